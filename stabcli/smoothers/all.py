"""Interchangeable motion-smoothing methods behind one interface (for ``compare``).

The inter-frame motion of a video is estimated once into a :class:`MotionTrack`
(the measured accumulated path ``M_k`` as similarity parameters, see
:mod:`stabcli.motion.geometry`); every :class:`Smoother` then turns that track into
an *intended* path ``N_k`` of the same shape. The correction of frame ``k`` is
``C_k = N_k^{-1} M_k`` as everywhere in stabcli, bounded and warped by
:mod:`stabcli.compensation.warping`.

Registered methods (:data:`SMOOTHERS`, built with :func:`make_smoother`):

=================  ======  =====================  ==============================================
name               causal  latency_frames         what
=================  ======  =====================  ==============================================
``none``           yes     0                      intended = measured (identity correction)
``kalman-control`` yes     0                      the paper: Kalman filter with the MAV model
``kalman``         yes     0                      the same without input (constant velocity)
``butterworth``    yes     0                      reference [1]: 2nd-order low-pass (+ gate)
``moving-average`` no      half window            centred box filter, shrinking at the ends
``gaussian``       no      kernel radius          Gaussian filter, ``mode='nearest'``
``l1-optimal``     no      :data:`WHOLE_SEQUENCE` Grundmann et al. 2011, one LP per parameter
``subspace``       no      ``window // 2``        Liu et al. 2011 on feature tracks (simplified)
=================  ======  =====================  ==============================================

``latency_frames`` is the *look-ahead*: the output at frame ``k`` depends on
inputs up to frame ``k + latency_frames`` (0 for causal methods; causal
filters still have a group delay, stated in their ``description``). Methods
whose window is given in seconds report it at :data:`NOMINAL_FPS`;
``latency_at(fps)`` gives it at another frame rate. ``l1-optimal`` reports
:data:`WHOLE_SEQUENCE` (its output may depend on every frame of the clip).

Frames with ``valid`` False carry a substitute pose (the estimator's
prediction or the previous pose). The Kalman methods skip their measurement
update there (prediction only, as in the causal pipeline); every other method
smooths the substitute as if it were measured.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import linprog
from scipy.signal import butter, lfilter, lfilter_zi

from stabcli.config import CompensationConfig, FilterConfig
from stabcli.errors import ConfigError
from stabcli.motion.geometry import Similarity, image_centre, invert_similarity, matrix_similarity, similarity_matrix
from stabcli.intention.kalman import IntentionEstimator
from stabcli.types import CHANNEL_NAMES, COMMAND_NAMES
from stabcli.intention.vehicle import CHANNEL_INPUTS, VehicleModel, default_model

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: Frame rate at which ``latency_frames`` is stated for windows given in seconds.
NOMINAL_FPS = 30.0
#: ``latency_frames`` of methods whose output can depend on the whole clip.
WHOLE_SEQUENCE: int = sys.maxsize
#: Pose columns: [angle_rad, log_scale, tx_px, ty_px] and their channel names
#: in :mod:`stabcli.intention.kalman` / :data:`stabcli.intention.vehicle.CHANNEL_INPUTS`.


# --------------------------------------------------------------------------- data


@dataclass(frozen=True)
class MotionTrack:
    """The measured motion of one video, shared by every smoother.

    Attributes
    ----------
    time_s : array, shape (n,)
        Frame times, s (increasing; non-increasing steps are replaced by the
        median interval where an interval is needed).
    poses : array, shape (n, 4)
        Measured accumulated path ``M_k`` (frame ``k`` -> frame 0) as
        ``[angle_rad, log_scale, tx_px, ty_px]`` about the image centre; the
        angle must be continuous (unwrapped), as the pipeline records it.
    valid : array of bool, shape (n,)
        False where the estimation failed and ``poses[k]`` is a substitute.
    commands : array, shape (n, 4), or None
        Commands (roll, pitch, yaw, altitude) used at each frame's time,
        or None when the flight has no command log.
    width, height : int
        Frame size, pixels (the pixels of ``poses`` and ``tracks``).
    tracks : array, shape (n, n_tracks, 2), or None
        Optional feature tracks in the same full-resolution pixels, NaN where
        a track is not observed (:func:`track_features`); only ``subspace``
        needs them.
    """

    time_s: FloatArray
    poses: FloatArray
    valid: BoolArray
    commands: FloatArray | None
    width: int
    height: int
    tracks: NDArray[np.floating[Any]] | None = field(default=None)

    def __post_init__(self) -> None:
        t = np.asarray(self.time_s, dtype=np.float64)
        p = np.asarray(self.poses, dtype=np.float64)
        v = np.asarray(self.valid, dtype=bool)
        n = t.shape[0]
        if t.ndim != 1:
            raise ValueError("MotionTrack.time_s must have shape (n,)")
        if p.shape != (n, 4):
            raise ValueError(f"MotionTrack.poses must have shape ({n}, 4), got {p.shape}")
        if v.shape != (n,):
            raise ValueError(f"MotionTrack.valid must have shape ({n},), got {v.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise ValueError("MotionTrack: time_s and poses must be finite")
        if self.width <= 0 or self.height <= 0:
            raise ValueError("MotionTrack: width and height must be positive")
        object.__setattr__(self, "time_s", t)
        object.__setattr__(self, "poses", p)
        object.__setattr__(self, "valid", v)
        if self.commands is not None:
            c = np.asarray(self.commands, dtype=np.float64)
            if c.shape != (n, 4):
                raise ValueError(f"MotionTrack.commands must have shape ({n}, 4), got {c.shape}")
            object.__setattr__(self, "commands", c)
        if self.tracks is not None:
            tr = np.asarray(self.tracks)
            if tr.ndim != 3 or tr.shape[0] != n or tr.shape[2] != 2:
                raise ValueError(f"MotionTrack.tracks must have shape ({n}, n_tracks, 2), got {tr.shape}")
            object.__setattr__(self, "tracks", tr)

    @property
    def n_frames(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def fps(self) -> float:
        """Mean frame rate ``(n - 1) / (t[-1] - t[0])``; :data:`NOMINAL_FPS` if undefined."""
        n = self.n_frames
        span = float(self.time_s[-1] - self.time_s[0]) if n >= 2 else 0.0
        return (n - 1) / span if span > 0 else NOMINAL_FPS

    def intervals(self) -> FloatArray:
        """``dt[k] = t[k] - t[k-1]`` (``dt[0]`` = the nominal interval), shape (n,), s.

        Non-positive intervals (broken timestamps) become the median positive one.
        """
        d = np.diff(self.time_s)
        pos = d[d > 0]
        nominal = float(np.median(pos)) if pos.size else 1.0 / NOMINAL_FPS
        out = np.empty(self.n_frames)
        out[0] = nominal
        out[1:] = np.where(d > 0, d, nominal)
        return out


# --------------------------------------------------------------------------- interface


@runtime_checkable
class Smoother(Protocol):
    """A motion-smoothing method: measured path in, intended path out.

    Attributes
    ----------
    name : str
        Registry name.
    causal : bool
        True if output ``k`` depends on frames ``0..k`` only.
    latency_frames : int
        Look-ahead in frames at :data:`NOMINAL_FPS` (:data:`WHOLE_SEQUENCE`
        for whole-clip methods).
    needs_commands : bool
        :meth:`smooth` raises :class:`~stabcli.errors.ConfigError` without
        ``track.commands``.
    needs_tracks : bool
        :meth:`smooth` raises without ``track.tracks``.
    description : str
        One line for reports.
    """

    name: str
    causal: bool
    latency_frames: int
    needs_commands: bool
    needs_tracks: bool
    description: str

    def latency_at(self, fps: float) -> int:
        """Look-ahead in frames at frame rate ``fps``."""
        ...

    def smooth(self, track: MotionTrack) -> FloatArray:
        """Intended path, shape (n, 4), same units as ``track.poses``."""
        ...


class _Base:
    name: str = ""
    causal: bool = True
    latency_frames: int = 0
    needs_commands: bool = False
    needs_tracks: bool = False
    description: str = ""

    def latency_at(self, fps: float) -> int:
        return self.latency_frames

    def __repr__(self) -> str:
        return f"<smoother {self.name}: {self.description}>"


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(f"{name} must be a positive number, got {value!r}")
    return v


# --------------------------------------------------------------------------- none


class NoSmoothing(_Base):
    """``none``: the intended path is the measured one (identity correction)."""

    name = "none"
    description = "no stabilization: intended = measured (identity correction)"

    def smooth(self, track: MotionTrack) -> FloatArray:
        return track.poses.copy()


# --------------------------------------------------------------------------- Kalman


class KalmanSmoother(_Base):
    """``kalman-control`` / ``kalman``: :class:`~stabcli.intention.kalman.IntentionEstimator`
    run frame by frame over the track, exactly as the causal pipeline runs it.

    Parameters
    ----------
    model : VehicleModel or None
        Vehicle model (``kalman-control``; default :func:`stabcli.intention.vehicle.default_model`).
        The no-input filter (``kalman``) uses none.
    config : FilterConfig
        Noise levels (default ``FilterConfig()``).
    use_model : bool
        False builds the no-input constant-velocity filter (``kalman``).

    Notes
    -----
    Frame ``k >= 1`` is ``predict(dt_k)`` then ``update(pose_k or None,
    command_k, dt_k)`` with ``dt_k = t_k - t_{k-1}``; invalid frames get no
    measurement update. The first frame starts the filter on its pose.
    A constant path stays exactly constant with the no-input filter, and with
    the model only if the model predicts no motion for the commands given
    (a static nonlinearity with ``f(0) != 0`` drifts under zero commands).
    """

    def __init__(self, model: VehicleModel | None = None, config: FilterConfig | None = None,
                 use_model: bool = True) -> None:
        self.use_model = use_model
        self.model = (model if model is not None else default_model()) if use_model else None
        self.config = config if config is not None else FilterConfig()
        if use_model:
            self.name = "kalman-control"
            self.needs_commands = True
            self.description = "Kalman filter with the MAV model and the pilot's commands (the paper; causal, no lag)"
        else:
            self.name = "kalman"
            self.needs_commands = False
            self.description = "Kalman filter without input (constant velocity; causal, lags commanded motion)"

    def smooth(self, track: MotionTrack) -> FloatArray:
        n = track.n_frames
        if self.use_model and track.commands is None:
            raise ConfigError("kalman-control needs the pilot's commands (the track has none)")
        cmds = track.commands if track.commands is not None else np.zeros((n, 4))
        dt = track.intervals()
        est = IntentionEstimator(self.config, track.width, float(dt[0]), self.model)
        out = np.empty((n, 4))
        out[0] = est.start(Similarity.from_array(track.poses[0]), cmds[0].copy()).as_array()
        for k in range(1, n):
            est.predict(float(dt[k]))
            pose = Similarity.from_array(track.poses[k]) if track.valid[k] else None
            out[k] = est.update(pose, cmds[k].copy(), float(dt[k])).as_array()
        return out


def _kalman_control(model: VehicleModel | None = None, config: FilterConfig | None = None) -> KalmanSmoother:
    return KalmanSmoother(model=model, config=config, use_model=True)


def _kalman(config: FilterConfig | None = None) -> KalmanSmoother:
    return KalmanSmoother(config=config, use_model=False)


# --------------------------------------------------------------------------- Butterworth (+ gate)


def control_gate(
    commands: FloatArray,
    time_s: FloatArray,
    inputs: Iterable[str],
    on_threshold: float = 0.1,
    off_threshold: float = 0.05,
    hold_s: float = 0.5,
) -> BoolArray:
    """Hysteresis gate "a command is active" for one channel (reference [1]).

    The gate opens when ``max |q_i|`` over the channel's commands exceeds
    ``on_threshold`` and closes once it has stayed below ``off_threshold``
    for longer than ``hold_s`` (the vehicle keeps moving for about its time
    constant plus dead time after the stick is released). Between the two
    thresholds the gate keeps its state. Causal.

    Parameters
    ----------
    commands : array, shape (n, 4)
        Roll, pitch, yaw, altitude per frame, in [-1, 1].
    time_s : array, shape (n,)
        Frame times, s.
    inputs : iterable of str
        Command names driving the channel (e.g. ``("roll", "yaw")``); empty:
        the gate never opens.

    Returns
    -------
    array of bool, shape (n,)
    """
    cols = [COMMAND_NAMES.index(c) for c in inputs]
    n = commands.shape[0]
    gate = np.zeros(n, dtype=bool)
    if not cols:
        return gate
    q = np.max(np.abs(commands[:, cols]), axis=1)
    active = False
    last = -math.inf
    for k in range(n):
        if q[k] > on_threshold or (active and q[k] >= off_threshold):
            active = True
            last = float(time_s[k])
        elif active and float(time_s[k]) - last > hold_s:
            active = False
        gate[k] = active
    return gate


class ButterworthSmoother(_Base):
    """``butterworth``: causal second-order Butterworth low-pass per parameter.

    The method of the paper's reference [1] (Aguilar & Angulo 2014, "Real-time
    video stabilization without phantom movements for micro aerial vehicles"):
    each accumulated parameter is low-passed (``scipy.signal.butter(2, ...)``
    + ``lfilter``), the filter state initialised with ``lfilter_zi`` scaled by
    the first sample so a constant path stays constant (no start transient).
    The cut-off is converted to the digital frequency with the track's mean
    frame rate (uniform sampling is assumed).

    With ``gate=True`` the control action acts as a logical gate with
    hysteresis (:func:`control_gate`): while a command driving a channel is
    active (paper Table 1: ``scale`` <- pitch, ``x`` <- roll, yaw, ``y`` <-
    altitude; the angle has no command and is always filtered), that
    channel's output *is* the measured path (no smoothing, so commanded motion
    is neither delayed nor removed: no phantom movements). When the gate
    closes the filter restarts in steady state at the current measured value,
    so the output is continuous there; when it opens the output jumps to the
    measured value (the correction drops to zero at once).

    Parameters
    ----------
    cutoff_hz : float
        Cut-off frequency, Hz (must be below half the frame rate).
    gate : bool
        Enable the control gate (needs commands).
    on_threshold, off_threshold, hold_s : float
        Gate hysteresis (see :func:`control_gate`).
    """

    name = "butterworth"
    causal = True
    latency_frames = 0

    def __init__(self, cutoff_hz: float = 1.0, gate: bool = False, on_threshold: float = 0.1,
                 off_threshold: float = 0.05, hold_s: float = 0.5) -> None:
        self.cutoff_hz = _positive("cutoff_hz", cutoff_hz)
        self.gate = bool(gate)
        if not 0.0 <= off_threshold <= on_threshold:
            raise ConfigError("gate thresholds must satisfy 0 <= off_threshold <= on_threshold")
        self.on_threshold, self.off_threshold = float(on_threshold), float(off_threshold)
        self.hold_s = float(hold_s)
        self.needs_commands = self.gate
        # Group delay of a 2nd-order Butterworth at DC: sqrt(2) / (2 pi fc).
        delay = math.sqrt(2.0) / (2.0 * math.pi * self.cutoff_hz)
        self.description = (
            f"causal 2nd-order Butterworth low-pass at {self.cutoff_hz:g} Hz "
            f"(group delay ~{delay:.2f} s)" + (", control-gated with hysteresis (ref. [1])" if self.gate else "")
        )

    def _filter(self, x: FloatArray, b: FloatArray, a: FloatArray) -> FloatArray:
        zi = lfilter_zi(b, a) * x[0]
        y, _ = lfilter(b, a, x, zi=zi)
        return np.asarray(y, dtype=np.float64)

    def smooth(self, track: MotionTrack) -> FloatArray:
        n = track.n_frames
        fs = track.fps
        wn = self.cutoff_hz / (0.5 * fs)
        if not wn < 1.0:
            raise ConfigError(
                f"butterworth cut-off {self.cutoff_hz:g} Hz is not below half the frame rate ({fs:g} fps)")
        b, a = butter(2, wn)
        out = np.empty((n, 4))
        if self.gate and track.commands is None:
            raise ConfigError("butterworth with gate=True needs the pilot's commands (the track has none)")
        for j, ch in enumerate(CHANNEL_NAMES):
            x = track.poses[:, j]
            if not self.gate or track.commands is None:
                out[:, j] = self._filter(x, b, a)
                continue
            g = control_gate(track.commands, track.time_s, CHANNEL_INPUTS.get(ch, ()),
                             self.on_threshold, self.off_threshold, self.hold_s)
            y = x.copy()  # gated frames follow the measured path
            # Each ungated run restarts the filter in steady state at its first sample.
            edges = np.flatnonzero(np.diff(np.concatenate([[True], g, [True]]).astype(np.int8)))
            for start, stop in zip(edges[::2], edges[1::2]):
                y[start:stop] = self._filter(x[start:stop], b, a)
            out[:, j] = y
        return out


# --------------------------------------------------------------------------- moving average / Gaussian


def centred_moving_average(x: FloatArray, half: int) -> FloatArray:
    """Centred box average of ``2 h_k + 1`` samples, ``h_k = min(half, k, n-1-k)``.

    The window shrinks symmetrically at the ends, so a constant stays
    constant and a linear ramp stays the same ramp everywhere (the first and
    last samples are passed unchanged).

    Parameters
    ----------
    x : array, shape (n,) or (n, m)
    half : int
        Half width, samples.

    Returns
    -------
    array, same shape as ``x``
    """
    arr = np.asarray(x, dtype=np.float64)
    n = arr.shape[0]
    if n == 0 or half <= 0:
        return arr.copy()
    d = arr - arr[0]  # exact for constants, better conditioned cumulative sums
    csum = np.concatenate([np.zeros((1, *d.shape[1:])), np.cumsum(d, axis=0)], axis=0)
    k = np.arange(n)
    h = np.minimum(np.minimum(k, n - 1 - k), half)
    count = (2 * h + 1).reshape((n,) + (1,) * (arr.ndim - 1))
    return np.asarray(arr[0] + (csum[k + h + 1] - csum[k - h]) / count, dtype=np.float64)


class MovingAverageSmoother(_Base):
    """``moving-average``: centred window of ``window_s`` seconds (offline).

    Window ``2 h + 1`` frames with ``h = round(window_s * fps / 2)``, shrunk
    symmetrically near the ends (:func:`centred_moving_average`): no padding,
    a constant stays constant, a ramp stays a ramp. Latency ``h`` frames.
    """

    name = "moving-average"
    causal = False

    def __init__(self, window_s: float = 1.0) -> None:
        self.window_s = _positive("window_s", window_s)
        self.latency_frames = self.latency_at(NOMINAL_FPS)
        self.description = f"centred moving average over {self.window_s:g} s (offline, window shrinks at the ends)"

    def latency_at(self, fps: float) -> int:
        return round(self.window_s * fps / 2.0)

    def smooth(self, track: MotionTrack) -> FloatArray:
        return centred_moving_average(track.poses, self.latency_at(track.fps))


class GaussianSmoother(_Base):
    """``gaussian``: ``scipy.ndimage.gaussian_filter1d`` of each parameter (offline).

    ``sigma = sigma_s * fps`` frames, ``mode='nearest'`` (the ends are padded
    with the first / last pose, so a ramp flattens within a few sigma of the
    ends), kernel truncated at ``truncate`` sigma: latency
    ``int(truncate * sigma + 0.5)`` frames.
    """

    name = "gaussian"
    causal = False

    def __init__(self, sigma_s: float = 0.5, truncate: float = 4.0) -> None:
        self.sigma_s = _positive("sigma_s", sigma_s)
        self.truncate = _positive("truncate", truncate)
        self.latency_frames = self.latency_at(NOMINAL_FPS)
        self.description = f"Gaussian smoothing, sigma {self.sigma_s:g} s (offline)"

    def latency_at(self, fps: float) -> int:
        return int(self.truncate * self.sigma_s * fps + 0.5)

    def smooth(self, track: MotionTrack) -> FloatArray:
        x = track.poses
        d = x - x[0]
        y = gaussian_filter1d(d, self.sigma_s * track.fps, axis=0, mode="nearest", truncate=self.truncate)
        return np.asarray(x[0] + y, dtype=np.float64)


# --------------------------------------------------------------------------- L1-optimal


def _difference_matrix(n: int, order: int) -> sp.csr_matrix:
    """Sparse forward difference of ``order``, shape (n - order, n)."""
    d = sp.identity(n, format="csr")
    for m in range(n, n - order, -1):
        d = sp.diags([-np.ones(m - 1), np.ones(m - 1)], [0, 1], shape=(m - 1, m), format="csr") @ d
    return sp.csr_matrix(d)


def l1_optimal_path(
    x: FloatArray,
    bound: float,
    weights: tuple[float, float, float] = (10.0, 1.0, 100.0),
    proximity: float = 1e-3,
) -> FloatArray:
    """L1-optimal smooth path of one parameter (Grundmann, Kwatra & Essa 2011).

    Solves the linear program

    ``min w1 |D P|_1 + w2 |D^2 P|_1 + w3 |D^3 P|_1 + eps |P - x|_1``
    subject to ``|x_k - P_k| <= bound``

    with ``scipy.optimize.linprog(method="highs")`` on sparse matrices. The
    path is written ``P = x + c`` with the correction split into non-negative
    slacks ``c = c+ - c-`` (``0 <= c+, c- <= bound``: the crop constraint), and
    each difference likewise, ``D^j P = p_j - n_j`` with ``p_j, n_j >= 0`` and
    cost ``w_j (p_j + n_j)`` (equality rows ``D^j (c+ - c-) - p_j + n_j =
    -D^j x``). At the optimum ``p_j + n_j = |D^j P|``. The L1 norms favour
    paths made of constant, linear and parabolic segments (static camera,
    constant pan, smooth transitions). The small proximity term ``eps`` (not
    in the paper) makes the optimum unique where the derivative terms do not
    decide (e.g. a constant path stays the same constant instead of any
    constant within the bound). The problem is solved in units of ``bound``
    (variables of order 1) and the result clipped to the bound against solver
    tolerances. About 2 s for 3000 frames on one core.

    Parameters
    ----------
    x : array, shape (n,)
        Measured path of one parameter.
    bound : float
        Largest allowed ``|x - P|`` (units of ``x``); ``<= 0`` returns ``x``.
    weights : (w1, w2, w3)
        Weights of the first, second and third differences (paper: 10, 1, 100).
    proximity : float
        ``eps`` above, per frame, in units of ``bound``.

    Returns
    -------
    array, shape (n,)

    Raises
    ------
    RuntimeError
        The solver did not reach an optimum.
    """
    xa = np.asarray(x, dtype=np.float64)
    n = xa.shape[0]
    if n <= 1 or not bound > 0:
        return xa.copy()
    z = (xa - xa[0]) / bound
    orders = [j for j in (1, 2, 3) if n > j]
    sizes = [n - j for j in orders]
    total = sum(sizes)
    n_var = 2 * n + 2 * total
    blocks: list[sp.csr_matrix] = []
    rhs: list[FloatArray] = []
    costs: list[FloatArray] = [np.full(2 * n, float(proximity))]
    col = 2 * n
    for j, m in zip(orders, sizes):
        dj = _difference_matrix(n, j)
        eye_m = sp.identity(m, format="csr")
        left = sp.csr_matrix((m, col - 2 * n))
        right = sp.csr_matrix((m, n_var - col - 2 * m))
        blocks.append(sp.hstack([dj, -dj, left, -eye_m, eye_m, right], format="csr"))
        rhs.append(-(dj @ z))
        costs.append(np.full(2 * m, weights[j - 1]))
        col += 2 * m
    hi = np.concatenate([np.ones(2 * n), np.full(2 * total, np.inf)])
    res = linprog(
        np.concatenate(costs), A_eq=sp.vstack(blocks, format="csr"), b_eq=np.concatenate(rhs),
        bounds=np.column_stack([np.zeros(n_var), hi]), method="highs",
    )
    if res.status != 0 or res.x is None:
        raise RuntimeError(f"l1-optimal: the linear program failed ({res.message})")
    corr = np.clip(np.asarray(res.x[:n] - res.x[n:2 * n], dtype=np.float64), -1.0, 1.0)
    return np.asarray(np.clip(xa[0] + (z + corr) * bound, xa - bound, xa + bound), dtype=np.float64)


class L1OptimalSmoother(_Base):
    """``l1-optimal``: Grundmann, Kwatra & Essa 2011, per similarity parameter.

    Each of ``angle_rad``, ``log_scale``, ``tx_px``, ``ty_px`` is smoothed by
    its own LP (:func:`l1_optimal_path`, weights 10, 1, 100). This decouples
    the paper's joint LP over the affine/similarity parameters, whose crop
    constraint keeps the warped crop-window corners inside the frame; here the
    crop budget is a box on the parameter differences instead:

    ``|tx_meas - tx_smooth| <= budget * shift_x``, same for ``ty`` with
    ``shift_y``, ``|angle diff| <= budget * max_rotation``,
    ``|log_scale diff| <= budget * log1p(max_zoom)``

    with the bounds of :class:`~stabcli.compensation.warping.Bounds` for ``compensation``
    (see :meth:`bounds`). The parameter difference approximates the
    correction ``N^{-1} M`` for small corrections. The pipeline's soft limit
    is the identity only up to ``knee`` times the bound: pass
    ``budget=compensation.knee`` to keep the L1 corrections out of it.
    Offline over the whole clip (``latency_frames`` = :data:`WHOLE_SEQUENCE`).

    Parameters
    ----------
    compensation : CompensationConfig
        Crop budget (default ``CompensationConfig()``).
    budget : float
        Fraction of the bounds the LP may use, in (0, 1].
    weights : (w1, w2, w3)
    proximity : float
        Tie-breaking weight of ``|P - x|_1`` (see :func:`l1_optimal_path`).
    """

    name = "l1-optimal"
    causal = False
    latency_frames = WHOLE_SEQUENCE

    def __init__(self, compensation: CompensationConfig | None = None, budget: float = 1.0,
                 weights: tuple[float, float, float] = (10.0, 1.0, 100.0), proximity: float = 1e-3) -> None:
        self.compensation = compensation if compensation is not None else CompensationConfig()
        if not 0.0 < budget <= 1.0:
            raise ConfigError("l1-optimal budget must be in (0, 1]")
        self.budget = float(budget)
        if len(weights) != 3 or any(not (math.isfinite(w) and w >= 0) for w in weights):
            raise ConfigError("l1-optimal weights must be three non-negative numbers")
        self.weights = (float(weights[0]), float(weights[1]), float(weights[2]))
        self.proximity = float(proximity)
        self.description = (
            f"L1-optimal camera path (Grundmann et al. 2011), weights {self.weights}, "
            "per parameter (offline, whole clip)"
        )

    def bounds(self, width: int, height: int) -> FloatArray:
        """Per-parameter bound on ``|measured - smoothed|``: [rad, log, px, px], shape (4,)."""
        c = self.compensation
        sx, sy = c.shift_bounds_px(width, height)
        return self.budget * np.array([math.radians(c.max_rotation_deg), math.log1p(c.max_zoom), sx, sy])

    def latency_at(self, fps: float) -> int:
        return WHOLE_SEQUENCE

    def smooth(self, track: MotionTrack) -> FloatArray:
        b = self.bounds(track.width, track.height)
        out = np.empty_like(track.poses)
        for j in range(4):
            out[:, j] = l1_optimal_path(track.poses[:, j], float(b[j]), self.weights, self.proximity)
        return out


# --------------------------------------------------------------------------- subspace


def track_features(
    greys: Iterable[NDArray[np.uint8]],
    max_corners: int = 300,
    quality: float = 0.01,
    min_distance_px: float = 8.0,
    redetect_fraction: float = 0.7,
    fb_threshold_px: float = 1.0,
    win_size: int = 21,
    max_level: int = 3,
    min_length: int = 2,
) -> NDArray[np.float32]:
    """KLT feature tracks through a sequence of grey frames.

    Corners (``cv2.goodFeaturesToTrack``) are followed frame to frame by
    pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) with a
    forward-backward check; a track ends when it is lost, fails the check or
    leaves the frame, and is never resumed. Whenever fewer than
    ``redetect_fraction * max_corners`` tracks are alive, new corners are
    detected away from the living ones (``min_distance_px``) and start new
    tracks.

    Parameters
    ----------
    greys : iterable of array, shape (H, W), uint8
        The frames (BGR frames are converted).
    max_corners : int
        Tracks alive at most at once.
    min_length : int
        Tracks observed in fewer frames are dropped.

    Returns
    -------
    array, shape (n_frames, n_tracks, 2), float32
        ``(x, y)`` in the frames' pixels, NaN where a track is not observed
        (each track covers one contiguous range of frames). Memory is
        ``8 * n_frames * n_tracks`` bytes: for long clips track downscaled
        frames or split the clip, and scale the result back to full
        resolution before :func:`subspace_from_tracks` / :class:`MotionTrack`.
    """
    histories: list[tuple[int, list[tuple[float, float]]]] = []  # (first frame, positions)
    pts = np.zeros((0, 1, 2), dtype=np.float32)
    ids: list[int] = []
    prev: NDArray[Any] | None = None
    lk: dict[str, Any] = {
        "winSize": (win_size, win_size), "maxLevel": max_level,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    }
    n_frames = 0
    for f, frame in enumerate(greys):
        cur = np.ascontiguousarray(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        h, w = cur.shape[:2]
        n_frames = f + 1
        if prev is not None and len(ids):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, **lk)
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, nxt, None, **lk)
            fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
            p = nxt.reshape(-1, 2)
            keep = ((st.ravel() == 1) & (st_b.ravel() == 1) & (fb < fb_threshold_px)
                    & (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1))
            pts = nxt[keep]
            ids = [i for i, k in zip(ids, keep) if k]
            for i, q in zip(ids, pts.reshape(-1, 2)):
                histories[i][1].append((float(q[0]), float(q[1])))
        if len(ids) < redetect_fraction * max_corners:
            mask = np.full((h, w), 255, dtype=np.uint8)
            for q in pts.reshape(-1, 2):
                cv2.circle(mask, (round(float(q[0])), round(float(q[1]))), math.ceil(min_distance_px), 0, -1)
            want = max_corners - len(ids)
            new = cv2.goodFeaturesToTrack(cur, want, quality, min_distance_px, mask=mask)
            if new is not None and len(new):
                new = new.astype(np.float32).reshape(-1, 1, 2)
                for q in new.reshape(-1, 2):
                    ids.append(len(histories))
                    histories.append((f, [(float(q[0]), float(q[1]))]))
                pts = np.concatenate([pts, new], axis=0)
        prev = cur
    kept = [hist for hist in histories if len(hist[1]) >= min_length]
    out = np.full((n_frames, len(kept), 2), np.nan, dtype=np.float32)
    for j, (start, pos) in enumerate(kept):
        out[start:start + len(pos), j] = np.asarray(pos, dtype=np.float32)
    return out


def fit_similarity(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Least-squares similarity ``dst ~ s R src + t`` (closed form), 3x3 matrix.

    Exact identity for ``src == dst``. Needs at least 2 distinct points
    (otherwise the translation of the centroids only).
    """
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    a_, b_ = src - cs, dst - cd
    den = float(np.sum(a_ * a_))
    if den > 0:
        a = float(np.sum(a_[:, 0] * b_[:, 0] + a_[:, 1] * b_[:, 1])) / den
        b = float(np.sum(a_[:, 0] * b_[:, 1] - a_[:, 1] * b_[:, 0])) / den
    else:
        a, b = 1.0, 0.0
    lin = np.array([[a, -b], [b, a]])
    out = np.eye(3)
    out[:2, :2] = lin
    out[:2, 2] = cd - lin @ cs
    return out


def subspace_from_tracks(
    tracks: NDArray[np.floating[Any]],
    window: int = 50,
    rank: int = 9,
    smooth_sigma: float | None = None,
    min_tracks: int = 8,
    ransac_threshold_px: float = 3.0,
    ridge: float = 1e-6,
) -> FloatArray:
    """Per-frame corrections by subspace video stabilization (Liu et al. 2011), simplified.

    For every frame ``f``:

    1. Take the window of frames ``f - h .. f + h`` with ``h = window // 2``,
       shrunk symmetrically near the ends of the clip, and further (halved)
       while fewer than ``min_tracks`` tracks cover the whole window.
    2. Trajectory matrix of the complete tracks, as displacements from their
       position at ``f``: ``M`` (``2 n_c`` x ``k``, x and y rows). Its
       rank-``r`` factorisation ``M ~ C E`` (``r = min(rank, k, 2 n_c)``)
       gives the eigen-trajectories ``E`` (``r`` x ``k``, top right singular
       vectors) and the coefficients ``C = M E^T``.
    3. Partial tracks observed at ``f`` and in at least ``r + 1`` frames of
       the window get their coefficients by (ridge-regularised) least squares
       on the frames where they are observed, against the same ``E``.
    4. The eigen-trajectories are smoothed over time by a Gaussian of
       ``smooth_sigma`` frames centred at ``f`` (weights over the window,
       normalised): ``E_s = E g``; the smoothed displacements ``C E_s`` give
       the smoothed track positions at ``f``.
    5. The correction is the similarity from the original to the smoothed
       positions: RANSAC inliers of ``cv2.estimateAffinePartial2D``, then a
       closed-form least-squares fit on them (:func:`fit_similarity`).

    Simplifications against the paper: the factorisation is recomputed in a
    window centred on every frame instead of the incremental moving
    factorisation with one global ``E``, the smoothing kernel is confined to
    that window, and the output is one similarity per frame, not the
    content-preserving warp. The output at ``f`` uses frames up to ``f + h``
    (latency ``window // 2`` frames).

    Parameters
    ----------
    tracks : array, shape (n_frames, n_tracks, 2)
        Track positions, pixels, NaN where missing (:func:`track_features`).
    window : int
        Window length, frames (paper: 50).
    rank : int
        Subspace rank (paper: 9).
    smooth_sigma : float, optional
        Gaussian std of the eigen-trajectory smoothing, frames (default
        ``window / 5``).
    min_tracks : int
        Fewest complete tracks a window must contain (else identity at frames
        where even a one-frame window has too few).
    ransac_threshold_px : float
        RANSAC threshold of the similarity fit, pixels.
    ridge : float
        Regularisation of the partial-track least squares.

    Returns
    -------
    array, shape (n_frames, 3, 3)
        Correction ``C_f`` (frame ``f`` pixels -> stabilized pixels).
    """
    tr = np.asarray(tracks, dtype=np.float64)
    if tr.ndim != 3 or tr.shape[2] != 2:
        raise ValueError("tracks must have shape (n_frames, n_tracks, 2)")
    if window < 1 or rank < 1:
        raise ValueError("window and rank must be positive")
    n_f = tr.shape[0]
    sigma = float(smooth_sigma) if smooth_sigma is not None else window / 5.0
    half = window // 2
    observed = np.all(np.isfinite(tr), axis=2)  # (F, N)
    out = np.tile(np.eye(3), (n_f, 1, 1))
    for f in range(n_f):
        here = observed[f]
        if int(here.sum()) < 2:
            continue
        h = min(half, f, n_f - 1 - f)
        while True:
            obs = observed[f - h:f + h + 1]
            complete = np.all(obs, axis=0)
            if int(complete.sum()) >= min_tracks or h == 0:
                break
            h //= 2
        if h == 0:
            continue  # no smoothing possible: identity
        k = 2 * h + 1
        win = tr[f - h:f + h + 1]  # (k, N, 2)
        disp = win - tr[f][None]  # displacement from the position at f (NaN where missing)
        comp = np.flatnonzero(complete)
        m_c = disp[:, comp, :].transpose(1, 2, 0).reshape(2 * comp.size, k)  # rows: x0, y0, x1, y1, ...
        r = min(rank, k, m_c.shape[0])
        # Top-r right singular vectors of m_c from its k x k Gram matrix.
        _, vecs = scipy.linalg.eigh(m_c.T @ m_c, subset_by_index=[k - r, k - 1])
        e = vecs[:, ::-1].T  # (r, k) orthonormal eigen-trajectories
        j = np.arange(-h, h + 1, dtype=np.float64)
        g = np.exp(-0.5 * (j / sigma) ** 2) if sigma > 0 else (j == 0).astype(np.float64)
        g /= g.sum()
        e_s = e @ g  # (r,)
        smooth_c = ((m_c @ e.T) @ e_s).reshape(comp.size, 2)
        src = [tr[f, comp]]
        dst = [tr[f, comp] + smooth_c]
        part = np.flatnonzero(here & ~complete & (obs.sum(axis=0) >= r + 1))
        if part.size:
            w = obs[:, part].astype(np.float64)  # (k, P)
            d = np.nan_to_num(disp[:, part, :])  # (k, P, 2)
            a_mat = np.einsum("rt,tp,st->prs", e, w, e) + ridge * np.eye(r)[None]
            rhs = np.einsum("rt,tp,tpc->prc", e, w, d)
            coef = np.linalg.solve(a_mat, rhs)  # (P, r, 2)
            smooth_p = np.einsum("prc,r->pc", coef, e_s)
            src.append(tr[f, part])
            dst.append(tr[f, part] + smooth_p)
        s_pts = np.concatenate(src, axis=0)
        d_pts = np.concatenate(dst, axis=0)
        inliers = np.ones(s_pts.shape[0], dtype=bool)
        if s_pts.shape[0] >= 3 and np.any(d_pts != s_pts):
            _, mask = cv2.estimateAffinePartial2D(
                s_pts.astype(np.float32), d_pts.astype(np.float32),
                method=cv2.RANSAC, ransacReprojThreshold=ransac_threshold_px)
            if mask is not None and int(mask.sum()) >= 2:
                inliers = mask.ravel().astype(bool)
        out[f] = fit_similarity(s_pts[inliers], d_pts[inliers])
    return out


def intended_from_corrections(poses: FloatArray, corrections: FloatArray, width: int, height: int) -> FloatArray:
    """Intended path ``N_k = M_k C_k^{-1}`` from measured poses and corrections.

    Parameters
    ----------
    poses : array, shape (n, 4)
        Measured ``M_k`` as ``[angle_rad, log_scale, tx_px, ty_px]``.
    corrections : array, shape (n, 3, 3)
        ``C_k`` (frame pixels -> stabilized pixels).

    Returns
    -------
    array, shape (n, 4)
        Angles kept continuous with the measured ones.
    """
    centre = image_centre(width, height)
    out = np.empty_like(np.asarray(poses, dtype=np.float64))
    for k in range(out.shape[0]):
        corr = corrections[k]
        if np.array_equal(corr, np.eye(3)):
            out[k] = poses[k]
            continue
        m = similarity_matrix(Similarity.from_array(poses[k]), centre)
        s = matrix_similarity(m @ invert_similarity(corr), centre)
        angle = float(poses[k, 0]) + math.remainder(s.angle_rad - float(poses[k, 0]), 2.0 * math.pi)
        out[k] = (angle, s.log_scale, s.tx_px, s.ty_px)
    return out


class SubspaceSmoother(_Base):
    """``subspace``: :func:`subspace_from_tracks` on ``track.tracks`` (offline).

    The corrections ``C_k`` become the intended path ``N_k = M_k C_k^{-1}``
    (:func:`intended_from_corrections`), so that the usual ``N_k^{-1} M_k``
    gives them back. Needs feature tracks in the track's full-resolution
    pixels (:func:`track_features`). Latency ``window // 2`` frames.
    """

    name = "subspace"
    causal = False
    needs_tracks = True

    def __init__(self, window: int = 50, rank: int = 9, smooth_sigma: float | None = None,
                 min_tracks: int = 8, ransac_threshold_px: float = 3.0) -> None:
        if int(window) < 1 or int(rank) < 1:
            raise ConfigError("subspace window and rank must be positive integers")
        self.window, self.rank = int(window), int(rank)
        self.smooth_sigma = smooth_sigma
        self.min_tracks = int(min_tracks)
        self.ransac_threshold_px = float(ransac_threshold_px)
        self.latency_frames = self.window // 2
        self.description = (
            f"subspace stabilization (Liu et al. 2011, simplified): rank {self.rank}, "
            f"window {self.window} frames (offline)"
        )

    def latency_at(self, fps: float) -> int:
        return self.window // 2

    def smooth(self, track: MotionTrack) -> FloatArray:
        if track.tracks is None:
            raise ConfigError("subspace needs feature tracks (MotionTrack.tracks, see track_features)")
        corr = subspace_from_tracks(track.tracks, self.window, self.rank, self.smooth_sigma,
                                    self.min_tracks, self.ransac_threshold_px)
        return intended_from_corrections(track.poses, corr, track.width, track.height)


# --------------------------------------------------------------------------- registry


SMOOTHERS: dict[str, Callable[..., Smoother]] = {
    "none": NoSmoothing,
    "kalman-control": _kalman_control,
    "kalman": _kalman,
    "butterworth": ButterworthSmoother,
    "moving-average": MovingAverageSmoother,
    "gaussian": GaussianSmoother,
    "l1-optimal": L1OptimalSmoother,
    "subspace": SubspaceSmoother,
}


def make_smoother(name: str, **options: Any) -> Smoother:
    """Build the registered smoother ``name`` with its keyword ``options``.

    Raises
    ------
    ConfigError
        Unknown name, unknown option or invalid option value.
    """
    try:
        factory = SMOOTHERS[name]
    except KeyError:
        raise ConfigError(f"unknown smoother {name!r} (choose from {', '.join(SMOOTHERS)})") from None
    try:
        return factory(**options)
    except TypeError as exc:
        raise ConfigError(f"smoother {name!r}: {exc}") from None
