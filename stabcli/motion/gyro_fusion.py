"""The gyro as a measurement of the camera's rotation: calibration from the flight, fusion with the image.

The image measures each frame's motion from the frame before (the estimate's
similarity: angle, ``x`` and ``y`` in pixels, and scale) with the estimator's
noise. A gyro measures the camera's rotation rates at kilohertz rates with
far less noise, but in its own axes, with a bias, and not the translation or
the scale. This module turns a gyro, already on the video's clock
(:mod:`stabcli.intention.gyro` syncs it), into better frame steps.

Camera model
------------
The camera's rates in FLU axes (x along the optical axis, y left, z up):
roll ``+`` = right side down, pitch ``+`` = nose down, yaw ``+`` = a left
turn. Over a frame interval the image turns by the roll and its centre moves
by ``x = -f yaw``, ``y = +f pitch`` pixels per second (``f``: the focal
length in pixels). The flight controller's axes are the camera's tilted up by
``a`` (the uptilt) about their common y axis, and the gyro log's three
columns are the flight controller's axes in some order and signs (the
*orientation*). So the image's rates ``[roll, x, y]`` are

    ``v = M (g - b)``,  ``M = diag(1, f, f) Pi U(a)^T P^T``

with ``Pi`` the rows (roll, -yaw, pitch) of the camera's FLU, ``U(a)`` the
uptilt (:func:`uptilt_matrix`) and ``P`` the signed permutation of the
orientation (:func:`orientation_matrix`).

Calibration (:func:`calibrate`)
-------------------------------
From the first pass: each frame interval's measured rates against the gyro's
mean over the same interval. A free 3x3 ``M`` and an intercept are fitted by
least squares on alternate blocks of :data:`BLOCK_S` (the *fit* blocks) and
scored on the others (the *validation* blocks: the validated ``R^2`` per
image channel). The rigid model is then read from ``M``: ``f`` from the
``x`` and ``y`` rows' scale, the orientation as the signed permutation (of
all 48) that with one uptilt comes nearest to the normalised ``M``, the
uptilt by its angle, the bias from the intercept. The errors come from a
block bootstrap. The applied model is fitted on all frames. A gyro whose
validated correlation is below :data:`MIN_VALIDATED_CORRELATION`, on the
whole motion or on its shake alone (two slow motions can correlate by
chance, two independent shakes do not), is refused,
and :attr:`GyroCalibration.reason` says why (in-camera stabilisation: the
pixels no longer move with the body). A validated ``M`` that is not near a
rotation (:data:`MAX_RIGID_MISFIT`: a reprojected picture, such as a 360
camera's hero mode) is applied as fitted, and said to be (``rigid`` False).

Fusion (:func:`fuse`)
---------------------
Per rotation channel ``c`` (angle, ``x``, ``y``) and frame ``k`` with the
interval ``dt``, the image's step ``s`` and the gyro's ``g`` (``M (g - b)``
integrated over the interval) measure

    ``s = r + beta dt + n_v``,  ``g = r + n_g``

``r`` is the camera's rotation step (no prior: every frame's is free),
``beta`` the part of the image's rate the gyro does not see (the translation's
image flow, the bias left after calibration), a random walk of spectral
density ``q``, and ``n_v``, ``n_g`` the two noises. ``beta`` is a Kalman
state, updated with ``d = s - g`` (variance ``sigma_v^2 + sigma_g^2``); the
fused step is ``s - sigma_v^2 / S e`` (``e`` the innovation of ``d``, ``S``
its variance) with variance ``sigma_v^2 (1 - sigma_v^2 / S)``. It is causal:
frame ``k``'s step uses the steps and the gyro up to ``t_k``. With an
infinite gyro noise it is the image's step, with none the gyro's plus the
tracked ``beta``. Where the image measured nothing (a blank or textureless
frame, too few matches), the step is the gyro's plus ``beta`` and the frame
is marked :attr:`~stabcli.types.Status.GYRO`.

``sigma_g`` follows from the gyro's own sample noise (half the variance of
successive differences) over the samples in the interval, plus the
calibration's relative error on the step. ``sigma_v^2`` is the estimate's
own variance scaled by ``kappa``; ``q`` and ``kappa`` are fitted per channel
by maximum likelihood of the innovations over the first pass.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from stabcli.geometry import Similarity
from stabcli.types import MotionEstimate, Status

Array = NDArray[np.float64]

#: Length of the alternating fit and validation blocks of the calibration, s.
BLOCK_S = 2.0
#: Below this validated correlation (root mean of the moving channels' validated R^2) the gyro is refused.
MIN_VALIDATED_CORRELATION = 0.5
#: Largest misfit of the free ``M`` to the rigid model (Frobenius norm of the normalised difference,
#: per unit of a rotation's norm, sqrt 3): beyond it ``M`` is no rotation and focal length.
MAX_RIGID_MISFIT = 0.35
#: The uptilts reported, degrees: an uptilt of ``a + 90`` about y is an uptilt of ``a`` with the
#: orientation's x and z swapped, so one turn of the y axis is split into four equal orientations;
#: this quarter (cameras tilted up to 60 degrees, or down to 30) names each rotation once.
UPTILT_RANGE_DEG = (-30.0, 60.0)
#: The shake's test (:func:`calibrate`): each rate minus its running mean over this many seconds.
SHAKE_WINDOW_S = 0.5
#: Frames needed for a calibration.
MIN_FRAMES = 30
#: Bootstrap resamples of the blocks for the errors.
BOOTSTRAP = 60
#: The fused channels: (name, the similarity's attribute, the image-rate row of ``M``).
CHANNELS: tuple[tuple[str, str, int], ...] = (("angle", "angle_rad", 0), ("x", "tx_px", 1), ("y", "ty_px", 2))
_VAR_INDEX = {"angle": 0, "x": 2, "y": 3}  # in MotionEstimate.variances / probe
_AXES = "XYZ"


def uptilt_matrix(uptilt_deg: float) -> Array:
    """Camera FLU rates to flight-controller FLU rates for a camera tilted up by ``uptilt_deg``."""
    a = math.radians(uptilt_deg)
    return np.array([[math.cos(a), 0.0, -math.sin(a)], [0.0, 1.0, 0.0], [math.sin(a), 0.0, math.cos(a)]])


@functools.lru_cache(maxsize=64)
def _orientation_matrix(orientation: str) -> Array:
    if len(orientation) != 3 or sorted(orientation.upper()) != list(_AXES):
        raise ValueError(f"orientation must name X, Y and Z once each (lower case: negated), got {orientation!r}")
    p = np.zeros((3, 3))
    for i, ch in enumerate(orientation):
        p[i, _AXES.index(ch.upper())] = 1.0 if ch.isupper() else -1.0
    p.setflags(write=False)
    return p


def orientation_matrix(orientation: str) -> Array:
    """The signed permutation ``P`` of an orientation: gyro columns ``= P`` flight-controller FLU rates.

    ``orientation`` has one letter per gyro column: which flight-controller axis it reads
    (``X`` roll, ``Y`` pitch, ``Z`` yaw, FLU), lower case when negated. ``"XYZ"``: the
    columns are FLU; ``"Xyz"``: FRD (PX4, ArduPilot).
    """
    return _orientation_matrix(orientation).copy()


ORIENTATIONS: tuple[str, ...] = tuple(
    "".join(a if s > 0 else a.lower() for a, s in zip(perm, signs))
    for perm in itertools.permutations(_AXES) for signs in itertools.product((1, -1), repeat=3))
"""All 48 orientations."""

_PI = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # image [roll, x, y] rows of camera FLU


def rigid_mixing(orientation: str, uptilt_deg: float, focal_px: float) -> Array:
    """``M = diag(1, f, f) Pi U(a)^T P^T``: image rates ``[roll rad/s, x px/s, y px/s]`` from the gyro's columns."""
    m = np.diag([1.0, focal_px, focal_px]) @ _PI @ uptilt_matrix(uptilt_deg).T @ orientation_matrix(orientation).T
    return np.asarray(m, dtype=np.float64)


@dataclass(frozen=True)
class GyroCalibration:
    """The camera-to-gyro model fitted on a flight.

    Attributes
    ----------
    mixing : array, shape (3, 3)
        The applied ``M``: image rates from the gyro's columns, rad/s; the rigid model's, or the free
        fit's when the free fit is validated but is no rotation (``rigid`` False).
    bias_rad_s : array, shape (3,)
        The gyro's bias per column, rad/s.
    orientation : str
        See :func:`orientation_matrix`.
    uptilt_deg, focal_px : float
    uptilt_se_deg, focal_se_px : float
        Their standard errors (block bootstrap).
    bias_se_rad_s : array, shape (3,)
    orientation_share : float
        The share of bootstrap resamples that found the same orientation.
    misfit : float
        How far the free ``M`` is from the rigid model (:data:`MAX_RIGID_MISFIT`).
    fit_r2, validated_r2 : tuple of 3 float
        Per image channel (roll, ``x``, ``y``): the free fit's ``R^2`` on the fit blocks and on the
        validation blocks (NaN for a channel that does not move).
    correlation : float
        Root mean of the validated ``R^2`` of the moving channels.
    frames : int
    accepted : bool
    reason : str
        Why it was refused ("" when accepted).
    rigid : bool
        Whether ``mixing`` is the rigid model (else the free fit: misfit above :data:`MAX_RIGID_MISFIT`).
    shake_correlation : float
        The validated correlation of the shake alone (the rates minus their running mean over
        :data:`SHAKE_WINDOW_S`); it must pass :data:`MIN_VALIDATED_CORRELATION` too.
    """

    mixing: Array
    bias_rad_s: Array
    orientation: str
    uptilt_deg: float
    focal_px: float
    uptilt_se_deg: float
    focal_se_px: float
    bias_se_rad_s: Array
    orientation_share: float
    misfit: float
    fit_r2: tuple[float, float, float]
    validated_r2: tuple[float, float, float]
    correlation: float
    frames: int
    accepted: bool
    reason: str = ""
    rigid: bool = True
    shake_correlation: float = math.nan

    def report(self) -> dict[str, Any]:
        """The summary's ``gyro.calibration``."""
        def r(v: float, n: int = 4) -> float | None:
            return round(float(v), n) if math.isfinite(v) else None
        return {
            "accepted": self.accepted, "reason": self.reason, "rigid": self.rigid, "orientation": self.orientation,
            "orientation_share": r(self.orientation_share, 3),
            "uptilt_deg": r(self.uptilt_deg, 2), "uptilt_se_deg": r(self.uptilt_se_deg, 2),
            "focal_px": r(self.focal_px, 1), "focal_se_px": r(self.focal_se_px, 1),
            "bias_deg_s": [r(math.degrees(b), 3) for b in self.bias_rad_s],
            "bias_se_deg_s": [r(math.degrees(b), 3) for b in self.bias_se_rad_s],
            "misfit": r(self.misfit, 3), "fit_r2": [r(v, 3) for v in self.fit_r2],
            "validated_r2": [r(v, 3) for v in self.validated_r2], "correlation": r(self.correlation, 3),
            "shake_correlation": r(self.shake_correlation, 3),
            "frames": self.frames,
        }


def _lstsq(v: Array, g: Array) -> tuple[Array, Array]:
    """``v ~ M g + c``: ``M`` (3, 3) and ``c`` (3,)."""
    a = np.column_stack([g, np.ones(g.shape[0])])
    coef, *_ = np.linalg.lstsq(a, v, rcond=None)
    return np.asarray(coef[:3].T), np.asarray(coef[3])


def _r2(v: Array, fitted: Array) -> tuple[float, float, float]:
    out = []
    for j in range(3):
        var = float(np.sum((v[:, j] - v[:, j].mean()) ** 2))
        out.append(1.0 - float(np.sum((v[:, j] - fitted[:, j]) ** 2)) / var if var > 1e-30 else math.nan)
    return out[0], out[1], out[2]


def _root_mean(r2: tuple[float, float, float]) -> float:
    """Root mean of the moving channels' R^2 (each clipped to [0, 1])."""
    moving = [x for x in r2 if math.isfinite(x)]
    return math.sqrt(max(0.0, float(np.mean(np.clip(moving, 0.0, 1.0))))) if moving else 0.0


def _high_passed(t: Array, x: Array) -> Array:
    """``x`` minus its running mean over :data:`SHAKE_WINDOW_S` (the frames' own spacing)."""
    from scipy.ndimage import uniform_filter1d  # scipy: only when a gyro is fused

    dt = float(np.median(np.diff(t))) if t.shape[0] > 1 else 1.0
    size = max(3, int(round(SHAKE_WINDOW_S / max(dt, 1e-6))) | 1)
    return np.asarray(x - uniform_filter1d(x, size=size, axis=0, mode="nearest"), dtype=np.float64)


def rigid_fit(m: Array) -> tuple[str, float, float, float]:
    """The rigid model nearest a free ``M``: orientation, uptilt (deg), focal (px) and the misfit."""
    f = 0.5 * float(np.linalg.norm(m[1]) + np.linalg.norm(m[2]))
    if not f > 0:
        return "XYZ", 0.0, 0.0, math.inf
    r = _PI.T @ np.diag([1.0, 1.0 / f, 1.0 / f]) @ m  # ~ U(a)^T P^T
    best = ("XYZ", 0.0, math.inf)
    for o in ORIENTATIONS:
        q = r @ _orientation_matrix(o)  # ~ U(a)^T = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
        a = math.degrees(math.atan2(q[0, 2] - q[2, 0], q[0, 0] + q[2, 2]))
        if not UPTILT_RANGE_DEG[0] < a <= UPTILT_RANGE_DEG[1]:
            continue  # the same rotation as another orientation's uptilt in the range (module docstring)
        miss = float(np.linalg.norm(q - uptilt_matrix(a).T))
        if miss < best[2]:
            best = (o, a, miss)
    return best[0], best[1], f, best[2] / math.sqrt(3.0)


def calibrate(time_s: Array, video_rates: Array, gyro_rates: Array, valid: NDArray[np.bool_] | None = None,
              *, seed: int = 0) -> GyroCalibration:
    """Fit the camera-to-gyro model on a flight (module docstring).

    Parameters
    ----------
    time_s : array, shape (m,)
        Each frame interval's centre on the video's clock, s.
    video_rates : array, shape (m, 3)
        The image's rates over each interval: roll (rad/s), ``x`` and ``y`` (px/s).
    gyro_rates : array, shape (m, 3)
        The gyro's mean over the same intervals, its own columns, rad/s.
    valid : array of bool, shape (m,), optional
        Intervals to use (both measured).
    seed : int
        Of the bootstrap.
    """
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(video_rates, dtype=np.float64)
    g = np.asarray(gyro_rates, dtype=np.float64)
    ok = np.all(np.isfinite(v), axis=1) & np.all(np.isfinite(g), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    t, v, g = t[ok], v[ok], g[ok]
    nan3 = (math.nan, math.nan, math.nan)
    empty = GyroCalibration(np.zeros((3, 3)), np.zeros(3), "XYZ", 0.0, 0.0, math.nan, math.nan,
                            np.full(3, math.nan), 0.0, math.inf, nan3, nan3, 0.0, int(t.shape[0]), False)
    if t.shape[0] < MIN_FRAMES:
        return replace(empty, reason=f"{t.shape[0]} frame intervals measured with the gyro (needs {MIN_FRAMES})")
    block = np.floor((t - t[0]) / BLOCK_S).astype(np.int64)
    fit_sel = block % 2 == 0
    val_sel = ~fit_sel
    if np.count_nonzero(val_sel) < MIN_FRAMES // 2 or np.count_nonzero(fit_sel) < MIN_FRAMES // 2:
        # Too short for two blocks each: halves instead.
        fit_sel = np.arange(t.shape[0]) < t.shape[0] // 2
        val_sel = ~fit_sel
    m_fit, c_fit = _lstsq(v[fit_sel], g[fit_sel])
    fit_r2 = _r2(v[fit_sel], g[fit_sel] @ m_fit.T + c_fit)
    val_r2 = _r2(v[val_sel], g[val_sel] @ m_fit.T + c_fit)
    corr = _root_mean(val_r2)
    # The shake alone (each rate minus its running mean over SHAKE_WINDOW_S): two slow motions can
    # correlate by chance, an independent shake does not.
    v_hp, g_hp = _high_passed(t, v), _high_passed(t, g)
    shake_corr = _root_mean(_r2(v_hp[val_sel], g_hp[val_sel] @ m_fit.T))
    m_all, c_all = _lstsq(v, g)
    orientation, uptilt, focal, misfit = rigid_fit(m_all)
    rigid = rigid_mixing(orientation, uptilt, focal) if math.isfinite(misfit) else m_all
    bias = -np.linalg.lstsq(rigid, c_all, rcond=None)[0] if math.isfinite(misfit) else np.zeros(3)
    # Block bootstrap of the rigid model's parameters.
    rng = np.random.default_rng(seed)
    ids = np.unique(block)
    rows = [np.flatnonzero(block == b) for b in ids]
    ups, foc, biases, same = [], [], [], 0
    for _ in range(BOOTSTRAP if len(ids) >= 4 else 0):
        pick = np.concatenate([rows[i] for i in rng.integers(0, len(ids), len(ids))])
        mb, cb = _lstsq(v[pick], g[pick])
        ob, ub, fb, missb = rigid_fit(mb)
        if not math.isfinite(missb):
            continue
        same += ob == orientation
        if ob == orientation:
            ups.append(ub)
            foc.append(fb)
            biases.append(-np.linalg.lstsq(rigid_mixing(ob, ub, fb), cb, rcond=None)[0])
    n_boot = BOOTSTRAP if len(ids) >= 4 else 0
    cal = GyroCalibration(
        mixing=rigid, bias_rad_s=np.asarray(bias, dtype=np.float64), orientation=orientation, uptilt_deg=uptilt,
        focal_px=focal, uptilt_se_deg=float(np.std(ups, ddof=1)) if len(ups) > 2 else math.nan,
        focal_se_px=float(np.std(foc, ddof=1)) if len(foc) > 2 else math.nan,
        bias_se_rad_s=np.std(np.array(biases), axis=0, ddof=1) if len(biases) > 2 else np.full(3, math.nan),
        orientation_share=same / n_boot if n_boot else math.nan, misfit=misfit, fit_r2=fit_r2,
        validated_r2=val_r2, correlation=corr, frames=int(t.shape[0]), accepted=True,
        rigid=misfit <= MAX_RIGID_MISFIT)
    cal = replace(cal, shake_correlation=shake_corr)
    if corr < MIN_VALIDATED_CORRELATION or shake_corr < MIN_VALIDATED_CORRELATION:
        which = (f"validated correlation {corr:.2f}" if corr < MIN_VALIDATED_CORRELATION
                 else f"validated correlation of the shake {shake_corr:.2f}")
        return replace(cal, accepted=False, reason=(
            f"the gyro does not explain the image's motion ({which} < {MIN_VALIDATED_CORRELATION:g}: in-camera "
            "stabilisation, or not this camera's gyro)"))
    if misfit > MAX_RIGID_MISFIT:
        # Validated, but no rotation and focal length (a reprojected or in-camera stabilised image):
        # the free linear map is applied, and said to be.
        free_bias = np.asarray(-np.linalg.lstsq(m_all, c_all, rcond=None)[0], dtype=np.float64)
        return replace(cal, mixing=m_all, bias_rad_s=free_bias, rigid=False)
    return cal


# --------------------------------------------------------------------------- fusion


@dataclass(frozen=True)
class FusionChannel:
    """One channel's fitted fusion: ``q`` (random walk of ``beta``, units^2/s^3), ``kappa`` (vision
    variance scale), ``p0`` (the initial variance of ``beta``: the spread of the rate differences)
    and what the fused steps' variance is of the image's, on the median frame."""

    q: float
    kappa: float
    p0: float
    variance_ratio: float = math.nan


@dataclass(frozen=True)
class Fusion:
    """The fused estimates and what the fusion did."""

    estimates: tuple[MotionEstimate, ...]
    channels: dict[str, FusionChannel]
    filled: int
    covered: int

    def report(self) -> dict[str, Any]:
        return {
            "frames_covered": self.covered, "frames_filled_by_gyro": self.filled,
            "channels": {c: {"q": float(f"{ch.q:.4g}"), "vision_variance_scale": round(ch.kappa, 4),
                             "variance_ratio": round(ch.variance_ratio, 4)} for c, ch in self.channels.items()},
        }


def _run(d: Array, dt: Array, rv: Array, rg: Array, use: NDArray[np.bool_], q: float,
         p0: float) -> tuple[Array, Array, float]:
    """The ``beta`` filter over one channel: its prior mean (rate) and variance per frame, and the
    innovations' negative log-likelihood. ``use``: frames whose image step is measured."""
    n = d.shape[0]
    b, p = 0.0, p0
    prior_b = np.zeros(n)
    prior_p = np.zeros(n)
    nll = 0.0
    for k in range(n):
        p += q * dt[k]
        prior_b[k], prior_p[k] = b, p
        if not use[k]:
            continue
        s = dt[k] * dt[k] * p + rv[k] + rg[k]
        e = d[k] - b * dt[k]
        gain = p * dt[k] / s
        b += gain * e
        p -= gain * dt[k] * p
        nll += 0.5 * (math.log(s) + e * e / s)
    return prior_b, prior_p, nll


def _fit_channel(d: Array, dt: Array, rv0: Array, rg: Array, use: NDArray[np.bool_], p0: float) -> tuple[float, float]:
    """``q`` and ``kappa`` by maximum likelihood (a grid, then a local refinement in the logs)."""
    from scipy.optimize import minimize  # scipy: only when a gyro is fused

    span = float(np.median(np.abs(d[use]) / np.maximum(dt[use], 1e-9))) if np.any(use) else 1.0
    q_ref = max(span * span, 1e-12)  # rate^2 per s: the rates' own scale

    def nll(x: Array) -> float:
        q = q_ref * math.exp(float(x[0]))
        kappa = math.exp(float(x[1]))
        return _run(d, dt, kappa * rv0, rg, use, q, p0)[2]

    starts = [np.array([lq, lk]) for lq in (-12.0, -6.0, 0.0) for lk in (-2.0, 0.0, 2.0)]
    x0 = min(starts, key=nll)
    res = minimize(nll, x0, method="Nelder-Mead", options={"xatol": 0.05, "fatol": 0.01, "maxiter": 120})
    x = np.clip(res.x, [-30.0, -12.0], [12.0, 12.0])
    return q_ref * math.exp(float(x[0])), math.exp(float(x[1]))


def step_references(statuses: Sequence[Status]) -> tuple[NDArray[np.intp], NDArray[np.bool_]]:
    """Per frame: the frame its step is counted from, and whether the image measured that step.

    A repeated frame (``DUPLICATE``) keeps the pose before it, so the next frame's step is counted
    from the last frame before the repeats, as the estimator measures it. Blank frames are given
    the gyro's step, so the step after them is counted from the frame before; the estimator's
    comes from the last frame with a picture, so it is not that step (``False``). Frame 0 and the
    repeated frames themselves: reference -1.
    """
    n = len(statuses)
    ref = np.full(n, -1, dtype=np.intp)
    one = np.zeros(n, dtype=bool)
    last, last_picture = -1, -1
    for k, st in enumerate(statuses):
        if st is Status.DUPLICATE:
            continue
        ref[k] = last
        one[k] = last >= 0 and last == last_picture
        last = k
        if st is not Status.BLANK:
            last_picture = k
    return ref, one


def fuse(estimates: Sequence[MotionEstimate], time_s: Array, gyro_steps: Array, gyro_var: Array,
         covered: NDArray[np.bool_], *, gyro_noise_scale: float = 1.0,
         vision_var_floor: Sequence[float] = (0.0, 0.0, 0.0),
         fitted: dict[str, FusionChannel] | None = None) -> Fusion:
    """Fuse each frame's image step with the gyro's (module docstring).

    Parameters
    ----------
    estimates : sequence of MotionEstimate
        The first pass's, one per frame.
    time_s : array, shape (n,)
        The frames' times on the video's clock.
    gyro_steps : array, shape (n, 3)
        Per frame ``k``: the gyro's rotation over ``[t_ref, t_k]`` in image units (angle rad, ``x``,
        ``y`` px), bias removed, ``ref`` from :func:`step_references`.
    gyro_var : array, shape (n, 3)
        Their variances.
    covered : array of bool, shape (n,)
        Whether the gyro covers the interval.
    gyro_noise_scale : float
        Multiplies the gyro's standard deviations (``inf``: the image alone, the estimates unchanged).
    vision_var_floor : sequence of 3 float
        The image's per-channel variance where an estimate has none (the noise probes').
    fitted : dict of FusionChannel, optional
        Per channel ``q``, ``kappa`` and ``p0`` to use instead of fitting them (a :class:`Fusion`'s
        ``channels``). The fit is the only part that reads the whole pass; with them given, frame
        ``k``'s step depends on frames ``0..k`` and the gyro up to ``t_k`` only.

    Returns
    -------
    Fusion
    """
    est = list(estimates)
    n = len(est)
    t = np.asarray(time_s, dtype=np.float64)
    statuses = [e.status for e in est]
    ref, one = step_references(statuses)
    dt = np.where(ref >= 0, t - t[np.maximum(ref, 0)], 0.0)
    dt = np.maximum(dt, 1e-6)
    cov = np.asarray(covered, dtype=bool) & (ref >= 0)
    measured = np.array([e.status is Status.OK and e.similarity is not None for e in est]) & one
    first_picture = next((k for k, st in enumerate(statuses) if st is not Status.BLANK), n)
    fillable = (np.array([st.failed and st is not Status.CUT for st in statuses])
                | (np.array([st is Status.OK for st in statuses]) & ~one)) & (np.arange(n) > first_picture)
    if math.isinf(gyro_noise_scale) or not np.any(cov):
        return Fusion(tuple(est), {}, 0, int(np.count_nonzero(cov)))
    new = [dict() for _ in range(n)]  # type: list[dict[str, float]]
    ratios: dict[int, dict[str, float]] = {}
    channels: dict[str, FusionChannel] = {}
    for c, attr, row in CHANNELS:
        vi = _VAR_INDEX[c]
        floor = float(vision_var_floor[row])
        s = np.array([getattr(e.similarity, attr) if e.similarity is not None else 0.0 for e in est])
        rv0 = np.array([max(e.variances[vi], floor) if e.variances is not None else floor for e in est])
        if not np.any(rv0 > 0):
            rv0 = np.full(n, 1e-12)
        rv0 = np.where(rv0 > 0, rv0, float(np.median(rv0[rv0 > 0])))
        g = np.asarray(gyro_steps[:, row], dtype=np.float64)
        rg = np.asarray(gyro_var[:, row], dtype=np.float64) * gyro_noise_scale**2
        d = s - g
        use = measured & cov
        if fitted is not None and c in fitted:
            q, kappa, p0 = fitted[c].q, fitted[c].kappa, fitted[c].p0
        else:
            rate_sd = float(np.std(d[use] / dt[use])) if np.count_nonzero(use) > 2 else 1.0
            p0 = max(rate_sd * rate_sd, 1e-12)
            q, kappa = _fit_channel(d, dt, rv0, rg, use, p0)
        rv = kappa * rv0
        prior_b, prior_p, _ = _run(d, dt, rv, rg, use, q, p0)
        ratio_all = []
        for k in range(n):
            if not cov[k]:
                continue
            if use[k]:
                big_s = dt[k] * dt[k] * prior_p[k] + rv[k] + rg[k]
                e = d[k] - prior_b[k] * dt[k]
                w = rv[k] / big_s
                new[k][attr] = s[k] - w * e
                ratios.setdefault(k, {})[c] = 1.0 - w
                ratio_all.append(1.0 - w)
            elif fillable[k]:
                new[k][attr] = g[k] + prior_b[k] * dt[k]
                new[k][c + "_var"] = rg[k] + dt[k] * dt[k] * prior_p[k]
        channels[c] = FusionChannel(q, kappa, p0, float(np.median(ratio_all)) if ratio_all else math.nan)
    out: list[MotionEstimate] = []
    filled = 0
    for k, e in enumerate(est):
        if not new[k]:
            out.append(e)
            continue
        if k in ratios and e.similarity is not None:
            r = ratios[k]
            sim = e.similarity
            fused = Similarity(new[k].get("angle_rad", sim.angle_rad), sim.log_scale,
                               new[k].get("tx_px", sim.tx_px), new[k].get("ty_px", sim.ty_px))
            var = e.variances
            if var is not None:
                var = (var[0] * r.get("angle", 1.0) ** 2, var[1], var[2] * r.get("x", 1.0) ** 2,
                       var[3] * r.get("y", 1.0) ** 2)
            probe = e.probe
            if probe is not None:
                probe = (probe[0] * r.get("angle", 1.0), probe[1], probe[2] * r.get("x", 1.0),
                         probe[3] * r.get("y", 1.0))
            out.append(replace(e, similarity=fused, variances=var, probe=probe))
        elif fillable[k] and "angle_rad" in new[k]:
            sim = Similarity(new[k]["angle_rad"], 0.0, new[k].get("tx_px", 0.0), new[k].get("ty_px", 0.0))
            why = e.reason or e.status.value
            out.append(MotionEstimate(Status.GYRO, similarity=sim, features=e.features, matches=e.matches,
                                      inliers=e.inliers, reason=f"gyro ({why})",
                                      variances=(new[k].get("angle_var", 0.0), 0.0, new[k].get("x_var", 0.0),
                                                 new[k].get("y_var", 0.0))))
            filled += 1
        else:
            out.append(e)
    return Fusion(tuple(out), channels, filled, int(np.count_nonzero(cov)))
