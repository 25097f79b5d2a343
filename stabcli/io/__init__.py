"""The outside world: video (PyAV), per-frame records (params CSV), control logs, model files, temporary files.

Only this package and the CLI read or write files; everything else takes arrays and dataclasses.
"""
