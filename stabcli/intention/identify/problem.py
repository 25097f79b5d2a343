"""The identification problem of one channel: the measured track, the commands, the held-out blocks.

:class:`ChannelProblem` holds what every fit of a channel reads: the
zero-order-held commands on a grid ten times finer than the frames, the
channel's measured per-frame velocity (low-passed by the zero-phase filter
:func:`lowpass`), which samples count (:attr:`ChannelProblem.valid`) and the
contiguous time blocks of the k-fold validation (:meth:`ChannelProblem.folds`).
:class:`Packed` names the slots of the flat parameter vector the joint fit
optimises (per input ``(Kp, Tp, Td, L)``). :func:`level_axes` turns the
measured translation path into the level axes before x and y are fitted.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.errors import InputError
from stabcli.intention.vehicle import Fopdt, TanhStatic, channel_unit, hold_samples
from stabcli.types import COMMAND_NAMES, POSE_COLUMN, MotionTrack

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
#: Contiguous time blocks of the k-fold validation.
FOLDS = 5
#: Frames within this many seconds of a held-out block are left out of its training data.
GUARD_S = 0.5


def log_samples(log: MotionTrack) -> tuple[Array, Array]:
    """The control log's samples (times on the video's clock, s; commands (m, 4))."""
    if log.log_times_s is None or log.log_commands is None or not len(log.log_times_s):
        raise InputError("identification needs the control log's samples (MotionTrack.log_times_s)")
    return log.log_times_s, log.log_commands


@functools.lru_cache(maxsize=32)
def _butter2(cutoff_hz: float, fps: float) -> tuple[Array, Array, Array]:
    """The second-order Butterworth low-pass of :func:`lowpass` and its steady-state initial conditions
    (designed once per rate: a fit filters thousands of times, and ``filtfilt`` solves for the initial
    conditions on every call: a fifth of an identification's time)."""
    from scipy import signal  # scipy on first use: a parent that only reads the results need not import it

    b, a = signal.butter(2, min(cutoff_hz, 0.4 * fps) / (0.5 * fps))
    zi = signal.lfilter_zi(b, a)
    return (np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64), np.asarray(zi, dtype=np.float64))


#: ``scipy.signal.filtfilt``'s default padding for a second-order filter: ``3 * max(len(a), len(b))``.
_PADLEN = 9


def lowpass(x: Array, fps: float, cutoff_hz: float = 2.0) -> Array:
    """``x`` through the zero-phase (forward and backward) second-order Butterworth low-pass at ``cutoff_hz``.

    The same result as ``scipy.signal.filtfilt(b, a, x)`` (odd extension by its default pad length, each
    direction started in the steady state of its first sample), with the initial conditions computed
    once per filter.
    """
    b, a, zi = _butter2(float(cutoff_hz), float(fps))
    from scipy import signal

    x = np.asarray(x, dtype=np.float64)
    if len(x) <= _PADLEN:
        return np.asarray(signal.filtfilt(b, a, x), dtype=np.float64)  # filtfilt's own short-signal handling
    ext = np.concatenate([2.0 * x[0] - x[_PADLEN:0:-1], x, 2.0 * x[-1] - x[-2:-_PADLEN - 2:-1]])
    forward, _ = signal.lfilter(b, a, ext, zi=zi * ext[0])
    backward, _ = signal.lfilter(b, a, forward[::-1], zi=zi * forward[-1])
    return np.asarray(backward[::-1][_PADLEN:-_PADLEN], dtype=np.float64)


class Packed:
    """Named view of the flat parameter vector of a channel's joint fit.

    The optimiser sees one flat vector: per input, in the order of the
    channel's commands, the gain ``Kp``, the time constant ``Tp`` (s), the dead
    time ``Td`` (s) and the saturation limit ``L`` of the static part
    ``L tanh(q / L)``. A vector of the same layout (bounds, standard errors)
    is read through the same view. The view holds no copy: each accessor
    indexes (or slices) the vector it was given.

    Parameters
    ----------
    vector : array, shape (4 m,)
        The packed parameters of ``m`` inputs.
    """

    #: Slots per input, and each slot's offset in an input's block.
    WIDTH = 4
    KP, TP, TD, LIMIT = range(WIDTH)
    #: The slots the model is nonlinear in, ``(Tp, Td, L)``: offsets within an input's block.
    SHAPE = slice(TP, WIDTH)

    def __init__(self, vector: Array) -> None:
        self.vector = vector

    def _slot(self, i: int, slot: int) -> float:
        value: float = self.vector[self.WIDTH * i + slot]  # numpy's scalar as indexing gives it, unconverted
        return value

    def kp(self, i: int) -> float:
        """Input ``i``'s gain."""
        return self._slot(i, self.KP)

    def tp(self, i: int) -> float:
        """Input ``i``'s time constant, s."""
        return self._slot(i, self.TP)

    def td(self, i: int) -> float:
        """Input ``i``'s dead time, s."""
        return self._slot(i, self.TD)

    def limit(self, i: int) -> float:
        """Input ``i``'s saturation limit."""
        return self._slot(i, self.LIMIT)

    def input(self, i: int) -> Array:
        """Input ``i``'s ``(Kp, Tp, Td, L)``."""
        return self.vector[self.WIDTH * i: self.WIDTH * (i + 1)]

    def fopdt(self, i: int) -> Array:
        """Input ``i``'s FOPDT ``(Kp, Tp, Td)``."""
        return self.vector[self.WIDTH * i + self.KP: self.WIDTH * i + self.TD + 1]

    def shape(self, i: int) -> Array:
        """Input ``i``'s ``(Tp, Td, L)``: what its unit-gain response depends on."""
        return self.vector[self.WIDTH * i + self.TP: self.WIDTH * (i + 1)]

    def gains(self) -> Array:
        """Every input's ``Kp``, in input order."""
        return self.vector[self.KP::self.WIDTH]

    @classmethod
    def gain_slots(cls, m: int) -> NDArray[np.int_]:
        """The indices of the ``m`` gains in the vector."""
        return cls.WIDTH * np.arange(m) + cls.KP

    @classmethod
    def pack(cls, inputs: Iterable[Sequence[float]]) -> Array:
        """The vector of the inputs' ``(Kp, Tp, Td, L)``, in the order given."""
        return np.concatenate([list(p) for p in inputs])

    @classmethod
    def repeat(cls, per_input: Array, m: int) -> Array:
        """A per-input ``(Kp, Tp, Td, L)`` vector (e.g. a bound) repeated for ``m`` inputs."""
        return np.tile(per_input, m)


def saturation(limit: float) -> TanhStatic:
    """The static part of the joint fit, ``L tanh(q / L)`` at ``limit``."""
    return TanhStatic(float(limit))


def saturations(commands: tuple[str, ...], params: Array) -> dict[str, Any]:
    """Each input's saturation at its fitted limit in ``params`` (:class:`Packed`)."""
    packed = Packed(params)
    return {c: saturation(packed.limit(i)) for i, c in enumerate(commands)}


class ChannelProblem:
    """The data of one channel on the fine grid and at the frames."""

    def __init__(self, log: MotionTrack, channel: str, lowpass_hz: float) -> None:
        self.channel = channel
        self.fps = log.fps
        self.dt = float(np.median(np.diff(log.time_s)))
        self.fine = 10
        self.fine_dt = self.dt / self.fine
        t_end = float(log.time_s[-1])
        self.fine_t = np.arange(0.0, t_end + self.fine_dt, self.fine_dt)
        q_fine = hold_samples(*log_samples(log), self.fine_t)
        self.q: dict[str, Array] = {c: q_fine[:, i] for i, c in enumerate(COMMAND_NAMES)}
        q_frames = hold_samples(*log_samples(log), log.time_s)
        self.q_frames: dict[str, Array] = {c: q_frames[:, i] for i, c in enumerate(COMMAND_NAMES)}
        pos = log.poses[:, POSE_COLUMN[channel]] / channel_unit(channel, log.width)
        self.time_s = log.time_s
        incr = np.diff(pos)
        dts = np.diff(log.time_s)
        valid = log.valid[1:] & log.valid[:-1] & (dts > 0)
        vel = np.where(valid, incr / np.where(dts > 0, dts, 1.0), 0.0)
        # Failed frames: interpolate the velocity so the filter is not disturbed.
        if not valid.all() and valid.any():
            k = np.arange(len(vel))
            vel = np.interp(k, k[valid], vel[valid])
        self.valid = valid
        self.lowpass_hz = lowpass_hz
        self.measured = lowpass(vel, log.fps, lowpass_hz)
        self.raw_velocity = vel
        # Frame k's position increment spans [t_{k-1}, t_k]: sample the fine
        # model's integral at the frame times.
        self.frame_idx = np.clip(np.round(log.time_s / self.fine_dt).astype(int), 0, len(self.fine_t) - 1)

    def input_velocity(self, command: str, static: Any, kp: float, tp: float, td: float) -> Array:
        """One input's frame-averaged model velocity (not low-passed)."""
        u = static(self.q[command])
        v = Fopdt(kp, tp, td).simulate(u, self.fine_dt)
        pos = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * self.fine_dt)])
        p = pos[self.frame_idx]
        return np.asarray(np.diff(p) / np.diff(self.time_s), dtype=np.float64)

    def parts(self, commands: tuple[str, ...], statics: dict[str, Any], params: Array) -> list[Array]:
        """Each input's frame velocity; ``params`` holds ``(Kp, Tp, Td, L)`` per input (:class:`Packed`)."""
        packed = Packed(params)
        return [self.input_velocity(c, statics[c], *packed.fopdt(i)) for i, c in enumerate(commands)]

    def model_velocity(self, commands: tuple[str, ...], statics: dict[str, Any], params: Array) -> Array:
        """The channel's low-passed model velocity."""
        total = np.zeros(len(self.time_s) - 1)
        for part in self.parts(commands, statics, params):
            total += part
        return lowpass(total, self.fps, self.lowpass_hz)

    def folds(self, k: int) -> list[tuple[Mask, Mask]]:
        """``(train, test)`` masks of the velocity samples for each contiguous held-out block."""
        n = len(self.valid)
        idx = np.arange(n)
        edges = np.linspace(0, n, k + 1).astype(int)
        guard = round(GUARD_S * self.fps)
        out = []
        for a, b in itertools.pairwise(edges):
            test = self.valid & (idx >= a) & (idx < b)
            train = self.valid & ~((idx >= a - guard) & (idx < b + guard))
            out.append((train, test))
        return out


def level_axes(log: MotionTrack) -> MotionTrack:
    """``log`` with its translation path turned from the first frame's axes into the level ones.

    The path is measured in the axes of frame 0, which that frame's roll jitter turns; the
    commands move the camera along the level axes. Unturned, a commanded sideways motion leaks
    into the vertical channel by ``sin`` of that roll (docs/decisions.md: level_axes), which the
    vertical fit then takes as noise or as a command. The
    level axes are the median measured roll in frame 0's axes (the horizon is level on average;
    the stabilize filter turns the model's motion by its causal estimate of the same angle,
    :meth:`~stabcli.intention.kalman.IntentionEstimator.predict`). Only where no command drives the
    angle (an acro FPV camera rolls on purpose: the filter then does not turn either).
    """
    valid = np.asarray(log.valid, dtype=bool)
    if not valid.any():
        return log
    angle = float(np.median(log.poses[valid, POSE_COLUMN["angle"]]))
    if angle == 0.0:
        return log
    c, s = math.cos(angle), math.sin(angle)
    poses = np.array(log.poses, dtype=np.float64)
    ix, iy = POSE_COLUMN["x"], POSE_COLUMN["y"]
    x, y = poses[:, ix].copy(), poses[:, iy].copy()
    poses[:, ix] = c * x + s * y
    poses[:, iy] = -s * x + c * y
    return replace(log, poses=poses)
