"""The horizon of a whole measured path: level or follow (``horizon="auto"``), and the level one.

:func:`horizon_mode` decides from the measured roll whether the horizon is held
level or followed; :func:`level_horizon` runs the level filter
(:func:`~stabcli.intention.state_space.level_model`) over a whole path, the same
filter the streaming estimator runs with ``horizon="level"``
(:class:`~stabcli.intention.kalman.IntentionEstimator`).
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np
from numpy.typing import NDArray

from stabcli.config import FilterConfig
from stabcli.intention.state_space import level_model, run_filter

Array = NDArray[np.float64]


#: A measured roll's wander within this many standard deviations of the random walk the estimator's
#: own noise makes (its excursion over N frames: about ``sigma sqrt(N)``; 3 of them cover it 99 % of the time)
#: is drift of the estimate, not a roll of the camera.
NOISE_WANDER_SIGMAS = 3.0


def horizon_mode(angle_rad: Array, valid: NDArray[np.bool_], time_s: Array, config: FilterConfig,
                 commanded: bool = False, noise_sd_rad: float = 0.0) -> tuple[str, str]:
    """``level`` or ``follow`` for a whole measured roll path (``config.horizon="auto"``), and why.

    Level unless the 2 s moving average of the measured roll (frames whose
    motion was measured) leaves ``±horizon_roll_deg`` of its start, and leaves
    the band the estimator's own noise explains: the measured roll is the sum
    of every frame's estimate, so a per-frame noise of ``noise_sd_rad`` alone
    makes it wander like a random walk (about ``noise_sd_rad sqrt(N)`` over N
    frames; :data:`NOISE_WANDER_SIGMAS` of them). A gimbal holds the horizon
    while its estimated roll drifts by that much.
    ``commanded``: a command model drives the angle (acro FPV); ``auto`` then
    uses it (``follow``: the model's filter, its constant-velocity fallback).
    """
    if config.horizon != "auto":
        return config.horizon, "set"
    if commanded:
        return "follow", "auto: the command model drives the angle"
    ok = np.asarray(valid, dtype=bool)
    if ok.sum() < 2:
        return "level", "auto: too few measured frames to see the horizon roll"
    t, a = np.asarray(time_s, dtype=np.float64)[ok], np.asarray(angle_rad, dtype=np.float64)[ok]
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1 / 30
    k = max(1, int(round(2.0 / max(dt, 1e-6))))
    slow = np.convolve(a, np.ones(k) / k, mode="valid") if len(a) >= k else np.array([a.mean()])
    wander = float(np.degrees(np.max(np.abs(slow - a[0]))))
    drift = math.degrees(NOISE_WANDER_SIGMAS * noise_sd_rad * math.sqrt(len(a)))
    if wander > max(config.horizon_roll_deg, drift):
        return "follow", f"auto: the measured roll's 2 s average wanders {wander:.2f} deg (> {config.horizon_roll_deg})"
    if wander > config.horizon_roll_deg:
        return "level", (f"auto: the measured roll's 2 s average wanders {wander:.2f} deg, within the {drift:.2f} deg "
                         f"the estimator's own noise explains (a roll the camera did not make)")
    return "level", f"auto: the measured roll's 2 s average stays within {wander:.2f} deg"


def level_horizon(angle_rad: Array, valid: NDArray[np.bool_], time_s: Array, restart: NDArray[np.bool_],
                  config: FilterConfig) -> Array:
    """The intended roll of a whole path under :func:`~stabcli.intention.state_space.level_model`, frame by frame (causal).

    The same filter the streaming estimator runs with ``horizon="level"``
    (:func:`~stabcli.intention.state_space.run_filter` is its whole-array reference), restarted where the
    path starts a new segment (``restart``: scene cuts).
    """
    jitter = math.radians(config.jitter_angle_deg)
    drift = math.radians(config.drift_angle_deg)
    n = len(angle_rad)
    out = np.empty(n)
    starts = [0, *[int(i) for i in np.flatnonzero(restart) if i > 0], n]
    t = np.asarray(time_s, dtype=np.float64)
    for a, b in zip(starts[:-1], starts[1:]):
        dt = np.diff(t[a:b], prepend=t[a])
        dt[dt <= 0] = 1 / 30
        out[a:b], _ = run_filter(partial(level_model, drift=drift, jitter=jitter), np.asarray(angle_rad[a:b]),
                                 np.zeros((b - a, 0)), dt, np.asarray(valid[a:b], dtype=bool), jitter)
    return out
