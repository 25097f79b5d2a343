"""Frozen, validated settings: the single source of stabcli's defaults."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from stabcli.errors import ConfigError

FeatureName = Literal["klt", "orb", "sift"]
RansacName = Literal["photometric", "inliers"]
FailurePolicy = Literal["predict", "identity"]
BorderName = Literal["crop", "black", "replicate", "reflect"]

FEATURES: tuple[str, ...] = ("klt", "orb", "sift")
RANSAC_VARIANTS: tuple[str, ...] = ("photometric", "inliers")
FAILURE_POLICIES: tuple[str, ...] = ("predict", "identity")
BORDERS: tuple[str, ...] = ("crop", "black", "replicate", "reflect")
CropMode = Literal["fit", "fixed"]
Interpolation = Literal["linear", "cubic", "lanczos"]
HorizonMode = Literal["auto", "level", "follow"]
HORIZON_MODES: tuple[str, ...] = ("auto", "level", "follow")
NoiseMode = Literal["auto", "fixed"]
NOISE_MODES: tuple[str, ...] = ("auto", "fixed")
CROP_MODES: tuple[str, ...] = ("fit", "fixed")
#: Resampling of the warp (OpenCV's INTER_LINEAR, INTER_CUBIC, INTER_LANCZOS4).
INTERPOLATIONS: tuple[str, ...] = ("linear", "cubic", "lanczos")

#: Analysis scale per feature type when none is given: chosen by measured
#: accumulated drift on synthetic flights (benchmarks/bench_features.py).
DEFAULT_ANALYSIS_SCALE: dict[str, float] = {"klt": 1.0, "orb": 0.5, "sift": 0.5}
#: Adaptive stop of the photometric RANSAC per feature type when none is given.
#: KLT: 8 (on stabcli's synthetic flights the same homography as all 32
#: hypotheses on every frame of clean footage, within the drift's seed-to-seed
#: spread on noisy footage, with about a quarter of the cost evaluations).
#: ORB and SIFT: all hypotheses (re-detected descriptors carry many outliers
#: and noisy positions on every frame, so the winner matters more; the RANSAC
#: is a small part of their cost anyway).
DEFAULT_PATIENCE: dict[str, int] = {"klt": 8, "orb": 0, "sift": 0}
#: The analysis frame is never wider than this (4K is analysed downscaled).
MAX_ANALYSIS_WIDTH = 1280
#: Most photometric RANSAC hypotheses per frame (32 by default; 1000 already
#: costs tens of ms per frame, more only hangs the run).
MAX_HYPOTHESES = 1000


@dataclass(frozen=True)
class EstimationConfig:
    """Inter-frame motion estimation (paper section 2).

    Attributes
    ----------
    features : {"klt", "orb", "sift"}
        Feature detector / matcher.
    ransac : {"photometric", "inliers"}
        ``photometric``: Algorithm 1 (minimum grey-level cost);
        ``inliers``: OpenCV's inlier-count RANSAC.
    hypotheses : int
        Number of 4-point homography hypotheses of the photometric RANSAC
        per batch: without the adaptive stop exactly these; with it, further
        batches while the RANSAC bound asks for more, up to
        :data:`~stabcli.motion.estimation.EXTENDED_FACTOR` batches.
    patience : int or None
        Adaptive stop of the photometric RANSAC: stop after this many
        hypotheses in a row that did not lower the best cost (by more than
        1 %), or once the best cost is down to the previous frame's (the noise
        floor); never before the classic RANSAC bound (99 %) for the best
        hypothesis's inlier ratio. 0 evaluates all ``hypotheses``; None: the
        per-feature default (:data:`DEFAULT_PATIENCE`).
    analysis_scale : float or None
        Scale of the frame the features are computed on (None: per-feature
        default, capped so the analysis frame is at most 1280 px wide).
    cost_width : int
        Width of the downscaled grey pair the photometric cost is evaluated on.
    max_features : int
        Upper bound on detected features per frame.
    min_matches : int
        Fewer matched pairs than this is a ``few_matches`` failure.
    inlier_threshold_px : float
        Reprojection threshold (analysis pixels) for inliers and refinement.
    seed : int
        Seed of RANSAC's random sampling (reset at every run: byte-identical output).
    noise_probe_every : int
        Every this many estimated frames, the RANSAC runs once more on the
        same matches with another seed (the estimate itself is not changed):
        the difference of the two is the estimator's own noise on this video
        (:attr:`~stabcli.types.MotionEstimate.probe`). 0: never.
    """

    features: FeatureName = "klt"
    ransac: RansacName = "photometric"
    hypotheses: int = 32
    patience: int | None = None
    analysis_scale: float | None = None
    cost_width: int = 128
    max_features: int = 400
    min_matches: int = 12
    inlier_threshold_px: float = 2.0
    seed: int = 0
    noise_probe_every: int = 4

    def __post_init__(self) -> None:
        if self.features not in FEATURES:
            raise ConfigError(f"unknown feature type {self.features!r} (choose from {', '.join(FEATURES)})")
        if self.ransac not in RANSAC_VARIANTS:
            raise ConfigError(f"unknown RANSAC variant {self.ransac!r}")
        if not 1 <= self.hypotheses <= MAX_HYPOTHESES:
            raise ConfigError(f"hypotheses must be between 1 and {MAX_HYPOTHESES}")
        if self.analysis_scale is not None and not 0.05 <= self.analysis_scale <= 1.0:
            raise ConfigError("analysis scale must be in [0.05, 1]")
        if not 32 <= self.cost_width <= 4096:
            raise ConfigError("cost width must be in [32, 4096] px")
        if isinstance(self.hypotheses, bool) or not isinstance(self.hypotheses, int):
            raise ConfigError("hypotheses must be an integer")
        if self.patience is not None and (isinstance(self.patience, bool) or not isinstance(self.patience, int)
                                          or not 0 <= self.patience <= MAX_HYPOTHESES):
            raise ConfigError(f"patience must be an integer between 0 and {MAX_HYPOTHESES}")
        if not (math.isfinite(self.inlier_threshold_px) and self.inlier_threshold_px > 0):
            raise ConfigError("inlier threshold must be a positive number of pixels")
        if not 0 <= self.seed < 2**32:
            raise ConfigError(f"seed must be in [0, 2^32), got {self.seed}")
        if self.min_matches < 4:
            raise ConfigError("min_matches must be at least 4 (a homography needs 4 pairs)")
        if self.max_features < self.min_matches:
            raise ConfigError("max_features must be at least min_matches")
        if isinstance(self.noise_probe_every, bool) or not isinstance(self.noise_probe_every, int) \
                or self.noise_probe_every < 0:
            raise ConfigError("noise_probe_every must be a non-negative integer")

    def effective_patience(self) -> int:
        """Adaptive-stop patience of the photometric RANSAC (0: all hypotheses)."""
        return self.patience if self.patience is not None else DEFAULT_PATIENCE[self.features]

    def effective_scale(self, width: int) -> float:
        """Analysis scale for a frame ``width`` pixels wide."""
        base = self.analysis_scale if self.analysis_scale is not None else DEFAULT_ANALYSIS_SCALE[self.features]
        return min(base, MAX_ANALYSIS_WIDTH / width) if width > 0 else base


#: The range of ``--smoothness`` (seconds).
MIN_SMOOTHNESS_S = 0.02
MAX_SMOOTHNESS_S = 30.0
#: ``--lookahead all``: the whole video.
LOOKAHEAD_ALL = "all"
#: The longest look-ahead in seconds (beyond it, ``all``).
MAX_LOOKAHEAD_S = 60.0


#: The vehicle models shipped with stabcli, by the name ``--model`` (and ``synth --vehicle``) takes:
#: ``default``, a quadrotor in angle mode with a forward camera (paper Table 1), and ``fpv``, an
#: acro-mode FPV quad with a hard-mounted camera (the roll stick rotates the image).
MODEL_NAMES: tuple[str, ...] = ("default", "fpv")
#: ``--model auto``: the model identified on the flight being stabilized (the default with a log).
AUTO_MODEL = "auto"


@dataclass(frozen=True)
class FilterConfig:
    """Motion intention (paper section 3): Kalman filter noise levels.

    Noise levels are resolution- and frame-rate-free: translations in
    fractions of the frame width, rates per second.

    Attributes
    ----------
    jitter_xy : float
        Std of the translational jitter (measurement noise), frame widths.
    jitter_angle_deg : float
        Std of the roll jitter, degrees.
    jitter_log_scale : float
        Std of the scale jitter, log units.
    drift_xy : float
        Random-walk rate of the drift/unmodelled state, frame widths / sqrt(s).
    drift_angle_deg, drift_log_scale : float
        Same for the angle and the scale.
    model_xy, model_log_scale, model_angle_deg : float
        Process noise on the commanded velocity (model error), per sqrt(s)
        (the angle's only where a model drives it: an acro FPV model).
        With ``model_noise="auto"`` the scale of a per-channel choice.
    free_accel_xy, free_accel_angle_deg, free_accel_log_scale : float
        Acceleration noise of the no-input constant-velocity filter, per s^1.5.
    fallback : bool
        Watch innovations and lower the command model's weight when it keeps
        disagreeing with the measured motion.
    fallback_evidence_low, fallback_evidence_high : float
        Evidence against the command model, a rate in nats per second stated
        per frame at 30 fps (nats per 1/30 s): the windowed mean of the
        log-likelihood ratio of the no-input filter over the model filter,
        from each filter's innovation normalised by its predicted variance,
        per second of video. Below ``low`` the model is fully trusted, above
        ``high`` it is dropped (0.1 and 0.5 match innovation-energy ratios of
        1.2 and 2 for filters of equal predicted variance at 30 fps). As a
        rate the thresholds hold at every frame rate: a frame at 10 fps
        carries three 30 fps frames' worth of evidence, and per frame the
        mean of the 3 frames a 0.3 s window holds at 10 fps would cross them by chance.
    innovation_window_s : float
        Time constant of the innovation-energy averages.
    horizon : {"auto", "level", "follow"}
        The camera's roll when no command drives it (Table 1). ``level``: its intention is
        a slow random walk (``drift_angle_deg``), so the horizon is held level;
        ``follow``: a constant-velocity filter that follows slow roll (banked
        turns, a hand); ``auto``: ``level`` unless the slow part of the measured
        roll leaves ``±horizon_roll_deg`` (decided from the first pass over the
        video; with one pass, ``follow``). When the vehicle model drives the
        angle (an acro FPV model: the roll stick rotates the image), the
        model's filter replaces ``follow`` (with the constant-velocity filter
        as its fallback) and ``auto`` uses it; ``level`` still holds the
        horizon level and the model's angle part is not used.
    horizon_roll_deg : float
        With ``horizon="auto"``: how far the 2 s average of the measured roll may
        wander before the horizon is taken to roll on purpose.
    noise : {"fixed", "auto"}
        ``fixed`` (the default): the levels above. ``auto``: the three jitter
        levels are measured on each video from its first pass
        (:mod:`stabcli.intention.noise`; the levels above are then the scale of
        the measurement's bounds; a run with one pass, ``--crop fixed`` without
        ``--model auto``, keeps the levels above). Opt-in: against the truth
        it costs fidelity to the intended path where the shake is strong (a
        larger R lags more), while it raises ITF and lowers the zoom on real videos.
    smoothness_s : float or None
        ``--smoothness``: the time constant of the intended path in seconds
        (the inverse of the no-input filters' natural frequency; larger is
        smoother and follows slow motion later). It sets every channel's
        ``free_accel_*`` (constant velocity: ``jitter / sqrt(30) / tau^2``),
        and the level horizon's and the commanded filters' drift
        (``jitter / sqrt(30) / tau``: how fast the intended path follows what
        the commands do not explain). None (the default): the levels above
        (about 0.2 s for x and y, 0.3 s for the roll, 0.15 s for the scale).
    lookahead : float or "all"
        Seconds of look-ahead (``--lookahead``): 0 (the default) is the causal
        filter, one frame of lag; more smooths each frame's intended pose with
        the frames (and commands) that follow, by the Rauch-Tung-Striebel
        smoother of the same model (:mod:`stabcli.intention.lookahead`); ``all``
        uses the whole video. Needs a first pass over the video.
    model_noise : {"auto", "fixed"}
        ``auto`` (the default): with commands and a first pass over the video
        (the fitted crop's, or ``--model auto``'s analysis pass), each commanded channel's model noise and the
        jitter of its commanded filter are the configured ones times the
        factors of :data:`~stabcli.intention.noise.MODEL_NOISE_FACTORS` and
        :data:`~stabcli.intention.noise.MODEL_JITTER_FACTORS` under which the
        commanded filter predicts the measured path best (its innovations'
        likelihood, :func:`~stabcli.intention.noise.choose_model_noise`): a
        model that fits this flight is trusted more. ``fixed``: the
        configured levels.
    """

    jitter_xy: float = 0.004
    jitter_angle_deg: float = 0.6
    jitter_log_scale: float = 0.004
    drift_xy: float = 0.001
    drift_angle_deg: float = 0.15
    drift_log_scale: float = 0.002
    model_xy: float = 0.01
    model_log_scale: float = 0.01
    model_angle_deg: float = 1.5
    free_accel_xy: float = 0.015
    free_accel_angle_deg: float = 1.0
    free_accel_log_scale: float = 0.03
    fallback: bool = True
    fallback_evidence_low: float = 0.1
    fallback_evidence_high: float = 0.5
    innovation_window_s: float = 0.3
    horizon: HorizonMode = "auto"
    horizon_roll_deg: float = 2.0
    noise: NoiseMode = "fixed"
    model_noise: NoiseMode = "auto"
    lookahead: float | str = 0.0
    smoothness_s: float | None = None

    def __post_init__(self) -> None:
        if self.horizon not in HORIZON_MODES:
            raise ConfigError(f"unknown horizon mode {self.horizon!r} (choose from {', '.join(HORIZON_MODES)})")
        if self.noise not in NOISE_MODES:
            raise ConfigError(f"unknown noise mode {self.noise!r} (choose from {', '.join(NOISE_MODES)})")
        if self.model_noise not in NOISE_MODES:
            raise ConfigError(f"unknown model noise mode {self.model_noise!r} (choose from {', '.join(NOISE_MODES)})")
        if self.lookahead != LOOKAHEAD_ALL and (
                isinstance(self.lookahead, (bool, str)) or not isinstance(self.lookahead, (int, float))
                or not (math.isfinite(self.lookahead) and 0.0 <= self.lookahead <= MAX_LOOKAHEAD_S)):
            raise ConfigError(f"look-ahead must be 'all' or a number of seconds in [0, {MAX_LOOKAHEAD_S:g}]")
        if self.smoothness_s is not None and not (
                isinstance(self.smoothness_s, (int, float)) and not isinstance(self.smoothness_s, bool)
                and math.isfinite(self.smoothness_s) and MIN_SMOOTHNESS_S <= self.smoothness_s <= MAX_SMOOTHNESS_S):
            raise ConfigError(f"smoothness must be between {MIN_SMOOTHNESS_S:g} and {MAX_SMOOTHNESS_S:g} s")
        for key, value in asdict(self).items():
            if isinstance(value, (bool, str)) or key in ("lookahead", "smoothness_s"):
                continue
            if not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ConfigError(f"filter setting {key} must be a positive number")
        if self.fallback_evidence_high <= self.fallback_evidence_low:
            raise ConfigError("fallback_evidence_high must exceed fallback_evidence_low")

    @property
    def looks_ahead(self) -> bool:
        """Whether the intended path is smoothed with the frames that follow (``lookahead`` not 0)."""
        return self.lookahead == LOOKAHEAD_ALL or float(self.lookahead) > 0.0


#: The largest rotation correction by default (``--crop fixed``: the crop is sized to it
#: from the first frame; a fitted crop following the horizon's slow roll needs less).
DEFAULT_MAX_ROTATION_DEG = 1.5
#: The same for a level horizon under a fitted crop. Holding the horizon corrects the
#: whole roll: the slow roll that ``--horizon auto`` still calls level (its 2 s average
#: within ``horizon_roll_deg``, 2 deg, of the start) plus the shake on it. 1.5 deg could not
#: hold that; the fitted crop only takes what the video's corrections need (their
#: ``fit_percentile``), up to this.
LEVEL_MAX_ROTATION_DEG = 5.0


@dataclass(frozen=True)
class CompensationConfig:
    """Motion compensation: the crop budget and the border.

    Attributes
    ----------
    margin : float
        Crop budget per axis as a fraction of the frame size: the correction
        may shift the picture by at most ``margin * width`` horizontally and
        ``margin * height`` vertically.
    max_shift_px : float or None
        Overrides ``margin`` with one bound in pixels for both axes.
    max_rotation_deg : float or None
        Largest rotation correction, degrees. None (the default):
        :data:`DEFAULT_MAX_ROTATION_DEG`, or with a fitted crop and a level horizon
        :data:`LEVEL_MAX_ROTATION_DEG` (:meth:`rotation_budget_deg`).
    max_zoom : float
        Largest scale correction, as a fraction (0.03 = 3 %).
    border : {"crop", "black", "replicate", "reflect"}
        ``crop`` applies one fixed zoom that hides the borders within the budget.
    knee : float
        Fraction of each bound up to which the correction passes unchanged;
        beyond it the correction eases smoothly into the bound.
    crop : {"fit", "fixed"}
        With ``border="crop"``: ``fit`` sizes the bounds to the corrections this
        video needs, from a first pass over the whole video (each bound the
        ``fit_percentile`` of its correction's magnitude, never beyond the budget
        above), and the zoom to the largest that any frame's bounded correction
        needs; ``fixed`` uses the whole budget from the first frame (one causal
        pass, for streaming), and the zoom that hides every correction within it.
    fit_percentile : float
        Percentile of each correction's magnitude that its fitted bound covers
        (one outlier frame does not set the zoom; beyond it corrections ease
        into the bound).
    project : bool
        Where a correction eases into its bound, move the filter's state to the
        pose shown (the filter then continues from inside the crop window, so
        its lag never grows beyond it); False only limits the output, and the
        filter goes on from the pose it could not show.
    interpolation : {"linear", "cubic", "lanczos"}
        How the warp resamples the frame: bilinear blurs a little on every
        frame (it averages neighbours at sub-pixel shifts); bicubic and Lanczos
        keep more of the input's sharpness at a higher cost per frame.
    zoom_window_s : float
        With a look-ahead and a fitted crop, the zoom is dynamic: per frame the
        largest zoom any frame within this window (centred, seconds) needs,
        eased over the window, so a fast pan crops its own stretch of the video
        and not the whole clip. 0: one fixed zoom. The causal filter keeps one
        fixed zoom (a zoom that widens ahead of a pan would be a look-ahead).
    """

    margin: float = 0.04
    max_shift_px: float | None = None
    max_rotation_deg: float | None = None
    max_zoom: float = 0.02
    border: BorderName = "crop"
    knee: float = 0.6
    crop: CropMode = "fit"
    fit_percentile: float = 99.0
    project: bool = True
    interpolation: Interpolation = "cubic"
    zoom_window_s: float = 2.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.margin <= 0.3:
            raise ConfigError("margin must be in [0, 0.3]")
        if self.max_shift_px is not None and not 0.0 <= self.max_shift_px <= 10000:
            raise ConfigError("max shift must be in [0, 10000] px")
        if self.max_rotation_deg is not None and not 0.0 <= self.max_rotation_deg <= 30.0:
            raise ConfigError("max rotation must be in [0, 30] degrees")
        if not 0.0 <= self.max_zoom <= 0.3:
            raise ConfigError("max zoom must be in [0, 0.3]")
        if self.border not in BORDERS:
            raise ConfigError(f"unknown border mode {self.border!r}")
        if not 0.0 <= self.knee < 1.0:
            raise ConfigError("knee must be in [0, 1)")
        if self.crop not in CROP_MODES:
            raise ConfigError(f"unknown crop mode {self.crop!r} (choose from {', '.join(CROP_MODES)})")
        if not 50.0 <= self.fit_percentile <= 100.0:
            raise ConfigError("fit percentile must be in [50, 100]")
        if self.interpolation not in INTERPOLATIONS:
            raise ConfigError(f"unknown interpolation {self.interpolation!r} (choose from {', '.join(INTERPOLATIONS)})")
        if not (math.isfinite(self.zoom_window_s) and 0.0 <= self.zoom_window_s <= 600.0):
            raise ConfigError("zoom window must be in [0, 600] s")

    def rotation_budget_deg(self, level: bool = False) -> float:
        """The largest rotation correction: ``max_rotation_deg`` when set; otherwise
        :data:`DEFAULT_MAX_ROTATION_DEG`, or :data:`LEVEL_MAX_ROTATION_DEG` for a
        ``level`` horizon under a fitted crop (which then takes only what the video needs)."""
        if self.max_rotation_deg is not None:
            return self.max_rotation_deg
        return LEVEL_MAX_ROTATION_DEG if level and self.fitted else DEFAULT_MAX_ROTATION_DEG

    @property
    def fitted(self) -> bool:
        """True when the crop is fitted to the video (a first pass over it is needed)."""
        return self.border == "crop" and self.crop == "fit"

    def shift_bounds_px(self, width: int, height: int) -> tuple[float, float]:
        """Largest |tx|, |ty| correction for a frame size."""
        if self.max_shift_px is not None:
            return (self.max_shift_px, self.max_shift_px)
        return (self.margin * width, self.margin * height)


@dataclass(frozen=True)
class StabilizerConfig:
    """Everything the causal stabilizer needs (no I/O settings)."""

    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    compensation: CompensationConfig = field(default_factory=CompensationConfig)
    on_failure: FailurePolicy = "predict"
    use_controls: bool = True

    def __post_init__(self) -> None:
        if self.on_failure not in FAILURE_POLICIES:
            raise ConfigError(f"unknown failure policy {self.on_failure!r}")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


#: The widest half of the default side-by-side video, pixels (:meth:`EncoderConfig.side_by_side_scale_for`).
SIDE_BY_SIDE_HALF_WIDTH = 640


@dataclass(frozen=True)
class EncoderConfig:
    """Video output settings.

    Attributes
    ----------
    codec : str
        Encoder name in the PyAV/FFmpeg build (libx264 by default).
    crf : int
        Constant rate factor (x264/x265 meaning; mapped to qscale for mpeg4).
    preset : str
        Encoder preset (x264/x265).
    side_by_side : bool
    side_by_side_scale : float or None
        Size of each half of the comparison video relative to the input
        (None: :meth:`side_by_side_scale_for`'s 0.5, at most
        :data:`SIDE_BY_SIDE_HALF_WIDTH` pixels wide).
    side_by_side_preset : str
        Encoder preset of the side-by-side video (a comparison to look at:
        a fast preset keeps its cost small, see the speed section of docs/results.md).
    side_by_side_crf : int
        Constant rate factor of the side-by-side video.
    output_format : str
        Container of the videos: mp4, mov (ProRes, DNxHR) or mkv.
    pix_fmt : str or None
        Pixel format of the stabilized video (None: the input's depth, in a
        format the encoder takes: :func:`stabcli.io.containers.output_pix_fmt`).
    data_streams : bool
        Copy the input's data streams (GoPro GPMF, ...) into the stabilized video.
    """

    codec: str = "libx264"
    crf: int = 18
    preset: str = "medium"
    side_by_side: bool = True
    side_by_side_scale: float | None = None
    side_by_side_preset: str = "superfast"
    side_by_side_crf: int = 20
    output_format: str = "mp4"
    pix_fmt: str | None = None
    data_streams: bool = True

    def __post_init__(self) -> None:
        if self.output_format not in ("mp4", "mov", "mkv"):
            raise ConfigError(f"output format must be mp4, mov or mkv, not {self.output_format!r}")
        if not 0 <= self.crf <= 63:
            raise ConfigError("crf must be in [0, 63]")
        if not 0 <= self.side_by_side_crf <= 63:
            raise ConfigError("side-by-side crf must be in [0, 63]")
        if self.side_by_side_scale is not None and not 0.1 <= self.side_by_side_scale <= 1.0:
            raise ConfigError("side-by-side scale must be in [0.1, 1]")

    def side_by_side_scale_for(self, width: int) -> float:
        """Each half's scale for an input ``width`` pixels wide: the one given, else 0.5 but at most
        :data:`SIDE_BY_SIDE_HALF_WIDTH` pixels per half (a comparison at 1080p or 4K need not cost more
        than at 720p: it is a preview, encoded on the cores the stabilized video needs)."""
        if self.side_by_side_scale is not None:
            return self.side_by_side_scale
        return max(0.1, min(0.5, SIDE_BY_SIDE_HALF_WIDTH / max(1, width)))
