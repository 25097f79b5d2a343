"""The outside world: video (PyAV), per-frame records (params CSV), control logs, model files, temporary files,
figures (PNG) and reports (compare's CSV, JSON and markdown, published together).

Only this package and the CLI read or write files; everything else takes arrays and dataclasses.
"""
