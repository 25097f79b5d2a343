"""Files in, files out: one stabilization job, a batch of them, and ``identify`` on files.

============  ==============================================================
module        what
============  ==============================================================
settings      RunSettings, ControlsOptions, StabilizeJob, OutputPaths
prepare       InputPlan (method, auto, passes); prepare_job: log, offset, model
run           stabilize_file: the plan's second stage, encoding, publishing
summary       Summary, its JSON and final line; warnings
batch         stabilize_input, --skip-existing, --jobs workers
processes     the identification child, worker init, signals, forking
identify      identify_file
============  ==============================================================
"""
