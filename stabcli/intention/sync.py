"""Find the offset between a control log's clock and the video's clock.

A control log and a video are rarely started together: the log's time ``t``
(seconds since its first message, or any other origin) corresponds to video
time ``t + offset``. :func:`estimate_offset` finds ``offset`` from the data
alone by cross-correlation; :func:`offset_from_creation_time` computes it from
absolute clocks when both are trusted.

Method of :func:`estimate_offset`
---------------------------------
For each commanded channel of the vehicle model (paper Table 1: ``scale`` <-
pitch, ``x`` <- roll and yaw, ``y`` <- altitude):

1. **Measured velocity.** The measured accumulated poses are resampled on a
   uniform frame grid (step: the median frame interval), differenced per frame
   (``x`` and ``y`` divided by the frame width, so frame widths per second;
   ``scale`` in log-scale per second), low-passed by a zero-phase 2nd-order
   Butterworth at :data:`LOWPASS_HZ` (jitter removed) and centred.
2. **Predicted velocity,** computed once on a fine uniform grid of the log's
   clock (step ``<= 2 ms``, a whole fraction of the frame interval): for each
   input command, the model's static part at the command samples, zero-order
   held (zero before the first sample and after the last one plus one median
   sample interval), then its FOPDT (:meth:`stabcli.intention.vehicle.Fopdt.simulate`);
   averaged over one frame interval (like the measured per-frame increment)
   and low-passed by the same filter.
3. **Correlation.** Commands at log time ``t`` act at video time
   ``t + offset``, so for a candidate offset the prediction at frame time
   ``t_k`` is the fine-grid signal at ``t_k - offset``. Per channel the
   score is the **multiple correlation** ``R_c`` of the measured velocity with
   the predictions of the channel's inputs (the least-squares fit of the
   measured velocity by ``sum_i a_i g_i``, ``R_c^2 = c^T G^{-1} c / var_m``
   with ``c`` the cross-covariances and ``G`` the covariance matrix of the
   predictions). ``R_c`` is in ``[0, 1]`` and does not depend on the
   model's gains, **their signs included**: a generic model on an unknown
   drone, with wrong gains or a reversed command convention (even on one of
   the two inputs of ``x``), still syncs. For a one-input channel ``R_c`` is
   the absolute Pearson correlation. What the model must get right is the
   shape and timing of the response (static part, ``Tp``, ``Td``).
   Channels are combined as the energy-weighted mean
   ``rho = sum_c w_c R_c / sum_c w_c`` with ``w_c = sqrt(var_m,c * sum_i
   var_g,i)`` (measured times predicted signal energy over the frames), so a
   channel without command activity (``g = 0``) contributes nothing.
4. **Search.** ``rho`` is evaluated on a grid of offsets covering the window
   (step one frame interval, or ``resolution_s``) by FFT cross-correlation of
   the measured velocity with the fine-grid predictions, then the best grid
   point is refined by a bounded Brent search on the exact ``rho`` (linear
   interpolation of the fine-grid predictions) within one grid step.

Confidence
----------
``confidence = rho_peak * (1 - (rho_side / rho_peak) ** 2)``, where
``rho_side`` is the highest *other* peak: the largest local maximum of the
grid curve further than :data:`SIDELOBE_EXCLUSION_S` (0.5 s) from the peak
(0 when there is none). It is in ``[0, 1]``: 0 for an ambiguous curve (a
second peak as high as the first), ``rho_peak`` for a unique peak, and
``0.75 rho_peak`` when the second peak reaches half the first. A best value
on the very edge of the window is no peak (the maximum may lie outside):
its confidence is 0.

Limits
------
The offset and the model's dead time cannot be told apart: a model whose
``Td`` is wrong by ``dT`` shifts the offset by about ``dT`` (a wrong ``Tp``
by a fraction of its error). Motion must be commanded within the video
(idle flights cannot be synced), and periodic command patterns give
ambiguous peaks (low confidence).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from stabcli.errors import ConfigError, ControlLogError
from stabcli.intention.correlation import confidence_of, margins, n_eff, shared_correlation
from stabcli.intention.vehicle import Fopdt, Static, VehicleModel, channel_unit
from stabcli.types import COMMAND_NAMES, COMMANDED_CHANNELS, POSE_COLUMN

__all__ = [
    "LOWPASS_HZ",
    "MIN_SYNC_SECONDS",
    "SIDELOBE_EXCLUSION_S",
    "SyncResult",
    "estimate_offset",
    "offset_from_creation_time",
]

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]


#: Shortest video accepted for syncing, s.
MIN_SYNC_SECONDS = 5.0
#: Cut-off of the zero-phase low-pass applied to both velocities, Hz.
LOWPASS_HZ = 2.0
#: Half-width of the region around the peak where other peaks are ignored, s.
SIDELOBE_EXCLUSION_S = 0.5
#: A command is active when its magnitude reaches this (stick noise below it).
ACTIVITY_THRESHOLD = 0.01
#: Offsets where the log covers less than this share of the video are never chosen.
MIN_OVERLAP = 0.5
_FINE_STEP_S = 0.002  # largest step of the fine prediction grid
_MARGIN_S = 2.0  # fine grid beyond the searched range (filter edge transients)
_MAX_GRID = 20_000_000  # largest fine grid, samples (memory guard)
_REFINE_XATOL_S = 1e-4
#: The option a refusal points at.
OFFSET_HINT = "give --controls-offset SECONDS"


@dataclass(frozen=True)
class SyncResult:
    """Outcome of :func:`estimate_offset`.

    Attributes
    ----------
    offset_s : float
        Offset, s: log time ``t`` is video time ``t + offset_s`` (the meaning
        of ``--controls-offset``).
    confidence : float
        In ``[0, 1]``: ``rho_peak * (1 - (rho_side / rho_peak)**2)`` (module
        docstring); 0 when the best value is on the edge of the window.
    correlation : float
        ``rho_peak``, the combined normalised correlation at ``offset_s``, in
        ``[0, 1]``.
    method : str
        ``"cross-correlation"``.
    channels : tuple of str
        Channels that took part (model channels with command activity and
        measured motion), in the order ``scale``, ``x``, ``y``.
    curve : (array, array), shapes (k,) and (k,)
        Offsets of the search grid (s, increasing) and ``rho`` at each.
    """

    offset_s: float
    confidence: float
    correlation: float
    method: str
    channels: tuple[str, ...]
    curve: tuple[Array, Array]


@dataclass(frozen=True)
class _Input:
    """One command driving one channel: held static output and FOPDT."""

    column: int
    static: Static
    kp: float
    tp_s: float
    td_s: float


@dataclass(frozen=True)
class _Channel:
    """Measured (centred) velocity of one channel and its predictions."""

    name: str
    measured: Array  # (nv,)
    var_m: float
    predictions: list[Array]  # per input, fine grid (L,)


def estimate_offset(
    time_s: Array,
    poses: Array,
    width: int,
    command_times_s: Array,
    commands: Array,
    model: VehicleModel,
    window_s: tuple[float, float] = (-10.0, 10.0),
    min_confidence: float = 0.5,
    resolution_s: float | None = None,
    *,
    source: str = "control log",
    valid: NDArray[np.bool_] | None = None,
) -> SyncResult:
    """Estimate the log-to-video clock offset by cross-correlation.

    See the module docstring for the method and the confidence.

    Parameters
    ----------
    time_s : array, shape (n,)
        Frame times on the video's clock, s, increasing.
    poses : array, shape (n, 4)
        Measured accumulated poses ``[angle_rad, log_scale, tx_px, ty_px]``
        (what ``stabilize`` measures); the angle is not used.
    width : int
        Frame width, px (``tx``, ``ty`` are divided by it).
    command_times_s : array, shape (m,)
        Command sample times on the log's clock, s, non-decreasing.
    commands : array, shape (m, 4)
        Roll, pitch, yaw, altitude in ``[-1, 1]`` (zero-order hold).
    model : VehicleModel
        Static part and FOPDT per input; gains (and their signs) may be wrong.
    window_s : (float, float)
        Offsets searched, s, ``low < high``; the result is inside.
    min_confidence : float
        Below this confidence :class:`~stabcli.errors.ControlLogError` is
        raised; 0 always returns.
    resolution_s : float, optional
        Step of the coarse search grid, s, at most one frame interval (the
        default). The grid's best point is refined to about 0.1 ms.
    source : str
        Names the log at the start of error messages.
    valid : array of bool, shape (n,), optional
        False for frames whose pose could not be measured (left out; the
        poses are interpolated across them).

    Returns
    -------
    SyncResult

    Raises
    ------
    ControlLogError
        If the correlation is too weak to trust (confidence below
        ``min_confidence``), the log has no command activity, none of it
        falls within the video for any offset of the window, the video shows
        no motion or is shorter than :data:`MIN_SYNC_SECONDS`. The message
        starts with ``source`` and ends with a hint to give the offset.
    ConfigError
        If ``window_s``, ``min_confidence`` or ``resolution_s`` is invalid.
    ValueError
        If the arrays have the wrong shapes or non-finite values.
    """
    lo, hi = _check_settings(window_s, min_confidence, resolution_s)
    t, p, ct, cv = _check_arrays(time_s, poses, width, command_times_s, commands, valid)
    prefix = f"{source}: cannot find the log-to-video offset:"
    duration = float(t[-1] - t[0]) if t.shape[0] else 0.0
    if t.shape[0] < 3 or duration < MIN_SYNC_SECONDS:
        raise ControlLogError(
            f"{prefix} the video is too short ({duration:.1f} s, {t.shape[0]} frames; "
            f"needs at least {MIN_SYNC_SECONDS:g} s); {OFFSET_HINT}")

    inputs = _active_inputs(model, cv)
    if not inputs:
        raise ControlLogError(
            f"{prefix} the log has no command activity on the model's channels (every roll, pitch, yaw and "
            f"altitude command that drives one stays below {ACTIVITY_THRESHOLD:g} in magnitude); {OFFSET_HINT}")

    # Uniform frame grid and measured velocities.
    dt = float(np.median(np.diff(t)))
    n_frames = math.floor(duration / dt + 1e-6) + 1
    t_uni = t[0] + dt * np.arange(n_frames)
    nv = n_frames - 1  # velocity samples: frame k to k + 1
    fps = 1.0 / dt
    cutoff = min(LOWPASS_HZ, 0.4 * fps)

    # Fine grid: step h = dt / f, f a multiple of k (coarse step dt / k).
    k_coarse = 1 if resolution_s is None else max(1, math.ceil(dt / resolution_s - 1e-9))
    f_min = max(1, math.ceil(dt / _FINE_STEP_S - 1e-9))
    f = k_coarse * math.ceil(f_min / k_coarse)
    step_ratio = f // k_coarse  # fine samples per coarse step
    h = dt / f
    coarse_step = dt / k_coarse
    n_off = math.floor((hi - lo) / coarse_step + 1e-9) + 1
    margin = math.ceil(_MARGIN_S / h)
    # Fine index j <-> log time tau0 + j h; offset o and frame k sample j = (t0 + k dt - o - tau0) / h.
    tau0 = float(t_uni[0]) - hi - margin * h
    length = margin + (n_off - 1) * step_ratio + (nv - 1) * f + 1 + margin
    if length + f > _MAX_GRID:
        raise ConfigError(
            f"search window [{lo:g}, {hi:g}] s with a {duration:.0f} s video needs a grid of {length + f} samples "
            f"(more than {_MAX_GRID}); narrow the window or coarsen resolution_s")

    sos_frames = signal.butter(2, cutoff / (0.5 * fps), output="sos")
    sos_fine = signal.butter(2, cutoff * 2.0 * h, output="sos")
    channels: list[_Channel] = []
    for name, chan_inputs in inputs.items():
        unit = channel_unit(name, width)
        pos = np.interp(t_uni, t, p[:, POSE_COLUMN[name]] / unit)
        vel = np.diff(pos) / dt
        if vel.shape[0] > 12:
            vel = np.asarray(signal.sosfiltfilt(sos_frames, vel), dtype=np.float64)
        vel = vel - float(np.mean(vel))
        var_m = float(np.sum(vel * vel))
        if not var_m > 1e-30:
            continue
        preds = [_predict(inp, ct, cv, tau0, h, f, length, dt, sos_fine) for inp in chan_inputs]
        channels.append(_Channel(name, vel, var_m, preds))
    if not channels:
        raise ControlLogError(
            f"{prefix} the video shows no motion on the commanded channel(s) "
            f"{', '.join(inputs)}; {OFFSET_HINT}")

    # Coarse search (FFT), offsets o_s = hi - s * coarse_step.
    starts = margin + step_ratio * np.arange(n_off)
    rho_desc, energy_desc = _coarse_scores(channels, starts, f, nv)
    if not np.any(energy_desc > 0):
        raise ControlLogError(
            f"{prefix} no command activity falls within the video ({duration:.1f} s) for any offset in "
            f"[{lo:g}, {hi:g}] s; widen the window or {OFFSET_HINT}")
    offsets = np.asarray((hi - coarse_step * np.arange(n_off))[::-1], dtype=np.float64)
    rho = rho_desc[::-1].copy()
    # An offset where the log covers little of the video correlates a few seconds
    # only and can peak by chance: weight each offset's correlation by the share
    # of the video the log covers there, and never choose one below MIN_OVERLAP.
    overlap = _overlap(offsets, float(t[0]), float(t[-1]), float(ct[0]), float(ct[-1]))
    if not np.any(overlap >= MIN_OVERLAP):
        raise ControlLogError(
            f"{prefix} the log ({float(ct[-1] - ct[0]):.1f} s) covers less than {MIN_OVERLAP:.0%} of the video "
            f"({duration:.1f} s) for every offset in [{lo:g}, {hi:g}] s; {OFFSET_HINT}")
    rho = np.where(overlap >= MIN_OVERLAP, rho * overlap, 0.0)
    best = int(np.argmax(rho))
    on_edge = best == 0 or best == n_off - 1

    def score(o: float) -> float:
        share = float(_overlap(np.array([o]), float(t[0]), float(t[-1]), float(ct[0]), float(ct[-1]))[0])
        return _exact_score(channels, o, float(t_uni[0]), dt, nv, tau0, h) * share

    offset = float(offsets[best])
    peak = float(rho[best])
    if not on_edge:
        a, b = max(lo, offset - coarse_step), min(hi, offset + coarse_step)
        res = optimize.minimize_scalar(lambda o: -score(float(o)), bounds=(a, b), method="bounded",
                                       options={"xatol": min(_REFINE_XATOL_S, 0.01 * coarse_step)})
        if res.success and -float(res.fun) >= peak:
            offset, peak = float(res.x), -float(res.fun)
    side, side_at = _sidelobe(offsets, rho, float(offsets[best]))
    peak = min(max(peak, 0.0), 1.0)
    if on_edge or peak <= 0.0:
        confidence = 0.0
    else:
        measured, fitted = _fitted_at(channels, offset, float(t_uni[0]), dt, nv, tau0, h)
        between = (shared_correlation(fitted, _fitted_at(channels, side_at, float(t_uni[0]), dt, nv, tau0, h)[1])
                   if math.isfinite(side_at) else 0.0)
        z_side, z_chance = margins(peak, side, n_eff(measured, fitted), (hi - lo) * 2.0 * cutoff, between)
        confidence = confidence_of(min(z_side, z_chance))
    used = tuple(c.name for c in channels)
    logger.debug("sync: offset %.4f s, correlation %.3f, side peak %.3f at %.3f s, confidence %.3f, channels %s, "
                 "grid step %.4f s (%d offsets)", offset, peak, side, side_at, confidence, used, coarse_step, n_off)
    if confidence < min_confidence:
        if on_edge:
            raise ControlLogError(
                f"{prefix} the best correlation ({peak:.2f}) is on the edge of the search window "
                f"[{lo:g}, {hi:g}] s at {offset:+.3f} s, so the offset may lie outside it (confidence 0.00 < "
                f"{min_confidence:g}); widen the window or {OFFSET_HINT}")
        second = f", next peak {side:.2f} at {side_at:+.3f} s" if math.isfinite(side_at) else ""
        raise ControlLogError(
            f"{prefix} correlation {peak:.2f} too weak (confidence {confidence:.2f} < {min_confidence:g}; best "
            f"at {offset:+.3f} s{second}); to accept the best candidate, give --controls-offset {offset:.3f}")
    return SyncResult(offset_s=offset, confidence=float(confidence), correlation=peak,
                      method="cross-correlation", channels=used, curve=(offsets, rho))


def offset_from_creation_time(video_creation_time: datetime, log_start_ns: int) -> float:
    """Offset from absolute clocks: the MP4 ``creation_time`` and the log's start.

    For logs whose clock is absolute (ROS time, ns since the Unix epoch) and a
    video whose ``creation_time`` tag is trusted. Phones and GoPro cameras
    usually write the *start* of the recording there, which is what this
    assumes; some cameras write the *end* (then subtract the video's duration
    from the result). The tag has whole-second precision on many cameras, and
    camera clocks drift: prefer :func:`estimate_offset` when it is confident.

    Parameters
    ----------
    video_creation_time : datetime.datetime
        Start of the recording; a naive datetime is taken as UTC (the MP4 tag
        is UTC).
    log_start_ns : int
        Time of the log's first message, ns since the Unix epoch.

    Returns
    -------
    float
        ``log_start - video_start`` in s: log time ``t`` (s since the log's
        first message) is video time ``t + offset``.

    Raises
    ------
    TypeError
        If the arguments have the wrong types.
    """
    if not isinstance(video_creation_time, datetime):
        raise TypeError(f"video_creation_time must be a datetime, got {type(video_creation_time).__name__}")
    if isinstance(log_start_ns, bool) or not isinstance(log_start_ns, (int, np.integer)):
        raise TypeError(f"log_start_ns must be an integer, got {type(log_start_ns).__name__}")
    created = video_creation_time
    if created.tzinfo is None or created.tzinfo.utcoffset(created) is None:
        created = created.replace(tzinfo=UTC)
    since_epoch = created - datetime(1970, 1, 1, tzinfo=UTC)
    video_ns = (since_epoch.days * 86_400 + since_epoch.seconds) * 1_000_000_000 + since_epoch.microseconds * 1000
    offset = (int(log_start_ns) - video_ns) / 1e9
    if abs(offset) > 86_400.0:
        logger.warning("log starts %.0f s %s the video's creation_time: the clocks probably disagree",
                       abs(offset), "after" if offset > 0 else "before")
    return offset


# --------------------------------------------------------------------------- internals


def _overlap(offsets: Array, t0: float, t1: float, c0: float, c1: float) -> Array:
    """Share of the video ``[t0, t1]`` the log ``[c0, c1]`` covers at each offset (log time + offset = video time)."""
    span = max(t1 - t0, 1e-9)
    covered = np.minimum(t1, c1 + offsets) - np.maximum(t0, c0 + offsets)
    return np.asarray(np.clip(covered / span, 0.0, 1.0), dtype=np.float64)


def _check_settings(window_s: tuple[float, float], min_confidence: float,
                    resolution_s: float | None) -> tuple[float, float]:
    try:
        lo, hi = (float(w) for w in window_s)
    except (TypeError, ValueError):
        raise ConfigError(f"sync window must be two numbers (low, high) in s, got {window_s!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"sync window must be finite with low < high, got [{lo:g}, {hi:g}] s")
    if not (isinstance(min_confidence, (int, float)) and 0.0 <= float(min_confidence) <= 1.0):
        raise ConfigError(f"min_confidence must be in [0, 1], got {min_confidence!r}")
    if resolution_s is not None and not (math.isfinite(resolution_s) and resolution_s > 0):
        raise ConfigError(f"resolution_s must be a positive number of seconds, got {resolution_s!r}")
    return lo, hi


def _check_arrays(time_s: Array, poses: Array, width: int, command_times_s: Array, commands: Array,
                  valid: NDArray[np.bool_] | None) -> tuple[Array, Array, Array, Array]:
    t = np.asarray(time_s, dtype=np.float64)
    p = np.asarray(poses, dtype=np.float64)
    ct = np.asarray(command_times_s, dtype=np.float64)
    cv = np.asarray(commands, dtype=np.float64)
    if t.ndim != 1 or p.shape != (t.shape[0], 4):
        raise ValueError(f"time_s must have shape (n,) and poses (n, 4), got {t.shape} and {p.shape}")
    if ct.ndim != 1 or cv.shape != (ct.shape[0], 4) or ct.shape[0] == 0:
        raise ValueError(f"command_times_s must have shape (m,) and commands (m, 4), m >= 1, "
                         f"got {ct.shape} and {cv.shape}")
    if isinstance(width, bool) or not isinstance(width, (int, np.integer)) or width <= 0:
        raise ValueError(f"width must be a positive integer, got {width!r}")
    if valid is not None:
        ok = np.asarray(valid, dtype=bool)
        if ok.shape != t.shape:
            raise ValueError(f"valid must have shape {t.shape}, got {ok.shape}")
        t, p = t[ok], p[ok]
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(ct)) and np.all(np.isfinite(cv))):
        raise ValueError("times, poses and commands must be finite")
    if t.shape[0] > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("time_s must be increasing")
    if ct.shape[0] > 1 and not np.all(np.diff(ct) >= 0):
        raise ValueError("command_times_s must be non-decreasing")
    return t, p, ct, cv


def _active_inputs(model: VehicleModel, commands: Array) -> dict[str, list[_Input]]:
    """Model inputs whose command is active in the log, per channel (Table 1 order)."""
    active = np.max(np.abs(commands), axis=0) >= ACTIVITY_THRESHOLD
    out: dict[str, list[_Input]] = {}
    for name in COMMANDED_CHANNELS:
        chan = model.channels.get(name)
        if chan is None:
            continue
        ins = []
        for inp in chan.inputs:
            col = COMMAND_NAMES.index(inp.command)
            if active[col]:
                ins.append(_Input(col, inp.static, inp.dynamics.kp, inp.dynamics.tp_s, inp.dynamics.td_s))
        if ins:
            out[name] = ins
    return out


def _predict(inp: _Input, ct: Array, cv: Array, tau0: float, h: float, f: int, length: int, dt: float,
             sos: Array) -> Array:
    """Predicted frame-averaged, low-passed velocity of one input on the fine grid.

    Returns shape ``(length,)``: sample ``j`` is the mean model velocity over
    log times ``[tau0 + j h, tau0 + j h + dt]``, low-passed.
    """
    # From rest: exact when the grid starts before the first command, else a
    # pre-roll of ten time constants (the FOPDT state has decayed by e^-10).
    pre_s = min(max(0.0, tau0 - float(ct[0])), 10.0 * max(inp.tp_s, 0.05) + inp.td_s + 1.0)
    n_pre = math.ceil(pre_s / h)
    u_samples = np.asarray(inp.static(cv[:, inp.column]), dtype=np.float64)
    steps = np.diff(ct)
    hold = float(np.median(steps[steps > 0])) if np.any(steps > 0) else 0.0
    # Input of each fine step: the mean of the held command over the step
    # (exact integral of the zero-order hold), so command edges between grid
    # points are not rounded to them (that would delay the response by h / 2
    # on average).
    edges = np.append(ct, float(ct[-1]) + hold)
    levels = np.append(u_samples, 0.0)
    area = np.concatenate([[0.0], np.cumsum(levels[:-1] * np.diff(edges))])
    t_edges = tau0 + h * np.arange(-n_pre, length + f + 1)
    i = np.searchsorted(edges, t_edges, side="right") - 1
    ic = np.clip(i, 0, None)
    integral = np.where(i >= 0, area[ic] + levels[ic] * (t_edges - edges[ic]), 0.0)
    u = np.diff(integral) / h
    v = Fopdt(inp.kp, inp.tp_s, inp.td_s).simulate(u, h)
    pos = np.concatenate([[0.0], np.cumsum(0.5 * h * (v[1:] + v[:-1]))])
    mean_v = (pos[n_pre + f:] - pos[n_pre:-f]) / dt
    return np.asarray(signal.sosfiltfilt(sos, mean_v), dtype=np.float64)


def _strided_sums(x: Array, kernel: Array, starts: NDArray[np.int_], f: int, nv: int) -> Array:
    """``sum_k kernel_k x[j + k f]`` for each ``j`` in ``starts`` (FFT correlation)."""
    up = np.zeros((nv - 1) * f + 1)
    up[::f] = kernel
    full = signal.fftconvolve(x, up[::-1], mode="valid")
    return np.asarray(full[starts], dtype=np.float64)


def _multiple_correlation(c: Array, s: Array, gram: Array, var_m: float, n: int) -> tuple[Array, Array]:
    """Per-offset multiple correlation of one channel and its prediction energy.

    Parameters
    ----------
    c : array, shape (q, N)
        ``sum_k m_k g_i`` (``m`` centred), per input and offset.
    s : array, shape (q, N)
        ``sum_k g_i``.
    gram : array, shape (q, q, N)
        ``sum_k g_i g_l``.
    var_m : float
        ``sum_k m_k^2``.
    n : int
        Number of frames summed.

    Returns
    -------
    r : array, shape (N,)
        Multiple correlation in ``[0, 1]``.
    energy : array, shape (N,)
        ``sum_i var_g,i`` over the active inputs.
    """
    q = c.shape[0]
    cov = np.moveaxis(gram - s[:, None, :] * s[None, :, :] / n, -1, 0)  # (N, q, q)
    diag = np.diagonal(cov, axis1=1, axis2=2).copy()  # (N, q)
    scale = max(float(np.max(diag)) if diag.size else 0.0, 1e-300)
    active = diag > 1e-9 * scale
    a = np.where(active, c.T, 0.0)  # (N, q)
    eye = np.eye(q)[None, :, :]
    mask = active[:, :, None] & active[:, None, :]
    cov = np.where(mask, cov, eye)
    trace = np.trace(cov, axis1=1, axis2=2)[:, None, None]
    cov = cov + 1e-10 * trace * eye
    x = np.linalg.solve(cov, a[:, :, None])[:, :, 0]
    r2 = np.clip(np.sum(a * x, axis=1) / var_m, 0.0, 1.0)
    energy = np.sum(np.where(active, diag, 0.0), axis=1)
    return np.sqrt(r2), energy


def _combine(parts: list[tuple[Array, Array, float]]) -> tuple[Array, Array]:
    """Energy-weighted mean of channel correlations: ``sum w R / sum w``."""
    num = np.zeros_like(parts[0][0])
    den = np.zeros_like(parts[0][0])
    for r, energy, var_m in parts:
        w = np.sqrt(var_m * energy)
        num += w * r
        den += w
    rho = np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)
    return np.asarray(rho, dtype=np.float64), den


def _coarse_scores(channels: list[_Channel], starts: NDArray[np.int_], f: int, nv: int) -> tuple[Array, Array]:
    ones = np.ones(nv)
    parts = []
    for ch in channels:
        q = len(ch.predictions)
        c = np.stack([_strided_sums(g, ch.measured, starts, f, nv) for g in ch.predictions])
        s = np.stack([_strided_sums(g, ones, starts, f, nv) for g in ch.predictions])
        gram = np.zeros((q, q, starts.shape[0]))
        for i in range(q):
            for j in range(i, q):
                gram[i, j] = gram[j, i] = _strided_sums(ch.predictions[i] * ch.predictions[j], ones, starts, f, nv)
        r, energy = _multiple_correlation(c, s, gram, ch.var_m, nv)
        parts.append((r, energy, ch.var_m))
    return _combine(parts)


def _exact_score(channels: list[_Channel], offset: float, t0: float, dt: float, nv: int, tau0: float,
                 h: float) -> float:
    """``rho`` at any offset: predictions linearly interpolated on the fine grid."""
    where = (t0 + dt * np.arange(nv) - offset - tau0) / h
    parts = []
    for ch in channels:
        grid = np.arange(ch.predictions[0].shape[0], dtype=np.float64)
        g = np.stack([np.interp(where, grid, p) for p in ch.predictions])  # (q, nv)
        c = (g @ ch.measured)[:, None]
        s = np.sum(g, axis=1)[:, None]
        gram = (g @ g.T)[:, :, None]
        r, energy = _multiple_correlation(c, s, gram, ch.var_m, nv)
        parts.append((r, energy, ch.var_m))
    rho, _ = _combine(parts)
    return float(rho[0])


def _fitted_at(channels: list[_Channel], offset: float, t0: float, dt: float, nv: int, tau0: float,
               h: float) -> tuple[Array, Array]:
    """Each channel's measured velocity and its least-squares fit by its predictions at ``offset``: (nv, c) each."""
    where = (t0 + dt * np.arange(nv) - offset - tau0) / h
    measured, fitted = [], []
    for ch in channels:
        grid = np.arange(ch.predictions[0].shape[0], dtype=np.float64)
        g = np.stack([np.interp(where, grid, p) for p in ch.predictions], axis=1)  # (nv, q)
        g = g - g.mean(axis=0)
        coef = np.linalg.lstsq(g, ch.measured, rcond=None)[0]
        measured.append(ch.measured)
        fitted.append(g @ coef)
    return np.column_stack(measured), np.column_stack(fitted)


def _sidelobe(offsets: Array, rho: Array, peak_at: float) -> tuple[float, float]:
    """Highest local maximum of the curve further than the exclusion from the peak.

    Returns ``(value, offset)``, ``(0.0, nan)`` when there is none. Window
    ends count as local maxima when not below their neighbour.
    """
    if rho.shape[0] < 2:
        return 0.0, math.nan
    left = np.concatenate([[-np.inf], rho[:-1]])
    right = np.concatenate([rho[1:], [-np.inf]])
    is_max = (rho >= left) & (rho >= right)
    far = np.abs(offsets - peak_at) > SIDELOBE_EXCLUSION_S
    cand = np.flatnonzero(is_max & far)
    if cand.shape[0] == 0:
        return 0.0, math.nan
    k = int(cand[np.argmax(rho[cand])])
    return float(rho[k]), float(offsets[k])
