"""Which commands a flight excites enough to fit, and which stretches identification leaves out.

A command is a candidate only when it is used enough (:func:`excitation`:
above 0.1 in :data:`MIN_ACTIVE_SHARE` of the flight, at :data:`MIN_LEVELS`
distinct amplitudes). Where the vehicle did not follow its commands (a
limit, the ground: :func:`stalled_samples`), the channel is identified again
without those samples.
"""

from __future__ import annotations

import numpy as np

from stabcli.errors import InputError
from stabcli.intention.identify.problem import GUARD_S, Array, Mask, log_samples
from stabcli.intention.vehicle import hold_samples
from stabcli.types import COMMAND_NAMES, MotionTrack

#: Excitation a command needs to be a candidate: share of the flight above 0.1, distinct amplitudes.
#: Three amplitudes let the static part (the saturation, network or polynomial) be told from a
#: gain, which a model meant for other flights needs; ``--model auto``, whose model only ever
#: sees the commands of the flight it was fitted on, asks for fewer (``min_levels``).
MIN_ACTIVE_SHARE = 0.05
MIN_LEVELS = 3
#: Stalls (:func:`stalled_samples`): the window (s), the factor by which the model's motion
#: there exceeds the camera's, and the largest share of a flight that may be left out (chosen
#: on a synthetic flight held at a zoom limit, tests/test_identify.py).
STALL_WINDOW_S = 0.5
STALL_FACTOR = 2.0
MAX_STALLED_SHARE = 0.5


def excitation(log: MotionTrack, command: str) -> tuple[float, int]:
    """Share of the frames where ``command`` is above 0.1, and its distinct amplitudes (0.1 steps)."""
    q = hold_samples(*log_samples(log), log.time_s)[:, COMMAND_NAMES.index(command)]
    active = float(np.mean(np.abs(q) > 0.1))
    levels = len({round(float(x), 1) for x in q if abs(x) > 0.1})
    return active, levels


def is_excited(log: MotionTrack, command: str, min_levels: int = MIN_LEVELS) -> bool:
    """``command`` is used enough to be fitted: :data:`MIN_ACTIVE_SHARE` of the flight, ``min_levels`` amplitudes."""
    active, levels = excitation(log, command)
    return active >= MIN_ACTIVE_SHARE and levels >= min_levels


def check_excitation(log: MotionTrack, channel: str, commands: tuple[str, ...], source: str,
                     min_levels: int = MIN_LEVELS) -> None:
    """Each of ``commands`` (given for ``channel``) is used enough (:func:`is_excited`), else an :class:`InputError`."""
    for c in commands:
        active, levels = excitation(log, c)
        if active < MIN_ACTIVE_SHARE or levels < min_levels:
            raise InputError(
                f"{source}: too little excitation on channel {channel}: command '{c}' is above 0.1 in "
                f"{100 * active:.0f} % of the flight at {levels} distinct amplitude(s); identification needs "
                f"holds of at least 0.5 s at several amplitudes of both signs (stabcli synth --commands rich "
                f"shows such a flight)")


def stalled_samples(valid: Mask, measured: Array, model: Array, fps: float) -> Mask:
    """Velocity samples where the vehicle did not follow its commands (see :data:`STALL_FACTOR`).

    A sample is stalled when, over the :data:`STALL_WINDOW_S` window around it, the
    model moves :data:`STALL_FACTOR` times more than the camera (RMS) and its error is
    above its typical (median) error over the flight: the commands moved the model,
    not the camera (a vehicle on the ground or at an altitude, zoom or geofence limit,
    a stick the controller ignored). Motion the
    model misses (a command not in the model) is not a stall: there the camera moves.
    Dilated by :data:`~stabcli.intention.identify.problem.GUARD_S` (the zero-phase
    low-pass spreads each sample); none when more than :data:`MAX_STALLED_SHARE` of
    the flight would go (then the model is wrong, not the flight).
    """
    if not valid.any():
        return np.zeros_like(valid)
    kernel = np.ones(max(3, round(STALL_WINDOW_S * fps)))
    count = np.maximum(np.convolve(valid.astype(np.float64), kernel, "same"), 1.0)

    def mean_sq(x: Array) -> Array:
        return np.asarray(np.convolve(np.where(valid, x, 0.0) ** 2, kernel, "same") / count, dtype=np.float64)

    err, moved, modelled = mean_sq(model - measured), mean_sq(measured), mean_sq(model)
    typical = float(np.median(err[valid]))
    bad = valid & (err > typical) & (modelled > STALL_FACTOR**2 * moved)
    if not bad.any():
        return bad
    g = round(GUARD_S * fps)
    bad = np.convolve(bad.astype(np.float64), np.ones(2 * g + 1), "same") > 0.5
    bad &= valid
    if bad.sum() > MAX_STALLED_SHARE * valid.sum():
        return np.zeros_like(valid)
    return np.asarray(bad, dtype=np.bool_)
