"""Sync a flight-controller log to the video by its gyro: offset, clock drift and camera orientation.

Betaflight, INAV, PX4 and ArduPilot log the gyro on the same clock as the
sticks. The video shows the camera's rotation: between frames ``k - 1`` and
``k`` the image turns by the rotation the gyro integrates over that interval.
Once the gyro is on the video's clock, the commands are too.

Model
-----
The log's clock ``tau`` and the video's ``t`` are related by

    ``tau(t) = (1 + d) t - o``

``o`` is the offset at the video's start (video time = log time + ``o``, the
meaning of ``--controls-offset``) and ``d`` the drift of the log's clock (it
runs fast by ``d`` s per s; reported in ms per minute). The offset at video
time ``t`` is then ``o - d t``.

For each frame interval ``[t_{k-1}, t_k]`` the measured rates are the frame's
step (angle in rad, image ``x`` and ``y`` in px) over the interval, and the
gyro's are its mean over ``[tau(t_{k-1}), tau(t_k)]``: the difference of its
running integral, so a frame step and the gyro cover the same stretch of
rotation. The video's three rates are fitted by a 3x3 matrix ``M`` of the
gyro's (roll rad/s, x and y px/s from roll, pitch, yaw rad/s):

    ``[roll, x, y]_k = M g_k``

``M`` holds what a pilot never states and what differs between frames:
which gyro axis is which image axis and their signs (Gyroflow's
``guess_orient`` searches the same), the camera's uptilt (it mixes the roll
and yaw axes) and the focal length in pixels (the ``x`` and ``y`` rows'
scale). It is fitted at each candidate offset, so the score, the **multiple
correlation** of each video rate with the three gyro rates, does not depend
on any of them.

Search
------
1. **Coarse.** Both sides low-passed at :data:`COARSE_LOWPASS_HZ`; the score
   on a grid of one frame interval over the window. Its highest local maxima
   (up to four, :data:`SIDELOBE_EXCLUSION_S` apart) are the candidates: a
   slow, repeated manoeuvre gives several, and the shake tells them apart.
2. **Windows.** For each candidate, the video is cut into up to
   :data:`MAX_WINDOWS` windows of at least :data:`MIN_WINDOW_S` (two or more
   when it is long enough, so that a drift is measured); each window is
   searched near the candidate on the unfiltered rates (a grid of a fifth of
   a frame, then a bounded Brent search) to well under a millisecond.
3. **Drift.** A straight line through the windows' offsets gives ``o`` and
   ``d``; both are then refined together on the whole video (Nelder-Mead).
   The log is put on the video's clock piecewise linearly through the
   windows (:meth:`GyroSync.offset_at`: the line plus each window's own
   departure from it), so a drift that changes over a flight is followed.
   The candidate with the highest unfiltered score is the answer. A window
   further than one frame interval from its line is refused by name (a gap
   in the log, or another flight).

Confidence
----------
A correlation's standard error depends on how many independent samples it
rests on. ``N_eff`` (Bartlett's formula: the frames over the sum of the two
signals' autocorrelation products) sets it. Two margins are in standard
errors (Fisher's ``z = atanh(rho)``):

* ``z_side``, the answer over the best other candidate:
  ``(z_peak - z_other) sqrt((N_eff - 3) / 2)``;
* ``z_chance``, the answer over the largest correlation that chance gives
  among the window's independent offsets (``sqrt(2 ln m)``, ``m`` the window
  over the signals' correlation time): ``z_peak sqrt(N_eff - 3) - sqrt(2 ln m)``.

Both are computed in the band below the coarse cut-off and in the band above
it, apart, and the band with the larger smaller margin counts: a slow,
repeated manoeuvre leaves few independent samples below the cut-off, the
shake many above it; footage whose shake was removed in the camera (EIS,
HyperSmooth) has none above it. ``confidence = z / (z + 3)`` with ``z`` the
smaller margin (0 below :data:`MIN_CORRELATION`, the share of the video's rotation a rigidly
mounted camera's gyro must explain): 0.5 when the answer stands 3 standard errors clear, 0.75 at
9, 0.9 at 27. A periodic manoeuvre whose next candidate correlates at 0.98
beside the answer's 1.00 is refused by the older rule ``rho (1 - (side /
rho)^2)`` (0.04) and accepted by this one when the shake separates them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from stabcli.errors import ConfigError, ControlLogError
from stabcli.geometry import Similarity, image_centre, invert_similarity, matrix_similarity, similarity_matrix
from stabcli.intention.correlation import confidence_of, margins, shared_correlation
from stabcli.intention.correlation import n_eff as effective_samples
from stabcli.intention.sync import MIN_OVERLAP, OFFSET_HINT

__all__ = [
    "COARSE_LOWPASS_HZ",
    "MAX_WINDOWS",
    "MIN_CORRELATION",
    "MIN_WINDOW_S",
    "SIDELOBE_EXCLUSION_S",
    "GyroSync",
    "SyncWindow",
    "confidence_of",
    "frame_steps",
    "sync_by_gyro",
]

Array = NDArray[np.float64]

#: Cut-off of the low-pass applied to both sides for the coarse search, Hz.
COARSE_LOWPASS_HZ = 4.0
#: Shortest sync window, s (a few seconds of shake fix an offset to a fraction of a millisecond).
MIN_WINDOW_S = 5.0
#: Most sync windows over one video.
MAX_WINDOWS = 8
#: Length a window aims at, s (a long flight gets more windows, up to MAX_WINDOWS; a video of
#: two MIN_WINDOW_S or more gets at least two, so that the drift is measured).
WINDOW_TARGET_S = 20.0
#: Half-width around the peak where other peaks are ignored, s.
SIDELOBE_EXCLUSION_S = 0.5
#: A camera fixed to the flight controller shows the rotation its gyro measures: the gyro must
#: explain at least half the variance of the video's rotation (R^2 0.5). Below it the camera is not
#: rigid with the gyro (a gimbal, in-camera stabilisation) or the log is another flight's, and the
#: margins in standard errors, which assume the two signals' relation is the only one, are not to
#: be trusted (an unrelated real log reached 0.48 at z 8.5 on a blurred, spiky phone clip).
MIN_CORRELATION = 0.7
#: Shortest video a gyro sync is tried on, s.
MIN_SYNC_S = 3.0
_GRID_HZ = 1000.0  # the gyro is resampled on this uniform grid (its running integral is exact on it)
_WINDOW_SEARCH_S = 0.5  # each window searches this far (s) either side of the coarse peak, at least 3 frames
_XATOL_S = 2e-5


@dataclass(frozen=True)
class SyncWindow:
    """One window's own offset.

    Attributes
    ----------
    start_s, end_s : float
        The window on the video's clock, s.
    offset_s : float
        Its offset (video time = log time + offset) at its centre, s.
    correlation : float
        The multiple correlation there, in ``[0, 1]``.
    residual_s : float
        Its distance from the fitted line (offset and drift), s.
    confidence : float
        Its own correlation's margin over chance within the window's search, as ``z / (z + 3)``.
    """

    start_s: float
    end_s: float
    offset_s: float
    correlation: float
    residual_s: float
    confidence: float = 0.0


@dataclass(frozen=True)
class GyroSync:
    """The log-to-video clock found from the gyro.

    Attributes
    ----------
    offset_s : float
        Offset at the video's start, s: log time ``tau`` is video time ``tau + offset_s`` there.
    drift_ms_per_min : float
        The log's clock runs fast by this many ms per minute of video (0 with one window: not measured).
    correlation : float
        Combined multiple correlation at the peak, in ``[0, 1]``.
    confidence : float
        ``z / (z + 3)`` (module docstring).
    z_side, z_chance : float
        The two margins in standard errors.
    n_eff : float
        Effective number of independent frames.
    windows : tuple of SyncWindow
    mixing : array, shape (3, 3)
        ``M``: the video's ``[roll rad/s, x px/s, y px/s]`` from the gyro's three axes (rad/s).
    curve : (array, array)
        The coarse search: offsets (s) and the score at each.
    """

    offset_s: float
    drift_ms_per_min: float
    correlation: float
    confidence: float
    z_side: float
    z_chance: float
    n_eff: float
    windows: tuple[SyncWindow, ...]
    mixing: Array
    curve: tuple[Array, Array]

    @property
    def drift(self) -> float:
        """The drift ``d`` (s per s)."""
        return self.drift_ms_per_min / 60_000.0

    def offset_at(self, t_video_s: float | Array) -> float | Array:
        """The offset at video time ``t`` (s): the drift's line ``o - d t``, plus the windows' own
        departures from it, linear between their centres and continued by the end segments beyond
        the first and the last: piecewise linear through the windows, so a drift that changes over a
        long flight is followed.
        """
        t = np.asarray(t_video_s, dtype=np.float64)
        line = self.offset_s - self.drift * t
        if len(self.windows) >= 2:
            c = np.array([0.5 * (w.start_s + w.end_s) for w in self.windows])
            r = np.array([w.residual_s for w in self.windows])
            bend = np.interp(t, c, r)
            bend = np.where(t < c[0], r[0] + (t - c[0]) * (r[1] - r[0]) / (c[1] - c[0]), bend)
            bend = np.where(t > c[-1], r[-1] + (t - c[-1]) * (r[-1] - r[-2]) / (c[-1] - c[-2]), bend)
            line = line + bend
        return float(line) if line.ndim == 0 else np.asarray(line)

    def log_time(self, t_video_s: Array) -> Array:
        """The log time of video times ``t`` (s): ``t - offset_at(t)``."""
        t = np.asarray(t_video_s, dtype=np.float64)
        return np.asarray(t - self.offset_at(t))

    def video_time(self, t_log_s: Array) -> Array:
        """The video time of log times ``tau`` (s), the inverse of :meth:`log_time`: the line's inverse,
        then a few fixed-point steps ``t = tau + offset_at(t)`` for the windows' departures (their
        slope is far below one, so each step shrinks the error by it)."""
        tau = np.asarray(t_log_s, dtype=np.float64)
        t = (tau + self.offset_s) / (1.0 + self.drift)
        for _ in range(3 if len(self.windows) >= 2 else 0):
            t = tau + np.asarray(self.offset_at(t))
        return np.asarray(t)

    @property
    def focal_px(self) -> float:
        """The focal length the fit implies, px: the ``x`` and ``y`` rows' mean scale."""
        return float(0.5 * (np.linalg.norm(self.mixing[1]) + np.linalg.norm(self.mixing[2])))


def frame_steps(poses: Array, valid: NDArray[np.bool_], width: int, height: int) -> tuple[Array, NDArray[np.bool_]]:
    """Each frame's motion from the frame before, in its own axes, from the accumulated path.

    Parameters
    ----------
    poses : array, shape (n, 4)
        The accumulated path ``M_k`` (frame ``k`` -> frame 0) as ``[angle_rad, log_scale, tx_px, ty_px]``.
    valid : array of bool, shape (n,)
        False where a pose is a substitute.
    width, height : int

    Returns
    -------
    steps : array, shape (n, 3)
        ``M_{k-1}^-1 M_k`` as angle (rad), ``x`` and ``y`` (px); row 0 is zero.
    valid : array of bool, shape (n,)
        Whether both poses of a step were measured (row 0 is False).
    """
    c = image_centre(width, height)
    p = np.asarray(poses, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    steps = np.zeros((p.shape[0], 3))
    prev = similarity_matrix(Similarity.from_array(p[0]), c)
    for k in range(1, p.shape[0]):
        cur = similarity_matrix(Similarity.from_array(p[k]), c)
        s = matrix_similarity(invert_similarity(prev) @ cur, c)
        steps[k] = (s.angle_rad, s.tx_px, s.ty_px)
        prev = cur
    out = np.zeros_like(ok)
    out[1:] = ok[1:] & ok[:-1]
    return steps, out


# --------------------------------------------------------------------------- the two signals


@dataclass(frozen=True)
class _Video:
    """The video's per-interval rates on the video clock."""

    t0: Array  # (m,) interval starts, s
    t1: Array  # (m,) interval ends, s
    rates: Array  # (m, 3) roll rad/s, x px/s, y px/s
    smooth: Array  # (m, 3) the same, low-passed (coarse search)


@dataclass(frozen=True)
class _Gyro:
    """The gyro's running integral on a uniform grid of the log clock."""

    start: float  # log time of sample 0, s
    step: float  # s
    integral: Array  # (L, 3) rad, raw
    integral_smooth: Array  # (L, 3) rad, low-passed rates integrated

    @property
    def end(self) -> float:
        return float(self.start + self.step * (self.integral.shape[0] - 1))

    def mean_rates(self, a: Array, b: Array, *, smooth: bool) -> tuple[Array, NDArray[np.bool_]]:
        """Mean rate over each log interval ``[a_k, b_k]`` and whether the log covers it."""
        c = self.integral_smooth if smooth else self.integral
        covered = (a >= self.start) & (b <= self.end)
        ia = np.clip((a - self.start) / self.step, 0.0, c.shape[0] - 1.000001)
        ib = np.clip((b - self.start) / self.step, 0.0, c.shape[0] - 1.000001)
        ja, jb = ia.astype(np.int64), ib.astype(np.int64)
        fa, fb = (ia - ja)[:, None], (ib - jb)[:, None]
        ca = c[ja] * (1 - fa) + c[ja + 1] * fa
        cb = c[jb] * (1 - fb) + c[jb + 1] * fb
        span = np.maximum(b - a, 1e-12)[:, None]
        return np.asarray((cb - ca) / span), covered


def _video(time_s: Array, steps: Array, valid: NDArray[np.bool_]) -> _Video:
    t = np.asarray(time_s, dtype=np.float64)
    s = np.asarray(steps, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool)
    ok[0] = False  # frame 0 has no step
    ok &= np.all(np.isfinite(s), axis=1)
    idx = np.flatnonzero(ok)
    t0, t1 = t[idx - 1], t[idx]
    rates = s[idx] / (t1 - t0)[:, None]
    fps = 1.0 / float(np.median(t1 - t0))
    cutoff = min(COARSE_LOWPASS_HZ, 0.4 * fps)
    # The rates are low-passed on the frame sequence (gaps in it are rare: failed frames).
    sos = signal.butter(2, cutoff / (0.5 * fps), output="sos")
    smooth = signal.sosfiltfilt(sos, rates, axis=0) if rates.shape[0] > 12 else rates.copy()
    return _Video(t0, t1, rates, np.asarray(smooth, dtype=np.float64))


def _gyro(t_s: Array, rates: Array, cutoff: float | None) -> _Gyro:
    t = np.asarray(t_s, dtype=np.float64)
    r = np.asarray(rates, dtype=np.float64)
    step = 1.0 / _GRID_HZ
    n = math.floor((t[-1] - t[0]) / step) + 1
    grid = t[0] + step * np.arange(n)
    uni = np.column_stack([np.interp(grid, t, r[:, i]) for i in range(3)])
    if cutoff is None:
        smooth = uni
    else:
        sos = signal.butter(2, cutoff / (0.5 * _GRID_HZ), output="sos")
        smooth = signal.sosfiltfilt(sos, uni, axis=0) if n > 30 else uni
    def integrate(x: Array) -> Array:
        c = np.zeros_like(x)
        c[1:] = np.cumsum(0.5 * (x[1:] + x[:-1]) * step, axis=0)
        return c
    return _Gyro(float(t[0]), step, integrate(uni), integrate(np.asarray(smooth)))


def interval_means(gyro_time_s: Array, gyro_rates: Array, start_s: Array, end_s: Array) -> tuple[Array, NDArray[np.bool_]]:
    """The gyro's mean rate over each interval ``[start_s, end_s]`` of its own clock (the difference
    of its running integral, as the sync scores it) and whether the gyro covers the interval."""
    g = _gyro(gyro_time_s, gyro_rates, None)
    a = np.asarray(start_s, dtype=np.float64)
    b = np.maximum(np.asarray(end_s, dtype=np.float64), a)
    return g.mean_rates(a, b, smooth=False)


# --------------------------------------------------------------------------- the score


def _fit(v: Array, g: Array) -> tuple[float, Array, Array]:
    """Combined multiple correlation of each column of ``v`` with the columns of ``g``.

    Returns ``rho`` (root mean of the channels' ``R^2`` over the channels that move),
    the fitted ``M`` (3, 3) and the fitted signal (n, 3).
    """
    vc = v - v.mean(axis=0)
    gc = g - g.mean(axis=0)
    gram = gc.T @ gc
    try:
        coef = np.linalg.solve(gram + 1e-18 * np.trace(gram) * np.eye(3), gc.T @ vc)  # (3 gyro, 3 video)
    except np.linalg.LinAlgError:
        return 0.0, np.zeros((3, 3)), np.zeros_like(v)
    fitted = gc @ coef
    var_v = np.sum(vc * vc, axis=0)
    moving = var_v > 1e-30
    if not np.any(moving):
        return 0.0, coef.T, fitted
    r2 = np.sum(fitted * vc, axis=0)[moving] / var_v[moving]
    return float(math.sqrt(max(0.0, float(np.mean(np.clip(r2, 0.0, 1.0)))))), coef.T, fitted


def _score(video: _Video, gyro: _Gyro, offset: float, drift: float, sel: NDArray[np.bool_] | None, *,
           smooth: bool, min_share: float = MIN_OVERLAP) -> tuple[float, int]:
    a = (1.0 + drift) * video.t0 - offset
    b = (1.0 + drift) * video.t1 - offset
    g, covered = gyro.mean_rates(a, b, smooth=smooth)
    use = covered if sel is None else covered & sel
    n_all = int(np.count_nonzero(sel)) if sel is not None else video.t0.shape[0]
    n = int(np.count_nonzero(use))
    if n < 10 or n < min_share * n_all:
        return 0.0, n
    v = video.smooth if smooth else video.rates
    rho, _, _ = _fit(v[use], g[use])
    return rho, n


def _band(video: _Video, gyro: _Gyro, offset: float, drift: float, band: str) -> tuple[float, Array, Array]:
    """The fit in one band (``"low"``: below the coarse cut-off; ``"high"``: above it): rho, fitted, video."""
    a = (1.0 + drift) * video.t0 - offset
    b = (1.0 + drift) * video.t1 - offset
    slow, covered = gyro.mean_rates(a, b, smooth=True)
    if band == "low":
        v, g = video.smooth, slow
    else:
        v, g = video.rates - video.smooth, gyro.mean_rates(a, b, smooth=False)[0] - slow
    rho, _, fitted = _fit(v[covered], g[covered])
    return rho, fitted, v[covered]


# --------------------------------------------------------------------------- the search


def sync_by_gyro(
    time_s: Array,
    steps: Array,
    gyro_time_s: Array,
    gyro_rates: Array,
    window_s: tuple[float, float] = (-60.0, 60.0),
    min_confidence: float = 0.5,
    *,
    valid: NDArray[np.bool_] | None = None,
    source: str = "control log",
    drift: bool = True,
) -> GyroSync:
    """Find the offset and drift of a log's clock from its gyro.

    Parameters
    ----------
    time_s : array, shape (n,)
        Frame times on the video's clock, s, increasing.
    steps : array, shape (n, 3)
        Each frame's motion from the frame before: angle (rad), ``x`` and ``y`` (px); row 0 is unused.
    gyro_time_s : array, shape (g,)
        Gyro sample times on the log's clock, s, increasing.
    gyro_rates : array, shape (g, 3)
        The gyro's three axes, rad/s, in any order and orientation.
    window_s : (float, float)
        Offsets searched, s.
    min_confidence : float
        Below it :class:`~stabcli.errors.ControlLogError` is raised (0: always return). Windows that
        disagree with the fitted line by more than a frame give confidence 0.
    valid : array of bool, shape (n,), optional
        False for frames whose step was not measured.
    source : str
        Names the log in messages.
    drift : bool
        Fit a clock drift over several windows (else one offset for the whole video).

    Returns
    -------
    GyroSync

    Raises
    ------
    ControlLogError
        The gyro does not explain the video's rotation clearly enough, the windows disagree, or the
        video is too short; the message names the log, the best candidate and the option that accepts it.
    ConfigError
        An invalid window or confidence.
    """
    lo, hi = (float(w) for w in window_s)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ConfigError(f"sync window must be finite with low < high, got [{lo:g}, {hi:g}] s")
    if not 0.0 <= min_confidence <= 1.0:
        raise ConfigError(f"min_confidence must be in [0, 1], got {min_confidence!r}")
    t = np.asarray(time_s, dtype=np.float64)
    ok = np.ones(t.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool).copy()
    prefix = f"{source}: cannot sync by gyro:"
    gt = np.asarray(gyro_time_s, dtype=np.float64)
    gr = np.asarray(gyro_rates, dtype=np.float64)
    if gt.ndim != 1 or gr.shape != (gt.shape[0], 3) or gt.shape[0] < 10 or not np.all(np.diff(gt) > 0):
        raise ValueError("gyro_time_s must be increasing, shape (g,), and gyro_rates (g, 3), g >= 10")
    duration = float(t[-1] - t[0]) if t.shape[0] else 0.0
    if t.shape[0] < 12 or duration < MIN_SYNC_S:
        raise ControlLogError(f"{prefix} the video is too short ({duration:.1f} s; needs {MIN_SYNC_S:g} s); {OFFSET_HINT}")
    video = _video(t, steps, ok)
    if video.t0.shape[0] < 10:
        raise ControlLogError(f"{prefix} fewer than 10 frames measured; {OFFSET_HINT}")
    dt = float(np.median(video.t1 - video.t0))
    fps = 1.0 / dt
    cutoff = min(COARSE_LOWPASS_HZ, 0.4 * fps)
    gyro = _gyro(gt, gr, cutoff)

    # 1. Coarse: one frame interval steps over the window, low-passed.
    offsets = np.arange(lo, hi + 0.5 * dt, dt)
    rho = np.array([_score(video, gyro, float(o), 0.0, None, smooth=True)[0] for o in offsets])
    if not np.any(rho > 0):
        raise ControlLogError(f"{prefix} the log's gyro ({float(gt[-1] - gt[0]):.1f} s) covers less than half "
                              f"the video for every offset in [{lo:g}, {hi:g}] s; {OFFSET_HINT}")
    # 2-3. Each of the coarse curve's highest peaks solved in full (windows, line, joint refine) on
    # the unfiltered rates: a slow, repeated manoeuvre gives several coarse peaks; the shake tells them apart.
    solved = [_solve(video, gyro, float(c), drift, dt, duration) for c in _candidates(offsets, rho)]
    solved.sort(key=lambda x: -x.rho)
    top = solved[0]
    on_edge = not (lo + dt < top.offset < hi - dt)
    o0, d0 = top.offset, top.drift

    # Confidence, in the band below and above the coarse cut-off apart: a slow, repeated manoeuvre
    # leaves few independent samples below it, the shake many above it (module docstring).
    a = (1.0 + d0) * video.t0 - o0
    b = (1.0 + d0) * video.t1 - o0
    g, covered = gyro.mean_rates(a, b, smooth=False)
    peak, mixing, _ = _fit(video.rates[covered], g[covered])
    other = max((x for x in solved[1:] if abs(x.offset - top.offset) > SIDELOBE_EXCLUSION_S),
                key=lambda x: x.rho, default=None)
    z_side, z_chance, n_eff = 0.0, 0.0, 0.0
    for band, independent in (("low", (hi - lo) * 2.0 * cutoff), ("high", (hi - lo) * fps)):
        r_top, fitted, v = _band(video, gyro, o0, d0, band)
        r_other, between = 0.0, 0.0
        if other is not None:
            r_other, fitted_other, _ = _band(video, gyro, other.offset, other.drift, band)
            if fitted_other.shape == fitted.shape:
                between = shared_correlation(fitted, fitted_other)
        n = effective_samples(v, fitted)
        zs, zc = margins(r_top, r_other, n, independent, between)
        if min(zs, zc) > min(z_side, z_chance):
            z_side, z_chance, n_eff = zs, zc, n
    top = replace(top, windows=tuple(_window_confidence(video, gyro, w, dt, duration) for w in top.windows))
    far = [w for w in top.windows if abs(w.residual_s) > dt]
    weak = peak < MIN_CORRELATION
    conf = 0.0 if on_edge or far or weak else confidence_of(min(z_side, z_chance))
    side = other.rho if other is not None else 0.0
    out = GyroSync(o0, d0 * 60_000.0, peak, conf, z_side, z_chance, n_eff, top.windows, mixing, (offsets, rho))
    if conf < min_confidence and weak:
        raise ControlLogError(
            f"{prefix} the gyro explains only {100 * peak * peak:.0f} % of the video's rotation at best (needs "
            f"{100 * MIN_CORRELATION ** 2:.0f} %: a camera on a gimbal or with in-camera stabilisation, or "
            f"another flight's log); best candidate {o0:+.3f} s: to accept it, give --controls-offset {o0:.3f}")
    if conf < min_confidence and far:
        names = ", ".join(f"{w.start_s:.0f}-{w.end_s:.0f} s ({w.offset_s:+.3f} s, {w.residual_s * 1e3:+.0f} ms)"
                          for w in far)
        raise ControlLogError(
            f"{prefix} the sync windows disagree by more than a frame ({dt * 1e3:.0f} ms) with one offset and "
            f"drift: {names}; the log may hold a gap or another flight; best candidate {o0:+.3f} s: to accept it, "
            f"give --controls-offset {o0:.3f}")
    if conf < min_confidence:
        where = ("on the edge of the search window, so the offset may lie outside it; widen --sync-window"
                 if on_edge else f"z {min(z_side, z_chance):.1f} standard errors, next candidate {side:.2f}")
        raise ControlLogError(
            f"{prefix} the gyro explains the video's rotation too weakly (correlation {peak:.2f}, confidence "
            f"{conf:.2f} < {min_confidence:g}, {where}); best candidate {o0:+.3f} s: to accept it, give "
            f"--controls-offset {o0:.3f}")
    return out


@dataclass(frozen=True)
class _Solved:
    offset: float
    drift: float
    rho: float
    windows: tuple[SyncWindow, ...]


def _window_confidence(video: _Video, gyro: _Gyro, w: SyncWindow, dt: float, duration: float) -> SyncWindow:
    """The window with its own confidence: its correlation's margin over chance among the offsets its
    refinement searched, in its own effective samples."""
    sel = (video.t1 > w.start_s) & (video.t0 < w.end_s)
    g, covered = gyro.mean_rates(video.t0 - w.offset_s, video.t1 - w.offset_s, smooth=False)
    use = sel & covered
    if np.count_nonzero(use) < 10:
        return w
    rho, _, fitted = _fit(video.rates[use], g[use])
    reach = _window_reach(duration, dt)
    _, z = margins(rho, 0.0, effective_samples(video.rates[use], fitted), 2.0 * reach / dt)
    return replace(w, confidence=confidence_of(z))


def _window_reach(duration: float, dt: float) -> float:
    """How far (s) each window searches either side of its candidate: a drift of 50 ms/min moves the
    offset 125 ms over a 300 s video; at least 0.1 s and three frames."""
    return max(_WINDOW_SEARCH_S * duration / 300.0, 0.1, 3 * dt)


def _candidates(offsets: Array, rho: Array, count: int = 4) -> list[float]:
    """The coarse curve's highest local maxima, at least the exclusion apart (the best first)."""
    local = np.zeros(rho.shape[0], dtype=bool)
    if rho.shape[0] >= 3:
        local[1:-1] = (rho[1:-1] >= rho[:-2]) & (rho[1:-1] >= rho[2:]) & (rho[1:-1] > 0)
    local[int(np.argmax(rho))] = True
    out: list[float] = []
    for i in np.flatnonzero(local)[np.argsort(-rho[local])]:
        if all(abs(offsets[i] - c) > SIDELOBE_EXCLUSION_S for c in out):
            out.append(float(offsets[i]))
        if len(out) == count:
            break
    return out


def _solve(video: _Video, gyro: _Gyro, centre: float, drift: bool, dt: float, duration: float) -> _Solved:
    """Offset and drift near one coarse peak: the windows' own offsets, the line through them, then a
    joint refine of offset and drift on the whole video (unfiltered rates). The windows cut the part
    of the video the log covers at that offset (a log started after the video covers its end only)."""
    t_first = max(float(video.t0[0]), gyro.start + centre)
    t_last = min(float(video.t1[-1]), gyro.end + centre)
    covered = max(0.0, t_last - t_first)
    fit = max(1, math.floor(covered / MIN_WINDOW_S))
    count = 1 if not drift else int(min(MAX_WINDOWS, fit, max(2, round(covered / WINDOW_TARGET_S))))
    edges = np.linspace(t_first, t_last, count + 1)
    reach = _window_reach(duration, dt)
    found: list[tuple[float, float, float, float]] = []  # start, end, offset at centre, rho
    for w in range(count):
        sel = (video.t1 > edges[w]) & (video.t0 < edges[w + 1])
        if np.count_nonzero(sel) < 10:
            continue
        o_w = _refine(video, gyro, centre, reach, dt, sel)
        found.append((float(edges[w]), float(edges[w + 1]), o_w, _score(video, gyro, o_w, 0.0, sel, smooth=False)[0]))
    if len(found) >= 2:
        centres = np.array([0.5 * (f[0] + f[1]) for f in found])
        slope, intercept = np.polyfit(centres, np.array([f[2] for f in found]), 1)
        o0, d0 = float(intercept), -float(slope)
        res = optimize.minimize(lambda p: -_score(video, gyro, float(p[0]), float(p[1]) * 1e-3, None,
                                                  smooth=False)[0],
                                np.array([o0, d0 * 1e3]), method="Nelder-Mead",
                                options={"xatol": _XATOL_S, "fatol": 1e-9,
                                         "initial_simplex": np.array([[o0, d0 * 1e3], [o0 + 0.2 * dt, d0 * 1e3],
                                                                      [o0, d0 * 1e3 + 0.1]])})
        if -float(res.fun) >= _score(video, gyro, o0, d0, None, smooth=False)[0]:
            o0, d0 = float(res.x[0]), float(res.x[1]) * 1e-3
    else:
        o0, d0 = (found[0][2] if found else centre), 0.0
    rho = _score(video, gyro, o0, d0, None, smooth=False)[0]
    windows = tuple(SyncWindow(s, e, o, r, float(o - (o0 - d0 * 0.5 * (s + e)))) for s, e, o, r in found)
    return _Solved(o0, d0, rho, windows)


def _refine(video: _Video, gyro: _Gyro, centre: float, reach: float, dt: float,
            sel: NDArray[np.bool_] | None) -> float:
    """The best offset within ``centre +- reach``: a grid of a fifth of a frame, then Brent on the unfiltered score."""
    grid = np.arange(centre - reach, centre + reach + 1e-12, 0.2 * dt)
    vals = np.array([_score(video, gyro, float(o), 0.0, sel, smooth=False)[0] for o in grid])
    i = int(np.argmax(vals))
    a, b = float(grid[max(0, i - 1)]), float(grid[min(len(grid) - 1, i + 1)])
    res = optimize.minimize_scalar(lambda o: -_score(video, gyro, float(o), 0.0, sel, smooth=False)[0],
                                   bounds=(a, b), method="bounded", options={"xatol": _XATOL_S})
    return float(res.x) if res.success and -float(res.fun) >= vals[i] else float(grid[i])
