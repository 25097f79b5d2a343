"""Identify a vehicle model from a flight log (paper sections 3.1-3.4), validated on held-out time.

Input: the measured camera path of a flight (the accumulated pose that
``stabilize`` measures, same code) and the commands. Per channel (angle,
scale, x, y), **which commands drive it is found, not assumed** (Table 1 is
one answer, an acro FPV quad another):

1. **Validation.** The flight is cut into ``k`` contiguous time blocks
   (``k = 5``); each is held out in turn, the model fitted on the rest (less a
   guard of ``GUARD_S`` either side, so the zero-phase filter does not leak
   the held-out block into the training data) and its error measured on the
   held-out block. Every choice below is made on these **held-out errors**,
   and they are what the fit report and the model JSON give. On a fold's
   training blocks the gains carry a small ridge (``GRID_RIDGE``), so a
   command those blocks never show (one the pilot used only in the held-out
   block) predicts nothing there instead of a gain fitted to nothing.
2. **Mapping** (forward selection). Starting from no input (the no-command
   filter: zero modelled velocity), the command whose addition lowers the
   channel's held-out RMSE most is added, as long as it lowers it by at least
   ``IMPROVEMENT`` and explains at least ``MIN_EXPLAINED`` of the no-input
   variance (a clear improvement, not noise). This screening models each
   candidate with a linear static part and the best FOPDT of a grid (chosen
   and fitted on each fold's training blocks); the selected inputs are then
   fitted in full (3, 4) and validated again. Commands with too little
   excitation (used in under 5 % of the flight or at fewer than 3 amplitudes)
   are not candidates.
3. **Dynamic linear part** (3.4) of the selected inputs: first order plus
   dead time ``Kp exp(-Td s) / (1 + Tp s)`` from the static output to the
   channel's velocity. Starting values from a grid of time constants (gains
   by linear least squares), then one joint nonlinear least-squares fit of
   every input's ``(Kp, Tp, Td, L)``, with the saturation ``L tanh(q / L)``
   (unit slope at 0, so ``Kp`` is the small-signal gain) as the static part
   during the fit. The model is simulated on a grid ten times finer than the
   frames from the zero-order-held commands and compared with the measured
   per-frame **position increments**, both low-passed by the same zero-phase
   filter to tame the jitter. Standard errors come from the Jacobian, scaled
   by the residuals' autocorrelation (the low-passed residuals are far from
   independent: the effective sample size is ``n / (1 + 2 sum rho_k)``, the
   sum over the initial positive lags).
4. **Static nonlinear part** (3.3) per input, chosen by held-out error among
   the saturation ``L tanh(q / L)`` of the dynamic fit, a **monotone** 5-neuron
   network (positive hidden weights and output weights of one sign, pinned to
   ``f(0) = 0``, flat outside the command range it was fitted on) and the
   eq. 6 polynomial (also pinned and clipped). Network and polynomial are fitted,
   as in the paper, to steady-state points ``(q, v_ss / Kp)`` from the
   settled parts of constant-command holds of the training blocks (other
   inputs' contributions removed); each form's held-out error is that of the
   whole model's velocity on the held-out block. The saturation is kept unless
   another form is better by more than ``STATIC_MARGIN`` (the simplest form
   that explains the data).

Units are those of
:mod:`stabcli.intention.vehicle` (angle rad per second, frame widths per second,
log-scale per second, seconds), so the model transfers across resolutions and
frame rates.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.errors import InputError, ModelError
from stabcli.intention.model_choice import model_kind
from stabcli.intention.vehicle import (
    ChannelModel,
    Fopdt,
    InputModel,
    MlpStatic,
    PolynomialStatic,
    Static,
    TanhStatic,
    VehicleModel,
    channel_unit,
    hold_samples,
)
from stabcli.io.models import model_from_json
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, POSE_COLUMN, MotionTrack

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
#: Minimum flight length accepted, seconds.
MIN_SECONDS = 8.0
#: Contiguous time blocks of the k-fold validation.
FOLDS = 5
#: Frames within this many seconds of a held-out block are left out of its training data.
GUARD_S = 0.5
#: A command joins a channel when it lowers the held-out RMSE by at least this share ...
IMPROVEMENT = 0.10
#: ... and explains at least this share of the channel's held-out variance without input (so a
#: command does not join for a sliver of what the others left).
MIN_EXPLAINED = 0.02
#: A network or polynomial replaces the saturation only when its held-out RMSE is lower by more than this share.
STATIC_MARGIN = 0.02
#: Tikhonov weight of the gains in the fits on a fold's training blocks (:func:`_grid_fit`,
#: :func:`_fit`), relative to each response's energy over the whole flight (no ridge on the whole
#: flight, so a model is fitted as before). A command used in only one time block has no excitation
#: in the training data of the fold that holds that block out: unregularised, its gain there was
#: fitted to the low-pass filter's leakage, and its held-out RMSE came out at up to 1e10 (a 20 s
#: synthetic pilot flight holding pitch, yaw and altitude once each). With the ridge, such a gain
#: shrinks to 0, the honest prediction of a command the training data never showed. A gain whose
#: training blocks hold a share f of the command's energy shrinks by f / (f + this): under 0.5 %
#: for f above 0.2. On stabcli's synthetic tune set (``benchmarks/bench_synth.py``), ``--model
#: auto`` at 10 fps went from 0.741 to 0.540 of the no-command error (30 fps 0.629 both; the
#: identified models unchanged); 1e-2 gave 0.681 and 0.621. On ../shared/bench (not tuned on)
#: every figure is unchanged.
GRID_RIDGE = 1e-3
#: Steady-state points needed to fit (and validate) a network or a polynomial.
MIN_STATIC_POINTS = 6
#: Excitation a command needs to be a candidate: share of the flight above 0.1, distinct amplitudes.
#: Three amplitudes let the static part (the saturation, network or polynomial) be told from a
#: gain, which a model meant for other flights needs; ``--model auto``, whose model only ever
#: sees the commands of the flight it was fitted on, asks for fewer (``min_levels``).
MIN_ACTIVE_SHARE = 0.05
MIN_LEVELS = 3
#: Stalls (:func:`stalled_samples`): the window (s), the factor by which the model's motion
#: there exceeds the camera's, the largest share of a flight that may be left out, and how
#: many times a channel is identified again (chosen on a synthetic flight held at a zoom
#: limit, tests/test_identify.py).
STALL_WINDOW_S = 0.5
STALL_FACTOR = 2.0
MAX_STALLED_SHARE = 0.5
STALL_PASSES = 2


def _samples(log: MotionTrack) -> tuple[Array, Array]:
    """The control log's samples (times on the video's clock, s; commands (m, 4))."""
    if log.log_times_s is None or log.log_commands is None or not len(log.log_times_s):
        raise InputError("identification needs the control log's samples (MotionTrack.log_times_s)")
    return log.log_times_s, log.log_commands


@dataclass
class InputFit:
    """Fit of one command's part of a channel.

    ``static`` is the chosen static part (``static_kind``: ``tanh``, ``mlp`` or
    ``polynomial``); ``validation`` the held-out RMSE of the channel's model
    velocity with each static form (``rmse_tanh``, ``rmse_mlp``,
    ``rmse_polynomial``; NaN: too few steady-state points), with the input
    alone (``rmse_alone``) and without it (``rmse_without``), in the
    channel's model units.
    """

    command: str
    kp: float
    tp_s: float
    td_s: float
    kp_std: float = math.nan
    tp_std: float = math.nan
    td_std: float = math.nan
    limit: float = math.inf
    static: Static = field(default_factory=lambda: TanhStatic(5.0))
    static_kind: str = "tanh"
    network: MlpStatic | None = None
    polynomial: PolynomialStatic | None = None
    network_rmse: float = math.nan
    polynomial_rmse: float = math.nan
    validation: dict[str, Any] = field(default_factory=dict)
    static_points: tuple[Array, Array] = field(default_factory=lambda: (np.zeros(0), np.zeros(0)))

    def gain_at(self, q: float) -> float:
        """Steady-state velocity of the model at command ``q`` (``Kp f(q)``, model units)."""
        return float(self.kp * self.static(np.array([q]))[0])

    def small_signal_gain(self) -> float:
        """``Kp f'(0)``: the velocity per unit command near 0."""
        h = 1e-4
        return (self.gain_at(h) - self.gain_at(-h)) / (2 * h)


@dataclass
class ChannelFit:
    """Fit of one channel: the inputs found and how well the model explains held-out data.

    ``r2`` and ``nrmse`` are of the held-out predictions (each block predicted
    by the model fitted on the others); ``validation_rmse`` their RMSE and
    ``none_rmse`` that of no input (zero modelled velocity), in model units;
    ``candidates``: per candidate command, the held-out RMSE of the channel with that
    command added to the ones selected before it (or why it was no candidate).
    """

    channel: str
    inputs: list[InputFit]
    r2: float = math.nan
    nrmse: float = math.nan
    validation_rmse: float = math.nan
    none_rmse: float = math.nan
    candidates: dict[str, Any] = field(default_factory=dict)
    time_s: Array = field(default_factory=lambda: np.zeros(0))
    measured_velocity: Array = field(default_factory=lambda: np.zeros(0))
    model_velocity: Array = field(default_factory=lambda: np.zeros(0))
    stalled_s: float = 0.0


def load_fitting_libraries() -> None:
    """Import the scipy modules the fits use (about 0.7 s), ahead of the first fit.

    They are imported on first use otherwise (a process that only reads
    identification results need not pay for them); a process that will fit
    and has time to spare before (``--model auto``'s child, while the
    analysis pass runs) calls this first.
    """
    import scipy.optimize  # noqa: F401
    import scipy.signal  # noqa: F401


@functools.lru_cache(maxsize=32)
def _butter2(cutoff_hz: float, fps: float) -> tuple[Array, Array]:
    """The second-order Butterworth low-pass of :func:`_lowpass` (designed once per rate: a fit filters thousands of times)."""
    from scipy import signal  # scipy on first use: a parent that only reads the results need not import it

    b, a = signal.butter(2, min(cutoff_hz, 0.4 * fps) / (0.5 * fps))
    return np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64)


def _lowpass(x: Array, fps: float, cutoff_hz: float = 2.0) -> Array:
    b, a = _butter2(float(cutoff_hz), float(fps))
    from scipy import signal

    return np.asarray(signal.filtfilt(b, a, x), dtype=np.float64)


def _mlp_forward(params: Array, q: Array, hidden: int) -> Array:
    w1, b1, w2, b2 = params[:hidden], params[hidden:2 * hidden], params[2 * hidden:3 * hidden], params[3 * hidden]
    return np.asarray(np.tanh(np.outer(q, w1) + b1) @ w2 + b2, dtype=np.float64)


def _excited_range(q: Array) -> tuple[float, float] | None:
    lo, hi = float(np.min(q)), float(np.max(q))
    lo, hi = max(-1.0, lo), min(1.0, hi)
    return (lo, hi) if lo < hi else None


#: The fixed hidden layer of :func:`fit_static_network`: slopes ``w1`` (per unit of command)
#: and knee positions ``-b1 / w1`` across the command range.
NETWORK_SLOPES = (0.5, 1.0, 2.0, 4.0, 8.0)
NETWORK_KNEES = tuple(np.linspace(-1.0, 1.0, 9))
#: Bound on the hidden biases (as for a trained network: no neuron is a step).
NETWORK_BIAS_LIMIT = 6.0


def fit_static_network(q: Array, v: Array) -> tuple[MlpStatic, float]:
    """A **monotone** network of tanh neurons through 0: a convex fit, no restarts.

    ``f(q) = s sum_j w2_j (tanh(w1_j q + b1_j) - tanh(b1_j))`` with a fixed
    hidden layer (every slope of :data:`NETWORK_SLOPES` at every knee of
    :data:`NETWORK_KNEES`, biases bounded to +-6), ``w2_j >= 0`` and one sign
    ``s`` (that of the data's slope). So ``f`` is monotone and ``f(0) = 0``.
    The output weights are non-negative least squares with a light ridge, so
    the curve stays smooth between points; the fit is unique (no seeds, no
    local minima), and only the neurons with a weight are kept. The network
    clips its input to the range of ``q`` (flat outside the commands it was
    fitted on: no extrapolated bends).

    Returns the network and its (in-sample) RMSE, units of ``v``.
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    sign = 1.0 if float(np.dot(q, v)) >= 0 else -1.0
    w1 = np.repeat(np.asarray(NETWORK_SLOPES), len(NETWORK_KNEES))
    b1 = np.clip(-w1 * np.tile(np.asarray(NETWORK_KNEES), len(NETWORK_SLOPES)),
                 -NETWORK_BIAS_LIMIT, NETWORK_BIAS_LIMIT)
    basis = np.tanh(np.outer(q, w1) + b1) - np.tanh(b1)
    scale = float(np.std(v)) or 1.0
    ridge = 1e-3 * scale
    a = np.vstack([basis, ridge * np.eye(len(w1))])
    from scipy import optimize

    w2, _ = optimize.nnls(a, np.concatenate([sign * v, np.zeros(len(w1))]))
    keep = w2 > 0
    if not np.any(keep):  # no monotone curve of that sign fits better than 0
        keep = np.zeros(len(w1), dtype=bool)
        keep[0] = True
    w1, b1, w2 = w1[keep], b1[keep], sign * w2[keep]
    net = MlpStatic(tuple(map(float, w1)), tuple(map(float, b1)), tuple(map(float, w2)),
                    float(-np.dot(w2, np.tanh(b1))), _excited_range(q))
    return net, float(np.sqrt(np.mean((net(q) - v) ** 2)))


def fit_static_polynomial(q: Array, v: Array, degree: int = 5) -> tuple[PolynomialStatic, float]:
    """Eq. 6: least-squares polynomial (highest power first) and its in-sample RMSE.

    The polynomial clips its input to the range of ``q`` (flat outside it).
    """
    deg = min(degree, max(1, len(q) - 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", np.exceptions.RankWarning)
        coef = np.polyfit(q, v, deg)
    coef = np.concatenate([np.zeros(degree - deg), coef])
    rmse = float(np.sqrt(np.mean((np.polyval(coef, q) - v) ** 2)))
    return PolynomialStatic(tuple(map(float, coef)), _excited_range(np.asarray(q, dtype=np.float64))), rmse


def _pinned(poly: PolynomialStatic) -> PolynomialStatic:
    """``poly`` shifted so that ``P(0) = 0`` (no command, no motion)."""
    c = list(poly.coefficients)
    c[-1] -= float(poly(np.zeros(1))[0])
    return PolynomialStatic(tuple(c), poly.q_range)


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


def _correlation_factor(r: Array, max_lag: int = 300) -> float:
    """``1 + 2 sum rho_k`` over the initial positive autocorrelations of ``r``:
    the variance inflation of a mean (``n / n_eff``) for correlated residuals."""
    x = np.asarray(r, dtype=np.float64) - float(np.mean(r))
    c0 = float(np.dot(x, x))
    if not c0 > 0:
        return 1.0
    total = 0.0
    for k in range(1, min(max_lag, len(x) // 4)):
        rho = float(np.dot(x[:-k], x[k:])) / c0
        if rho <= 0:
            break
        total += rho
    return 1.0 + 2.0 * total


def _tanh(limit: float) -> TanhStatic:
    return TanhStatic(float(limit))


class _ChannelProblem:
    """The data of one channel on the fine grid and at the frames."""

    def __init__(self, log: MotionTrack, channel: str, lowpass_hz: float) -> None:
        self.channel = channel
        self.fps = log.fps
        self.dt = float(np.median(np.diff(log.time_s)))
        self.fine = 10
        self.fine_dt = self.dt / self.fine
        t_end = float(log.time_s[-1])
        self.fine_t = np.arange(0.0, t_end + self.fine_dt, self.fine_dt)
        q_fine = hold_samples(*_samples(log), self.fine_t)
        self.q: dict[str, Array] = {c: q_fine[:, i] for i, c in enumerate(COMMAND_NAMES)}
        q_frames = hold_samples(*_samples(log), log.time_s)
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
        self.measured = _lowpass(vel, log.fps, lowpass_hz)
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
        """Each input's frame velocity; ``params`` holds ``(Kp, Tp, Td, L)`` per input."""
        return [self.input_velocity(c, statics[c], *params[4 * i: 4 * i + 3]) for i, c in enumerate(commands)]

    def model_velocity(self, commands: tuple[str, ...], statics: dict[str, Any], params: Array) -> Array:
        """The channel's low-passed model velocity."""
        total = np.zeros(len(self.time_s) - 1)
        for part in self.parts(commands, statics, params):
            total += part
        return _lowpass(total, self.fps, self.lowpass_hz)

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


def _tanh_statics(commands: tuple[str, ...], params: Array) -> dict[str, Any]:
    return {c: _tanh(params[4 * i + 3]) for i, c in enumerate(commands)}


#: Bounds of each input's ``(Kp, Tp, Td, L)`` in the joint fit. A multirotor answers its
#: sticks within a fraction of a second; a time constant beyond 3 s or a dead time beyond
#: 0.6 s (twice the slowest responses of the grid below) is a command fitted to the slow
#: drift of the measured path, not a response to it. With the old bounds (10 s, 2 s) such
#: fits were kept: ``--model auto`` on bench v3/p30 had x <- altitude with Tp 8.6 s and
#: Td 1.4 s. On the synth tune set (10 random-shake flights) auto/none mean 0.595 -> 0.583;
#: on ../shared/bench unchanged (0.636 -> 0.635).
_LOWER = np.array([-np.inf, 0.005, 0.0, 0.2])
_UPPER = np.array([np.inf, 3.0, 0.6, 5.0])
#: Time constants and dead times (s) of the starting grid and of the screening of candidates.
_GRID = [(tp, td) for tp in (0.05, 0.1, 0.2, 0.35, 0.6, 1.0, 1.6) for td in (0.0, 0.05, 0.1, 0.2, 0.35, 0.5)]


def _identity(q: Array) -> Array:
    return q


def _fit(prob: _ChannelProblem, commands: tuple[str, ...], mask: Mask, p0: Array, max_nfev: int) -> Any:
    """Joint least squares of every input's ``(Kp, Tp, Td, L)`` on the samples in ``mask``.

    The model is linear in each ``Kp``: each input's low-passed response to a
    unit gain is simulated once per parameter set, and the Jacobian takes its
    ``Kp`` column exactly and the others by one-sided differences of that input alone.
    """
    m = len(commands)
    lower, upper = np.tile(_LOWER, m), np.tile(_UPPER, m)
    meas = prob.measured

    def unit(i: int, tp: float, td: float, lim: float) -> Array:
        v = prob.input_velocity(commands[i], _tanh(lim), 1.0, tp, td)
        return _lowpass(v, prob.fps, prob.lowpass_hz)

    cache: dict[bytes, list[Array]] = {}

    def units(p: Array) -> list[Array]:
        key = p.tobytes()
        if key not in cache:
            cache.clear()
            cache[key] = [unit(i, *p[4 * i + 1: 4 * i + 4]) for i in range(m)]
        return cache[key]

    start = np.clip(p0, lower + 1e-9, upper - 1e-9)
    # Each gain's ridge from its starting response (cached: the solver's first evaluation is at ``start``).
    ridge = _fold_ridge(prob, units(start)) if _is_fold(prob, mask) else np.zeros(m)

    def residual(p: Array) -> Array:
        total = np.zeros_like(meas)
        for i, u in enumerate(units(p)):
            total += p[4 * i] * u
        return np.concatenate([(total - meas)[mask], ridge * p[0::4]])

    def jacobian(p: Array) -> Array:
        cols = []
        for i, base in enumerate(units(p)):
            cols.append(base)
            shape = [float(x) for x in p[4 * i + 1: 4 * i + 4]]
            for k in range(3):
                h = 1e-4 * max(1.0, abs(shape[k]))
                if shape[k] + h > _UPPER[k + 1]:
                    h = -h
                moved = list(shape)
                moved[k] += h
                cols.append(p[4 * i] * (unit(i, *moved) - base) / h)
        penalty = np.zeros((m, 4 * m))
        penalty[np.arange(m), 4 * np.arange(m)] = ridge
        return np.vstack([np.column_stack(cols)[mask], penalty])

    from scipy import optimize

    return optimize.least_squares(residual, start, jac=jacobian, bounds=(lower, upper), x_scale="jac",
                                  max_nfev=max_nfev)


def _unit_grid(prob: _ChannelProblem, command: str) -> Array:
    """Low-passed responses (unit gain, linear static part) of ``command`` for each grid point, shape (G, n)."""
    return np.array([_lowpass(prob.input_velocity(command, _identity, 1.0, tp, td), prob.fps, prob.lowpass_hz)
                     for tp, td in _GRID])


def _is_fold(prob: _ChannelProblem, mask: Mask) -> bool:
    """``mask`` is a fold's training blocks, not the whole flight (where the fits carry no ridge)."""
    return not np.array_equal(mask, prob.valid)


def _fold_ridge(prob: _ChannelProblem, responses: list[Array]) -> Array:
    """The ridge row weights of the gains of ``responses`` on a fold's training blocks:
    ``sqrt(GRID_RIDGE x`` each response's energy over the whole flight``)``."""
    return np.sqrt(GRID_RIDGE * np.array([float(np.sum(r[prob.valid] ** 2)) for r in responses], dtype=np.float64))


def _grid_fit(prob: _ChannelProblem, units: dict[str, Array], fixed: dict[str, int], command: str,
              mask: Mask) -> tuple[int, Array]:
    """Grid point of ``command`` (others at their ``fixed`` points) and gains of least squares on ``mask``
    (ridge-regularised by :data:`GRID_RIDGE`)."""
    meas = prob.measured[mask]
    base = [units[c][j][mask] for c, j in fixed.items()]
    fold = _is_fold(prob, mask)
    if fold:
        target = np.concatenate([meas, np.zeros(len(base) + 1)])
        base_ridge = _fold_ridge(prob, [units[c][j] for c, j in fixed.items()])
        grid_ridge = _fold_ridge(prob, list(units[command]))
    best: tuple[float, int, Array] | None = None
    for j in range(len(_GRID)):
        design = np.column_stack([*base, units[command][j][mask]])
        if fold:
            ridge = np.diag(np.append(base_ridge, grid_ridge[j]))
            gains, *_ = np.linalg.lstsq(np.vstack([design, ridge]), target, rcond=None)
        else:
            gains, *_ = np.linalg.lstsq(design, meas, rcond=None)
        cost = float(np.sum((design @ gains - meas) ** 2))
        if best is None or cost < best[0]:
            best = (cost, j, gains)
    assert best is not None
    return best[1], best[2]


def _screen(prob: _ChannelProblem, units: dict[str, Array], fixed: dict[str, int], command: str,
            folds: list[tuple[Mask, Mask]]) -> float:
    """Held-out RMSE of the channel with ``command`` added to the ``fixed`` inputs, each a linear
    static part and FOPDT from the grid (the grid point and gains chosen on each fold's training data)."""
    sse, count = 0.0, 0
    for train, test in folds:
        j, gains = _grid_fit(prob, units, fixed, command, train)
        design = np.column_stack([*(units[c][i][test] for c, i in fixed.items()), units[command][j][test]])
        sse += float(np.sum((design @ gains - prob.measured[test]) ** 2))
        count += int(test.sum())
    return math.sqrt(sse / max(count, 1))


@dataclass
class _SetFit:
    """A set of inputs fitted on the whole flight and validated on held-out blocks."""

    commands: tuple[str, ...]
    params: Array
    result: Any
    fold_params: list[Array]
    cv_rmse: float
    cv_prediction: Array


def _validated(prob: _ChannelProblem, commands: tuple[str, ...], p0: Array, folds: list[tuple[Mask, Mask]]) -> _SetFit:
    full = _fit(prob, commands, prob.valid, p0, max_nfev=300)
    fold_params = []
    pred = np.full(len(prob.measured), np.nan)
    for train, test in folds:
        res = _fit(prob, commands, train, full.x, max_nfev=50)
        fold_params.append(res.x)
        pred[test] = prob.model_velocity(commands, _tanh_statics(commands, res.x), res.x)[test]
    test_all = np.isfinite(pred)
    rmse = float(np.sqrt(np.mean((pred[test_all] - prob.measured[test_all]) ** 2)))
    return _SetFit(commands, full.x, full, fold_params, rmse, pred)


def _steady_points(prob: _ChannelProblem, fit_cmds: tuple[str, ...], i: int, params: Array,
                   mask: Mask) -> tuple[Array, Array]:
    """Steady-state points ``(q, v_ss)`` of input ``i``: settled parts of its holds inside
    ``mask``, the other inputs' modelled velocity removed; with the point (0, 0)."""
    c = fit_cmds[i]
    parts = prob.parts(fit_cmds, _tanh_statics(fit_cmds, params), params)
    others = np.sum(parts, axis=0) - parts[i]
    tp, td = float(params[4 * i + 1]), float(params[4 * i + 2])
    settle = td + 3.0 * tp
    t = prob.time_s
    q = prob.q_frames[c]
    qs, vs = [0.0], [0.0]
    for a, b in _hold_segments(q[1:], t[1:], settle + 0.2):
        sel = np.arange(a, b)
        sel = sel[(t[1 + sel] >= t[1 + a] + settle) & mask[sel]]
        if len(sel) >= 3:
            qs.append(float(q[1 + a]))
            vs.append(float(np.mean(prob.raw_velocity[sel] - others[sel])))
    return np.array(qs), np.array(vs)


def _static_forms(q: Array, v: Array, kp: float, limit: float) -> dict[str, Any]:
    """The candidate static parts for steady-state points ``(q, v)`` (``v / kp`` fitted)."""
    forms: dict[str, Any] = {"tanh": _tanh(limit)}
    if len(q) >= MIN_STATIC_POINTS and abs(kp) > 1e-12 and _excited_range(q) is not None:
        forms["mlp"] = fit_static_network(q, v / kp)[0]
        forms["polynomial"] = _pinned(fit_static_polynomial(q, v / kp)[0])
    return forms


def _choose_statics(prob: _ChannelProblem, sf: _SetFit, folds: list[tuple[Mask, Mask]]) -> list[tuple[str, dict[str, float]]]:
    """Per input: the static form of least held-out error (the saturation unless beaten by
    more than :data:`STATIC_MARGIN`) and every form's held-out RMSE."""
    cmds = sf.commands
    out = []
    for i, c in enumerate(cmds):
        sse = {"tanh": 0.0, "mlp": 0.0, "polynomial": 0.0}
        count = 0
        for (train, test), p in zip(folds, sf.fold_params):
            q, v = _steady_points(prob, cmds, i, p, train)
            forms = _static_forms(q, v, float(p[4 * i]), float(p[4 * i + 3]))
            count += int(test.sum())
            base = _tanh_statics(cmds, p)
            for kind in sse:
                if kind not in forms:
                    sse[kind] = math.nan
                    continue
                statics = {**base, c: forms[kind]}
                err = (prob.model_velocity(cmds, statics, p) - prob.measured)[test]
                sse[kind] += float(np.sum(err**2))
        rmse = {kind: math.sqrt(value / max(count, 1)) if math.isfinite(value) else math.nan
                for kind, value in sse.items()}
        chosen = "tanh"
        for kind in ("mlp", "polynomial"):
            if math.isfinite(rmse[kind]) and rmse[kind] < (1.0 - STATIC_MARGIN) * rmse[chosen]:
                chosen = kind
        out.append((chosen, rmse))
    return out


def excitation(log: MotionTrack, command: str) -> tuple[float, int]:
    """Share of the frames where ``command`` is above 0.1, and its distinct amplitudes (0.1 steps)."""
    q = hold_samples(*_samples(log), log.time_s)[:, COMMAND_NAMES.index(command)]
    active = float(np.mean(np.abs(q) > 0.1))
    levels = len({round(float(x), 1) for x in q if abs(x) > 0.1})
    return active, levels


def _excited(log: MotionTrack, command: str, min_levels: int = MIN_LEVELS) -> bool:
    active, levels = excitation(log, command)
    return active >= MIN_ACTIVE_SHARE and levels >= min_levels


def _check_excitation(log: MotionTrack, channel: str, commands: tuple[str, ...], source: str,
                      min_levels: int = MIN_LEVELS) -> None:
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
    Dilated by :data:`GUARD_S` (the zero-phase low-pass spreads each sample); none
    when more than :data:`MAX_STALLED_SHARE` of the flight would go (then the model is
    wrong, not the flight).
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


def identify_channel(log: MotionTrack, channel: str, *, lowpass_hz: float = 2.0,
                     commands: tuple[str, ...] | None = None, search: bool = True,
                     folds: int = FOLDS, unit_grids: dict[str, Array] | None = None,
                     min_levels: int = MIN_LEVELS) -> ChannelFit:
    """Identify one channel (see the module docstring).

    ``commands``: the candidate commands (default: every command with enough
    excitation: :data:`MIN_ACTIVE_SHARE` and ``min_levels`` amplitudes). ``search``: choose among them by forward selection on the
    held-out error; ``False``: fit exactly ``commands``. ``unit_grids``: each
    command's grid responses (:func:`_unit_grid`), shared by the channels of
    one flight (they depend on the log, not on the channel); filled as computed.

    Stretches where the vehicle did not follow its commands (:func:`stalled_samples`
    of the fitted model) are left out and the channel identified again, up to
    :data:`STALL_PASSES` times; ``ChannelFit.stalled_s`` says how much went.
    """
    prob = _ChannelProblem(log, channel, lowpass_hz)
    grids = {} if unit_grids is None else unit_grids
    measured_valid = prob.valid.copy()
    fit = _identify_channel(prob, log, channel, commands, search, folds, grids, min_levels)
    excluded = np.zeros_like(measured_valid)
    for _ in range(STALL_PASSES):
        if not fit.inputs:
            break
        stalled = stalled_samples(measured_valid, prob.measured, fit.model_velocity, prob.fps)
        if np.array_equal(stalled, excluded):
            break
        excluded = stalled
        prob.valid = measured_valid & ~stalled
        fit = _identify_channel(prob, log, channel, commands, search, folds, grids, min_levels)
    fit.stalled_s = float(np.sum(np.diff(log.time_s)[excluded & measured_valid]))
    return fit


def _identify_channel(prob: _ChannelProblem, log: MotionTrack, channel: str, commands: tuple[str, ...] | None,
                      search: bool, folds: int, grids: dict[str, Array], min_levels: int) -> ChannelFit:
    """One identification of ``channel`` on the samples ``prob.valid``."""
    blocks = prob.folds(folds)
    candidates: tuple[str, ...] = (tuple(c for c in COMMAND_NAMES if _excited(log, c, min_levels)) if commands is None
                                   else tuple(commands))
    valid = prob.valid
    none_rmse = float(np.sqrt(np.mean(prob.measured[valid] ** 2)))
    report: dict[str, Any] = {c: "too little excitation" for c in COMMAND_NAMES
                              if commands is None and c not in candidates}
    for c in candidates:
        if c not in grids:
            grids[c] = _unit_grid(prob, c)
    units = {c: grids[c] for c in candidates}
    selected: dict[str, int] = {}
    if search:
        current = none_rmse
        remaining = list(candidates)
        while remaining:
            trials = {c: _screen(prob, units, selected, c, blocks) for c in remaining}
            for c, rmse in trials.items():
                report[c] = {"selected": False, "rmse": round(rmse, 6)}
            c = min(trials, key=lambda x: trials[x])
            explained = (current**2 - trials[c] ** 2) / max(none_rmse**2, 1e-30)
            if not (trials[c] < (1.0 - IMPROVEMENT) * current and explained >= MIN_EXPLAINED):
                break
            selected[c] = _grid_fit(prob, units, selected, c, valid)[0]
            current = trials[c]
            remaining.remove(c)
            report[c] = {"selected": True, "rmse": round(trials[c], 6)}
    else:
        for c in candidates:
            selected[c] = _grid_fit(prob, units, selected, c, valid)[0]
    chosen: _SetFit | None = None
    if selected:
        fixed = tuple(c for c in COMMAND_NAMES if c in selected)
        last = fixed[-1]
        _, gains = _grid_fit(prob, units, {c: selected[c] for c in fixed if c != last}, last, valid)
        gain_of = dict(zip([c for c in fixed if c != last] + [last], gains))
        p0 = np.concatenate([[gain_of[c], *_GRID[selected[c]], 2.0] for c in fixed])
        chosen = _validated(prob, fixed, p0, blocks)
    if chosen is None:
        return ChannelFit(channel, [], 0.0, math.nan, none_rmse, none_rmse, report, log.time_s[1:], prob.measured,
                          np.zeros_like(prob.measured))
    cmds, p = chosen.commands, chosen.params
    res = chosen.result
    fun, jac = res.fun[:-len(cmds)], res.jac[:-len(cmds)]  # without the gains' ridge rows
    dof = max(1, len(fun) - len(p))
    s2 = float(np.sum(fun**2)) / dof * _correlation_factor(fun)
    try:
        std = np.sqrt(np.clip(np.diag(np.linalg.pinv(jac.T @ jac) * s2), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(len(p), math.nan)
    statics_choice = _choose_statics(prob, chosen, blocks)
    # Held-out error of each input's contribution: the channel without it.
    fits: list[InputFit] = []
    final_statics: dict[str, Any] = {}
    for i, c in enumerate(cmds):
        kp, tp, td, lim = (float(x) for x in p[4 * i: 4 * i + 4])
        f = InputFit(c, kp, tp, td, float(std[4 * i]), float(std[4 * i + 1]), float(std[4 * i + 2]), lim)
        q_arr, v_arr = _steady_points(prob, cmds, i, p, valid)
        f.static_points = (q_arr, v_arr)
        forms = _static_forms(q_arr, v_arr, kp, lim)
        if "mlp" in forms:
            f.network, f.polynomial = forms["mlp"], forms["polynomial"]
            f.network_rmse = float(np.sqrt(np.mean((kp * f.network(q_arr) - v_arr) ** 2)))
            f.polynomial_rmse = float(np.sqrt(np.mean((kp * f.polynomial(q_arr) - v_arr) ** 2)))
        kind, held_out = statics_choice[i]
        if kind not in forms:  # the whole flight has fewer points than the folds had
            kind = "tanh"
        f.static, f.static_kind = forms[kind], kind
        f.validation = {"static": kind, **{f"rmse_{k}": round(v, 6) if math.isfinite(v) else None
                                           for k, v in held_out.items()}}
        final_statics[c] = f.static
        fits.append(f)
    model_v = prob.model_velocity(cmds, final_statics, p)
    test = np.isfinite(chosen.cv_prediction)
    meas = prob.measured[test]
    resid = chosen.cv_prediction[test] - meas
    r2 = 1.0 - float(np.sum(resid**2)) / max(1e-30, float(np.sum((meas - meas.mean()) ** 2)))
    nrmse = float(np.sqrt(np.mean(resid**2))) / max(1e-30, float(np.ptp(meas)))
    return ChannelFit(channel, fits, r2, nrmse, chosen.cv_rmse, none_rmse, report, log.time_s[1:], prob.measured,
                      model_v)


def level_axes(log: MotionTrack) -> MotionTrack:
    """``log`` with its translation path turned from the first frame's axes into the level ones.

    The path is measured in the axes of frame 0, which that frame's roll jitter turns; the
    commands move the camera along the level axes. Unturned, a commanded sideways motion leaks
    into the vertical channel by ``sin`` of that roll (1.3 degrees on a bench training flight:
    2.3 % of the sideways motion, which the vertical fit then takes as noise or as a command). The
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


def identify_model(log: MotionTrack, source: str = "flight",
                   mapping: dict[str, tuple[str, ...]] | None = None,
                   min_levels: int = MIN_LEVELS) -> tuple[VehicleModel, list[ChannelFit]]:
    """Identify every channel and assemble a :class:`VehicleModel`.

    ``mapping``: channel -> commands to fit exactly (each must have enough
    excitation; none: the channel is not fitted), e.g. from ``--map x=roll+yaw``;
    the other channels' commands are found from every command/channel pair
    (:func:`identify_channel`). The model's ``extra`` holds the fit report
    (held-out errors), the mapping found and the kind of vehicle it looks
    like (:func:`stabcli.intention.model_choice.model_kind`). ``min_levels``: the
    distinct amplitudes a command needs to be fitted (:data:`MIN_LEVELS`).
    """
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
    if mapping is not None:
        for channel, cmds in mapping.items():
            if channel not in COMMANDED_CHANNELS or any(c not in COMMAND_NAMES for c in cmds):
                raise InputError(f"{source}: mapping {channel} <- {'+'.join(cmds)}: unknown channel or command")
            _check_excitation(log, channel, cmds, source, min_levels)
    if not any(_excited(log, c, min_levels) for c in COMMAND_NAMES):
        shown = ", ".join(f"{c} {100 * excitation(log, c)[0]:.0f} %" for c in COMMAND_NAMES)
        raise InputError(f"{source}: too little excitation: no command is used enough to identify anything (above 0.1 "
                         f"in: {shown}); identification needs holds of at least 0.5 s at several amplitudes of both "
                         f"signs (stabcli synth --commands rich shows such a flight)")
    fits: list[ChannelFit] = []
    grids: dict[str, Array] = {}
    levelled = False
    for channel in COMMANDED_CHANNELS:
        if channel in ("x", "y") and not levelled and not any(cf.inputs for cf in fits if cf.channel == "angle"):
            log, levelled = level_axes(log), True
        if mapping is None or channel not in mapping:
            fits.append(identify_channel(log, channel, unit_grids=grids, min_levels=min_levels))
        elif mapping[channel]:
            fits.append(identify_channel(log, channel, commands=mapping[channel], search=False, unit_grids=grids,
                                         min_levels=min_levels))
    channels = {}
    for cf in fits:
        if cf.inputs:
            inputs = tuple(InputModel(f.command, f.static, Fopdt(f.kp, f.tp_s, f.td_s), _validation_json(cf, f))
                           for f in cf.inputs)
            channels[cf.channel] = ChannelModel(cf.channel, inputs)
    if not channels:
        raise InputError(f"{source}: the commands explain none of the measured motion (no command lowers any "
                         f"channel's held-out error by {100 * IMPROVEMENT:.0f} %): check the log (--map, "
                         f"--controls-offset) or fly with more varied commands")
    found = {ch: tuple(i.command for i in cm.inputs) for ch, cm in channels.items()}
    kind = model_kind(found)
    extra = {"identification": fit_report(fits), "mapping": {ch: list(c) for ch, c in found.items()}, "kind": kind}
    model = VehicleModel(channels=channels, description=f"identified by stabcli identify from {source}",
                         identified_fps=log.fps, identified_width=log.width, identified_height=log.height,
                         extra=extra)
    check_loadable(model, source)
    return model, fits


def _validation_json(cf: ChannelFit, f: InputFit) -> dict[str, Any]:
    """The per-input ``validation`` of the model JSON: held-out errors, model units."""
    return {"folds": FOLDS, "channel_rmse": round(cf.validation_rmse, 6), "no_input_rmse": round(cf.none_rmse, 6),
            "r2": round(cf.r2, 4), **f.validation}


KIND_TEXT = {
    "default": "an angle-mode quadrotor with a forward camera (Table 1: scale <- pitch, x <- roll + yaw, "
               "y <- altitude; --model default)",
    "fpv": "an acro FPV quad with a hard-mounted camera (angle <- roll, x <- yaw, y <- pitch; --model fpv)",
    "other": "neither known kind (angle-mode forward camera, acro FPV)",
}


def check_loadable(model: VehicleModel, source: str) -> None:
    """What identify writes, stabilize must read: a degenerate fit (a gain or weight beyond the
    loader's limits) is an :class:`InputError` here rather than a saved model ``--model`` refuses."""
    try:
        model_from_json(model.to_json(), source)
    except ModelError as exc:
        raise InputError(f"{source}: the identified model is degenerate and was not written ({exc}); "
                         f"fly the identification with more varied commands") from None


def fit_report(fits: list[ChannelFit]) -> dict[str, Any]:
    """Fit quality per channel and input (stored in the model JSON's ``extra``): held-out errors."""
    out: dict[str, Any] = {}
    for cf in fits:
        out[cf.channel] = {
            "validated_r2": round(cf.r2, 4), "validated_nrmse": round(cf.nrmse, 4),
            "validated_rmse": round(cf.validation_rmse, 6), "no_input_rmse": round(cf.none_rmse, 6),
            "candidates": cf.candidates, "stalled_s": round(cf.stalled_s, 2),
            "inputs": {
                f.command: {
                    "kp": f.kp, "kp_std": f.kp_std, "tp_s": f.tp_s, "tp_std": f.tp_std,
                    "td_s": f.td_s, "td_std": f.td_std, "limit": f.limit,
                    "gain_at_plus1": f.gain_at(1.0), "gain_at_minus1": f.gain_at(-1.0),
                    "static": f.static_kind, **{k: v for k, v in f.validation.items() if k != "static"},
                    "static_points": len(f.static_points[0]),
                } for f in cf.inputs
            },
        }
    return out


def _num(value: Any) -> str:
    return f"{value:9.5f}" if isinstance(value, float) else f"{'-':>9s}"


def format_report(fits: list[ChannelFit]) -> str:
    """A short human-readable fit report: the mapping found, the parameters, held-out errors."""
    lines = [f"held-out errors: {FOLDS}-fold over contiguous time blocks (model units per second)",
             ("channel  input     Kp (+-std)            Tp s (+-std)      Td s (+-std)      static      "
              "RMSE tanh   mlp       poly      val R2  no input")]
    for cf in fits:
        if not cf.inputs:
            lines.append(f"{cf.channel:8s} (none)    no command lowers its held-out RMSE {cf.none_rmse:.5f} by "
                         f"{100 * IMPROVEMENT:.0f} %")
        for f in cf.inputs:
            v = f.validation
            lines.append(
                f"{cf.channel:8s} {f.command:9s} {f.kp:9.4f} ({f.kp_std:8.4f})  {f.tp_s:6.3f} ({f.tp_std:6.3f})  "
                f"{f.td_s:6.3f} ({f.td_std:6.3f})  {f.static_kind:10s} {_num(v.get('rmse_tanh'))} "
                f"{_num(v.get('rmse_mlp'))} {_num(v.get('rmse_polynomial'))} {cf.r2:6.3f}  "
                f"{cf.none_rmse:9.5f}")
    stalls = [f"{cf.channel} {cf.stalled_s:.1f} s" for cf in fits if cf.stalled_s > 0]
    if stalls:
        lines.append("left out where the camera did not follow the commands (a limit, the ground): "
                     + ", ".join(stalls))
    found = {cf.channel: tuple(f.command for f in cf.inputs) for cf in fits if cf.inputs}
    given = {cf.channel for cf in fits if cf.inputs and not cf.candidates}  # fixed (--map), not searched
    lines.append("mapping found: " + (", ".join(f"{ch} <- {' + '.join(c)}" + (" (given)" if ch in given else "")
                                                for ch, c in found.items()) or "none"))
    lines.append(f"the flight looks like {KIND_TEXT[model_kind(found)]}")
    return "\n".join(lines)
