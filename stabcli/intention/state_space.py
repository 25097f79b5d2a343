"""The channels' state-space models (paper eq. 7 in state form), and the whole-array filter over one.

:func:`free_model` (constant velocity: the no-input filter), :func:`level_model`
(a random walk: a level horizon) and :func:`control_model` (the MAV model with
its commands, the dead time fed from :class:`DelayedInputs`) build one
channel's matrices at one frame interval; :func:`run_filter` runs a whole
array through them (the reference the streaming
:class:`~stabcli.intention.kalman.ChannelFilter` is tested against).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from stabcli.intention.gaussian import predict, update, white_acceleration_noise

Array = NDArray[np.float64]


#: Longest dead time in frames (the ring buffer of :class:`DelayedInputs`):
#: far beyond 10 s (the model file's limit) at 240 fps (2400 frames); reached
#: only with an implausible frame rate.
MAX_DELAY_FRAMES = 1 << 20


@dataclass(frozen=True)
class StateModel:
    """Matrices of one linear-Gaussian channel model at one sample interval.

    Attributes
    ----------
    F : array, shape (n, n)
    B : array, shape (n, m)
        Input matrix of the known input ``w_k`` of step ``k``: per input
        ``i``, ``u_{i, k-1-d_i}``, its input ``d_i`` frames before ``u_{k-1}``
        (:class:`DelayedInputs`).
    H : array, shape (1, n)
    Q : array, shape (n, n)
    R : array, shape (1, 1)
    delays : tuple of int
        ``d_i``, the whole frames of dead time of each input (``()``: no input).
    """

    F: Array
    B: Array
    H: Array
    Q: Array
    R: Array
    delays: tuple[int, ...] = ()


class DelayedInputs:
    """The known input of each step: past inputs, delayed by the dead time, from a ring buffer.

    :meth:`push` takes the inputs ``u_{k-1}`` (one per input of the channel)
    and returns ``w_k`` (see :class:`StateModel`) and which of its entries
    lie before the first frame (taken as 0, see :func:`step_noise`).

    Parameters
    ----------
    delays : tuple of int
        Whole frames of dead time of each input, each at most
        :data:`MAX_DELAY_FRAMES`.
    """

    def __init__(self, delays: tuple[int, ...]) -> None:
        if any(not 0 <= d <= MAX_DELAY_FRAMES for d in delays):
            raise ValueError(f"delays must be in [0, {MAX_DELAY_FRAMES}] frames, got {delays}")
        self.delays = delays
        self._d = np.asarray(delays, dtype=np.intp)
        self._cols = np.arange(len(delays))
        self._len = max(delays, default=0) + 1
        self._buf = np.zeros((self._len, len(delays)))
        self._pos = -1  # row of the newest input
        self.pushes = 0

    def push(self, u_prev: Array) -> tuple[Array, NDArray[np.bool_]]:
        """Store ``u_{k-1}``; return ``w_k``, shape ``(m,)``, and which entries are from before the first frame."""
        self._pos = (self._pos + 1) % self._len
        self._buf[self._pos] = u_prev
        self.pushes += 1
        w = np.array(self._buf[(self._pos - self._d) % self._len, self._cols], dtype=np.float64)
        return w, self._d >= self.pushes


@dataclass(frozen=True)
class InputDynamics:
    """Discretised FOPDT of one input, in channel units per second."""

    a: float
    g0: float
    g1: float
    delay: int


#: The frame interval at which the jitter settings are stated (30 fps).
REFERENCE_DT_S = 1.0 / 30.0


def measurement_noise(jitter: float, dt_s: float) -> Array:
    """R of one frame: the jitter's spectral density, ``jitter`` per frame at 30 fps.

    The jitter settings are the per-frame standard deviation at 30 fps; as a
    noise density they hold at every rate, so a frame at 60 fps (half the
    integration time) carries twice the variance and one at 10 fps a third,
    and the filter keeps the same bandwidth in Hz whatever the frame rate.
    """
    return np.array([[jitter**2 * REFERENCE_DT_S / max(dt_s, 1e-6)]])


def free_model(dt_s: float, accel: float, jitter: float) -> StateModel:
    """Constant velocity ``[p, v]`` with white-noise acceleration ``accel``."""
    dt = dt_s
    return StateModel(
        F=np.array([[1.0, dt], [0.0, 1.0]]), B=np.zeros((2, 0)), H=np.array([[1.0, 0.0]]),
        Q=white_acceleration_noise(dt, accel**2),
        R=measurement_noise(jitter, dt_s),
    )


def level_model(dt_s: float, drift: float, jitter: float) -> StateModel:
    """Random walk ``p_k = p_{k-1} + w`` (``drift`` per sqrt(s)): a level horizon that only creeps."""
    return StateModel(
        F=np.eye(1), B=np.zeros((1, 0)), H=np.ones((1, 1)),
        Q=np.array([[drift**2 * dt_s]]), R=measurement_noise(jitter, dt_s),
    )


def control_model(
    dt_s: float, inputs: list[InputDynamics], drift: float, model_noise: float, jitter: float
) -> StateModel:
    """The MAV model with control input (see module docstring for the state).

    Layout: ``[p, b, v_1, s_1, v_2, s_2, ...]``; the known input ``w_k`` holds,
    per input ``i``, ``u_{i, k-1-d_i}`` (:class:`DelayedInputs`), and ``s_i``
    keeps it for the next step's ``u_{i, k-2-d_i}``.
    """
    m = len(inputs)
    n = 2 + 2 * m
    F = np.zeros((n, n))
    B = np.zeros((n, m))
    Q = np.zeros((n, n))
    F[0, 0] = 1.0
    F[1, 1] = 1.0
    Q[1, 1] = drift**2 * dt_s
    for i, inp in enumerate(inputs):
        iv, held = 2 + 2 * i, 3 + 2 * i
        # v_k = a v_{k-1} + g0 u_{k-1-d} + g1 u_{k-2-d}
        F[iv, iv] = inp.a
        B[iv, i] = inp.g0
        F[iv, held] = inp.g1
        # p_k = p_{k-1} + dt/2 (v_{k-1} + v_k)  (trapezoid)
        F[0, :] += 0.5 * dt_s * F[iv, :]
        B[0, :] += 0.5 * dt_s * B[iv, :]
        F[0, iv] += 0.5 * dt_s
        # s_k = u_{k-1-d}
        B[held, i] = 1.0
        Q[iv, iv] = model_noise**2 * dt_s
    H = np.zeros((1, n))
    H[0, 0] = 1.0
    H[0, 1] = 1.0
    return StateModel(F=F, B=B, H=H, Q=Q, R=measurement_noise(jitter, dt_s), delays=tuple(inp.delay for inp in inputs))


def initial_variance(jitter: float) -> float:
    """The variance of every state at the first frame, and of the inputs before it."""
    return jitter**2 * 1e-2


def step_noise(model: StateModel, before_start: NDArray[np.bool_], jitter: float) -> Array:
    """Process noise of a step whose delayed inputs ``before_start`` lie before the first frame.

    Those inputs were never seen (the commands are read from the first frame
    on): 0 in the mean, with :func:`initial_variance`, entering through their
    column of ``B``. While the dead time of an input has not yet passed since
    the first frame, the filter so stays as unsure of the motion in the
    pipeline as it is of the initial velocity.
    """
    if not before_start.any():
        return model.Q
    b = model.B[:, before_start]
    return np.asarray(model.Q + initial_variance(jitter) * (b @ b.T), dtype=np.float64)


def initial_covariance(model: StateModel, jitter: float) -> Array:
    """Initial P: the first frame defines the origin, but its measurement carries that
    frame's jitter, so the intended position starts known to within one measurement's
    variance ``R`` (later frames then average the first frame's shake out instead of
    keeping it as an offset of the whole path); velocities start at rest but uncertain."""
    n = model.F.shape[0]
    P = np.eye(n) * initial_variance(jitter)
    P[0, 0] = model.R[0, 0]
    return P


def run_filter(
    model_at: Callable[[float], StateModel], z: Array, u: Array, dt: Array, valid: NDArray[np.bool_], jitter: float
) -> tuple[Array, Array]:
    """Whole-array reference of :class:`ChannelFilter` (the functional form of the same equations).

    Parameters
    ----------
    model_at : callable
        ``dt_s -> StateModel``.
    z : array, shape (n,)
        Measurements (accumulated channel value); ``z[0]`` initialises.
    u : array, shape (n, m)
        Inputs ``u_k`` sampled at each frame (row ``k-1`` drives step ``k``,
        delayed by the model's ``delays``: step ``k`` takes row ``k-1-d``;
        before the first row, 0 with :func:`step_noise`).
    dt : array, shape (n,)
        ``dt[k]`` = interval from frame ``k-1`` to ``k`` (``dt[0]`` unused).
    valid : array of bool, shape (n,)
        False: no measurement at that frame (predict only).

    Returns
    -------
    intended : array, shape (n,)
        ``H x`` after each update.
    innovations : array, shape (n,)
        ``z - H x_prior`` (NaN where not valid).
    """
    m0 = model_at(float(dt[1]) if len(dt) > 1 else 1.0)
    x = np.zeros(m0.F.shape[0])
    x[0] = z[0]
    P = initial_covariance(m0, jitter)
    out = np.empty_like(z)
    innov = np.full_like(z, np.nan)
    out[0] = float((m0.H @ x)[0])

    for k in range(1, len(z)):
        m = model_at(float(dt[k]))
        if m.B.shape[1]:
            # The delayed inputs read straight from the whole array (the
            # streaming filter keeps them in a ring buffer instead).
            rows = k - 1 - np.asarray(m.delays, dtype=np.intp)
            before = rows < 0
            w = np.where(before, 0.0, u[np.maximum(rows, 0), np.arange(len(rows))])
            x, P = predict(x, P, m.F, step_noise(m, before, jitter), u=w, B=m.B)
        else:
            x, P = predict(x, P, m.F, m.Q)
        if valid[k]:
            innov[k] = z[k] - float((m.H @ x)[0])
            x, P = update(x, P, z[k], m.R, m.H)
        out[k] = float((m.H @ x)[0])
    return out, innov
