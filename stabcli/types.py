"""Names and data shared by every stage: commands, channels, statuses, per-frame results.

Each of these is defined here once; every other module imports it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from stabcli.geometry import Similarity

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
GreyImage = NDArray[np.uint8]  # shape (H, W)
#: A yuv420p frame's Y, U and V planes: shapes (H, W), (H/2, W/2), (H/2, W/2); uint8, or uint16 holding
#: 10-bit values (yuv420p10le) when a deeper input is encoded at its depth.
Planes = tuple[NDArray[Any], NDArray[Any], NDArray[Any]]
Points = NDArray[np.float32]  # shape (n, 2), pixel coordinates (x, y)
#: Called with the number of frames just done (a progress bar's ``update``). A bar that counts each pass
#: over the frames on its own also has ``begin(label)`` (see :func:`begin_pass`).
ProgressCallback = Callable[[int], None]


def begin_pass(progress: ProgressCallback | None, label: str) -> None:
    """Tell ``progress`` that a pass over the frames begins (``analysis``, ``encoding``): a bar with a
    ``begin`` method starts counting again under that label; a plain callback just keeps counting."""
    begin = getattr(progress, "begin", None)
    if begin is not None:
        begin(label)

CommandName = Literal["roll", "pitch", "yaw", "altitude"]
#: The pilot's commands, in the column order of every command array (n, 4).
COMMAND_NAMES: tuple[CommandName, ...] = ("roll", "pitch", "yaw", "altitude")

ChannelName = Literal["angle", "scale", "x", "y"]
#: The motion channels, in the column order of every pose array (n, 4):
#: ``[angle_rad, log_scale, tx_px, ty_px]`` (see :mod:`stabcli.geometry`).
CHANNEL_NAMES: tuple[ChannelName, ...] = ("angle", "scale", "x", "y")
#: Column of each channel in a pose array.
POSE_COLUMN: dict[str, int] = {name: i for i, name in enumerate(CHANNEL_NAMES)}
#: The channels a vehicle model can drive with commands: any of them (paper
#: Table 1 drives scale, x and y and leaves the angle free; an acro FPV model
#: drives the angle with the roll stick).
COMMANDED_CHANNELS: tuple[ChannelName, ...] = CHANNEL_NAMES
#: Frame rate assumed where a track is too short to tell its own, and at which
#: smoothers state latencies of windows given in seconds.
NOMINAL_FPS = 30.0


class Status(str, Enum):
    """Outcome of the inter-frame motion estimation of one frame.

    Every value but ``OK`` and ``REFERENCE`` is a failure handled by the
    configured failure policy (``StabilizerConfig.on_failure``).
    """

    OK = "ok"
    #: The first frame: nothing to compare with, the path starts here.
    REFERENCE = "reference"
    #: Black, uniform or textureless frame (too few features detected).
    BLANK = "blank"
    FEW_FEATURES = "few_features"
    FEW_MATCHES = "few_matches"
    #: RANSAC found no plausible homography (degenerate, implausible scale or
    #: perspective, or too few inliers).
    DEGENERATE = "degenerate"
    #: A scene cut: no usable match and the picture changed wholesale; the
    #: path starts a new segment here (the filter restarts, the view is not dragged).
    CUT = "cut"
    #: The same picture as the previous frame (a repeated frame from the
    #: camera or a frame-rate conversion): shown with the previous correction.
    DUPLICATE = "duplicate"
    #: The picture gave no motion (blank, textureless, too few matches) but a fused gyro did: the
    #: frame's rotation is the gyro's (:mod:`stabcli.motion.gyro_fusion`); not a failure.
    GYRO = "gyro"

    @property
    def failed(self) -> bool:
        """True when no inter-frame motion was measured for this frame."""
        return self not in (Status.OK, Status.REFERENCE, Status.DUPLICATE, Status.GYRO)


@dataclass(frozen=True)
class Matches:
    """Point correspondences between the reference (previous) and current frame.

    Attributes
    ----------
    ref_pts, cur_pts : array, shape (n, 2), float32
        Matched positions in the previous and the current analysis frame.
    n_features : int
        Features detected (before matching) in the current frame, or tracked
        from the previous one for KLT.
    """

    ref_pts: Points
    cur_pts: Points
    n_features: int

    def __len__(self) -> int:
        return int(self.cur_pts.shape[0])


@dataclass(frozen=True)
class MotionEstimate:
    """Result of estimating the motion of the current frame to the previous one.

    Falsy when the estimation failed (scikit-image's habit); ``reason`` then
    says why and ``similarity`` is ``None``.

    Attributes
    ----------
    status : Status
    similarity : Similarity or None
        Inter-frame similarity (current -> previous frame), full-resolution pixels.
    homography : array, shape (3, 3), or None
        The selected homography in analysis pixels.
    features, matches, inliers : int
    cost : float
        Photometric cost of the selected homography (mean absolute grey
        difference, 0-255), NaN when not computed.
    reason : str
        Human-readable detail for failures ("" when OK).
    variances : tuple of 4 float, or None
        The estimate's own uncertainty: variances of ``similarity``'s
        ``(angle_rad, log_scale, tx_px, ty_px)`` from its inliers' residuals
        and spread (None when not measured).
    shear : float or None
        The angle between the images of the frame's two axes under the
        homography (radians, the vertical axis's angle minus the horizontal's):
        what a rolling shutter adds while the pan speed changes
        (:mod:`stabcli.motion.rolling_shutter`).
    probe : tuple of 4 float, or None
        On the frames the noise probe ran (:attr:`~stabcli.config.EstimationConfig.noise_probe_every`):
        the similarity the RANSAC gives on the same matches with another seed,
        minus ``similarity`` (``angle_rad, log_scale, tx_px, ty_px``); twice
        the variance of the estimator's noise is the mean of its square.
    """

    status: Status
    similarity: Similarity | None = None
    homography: NDArray[np.float64] | None = None
    features: int = 0
    matches: int = 0
    inliers: int = 0
    cost: float = float("nan")
    reason: str = ""
    variances: tuple[float, float, float, float] | None = None
    probe: tuple[float, float, float, float] | None = None
    shear: float | None = None

    def __bool__(self) -> bool:
        return self.status is Status.OK


@dataclass(frozen=True)
class FrameResult:
    """Everything stabcli knows about one frame once it has been stabilized.

    This is the single per-frame record: the params CSV writer and the tests
    read it, never private state. Poses are in frame-0 pixels (see
    :mod:`stabcli.geometry` for the conventions).

    Attributes
    ----------
    index : int
        Frame number in decoding order, from 0.
    timestamp_us : int
        Presentation time from the container's pts, microseconds from the first frame.
    status : Status
    estimate : MotionEstimate
    raw : Similarity
        The inter-frame motion used for this frame (measured, or the
        substitute chosen by the failure policy when ``status.failed``).
    accumulated : Similarity
        Measured camera pose ``M_k`` in frame-0 coordinates.
    intended : Similarity
        Estimated intended pose ``N_k``.
    correction : Similarity
        Correction ``C_k = N_k^{-1} M_k`` after the crop-budget bound, as
        applied to the frame (about the frame centre).
    command : array, shape (4,)
        Commands used for this frame (roll, pitch, yaw, altitude).
    command_in_log : bool
        False when the frame's time is outside the control log (zeros used).
    control_weight : dict of str to float
        Weight of the command model per channel (1 = model trusted fully,
        0 = fallen back to the no-input filter).
    bounded : bool
        True when the crop budget limited the correction.
    zoom : float
        The crop zoom applied to the frame about its centre after the correction
        (1: none; the same on every frame unless the zoom is dynamic).
    """

    index: int
    timestamp_us: int
    status: Status
    estimate: MotionEstimate
    raw: Similarity
    accumulated: Similarity
    intended: Similarity
    correction: Similarity
    command: NDArray[np.float64]
    command_in_log: bool
    control_weight: dict[str, float] = field(default_factory=dict)
    bounded: bool = False
    zoom: float = 1.0


@dataclass(frozen=True)
class MotionTrack:
    """The measured motion of one video (and its commands): what smoothers, identify and sync read.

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
        a track is not observed (:func:`stabcli.smoothers.subspace.track_features`);
        only ``subspace`` needs them.
    log_times_s, log_commands : array, shape (m,) and (m, 4), or None
        The control log's own samples on the video's clock (s), held between
        samples (zero-order hold); identification and time sync read these
        rather than the per-frame ``commands``.
    """

    time_s: FloatArray
    poses: FloatArray
    valid: BoolArray
    commands: FloatArray | None
    width: int
    height: int
    tracks: NDArray[np.floating[Any]] | None = field(default=None)
    log_times_s: FloatArray | None = None
    log_commands: FloatArray | None = None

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
        if (self.log_times_s is None) != (self.log_commands is None):
            raise ValueError("MotionTrack: log_times_s and log_commands go together")
        if self.log_times_s is not None and self.log_commands is not None:
            lt = np.asarray(self.log_times_s, dtype=np.float64)
            lc = np.asarray(self.log_commands, dtype=np.float64)
            if lt.ndim != 1 or lc.shape != (lt.shape[0], 4):
                raise ValueError(f"MotionTrack: log_commands must have shape ({lt.shape[0]}, 4), got {lc.shape}")
            object.__setattr__(self, "log_times_s", lt)
            object.__setattr__(self, "log_commands", lc)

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
