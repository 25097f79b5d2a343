"""Synthetic MAV flights with ground truth (``stabcli synth``), for tests and benchmarks.

config (SynthConfig, random streams) -> commands (the pilot's commands) ->
simulate (intended path through :mod:`stabcli.intention.vehicle`, jitter,
truth) -> render (frames, ``flight.mp4``); flight writes the four files, and with
an :class:`~stabcli.synth.fclog.FcLogConfig` the flight controller's log of
:mod:`stabcli.synth.fclog` (:mod:`stabcli.synth.fclog_files`) too.
"""
