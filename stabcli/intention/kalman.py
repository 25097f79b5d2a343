"""Motion intention: Kalman filters per motion channel (paper section 3.5).

Channels and their states (all causal, one frame at a time):

* **Commanded channels** (``scale`` <- pitch, ``x`` <- roll and yaw, ``y`` <-
  altitude, Table 1) use :func:`control_model`: the state-space form of the
  MAV model ``x_k = A x_{k-1} + B u_{k-1}``, ``z_k = C x_k`` with

  - ``p``: intended pose from the commands (integral of the velocity),
  - ``b``: a slowly varying drift / unmodelled-motion state (random walk), so
    the intended path follows the slow drift of the measured path (estimation
    errors add up, the model does not know the wind) instead of showing it,
  - per command ``i``: its velocity ``v_i`` (the FOPDT output) and ``s_i``,
    the delayed input it took last (``u_{k-1-d}`` after step ``k``, needed
    once more as ``u_{k-2-d}`` by the fractional part of the dead time),

  measured as ``z = p + b``; the intended pose is ``p + b`` after the update.
  ``u = f(q)`` is the command ``q`` passed through the static nonlinearity.
  The rest of the dead time is not in the state: the delayed inputs are past
  commands, known exactly, so :class:`DelayedInputs` keeps the past inputs in
  a ring buffer and feeds ``u_{k-1-d}`` as the known input of step ``k``
  (exact for whole and fractional frame delays). The inputs from before the
  first frame are not known: they are taken as 0 with the variance of the
  initial state (:func:`step_noise`), which is what a delay line of ``d + 1``
  such states did. The filter is that delay-line filter exactly, with
  ``2 + 2 m`` states whatever the dead time: 10 s at 240 fps (2400 frames of
  delay) costs a ring buffer of 2401 numbers per input, not 2400 states.
* The **no-input filter** (:func:`free_model`) for the same channels is a
  constant-velocity model (what Kalman stabilizers without commands do); it is
  used when no commands are given and as the fallback.
* The **angle** has no command in Table 1, but the camera's roll does wander
  (banked turns, a hand): it runs the same constant-velocity no-input filter
  (:func:`free_model`, acceleration noise ``free_accel_angle_deg``), so a slow
  rotation is followed instead of saturating the rotation budget
  (``horizon="follow"``), or the level filter (:func:`level_model`,
  ``horizon="level"``). A model that drives the angle (acro FPV: the roll
  stick rotates the image; units rad/s) makes it a commanded channel like the
  others, its constant-velocity filter the fallback, unless ``horizon="level"``
  (then the horizon is held level and the model's angle part is not used).

Pure functions build the matrices and run a whole array (the reference the
streaming class is tested against); :class:`ChannelFilter` runs the same
equations frame by frame (:mod:`stabcli.intention.gaussian`: filterpy's
equations, tested against filterpy); :class:`IntentionEstimator` runs all channels,
blends the commanded and no-input filters by their innovations and reports
when the model had to be dropped.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.config import FilterConfig
from stabcli.errors import ModelError
from stabcli.geometry import Similarity
from stabcli.intention.gaussian import LinearKalman, predict, update, white_acceleration_noise
from stabcli.intention.vehicle import VehicleModel, channel_unit
from stabcli.types import CHANNEL_NAMES, COMMAND_NAMES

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


def horizon_mode(angle_rad: Array, valid: NDArray[np.bool_], time_s: Array, config: FilterConfig,
                 commanded: bool = False) -> tuple[str, str]:
    """``level`` or ``follow`` for a whole measured roll path (``config.horizon="auto"``), and why.

    Level unless the 2 s moving average of the measured roll (frames whose
    motion was measured) leaves ``±horizon_roll_deg`` of its start.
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
    if wander > config.horizon_roll_deg:
        return "follow", f"auto: the measured roll's 2 s average wanders {wander:.2f} deg (> {config.horizon_roll_deg})"
    return "level", f"auto: the measured roll's 2 s average stays within {wander:.2f} deg"


def level_horizon(angle_rad: Array, valid: NDArray[np.bool_], time_s: Array, restart: NDArray[np.bool_],
                  config: FilterConfig) -> Array:
    """The intended roll of a whole path under :func:`level_model`, frame by frame (causal).

    The same filter the streaming estimator runs with ``horizon="level"``
    (:func:`run_filter` is its whole-array reference), restarted where the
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


class ChannelFilter:
    """Streaming Kalman filter of one channel (:class:`~stabcli.intention.gaussian.LinearKalman`).

    The matrices are rebuilt when the frame interval changes by more than
    0.5 % (variable frame rate), otherwise reused.
    """

    def __init__(self, model_at: Callable[[float], StateModel], jitter: float, nominal_dt_s: float) -> None:
        self._model_at = model_at
        self._jitter = jitter
        self._dt: float | None = None
        self._model = model_at(nominal_dt_s)
        n, m = self._model.F.shape[0], self._model.B.shape[1]
        if m != len(self._model.delays):
            raise ValueError("StateModel.delays must give the dead time of each input (column of B)")
        self.kf = LinearKalman(dim_x=n)
        self.n_inputs = len(self._model.delays)
        self._inputs = DelayedInputs(self._model.delays)
        self._set_dt(nominal_dt_s)

    def _set_dt(self, dt_s: float) -> None:
        if self._dt is None or abs(dt_s - self._dt) > 0.005 * self._dt:
            model = self._model_at(dt_s)
            if model.delays != self._model.delays:
                raise ValueError("the dead time in frames must not change with the interval")
            self._dt = dt_s
            self._model = model
            self.kf.F, self.kf.H, self.kf.Q, self.kf.R = self._model.F, self._model.H, self._model.Q, self._model.R
            self.kf.B = self._model.B if self.n_inputs else None

    def start(self, z0: float) -> float:
        """Initialise on the first frame's measurement (no input before it)."""
        self.kf.x = np.zeros((self._model.F.shape[0], 1))
        self.kf.x[0, 0] = z0
        self.kf.P = initial_covariance(self._model, self._jitter)
        self._inputs = DelayedInputs(self._model.delays)
        return self.value()

    def predict(self, dt_s: float, u_prev: Array) -> float:
        """Time update from the previous frame using its inputs ``u_{k-1}`` (one per input)."""
        self._set_dt(dt_s)
        if self.n_inputs:
            w, before_start = self._inputs.push(np.asarray(u_prev, dtype=np.float64))
            self.kf.predict(u=w.reshape(-1, 1), Q=step_noise(self._model, before_start, self._jitter))
        else:
            self.kf.predict()
        return self.value()

    def update(self, z: float) -> float:
        """Measurement update; returns the innovation ``z - H x_prior`` (its predicted variance: :attr:`S`)."""
        self.kf.update(z)
        return self.kf.y

    @property
    def S(self) -> float:
        """The predicted variance of the last update's innovation, ``H P_prior H' + R``."""
        return float(self.kf.S)

    def value(self) -> float:
        return float((self.kf.H @ self.kf.x)[0, 0])

    def shift(self, delta: float) -> None:
        """Move the filtered position (the state's first element, which every model measures
        with weight 1) by ``delta``; velocities, inputs and covariance are kept."""
        self.kf.x[0, 0] += delta


class IntentionEstimator:
    """All four channels; the commanded filter blended with the no-input one.

    Per commanded channel, both filters run on the same measurements. Each
    update gives each filter's innovation ``e`` and its predicted variance
    ``S`` (state uncertainty plus jitter), so its log-likelihood. The
    evidence against the model is the exponentially weighted mean (time
    constant ``innovation_window_s``) of the log-likelihood ratio, free over
    model (:func:`evidence_against`), per second of video (stated per 30 fps
    frame, so the thresholds mean the same at every frame rate): innovations normalised by their
    predicted variance, so a filter that knows it is uncertain is not blamed
    for it, and each variance scaled by how far it misstated that filter's
    innovations over the last seconds (:data:`EVIDENCE_CALIBRATION_S`), under
    a Student-t likelihood with :data:`EVIDENCE_DOF` degrees of freedom, so
    a few outlying measurements (a moving object, a frame whose motion came
    out wrong) do not outweigh many that the model predicts well. The model's target weight is 1
    for ``D <= fallback_evidence_low``, 0 for ``D >= fallback_evidence_high``
    and linear between; the weight moves toward its target by at most
    ``dt / innovation_window_s`` per frame (falling four times faster) and
    never by so much that the output moves by more than the jitter level in
    one frame. The intended pose is ``w * model + (1 - w) * free``. A model
    that does not fit the vehicle is thereby never worse than the no-input
    filter for long.
    """

    def __init__(
        self,
        config: FilterConfig,
        width: int,
        nominal_dt_s: float,
        model: VehicleModel | None,
        model_noise_factor: Mapping[str, float] | None = None,
        record: bool = False,
        model_jitter_factor: Mapping[str, float] | None = None,
    ) -> None:
        self.config = config
        self.width = width
        self.model = model
        c = config
        w = float(width)
        self._jitter = {
            "angle": math.radians(c.jitter_angle_deg), "scale": c.jitter_log_scale,
            "x": c.jitter_xy * w, "y": c.jitter_xy * w,
        }
        self._drift = {
            "angle": math.radians(c.drift_angle_deg), "scale": c.drift_log_scale,
            "x": c.drift_xy * w, "y": c.drift_xy * w,
        }
        self._accel = {"scale": c.free_accel_log_scale, "x": c.free_accel_xy * w, "y": c.free_accel_xy * w}
        self._accel_angle = math.radians(c.free_accel_angle_deg)
        #: The configured model noise; ``model_noise_factor`` (per channel, from
        #: :func:`~stabcli.intention.noise.choose_model_noise`) multiplies it.
        self.configured_model_noise = {"angle": math.radians(c.model_angle_deg), "scale": c.model_log_scale,
                                       "x": c.model_xy * w, "y": c.model_xy * w}
        noise_factor = dict(model_noise_factor or {})
        self._model_noise = {ch: v * noise_factor.get(ch, 1.0)
                             for ch, v in self.configured_model_noise.items()}
        #: The configured jitter (measurement noise) per channel; the commanded filters' is
        #: ``model_jitter_factor`` times it.
        self.configured_jitter = dict(self._jitter)
        jitter_factor = dict(model_jitter_factor or {})
        self._model_jitter = {ch: v * jitter_factor.get(ch, 1.0) for ch, v in self._jitter.items()}
        #: ``record``: what each commanded filter was given, per channel (:meth:`likelihood`).
        self.trace: dict[str, list[tuple[Any, ...]]] | None = {} if record else None
        self.nominal_dt_s = nominal_dt_s
        # The evidence is a rate: nats per second, stated per frame at 30 fps. A frame at 10 fps
        # spans three 30 fps frames, so its log-likelihood ratio counts a third per frame; the
        # thresholds then ask the same evidence per second at every frame rate (per frame, a
        # 0.3 s window holds 3 frames at 10 fps: their mean crosses a per-frame threshold by chance).
        self._evidence_rate = REFERENCE_DT_S / nominal_dt_s
        self.reset()

    def _dynamics(self, channel: str, dt_s: float) -> list[InputDynamics]:
        assert self.model is not None
        unit = channel_unit(channel, self.width)
        out = []
        for inp in self.model.channels[channel].inputs:
            fo = inp.dynamics
            # Whole frames of delay at the nominal interval (the delay line's
            # length); the remainder at the actual interval (variable frame rate).
            d = fo.discretise(self.nominal_dt_s)[3]
            if d > MAX_DELAY_FRAMES:
                raise ModelError(
                    f"vehicle model: channels.{channel} input {inp.command}: td_s = {fo.td_s:g} s is {d} frames "
                    f"at {1.0 / self.nominal_dt_s:.6g} fps, more than {MAX_DELAY_FRAMES} (an implausible frame rate?)"
                )
            theta = min(max(0.0, fo.td_s - d * dt_s), dt_s * (1.0 - 1e-9))
            a, g0, g1, _ = fo.discretise(dt_s, theta)
            out.append(InputDynamics(a, g0 * unit, g1 * unit, d))
        return out

    def _control_model(self, channel: str, dt_s: float, model_noise: float | None = None,
                       jitter: float | None = None) -> StateModel:
        """The commanded channel's state-space model at interval ``dt_s`` (``model_noise``,
        ``jitter``: instead of its own)."""
        j = self._model_jitter[channel] if jitter is None else jitter
        noise = self._model_noise[channel] if model_noise is None else model_noise
        return control_model(dt_s, self._dynamics(channel, dt_s), self._drift[channel], noise, j)

    def likelihood(self, channel: str, model_noise: float, jitter: float | None = None) -> tuple[float, int]:
        """The log-likelihood (nats, Student-t as :func:`innovation_log_likelihood`) of what the
        commanded filter of ``channel`` was given (``record=True``), replayed through the same
        filter with ``model_noise`` (channel units per sqrt(s)) and ``jitter`` (its measurement
        noise; None: the configured), and the number of updates."""
        assert self.trace is not None, "record=True first"
        j = self._jitter[channel]
        f: ChannelFilter | None = None
        total, updates = 0.0, 0
        for event in self.trace.get(channel, []):
            if event[0] == "start":
                f = ChannelFilter(partial(self._control_model, channel, model_noise=model_noise,
                                          jitter=j if jitter is None else jitter), j, self.nominal_dt_s)
                f.start(event[1])
            elif f is None:
                continue
            elif event[0] == "predict":
                f.predict(event[1], event[2])
            elif event[0] == "shift":
                f.shift(event[1])
            else:
                e = f.update(event[1])
                total += innovation_log_likelihood(float(e), f.S)
                updates += 1
        return total, updates

    def likelihoods(self, channel: str, pairs: Sequence[tuple[float, float]]) -> tuple[Array, int]:
        """:meth:`likelihood` for many ``(model_noise, jitter)`` pairs at once, and the number of updates.

        The same filter equations (:class:`~stabcli.intention.gaussian.LinearKalman`'s, Joseph
        form) with the states and covariances of all pairs stacked: the matrices ``F``, ``B``
        and ``H`` do not depend on the noise, so one pass over the record serves every pair
        (:meth:`likelihood` is the reference, one filter per pair).
        """
        assert self.trace is not None, "record=True first"
        j0 = self._jitter[channel]
        g = len(pairs)
        total = np.zeros(g)
        updates = 0
        models: list[StateModel] = []
        Q = np.zeros((g, 0, 0))
        built_dt: float | None = None
        x = np.zeros((g, 0))
        P = np.zeros((g, 0, 0))
        inputs: DelayedInputs | None = None

        def build(dt_s: float) -> list[StateModel]:
            return [self._control_model(channel, dt_s, model_noise=q, jitter=r) for q, r in pairs]

        for event in self.trace.get(channel, []):
            if event[0] == "start":
                models, built_dt = build(self.nominal_dt_s), self.nominal_dt_s
                Q = np.stack([m.Q for m in models])
                n = models[0].F.shape[0]
                x = np.zeros((g, n))
                x[:, 0] = event[1]
                P = np.stack([initial_covariance(m, j0) for m in models])
                inputs = DelayedInputs(models[0].delays)
            elif inputs is None:
                continue
            elif event[0] == "predict":
                dt_s = float(event[1])
                if built_dt is None or abs(dt_s - built_dt) > 0.005 * built_dt:  # as ChannelFilter._set_dt
                    models, built_dt = build(dt_s), dt_s
                    Q = np.stack([m.Q for m in models])
                m0 = models[0]
                w, before = inputs.push(np.asarray(event[2], dtype=np.float64))  # a commanded filter has inputs
                x = x @ m0.F.T + (m0.B @ w)[None, :]
                step_q = np.stack([step_noise(m, before, j0) for m in models]) if before.any() else Q
                P = m0.F @ P @ m0.F.T + step_q
            elif event[0] == "shift":
                x[:, 0] += event[1]
            else:
                h = models[0].H[0]
                R = np.array([m.R[0, 0] for m in models])
                y = float(event[1]) - x @ h
                PHT = P @ h
                S = PHT @ h + R
                K = PHT / S[:, None]
                x = x + K * y[:, None]
                I_KH = np.eye(len(h))[None, :, :] - K[:, :, None] * h[None, None, :]
                P = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K[:, :, None] * K[:, None, :] * R[:, None, None]
                total += innovation_log_likelihood(y, S)
                updates += 1
        return total, updates

    def _record(self, channel: str, *event: Any) -> None:
        if self.trace is not None:
            self.trace.setdefault(channel, []).append(event)

    def reset(self) -> None:
        """Start over (the next :meth:`start` defines the origin)."""
        self.filters_free: dict[str, ChannelFilter] = {}
        self.filters_model: dict[str, ChannelFilter] = {}
        self.inputs: dict[str, tuple[str, ...]] = {}
        dt0 = self.nominal_dt_s
        for ch in CHANNEL_NAMES:
            j = self._jitter[ch]
            # The angle has no command in Table 1, but the camera's roll does
            # wander (banked turns, a hand): constant velocity, so a slow
            # rotation is followed without lag instead of saturating the
            # rotation budget; or held level. A model that drives the angle
            # (acro FPV) replaces "follow"; "level" keeps the horizon level.
            if ch == "angle":
                if self.config.horizon == "level":
                    model_at = partial(level_model, drift=self._drift["angle"], jitter=j)
                    self.filters_free[ch] = ChannelFilter(model_at, j, dt0)
                    continue
                model_at = partial(free_model, accel=self._accel_angle, jitter=j)
            else:
                model_at = partial(free_model, accel=self._accel[ch], jitter=j)
            self.filters_free[ch] = ChannelFilter(model_at, j, dt0)
            if self.model is not None and ch in self.model.channels and self.model.channels[ch].inputs:
                self.inputs[ch] = tuple(i.command for i in self.model.channels[ch].inputs)
                self.filters_model[ch] = ChannelFilter(partial(self._control_model, ch), j, dt0)
        # The axes the commanded motion is in (:meth:`_rotate_commanded_motion`): the level roll
        # (a slow random walk, as ``horizon="level"``), whatever the horizon shown.
        self.axes = ChannelFilter(partial(level_model, drift=self._drift["angle"], jitter=self._jitter["angle"]),
                                  self._jitter["angle"], dt0)
        # Not turned where the model drives the angle (acro FPV, see predict) or nothing is commanded.
        self._turns_motion = bool(self.filters_model) and "angle" not in self.filters_model
        self.weight = {ch: 1.0 for ch in self.filters_model}
        self._evidence = {ch: 0.0 for ch in self.filters_model}
        #: Per commanded channel, the running mean of ``e^2 / S`` of the model filter and of the
        #: no-input filter (:data:`EVIDENCE_CALIBRATION_S`): how far each one's predicted variance
        #: misstates its innovations on this video.
        self.calibration = {ch: [1.0, 1.0] for ch in self.filters_model}
        self._calibrated = {ch: 0 for ch in self.filters_model}  # updates in the calibration so far
        self.frames_dropped = {ch: 0 for ch in self.filters_model}
        self.first_drop_frame: dict[str, int | None] = {ch: None for ch in self.filters_model}
        self._u_prev: NDArray[np.float64] | None = None
        self._k = 0

    def _static_inputs(self, command: NDArray[np.float64]) -> dict[str, NDArray[np.float64]]:
        assert self.model is not None
        out = {}
        for ch in self.inputs:
            vals = [
                float(inp.static(np.array(command[COMMAND_NAMES.index(inp.command)])))
                for inp in self.model.channels[ch].inputs
            ]
            out[ch] = np.array(vals)
        return out

    def start(self, pose: Similarity, command: NDArray[np.float64]) -> Similarity:
        """First frame: the measured pose is the origin."""
        z = _pose_values(pose)
        for ch, f in self.filters_free.items():
            f.start(z[ch])
        for ch, f in self.filters_model.items():
            f.start(z[ch])
            self._record(ch, "start", z[ch])
        self.axes.start(z["angle"])
        self._u_prev = command.copy()
        self._k = 0
        return self._output()

    def restart(self, pose: Similarity, command: NDArray[np.float64]) -> Similarity:
        """Start over at ``pose`` (a scene cut), keeping the fallback weights."""
        weight = dict(self.weight)
        dropped = dict(self.frames_dropped)
        first = dict(self.first_drop_frame)
        calibration = {ch: list(c) for ch, c in self.calibration.items()}
        calibrated = dict(self._calibrated)
        k = self._k
        self.reset()
        self.weight, self.frames_dropped, self.first_drop_frame = weight, dropped, first
        self.calibration, self._calibrated = calibration, calibrated
        out = self.start(pose, command)
        self._k = k
        return out

    def predict(self, dt_s: float, command: NDArray[np.float64] | None = None) -> Similarity:
        """Time update to the current frame; returns the predicted intended pose.

        ``command``: the commands over the interval just ended (their time
        average from the log samples at their own times,
        :meth:`~stabcli.io.logs.series.ControlSeries.mean_between`); None: the
        command given at the previous frame, held over the interval.
        """
        assert self._u_prev is not None, "start() first"
        self._k += 1
        held = self._u_prev if command is None else command
        u = self._static_inputs(held) if self.model is not None else {}
        # The axes the model's motion is in, before this step (frame k-1's): the level roll. Not
        # where the model drives the angle (acro FPV: the roll stick turns the camera on purpose,
        # far from level; turning by the level roll cost 6 % on a synthetic FPV flight), nor
        # without commanded channels (nothing to turn; the level filter is then not run).
        angle = self.axes.value() if self._turns_motion else 0.0
        if self._turns_motion:
            self.axes.predict(dt_s, np.zeros(0))
        for ch, f in self.filters_free.items():
            f.predict(dt_s, np.zeros(0))
        moved = {}
        for ch, f in self.filters_model.items():
            before = f.value()
            f.predict(dt_s, u[ch])
            moved[ch] = f.value() - before
            self._record(ch, "predict", dt_s, u[ch])
        self._rotate_commanded_motion(angle, moved)
        return self._output()

    def _rotate_commanded_motion(self, angle: float, moved: dict[str, float]) -> None:
        """Turn this step's commanded translation into the axes of frame 0 (the path's coordinates).

        The model moves the camera along the level (intended) axes; the path is measured in the
        axes of the first frame, which that frame's roll jitter turns by ``angle`` (the level
        roll in frame 0's axes, :attr:`axes`: it converges to minus the first frame's jitter).
        Unturned, a commanded sideways motion leaks into the other axis by ``sin(angle)`` of it:
        on a bench flight whose first frame is rolled by 1.4 degrees, 2 px/s of vertical drift per
        100 px/s of yaw, which the filter then followed as model error. Applied to the commanded
        filters' positions as a known shift (recorded, so :meth:`likelihood` replays it).
        """
        if not angle or not ({"x", "y"} & moved.keys()):
            return
        dx, dy = moved.get("x", 0.0), moved.get("y", 0.0)
        c, s = math.cos(angle), math.sin(angle)
        for ch, delta in (("x", (c - 1.0) * dx - s * dy), ("y", s * dx + (c - 1.0) * dy)):
            if ch in self.filters_model and delta:
                self.filters_model[ch].shift(delta)
                self._record(ch, "shift", delta)

    def update(self, pose: Similarity | None, command: NDArray[np.float64], dt_s: float) -> Similarity:
        """Measurement update with the measured pose (None: no measurement)."""
        if pose is not None:
            z = _pose_values(pose)
            alpha = min(1.0, dt_s / self.config.innovation_window_s)
            if self._turns_motion:
                self.axes.update(z["angle"])
            for ch, f in self.filters_free.items():
                e_free = f.update(z[ch])
                if ch in self.filters_model:
                    fm = self.filters_model[ch]
                    e_model = fm.update(z[ch])
                    self._record(ch, "update", z[ch])
                    cal = self.calibration[ch]
                    d = evidence_against(e_model, fm.S * cal[0], e_free, f.S * cal[1])
                    if EVIDENCE_CALIBRATION_S > 0:
                        # The running mean over the updates so far (the configured 1 counting as
                        # EVIDENCE_CALIBRATION_PRIOR_S of them), exponential once they span
                        # EVIDENCE_CALIBRATION_S.
                        self._calibrated[ch] += 1
                        beta = max(min(1.0, dt_s / EVIDENCE_CALIBRATION_S),
                                   1.0 / (self._calibrated[ch] + EVIDENCE_CALIBRATION_PRIOR_S / dt_s))
                        cal[0] += beta * (min(e_model * e_model / fm.S, EVIDENCE_CALIBRATION_CLIP) - cal[0])
                        cal[1] += beta * (min(e_free * e_free / f.S, EVIDENCE_CALIBRATION_CLIP) - cal[1])
                    self._evidence[ch] += alpha * (d * self._evidence_rate - self._evidence[ch])
            if self.config.fallback:
                self._adapt_weights(alpha)
        self._u_prev = command.copy()
        return self._output()

    def shift(self, delta: Similarity) -> Similarity:
        """Move every channel's no-input filter by ``delta``; returns the intended pose after it.

        The crop window's projection (:class:`~stabcli.stabilizer.CausalStabilizer`): where the
        correction reached its bound, the no-input filter continues from the pose that was
        shown instead of the one that could not be, so its lag never grows beyond the window.
        The commanded filters keep their state: their pose is the pilot's intention, which the
        crop window limits on screen but does not change (a good model's path is right even
        where the window cannot show it all). So does a level horizon (``horizon="level"``):
        moved, its random walk would stay where the roll took it instead of level.
        """
        d = _pose_values(delta)
        for ch, f in self.filters_free.items():
            if ch == "angle" and self.config.horizon == "level":
                continue  # a level horizon is an intention too: it stays level, the window limits the view
            if d[ch]:
                f.shift(d[ch])
        return self._output()

    def _adapt_weights(self, alpha: float) -> None:
        c = self.config
        for ch in self.filters_model:
            evidence = self._evidence[ch]
            target = float(np.clip((c.fallback_evidence_high - evidence)
                                   / (c.fallback_evidence_high - c.fallback_evidence_low), 0.0, 1.0))
            w = self.weight[ch]
            # Drop fast, recover slowly: a model caught disagreeing is trusted
            # again only after a long stretch of agreement. And never faster
            # than moves the output by the jitter level in one frame: the blend
            # w * model + (1 - w) * free must not jump where the two disagree.
            gap = abs(self.filters_model[ch].value() - self.filters_free[ch].value())
            most = self._jitter[ch] / gap if gap > 0 else math.inf
            w += float(np.clip(target - w, -min(4.0 * alpha, most), min(alpha / 10.0, most)))
            self.weight[ch] = w
            if w < 0.5:
                self.frames_dropped[ch] += 1
                if self.first_drop_frame[ch] is None:
                    self.first_drop_frame[ch] = self._k

    def _output(self) -> Similarity:
        vals = {}
        for ch in CHANNEL_NAMES:
            free = self.filters_free[ch].value()
            if ch in self.filters_model:
                w = self.weight[ch]
                vals[ch] = w * self.filters_model[ch].value() + (1.0 - w) * free
            else:
                vals[ch] = free
        return Similarity(vals["angle"], vals["scale"], vals["x"], vals["y"])


#: Degrees of freedom of the Student-t likelihood of :func:`evidence_against`
#: (``math.inf``: Gaussian). 4 is the usual robust choice: the density is close
#: to the Gaussian within two standard deviations, and its tails grow only
#: logarithmically in the innovation. Measured motion has such tails: moving
#: objects, and frames whose motion was estimated wrong, give innovations of
#: tens of standard deviations that are not evidence about the vehicle.
EVIDENCE_DOF = 4.0

#: Time constant (s) of each filter's calibration in the evidence: the running mean of its
#: squared normalised innovations ``e^2 / S``, by which the evidence multiplies its predicted
#: variance, so the two filters are compared by the predictive densities they really have on this
#: video, not by the ones their configured noise claims. Uncalibrated, a filter whose ``S``
#: understates its innovations (the no-input filter under shake larger than the configured level,
#: or coloured shake at 10 fps: RMS normalised innovation 2.0 against the model filter's 1.3 on a
#: bench flight) is overconfident: the few frames where correlated shake happens to follow its
#: constant velocity give it a large likelihood, which dropped a right model for about 2 s at a
#: time. 10 s: long against the evidence's 0.3 s window, so a model that starts to disagree
#: mid-flight (a payload, the ground) is not calibrated into acceptance: on synthetic flights whose
#: vehicle changes its gain halfway (x0, x0.5, x1.6) at 10 fps, 2 s cost 7-15 % of error in the
#: changed half against no calibration, 10 s 3-6 %; on stabcli's synthetic tune set 1, 2, 5 and
#: 10 s gave the same errors within 2 %. Until the updates span it, the mean is over those so far
#: (with :data:`EVIDENCE_CALIBRATION_PRIOR_S`), so the calibration holds from the first seconds.
#: 0: no calibration.
EVIDENCE_CALIBRATION_S = 10.0
#: The configured variance counts as this many seconds of updates in the calibration's mean, so the
#: filters' start-up (their variances still settling) cannot calibrate either of them.
EVIDENCE_CALIBRATION_PRIOR_S = 2.0
#: A frame's squared normalised innovation counts at most this much in the calibration (4 sigma):
#: a cut or a moving object must not make a filter look uncertain for seconds.
EVIDENCE_CALIBRATION_CLIP = 16.0


def evidence_against(e_model: float, s_model: float, e_free: float, s_free: float,
                     dof: float = EVIDENCE_DOF) -> float:
    """One frame's log-likelihood ratio (nats) of the no-input filter over the model filter.

    Each filter's innovation ``e`` is weighed against its predicted variance
    ``S`` by a Student-t density with ``dof`` degrees of freedom and scale
    ``sqrt(S)``: ``(nu + 1)/2 (ln(1 + e_m^2/(nu S_m)) - ln(1 + e_f^2/(nu S_f))) + ln(S_m/S_f)/2``.
    With ``dof = inf`` this is the Gaussian ratio ``(e_m^2/S_m - e_f^2/S_f)/2 + ln(S_m/S_f)/2``.
    """
    return float(innovation_log_likelihood(e_free, s_free, dof) - innovation_log_likelihood(e_model, s_model, dof))


def innovation_log_likelihood(e: Any, s: Any, dof: float = EVIDENCE_DOF) -> Any:
    """One innovation's log-likelihood (nats, without the constant) under the Student-t of
    :func:`evidence_against`: ``-ln(S)/2 - (nu + 1)/2 ln(1 + e^2/(nu S))``; their difference
    between the two filters is :func:`evidence_against`. ``e``, ``s``: floats, or arrays (elementwise)."""
    if isinstance(e, np.ndarray) or isinstance(s, np.ndarray):
        sa = np.maximum(s, 1e-300)
        ra = e * e / sa
        fa = 0.5 * ra if math.isinf(dof) else 0.5 * (dof + 1.0) * np.log1p(ra / dof)
        return -fa - 0.5 * np.log(sa)
    sv = max(s, 1e-300)
    r = e * e / sv
    fit = 0.5 * r if math.isinf(dof) else 0.5 * (dof + 1.0) * math.log1p(r / dof)
    return -fit - 0.5 * math.log(sv)


def _pose_values(pose: Similarity) -> dict[str, float]:
    return {"angle": pose.angle_rad, "scale": pose.log_scale, "x": pose.tx_px, "y": pose.ty_px}
