"""Identify a vehicle model from a flight log (paper sections 3.1-3.4).

Input: the measured camera path of a flight (the accumulated pose that
``stabilize`` measures, same code) and the commands. Per channel of Table 1
(``scale`` <- pitch, ``x`` <- roll and yaw, ``y`` <- altitude):

1. **Dynamic linear part** (3.4): first order plus dead time
   ``Kp exp(-Td s) / (1 + Tp s)`` from the static output to the channel's
   velocity. Starting values come from a grid of time constants (gains by
   linear least squares); then one joint nonlinear least-squares fit over the
   whole log estimates every input's ``(Kp, Tp, Td, L)`` together (``x`` fits
   roll and yaw jointly), with the saturation ``L tanh(q / L)`` (unit slope at
   0, so ``Kp`` is the small-signal gain) as the static part during the fit.
   The model is simulated on a grid ten times finer than the frames from the
   zero-order-held commands and compared with the measured per-frame
   **position increments** (the measured velocity is a frame-averaged one),
   both low-passed by the same zero-phase filter to tame the jitter. Standard
   errors come from the Jacobian (assuming independent residuals).
2. **Static nonlinear part** (3.3), once, after the dynamic fit:
   steady-state points ``(q, v_ss)`` from the settled parts of constant-command
   holds (other inputs' contributions removed with the fitted dynamic model),
   fitted by a one-hidden-layer tanh network (5 neurons, several seeded
   restarts, minimum RMSE) and by the fifth-degree polynomial of eq. 6; both
   RMSEs are reported, as the paper does. The network fitted to ``v_ss / Kp``,
   shifted so that ``f(0) = 0``, becomes the model's static part. With fewer
   than six points the fitted saturation is kept instead.

Units are those of
:mod:`stabcli.intention.vehicle` (frame widths per second, log-scale per second,
seconds), so the model transfers across resolutions and frame rates.
"""

from __future__ import annotations

import itertools
import logging
import math
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from stabcli.errors import InputError, ModelError
from stabcli.intention.vehicle import (
    CHANNEL_INPUTS,
    ChannelModel,
    Fopdt,
    InputModel,
    MlpStatic,
    PolynomialStatic,
    VehicleModel,
    hold_samples,
    model_from_json,
)
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, POSE_COLUMN, MotionTrack

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
#: Minimum flight length accepted, seconds.
MIN_SECONDS = 8.0


def _samples(log: MotionTrack) -> tuple[Array, Array]:
    """The control log's samples (times on the video's clock, s; commands (m, 4))."""
    if log.log_times_s is None or log.log_commands is None or not len(log.log_times_s):
        raise InputError("identification needs the control log's samples (MotionTrack.log_times_s)")
    return log.log_times_s, log.log_commands


@dataclass
class InputFit:
    """Fit of one command's part of a channel."""

    command: str
    kp: float
    tp_s: float
    td_s: float
    kp_std: float = math.nan
    tp_std: float = math.nan
    td_std: float = math.nan
    network: MlpStatic | None = None
    polynomial: PolynomialStatic | None = None
    network_rmse: float = math.nan
    polynomial_rmse: float = math.nan
    static_points: tuple[Array, Array] = field(default_factory=lambda: (np.zeros(0), np.zeros(0)))


@dataclass
class ChannelFit:
    """Fit of one channel: its inputs and how well the model explains it."""

    channel: str
    inputs: list[InputFit]
    r2: float = math.nan
    nrmse: float = math.nan
    time_s: Array = field(default_factory=lambda: np.zeros(0))
    measured_velocity: Array = field(default_factory=lambda: np.zeros(0))
    model_velocity: Array = field(default_factory=lambda: np.zeros(0))


def _lowpass(x: Array, fps: float, cutoff_hz: float = 2.0) -> Array:
    cutoff = min(cutoff_hz, 0.4 * fps)
    b, a = signal.butter(2, cutoff / (0.5 * fps))
    return np.asarray(signal.filtfilt(b, a, x), dtype=np.float64)


def _mlp_forward(params: Array, q: Array, hidden: int) -> Array:
    w1, b1, w2, b2 = params[:hidden], params[hidden:2 * hidden], params[2 * hidden:3 * hidden], params[3 * hidden]
    return np.asarray(np.tanh(np.outer(q, w1) + b1) @ w2 + b2, dtype=np.float64)


def fit_static_network(q: Array, v: Array, hidden: int = 5, restarts: int = 10, seed: int = 0) -> tuple[MlpStatic, float]:
    """One hidden layer of ``hidden`` tanh neurons, least squares, seeded restarts.

    Inputs are commands in [-1, 1]; hidden weights and biases are bounded to
    +-6 and weights decayed lightly, so the curve stays smooth between points.

    Returns the network of minimum RMSE and that RMSE (units of ``v``).
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    rng = np.random.default_rng(seed)
    scale = float(np.std(v)) or 1.0
    best: tuple[float, Array] | None = None
    # Hidden weights and biases are bounded and all weights lightly decayed:
    # with a few dozen steady-state points an unconstrained network fits them
    # with near-step neurons that swing wildly between the points (and on the
    # ramps of real commands).
    lim = 6.0
    lower = np.concatenate([np.full(2 * hidden, -lim), np.full(hidden + 1, -np.inf)])
    upper = -lower
    decay = 1e-3 * scale

    def residual(p: Array) -> Array:
        return np.concatenate([_mlp_forward(p, q, hidden) - v, decay * p[: 3 * hidden]])

    reg = np.hstack([decay * np.eye(3 * hidden), np.zeros((3 * hidden, 1))])

    def jacobian(p: Array) -> Array:
        w1, b1, w2 = p[:hidden], p[hidden:2 * hidden], p[2 * hidden:3 * hidden]
        h = np.tanh(np.outer(q, w1) + b1)
        dh = (1.0 - h * h) * w2
        jac = np.hstack([dh * q[:, None], dh, h, np.ones((len(q), 1))])
        return np.vstack([jac, reg])

    for _ in range(restarts):
        p0 = np.concatenate([rng.uniform(-2.0, 2.0, hidden), rng.uniform(-1.0, 1.0, hidden),
                             rng.normal(0, scale, hidden), [0.0]])
        res = optimize.least_squares(residual, p0, jac=jacobian, bounds=(lower, upper), max_nfev=500)
        rmse = float(np.sqrt(np.mean((_mlp_forward(res.x, q, hidden) - v) ** 2)))
        if best is None or rmse < best[0]:
            best = (rmse, res.x)
    assert best is not None
    p = best[1]
    net = MlpStatic(tuple(map(float, p[:hidden])), tuple(map(float, p[hidden:2 * hidden])),
                    tuple(map(float, p[2 * hidden:3 * hidden])), float(p[3 * hidden]))
    return net, best[0]


def fit_static_polynomial(q: Array, v: Array, degree: int = 5) -> tuple[PolynomialStatic, float]:
    """Eq. 6: least-squares polynomial (highest power first) and its RMSE."""
    deg = min(degree, max(1, len(q) - 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        coef = np.polyfit(q, v, deg)
    coef = np.concatenate([np.zeros(degree - deg), coef])
    rmse = float(np.sqrt(np.mean((np.polyval(coef, q) - v) ** 2)))
    return PolynomialStatic(tuple(map(float, coef))), rmse


def _hold_segments(q: Array, t: Array, min_s: float) -> list[tuple[int, int]]:
    """Index ranges [i, j) where ``q`` stays constant for at least ``min_s``."""
    out = []
    i = 0
    n = len(q)
    while i < n:
        j = i + 1
        while j < n and abs(q[j] - q[i]) < 1e-3:
            j += 1
        if t[j - 1] - t[i] >= min_s:
            out.append((i, j))
        i = j
    return out


class _ChannelProblem:
    """The data of one channel on the fine grid and at the frames."""

    def __init__(self, log: MotionTrack, channel: str, lowpass_hz: float) -> None:
        self.channel = channel
        self.commands = CHANNEL_INPUTS[channel]
        self.fps = log.fps
        self.dt = float(np.median(np.diff(log.time_s)))
        self.fine = 10
        self.fine_dt = self.dt / self.fine
        t_end = float(log.time_s[-1])
        self.fine_t = np.arange(0.0, t_end + self.fine_dt, self.fine_dt)
        q_fine = hold_samples(*_samples(log), self.fine_t)
        self.q = {c: q_fine[:, COMMAND_NAMES.index(c)] for c in self.commands}
        q_frames = hold_samples(*_samples(log), log.time_s)
        self.q_frames = {c: q_frames[:, COMMAND_NAMES.index(c)] for c in self.commands}
        unit = 1.0 if channel == "scale" else float(log.width)
        pos = log.poses[:, POSE_COLUMN[channel]] / unit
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
        self.measured = _lowpass(vel, log.fps, lowpass_hz)
        self.raw_velocity = vel
        # Frame k's position increment spans [t_{k-1}, t_k]: sample the fine
        # model's integral at the frame times.
        self.frame_idx = np.clip(np.round(log.time_s / self.fine_dt).astype(int), 0, len(self.fine_t) - 1)

    def model_velocity(self, statics: dict[str, Any], params: Array, only: str | None = None) -> tuple[Array, list[Array]]:
        """Frame-averaged model velocity (low-passed), and each input's part.

        ``only``: simulate just that command, with ``params`` its (Kp, Tp, Td).
        """
        parts = []
        total = np.zeros(len(self.time_s) - 1)
        for i, c in enumerate(self.commands if only is None else (only,)):
            kp, tp, td = params[3 * i: 3 * i + 3]
            u = statics[c](self.q[c])
            v = Fopdt(kp, tp, td).simulate(u, self.fine_dt)
            pos = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * self.fine_dt)])
            p = pos[self.frame_idx]
            frame_v = np.diff(p) / np.diff(self.time_s)
            parts.append(frame_v)
            total += frame_v
        return _lowpass(total, self.fps, self.lowpass_hz), parts

    def residual(self, statics: dict[str, Any], params: Array) -> Array:
        model, _ = self.model_velocity(statics, params)
        return (model - self.measured)[self.valid]


def _check_excitation(log: MotionTrack, channel: str, source: str) -> None:
    q_frames = hold_samples(*_samples(log), log.time_s)
    for c in CHANNEL_INPUTS[channel]:
        q = q_frames[:, COMMAND_NAMES.index(c)]
        active = float(np.mean(np.abs(q) > 0.1))
        levels = len({round(float(x), 1) for x in q if abs(x) > 0.1})
        if active < 0.05 or levels < 3:
            raise InputError(
                f"{source}: too little excitation on channel {channel}: command '{c}' is above 0.1 in "
                f"{100 * active:.0f} % of the flight at {levels} distinct amplitude(s); identification needs "
                f"holds of at least 0.5 s at several amplitudes of both signs (stabcli synth --commands rich "
                f"shows such a flight)")


def _saturation(limit: float) -> Any:
    return lambda q: limit * np.tanh(q / limit)


def identify_channel(log: MotionTrack, channel: str, *, lowpass_hz: float = 2.0, seed: int = 0) -> ChannelFit:
    """Identify one channel (see the module docstring).

    1. Initial time constants from a grid (gains by linear least squares).
    2. Joint least squares of every input's ``(Kp, Tp, Td, L)`` with the
       saturation ``L tanh(q / L)`` (unit slope at 0, so ``Kp`` is the
       small-signal gain) as the static part during the dynamic fit.
    3. Steady-state points ``(q, v_ss)`` from the settled parts of holds; the
       network and the eq. 6 polynomial are fitted to them (RMSEs reported);
       the network fitted to ``v_ss / Kp`` becomes the model's static part.
    """
    prob = _ChannelProblem(log, channel, lowpass_hz)
    n_in = len(prob.commands)
    linear = {c: (lambda q: q) for c in prob.commands}
    grid = [(tp, td) for tp in (0.05, 0.1, 0.2, 0.35, 0.6, 1.0, 1.6) for td in (0.0, 0.05, 0.1, 0.2, 0.35, 0.5)]
    unit = {c: [prob.model_velocity(linear, np.array([1.0, tp, td]), only=c)[0] for tp, td in grid]
            for c in prob.commands}
    meas = prob.measured[prob.valid]
    best: tuple[float, Array] | None = None
    for combo in itertools.product(range(len(grid)), repeat=n_in):
        design = np.column_stack([unit[c][j][prob.valid] for c, j in zip(prob.commands, combo)])
        gains, *_ = np.linalg.lstsq(design, meas, rcond=None)
        cost = float(np.sum((design @ gains - meas) ** 2))
        if best is None or cost < best[0]:
            best = (cost, np.concatenate([[g, *grid[j], 2.0] for g, j in zip(gains, combo)]))
    assert best is not None

    def unpack(p: Array) -> tuple[dict[str, Any], Array]:
        statics = {c: _saturation(p[4 * i + 3]) for i, c in enumerate(prob.commands)}
        dyn = np.concatenate([p[4 * i: 4 * i + 3] for i in range(n_in)])
        return statics, dyn

    def residual(p: Array) -> Array:
        statics, dyn = unpack(p)
        return prob.residual(statics, dyn)

    lower = np.tile([-np.inf, 0.005, 0.0, 0.2], n_in)
    upper = np.tile([np.inf, 10.0, 2.0, 5.0], n_in)
    res = optimize.least_squares(residual, best[1], bounds=(lower, upper), x_scale="jac", max_nfev=300)
    p = res.x
    dof = max(1, len(res.fun) - len(p))
    s2 = float(np.sum(res.fun**2)) / dof
    try:
        std = np.sqrt(np.clip(np.diag(np.linalg.pinv(res.jac.T @ res.jac) * s2), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(len(p), math.nan)
    statics, dyn = unpack(p)
    fits = []
    _, parts = prob.model_velocity(statics, dyn)
    total_parts = np.sum(parts, axis=0)
    for i, c in enumerate(prob.commands):
        kp, tp, td, _lim = (float(x) for x in p[4 * i: 4 * i + 4])
        f = InputFit(c, kp, tp, td, float(std[4 * i]), float(std[4 * i + 1]), float(std[4 * i + 2]))
        # Steady-state points: settled parts of holds, other inputs removed.
        settle = td + 3.0 * tp
        others = total_parts - parts[i]
        qs, vs = [0.0], [0.0]
        for a, b in _hold_segments(prob.q_frames[c][1:], log.time_s[1:], settle + 0.2):
            sel = np.arange(a, b)
            sel = sel[(log.time_s[1 + sel] >= log.time_s[1 + a] + settle) & prob.valid[sel]]
            if len(sel) >= 3:
                qs.append(float(prob.q_frames[c][1 + a]))
                vs.append(float(np.mean(prob.raw_velocity[sel] - others[sel])))
        q_arr, v_arr = np.array(qs), np.array(vs)
        f.static_points = (q_arr, v_arr)
        if len(q_arr) >= 6 and abs(kp) > 1e-12:
            net, f.network_rmse = fit_static_network(q_arr, v_arr, seed=seed)
            f.polynomial, f.polynomial_rmse = fit_static_polynomial(q_arr, v_arr)
            static, _ = fit_static_network(q_arr, v_arr / kp, seed=seed)
            # No command, no motion: pin f(0) = 0 (a bias would make the
            # model fly the camera with the sticks centred).
            f.network = MlpStatic(static.w1, static.b1, static.w2,
                                  static.b2 - float(static(np.zeros(1))[0]))
        else:
            lim = float(p[4 * i + 3])
            f.network = MlpStatic((1.0 / lim,), (0.0,), (lim,), 0.0)
        fits.append(f)
    model_v, _ = prob.model_velocity(statics, dyn)
    resid = (model_v - prob.measured)[prob.valid]
    r2 = 1.0 - float(np.sum(resid**2)) / max(1e-30, float(np.sum((meas - meas.mean()) ** 2)))
    nrmse = float(np.sqrt(np.mean(resid**2))) / max(1e-30, float(np.ptp(meas)))
    return ChannelFit(channel, fits, r2, nrmse, log.time_s[1:], prob.measured, model_v)


def identify_model(log: MotionTrack, source: str = "flight", seed: int = 0) -> tuple[VehicleModel, list[ChannelFit]]:
    """Identify every channel and assemble a :class:`VehicleModel`."""
    duration = float(log.time_s[-1] - log.time_s[0]) if len(log.time_s) else 0.0
    if duration < MIN_SECONDS or len(log.time_s) < 60:
        raise InputError(f"{source}: video too short for identification ({duration:.1f} s, {len(log.time_s)} frames; "
                         f"needs at least {MIN_SECONDS:.0f} s)")
    log_t = _samples(log)[0]
    covered = (log.time_s >= log_t[0]) & (log.time_s <= log_t[-1] + 0.5)
    if covered.mean() < 0.8:
        raise InputError(f"{source}: the control log covers only {100 * covered.mean():.0f} % of the video "
                         f"(log {log_t[0]:.2f}-{log_t[-1]:.2f} s, video "
                         f"0-{duration:.2f} s): durations do not match (check --controls-offset)")
    if log.valid.mean() < 0.7:
        raise InputError(f"{source}: motion could be measured on only {100 * log.valid.mean():.0f} % of the frames")
    fits = []
    for channel in COMMANDED_CHANNELS:
        _check_excitation(log, channel, source)
        fits.append(identify_channel(log, channel, seed=seed))
    channels = {}
    for cf in fits:
        inputs = []
        for f in cf.inputs:
            static = f.network if f.network is not None else MlpStatic((1.0,), (0.0,), (1.0,), 0.0)
            inputs.append(InputModel(f.command, static, Fopdt(f.kp, f.tp_s, f.td_s)))
        channels[cf.channel] = ChannelModel(cf.channel, tuple(inputs))
    extra = {"identification": fit_report(fits)}
    model = VehicleModel(channels=channels, description=f"identified by stabcli identify from {source}",
                         identified_fps=log.fps, identified_width=log.width, identified_height=log.height,
                         extra=extra)
    check_loadable(model, source)
    return model, fits


def check_loadable(model: VehicleModel, source: str) -> None:
    """What identify writes, stabilize must read: a degenerate fit (a gain or weight beyond the
    loader's limits) is an :class:`InputError` here rather than a saved model ``--model`` refuses."""
    try:
        model_from_json(model.to_json(), source)
    except ModelError as exc:
        raise InputError(f"{source}: the identified model is degenerate and was not written ({exc}); "
                         f"fly the identification with more varied commands") from None


def fit_report(fits: list[ChannelFit]) -> dict[str, Any]:
    """Fit quality per channel and input (stored in the model JSON's ``extra``)."""
    out: dict[str, Any] = {}
    for cf in fits:
        out[cf.channel] = {
            "r2": round(cf.r2, 4), "nrmse": round(cf.nrmse, 4),
            "inputs": {
                f.command: {
                    "kp": f.kp, "kp_std": f.kp_std, "tp_s": f.tp_s, "tp_std": f.tp_std,
                    "td_s": f.td_s, "td_std": f.td_std,
                    "network_rmse": f.network_rmse, "polynomial_rmse": f.polynomial_rmse,
                    "polynomial": None if f.polynomial is None else list(f.polynomial.coefficients),
                    "static_points": int(len(f.static_points[0])),
                } for f in cf.inputs
            },
        }
    return out


def format_report(fits: list[ChannelFit]) -> str:
    """A short human-readable fit report."""
    lines = ["channel  input     Kp (+-std)            Tp s (+-std)      Td s (+-std)      R2     net RMSE  poly RMSE"]
    for cf in fits:
        for f in cf.inputs:
            lines.append(
                f"{cf.channel:8s} {f.command:9s} {f.kp:9.4f} ({f.kp_std:8.4f})  {f.tp_s:6.3f} ({f.tp_std:6.3f})  "
                f"{f.td_s:6.3f} ({f.td_std:6.3f})  {cf.r2:6.3f} {f.network_rmse:9.5f} {f.polynomial_rmse:9.5f}")
    return "\n".join(lines)
