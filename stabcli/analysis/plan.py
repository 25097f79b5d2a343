"""The plan of a run: every automatic decision made by one named step, in a fixed order, with its reason.

A ``stabilize`` run decides, per input, the log's offset, the vehicle model,
the filter's noise, the roll model (horizon), the crop window and its zoom,
and then what steps through the frames. Each decision is made by one step of
the plan and recorded, with its reason, in :class:`RunDecisions`; the summary,
the final line and ``--plot`` read that record (never the stepper's
attributes). The steps, in the order they run:

==================  ==========================================================
step                decides
==================  ==========================================================
``measure``         the analysis pass, when a later step needs the whole video
``sync``            the log's time offset (given, ``auto``, ``creation-time``)
``identify``        the vehicle model (a file, a shipped model, ``auto``)
``tune noise``      the jitter levels and the model noise (the first pass)
``choose horizon``  the roll model (``--horizon``)
``weigh shake``     how much of each channel's correction is shake, not the estimator's noise
``fit crop``        the correction bounds and the zoom (``--crop``, ``--window``)
``replay``          the frame stepper the encoding loop runs
==================  ==========================================================

Each step reads a frozen :class:`PlanState` and returns a new one. The plan
runs in two stages: :data:`PREPARE_STEPS` before the outputs are checked
(the log and the model are inputs, and their errors come first), and
:data:`RUN_STEPS` inside the output folder's lock. A run goes over the video
once (a streaming method with a fixed crop: the causal stabilizer runs while
encoding) or twice (the ``measure`` pass first; then the encoding replays the
outputs computed from it). The filter stays causal either way: only the
settings (noise, horizon, crop) come from the whole video.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, cast

import numpy as np
from numpy.typing import NDArray

from stabcli.analysis.decisions import (
    AUTO_NONE_SOURCE,
    AUTO_SOURCE,
    NO_MODEL_SOURCE,
    Decided,
    FrameStepper,
    Replay,
    RunDecisions,
)
from stabcli.analysis.measure import Measurement, measure_motion
from stabcli.compensation.crop import Corrections, corrections_of, dynamic_zooms, jitter_bounds, tighter
from stabcli.compensation.warping import Bounds, crop_zoom
from stabcli.config import HorizonMode, StabilizerConfig
from stabcli.errors import ConfigError, ControlLogError, VideoError
from stabcli.intention.horizon import horizon_mode, level_horizon
from stabcli.intention.lookahead import blended_path, lag_frames
from stabcli.intention.model_choice import DEFAULT_MODEL_SOURCE
from stabcli.intention.noise import MIN_PROBES, shake_gains
from stabcli.intention.tuning import FilterTuning, tune_filter
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.logs.gyro import GyroSource
from stabcli.io.logs.series import ControlSeries, GyroSeries
from stabcli.io.videoreader import creation_time_tag
from stabcli.smoothers.base import Smoother
from stabcli.smoothers.registry import MethodSpec
from stabcli.stabilizer import CausalStabilizer
from stabcli.types import CHANNEL_NAMES, POSE_COLUMN, FloatArray, FrameResult, MotionTrack, ProgressCallback, Status

if TYPE_CHECKING:
    from stabcli.intention.auto import AutoModel

T = TypeVar("T")
OffsetSpec = float | Literal["auto", "creation-time"]
#: ``--sync-window``'s default for the command sync, s (the gyro sync searches the whole log).
SYNC_WINDOW_S = 10.0
#: ``--model auto``'s identification: ``(track, source, --map channel items) -> AutoModel``
#: (in a child process when the job can fork one).
Identifier = Callable[[MotionTrack, str, "Mapping[str, tuple[str, ...]] | None"], "AutoModel"]

@dataclass(frozen=True)
class LogInput:
    """A run's control log as read, and how to align it with the video.

    Attributes
    ----------
    path : Path
    series : ControlSeries
        Its samples, shifted by the given offset (by 0 when the offset is found by ``sync``).
    info : mapping
        What the reader reports of the log (the summary's ``controls``).
    offset : float or "auto" or "creation-time"
    sync_window_s : float or None
        With ``offset="auto"``: offsets searched within +- this; None: :data:`SYNC_WINDOW_S` for the
        command sync, every offset at which the log covers the video for the gyro sync.
    """

    path: Path
    series: ControlSeries
    info: Mapping[str, Any]
    offset: OffsetSpec = 0.0
    sync_window_s: float | None = None
    #: The log's gyro, when it has one: on the log's clock (as ``series`` before any offset), rad/s in
    #: the log's own axes. ``--controls-offset auto`` syncs by it; ``--gyro auto`` fuses it.
    gyro: GyroSeries | None = None
    #: The file's other logs (a multi-log blackbox read without ``--log`` under ``--controls-offset
    #: auto``): the sync chooses the one whose motion matches the video.
    alternatives: tuple[LogInput, ...] = ()


@dataclass(frozen=True)
class FirstPass:
    """The causal filter over the whole video: every frame's record and the intended path."""

    results: tuple[FrameResult, ...]
    intended: FloatArray
    fallback: dict[str, dict[str, Any]]


@dataclass(frozen=True)
class PlanState:
    """The frozen snapshot each step reads (and replaces with its own additions).

    Attributes
    ----------
    video : Path
    config : StabilizerConfig
        The run's settings (``use_controls``: whether this input has a log).
    method : MethodSpec
    log : LogInput or None
    given_model : Decided[VehicleModel or None]
        The model ``--model`` names (with ``--model auto``, the shipped default, which syncs the log).
    auto_model : bool
        ``--model auto``: the model is identified on this flight.
    channels : mapping or None
        ``--map``'s channel items (``--model auto`` fits exactly those commands).
    identifier : callable or None
        Runs ``--model auto``'s identification (default: in this process).
    progress : callable or None
        Called with 1 per frame of a pass that decodes the video.
    two_pass : bool or None
        Force the causal first pass (``compare``); default: a fitted crop or an offline method.
    """

    video: Path
    config: StabilizerConfig
    method: MethodSpec
    log: LogInput | None = None
    given_model: Decided[VehicleModel | None] = Decided(None, NO_MODEL_SOURCE)
    auto_model: bool = False
    channels: Mapping[str, tuple[str, ...]] | None = None
    identifier: Identifier | None = None
    progress: ProgressCallback | None = None
    two_pass: bool | None = None
    #: ``--gyro``'s source (None: no gyro); fused into the first pass by ``fuse gyro``.
    gyro: GyroSource | None = None
    decisions: RunDecisions = field(default_factory=RunDecisions)
    #: The log aligned by ``sync``.
    controls: ControlSeries | None = None
    measurement: Measurement | None = None
    #: Wall time of the analysis pass and the identification of ``--model auto``.
    model_auto_s: float = 0.0
    smoother: Smoother | None = None
    tuning: FilterTuning[Any] | None = None
    first_pass: FirstPass | None = None
    corrections: Corrections | None = None
    #: Frame size and nominal interval of a one-pass run (from the reader).
    frame: tuple[int, int, float] | None = None
    stepper: FrameStepper | None = None

    @property
    def mode(self) -> Literal["stream", "causal", "offline"]:
        """``stream``: the causal stabilizer runs while encoding; ``causal``: its first pass over
        the whole video, then a replay; ``offline``: a whole-path smoother, then a replay."""
        if not self.method.streaming:
            return "offline"
        two = (self.config.compensation.fitted or self.config.filter.looks_ahead or self.gyro is not None) \
            if self.two_pass is None else self.two_pass
        return "causal" if two else "stream"

    @property
    def filter_model(self) -> VehicleModel | None:
        """The model the filter runs (None: the no-input filter)."""
        uses = self.config.use_controls and self.method.uses_commands
        return self.decisions.model.value if uses else None

    def size(self) -> tuple[int, int, float]:
        """Frame width, height and nominal interval."""
        if self.measurement is not None:
            t = self.measurement.track
            return t.width, t.height, self.measurement.nominal_dt_s
        assert self.frame is not None, "a one-pass run is given its frame size by the reader"
        return self.frame

    def decide(self, **decisions: Any) -> PlanState:
        """This state with some decisions replaced."""
        return replace(self, decisions=replace(self.decisions, **decisions))


# --------------------------------------------------------------------------- the steps


def measure(state: PlanState) -> PlanState:
    """``measure``: the analysis pass, when this stage's later steps need the whole video.

    Before the outputs are checked, ``sync`` (``--controls-offset auto``) and
    ``identify`` (``--model auto``) need it; inside the run, every mode but
    ``stream`` does. An offline method is built first: whether it needs KLT
    feature tracks decides what the pass collects.
    """
    in_run = state.frame is not None
    if state.mode == "offline" and state.smoother is None:
        state = replace(state, smoother=state.method.build(filter_config=state.config.filter,
                                                           compensation=state.config.compensation))
    if in_run and state.smoother is not None and state.smoother.needs_commands and state.controls is None:
        raise ConfigError(f"method {state.method.name} needs --controls")
    needed = (state.mode != "stream") if in_run else (state.gyro is not None or (
        state.log is not None and (state.log.offset == "auto" or state.auto_model)))
    tracks = state.smoother is not None and state.smoother.needs_tracks
    m = state.measurement
    if not needed or (m is not None and (not tracks or m.track.tracks is not None)):
        return state
    controls = state.controls if in_run else (state.log.series if state.log is not None else None)
    m = measure_motion(state.video, state.config, controls=controls, with_tracks=tracks, progress=state.progress)
    state = replace(state, measurement=m)
    if m.rolling_shutter is not None:
        fit = m.rolling_shutter
        state = state.decide(rolling_shutter=Decided(fit.readout if fit.applied else 0.0, fit.how, fit.report()))
    return state


def sync(state: PlanState) -> PlanState:
    """``sync``: the log's time offset: given, found by cross-correlation (``auto``) or from the clocks."""
    log = state.log
    if log is None:
        return state
    if log.offset == "auto" and log.alternatives:
        offset, controls, log = _choose_log(state, log)
        state = replace(state, log=log)
    elif log.offset == "auto":
        offset, controls = _auto_offset(state, log)
    elif log.offset == "creation-time":
        offset = _creation_time_offset(state.video, log)
        controls = log.series.shifted(offset.value)
    else:
        offset = Decided(float(log.offset), "given")
        controls = log.series
    state = replace(state, controls=controls)
    if state.measurement is not None:
        state = replace(state, measurement=state.measurement.with_controls(controls))
    return state.decide(offset=offset)


def _auto_offset(state: PlanState, log: LogInput, min_confidence: float = 0.5) -> tuple[Decided[float], ControlSeries]:
    """``--controls-offset auto`` for one log: by its gyro when it has one, else by the command model."""
    from stabcli.intention.sync import estimate_offset  # scipy.optimize: only when asked for

    assert state.measurement is not None and state.given_model.value is not None
    track = state.measurement.track
    if log.gyro is not None:
        return gyro_offset(track, log, log.gyro, min_confidence)
    window = SYNC_WINDOW_S if log.sync_window_s is None else log.sync_window_s
    try:
        res = estimate_offset(track.time_s, track.poses, track.width, log.series.times_us / 1e6, log.series.values,
                              state.given_model.value, window_s=(-window, window), min_confidence=min_confidence,
                              source=str(log.path), valid=track.valid)
    except ControlLogError as exc:
        fpv_log = log.info.get("format") in ("blackbox", "blackbox-csv")
        if fpv_log and state.given_model.reason == DEFAULT_MODEL_SOURCE:
            raise ControlLogError(f"{exc}; a Betaflight/INAV log is usually an acro FPV quad's: the sync "
                                  f"predicts its motion with the generic angle-mode model unless you give "
                                  f"--model fpv") from None
        raise
    offset = Decided(res.offset_s, "auto (cross-correlation of predicted and measured motion)",
                     {"offset_source": "commands",
                      "offset_confidence": round(res.confidence, 4),
                      "offset_correlation": round(res.correlation, 4),
                      "offset_channels": list(res.channels), "sync_window_s": [-window, window]})
    return offset, log.series.shifted(res.offset_s)


def _choose_log(state: PlanState, log: LogInput) -> tuple[Decided[float], ControlSeries, LogInput]:
    """``--controls-offset auto`` on a file of several logs and no ``--log``: the log whose motion
    matches the video (the most confident sync, if confident enough)."""
    tried: list[tuple[float, LogInput, tuple[Decided[float], ControlSeries] | None, str]] = []
    for candidate in (log, *log.alternatives):
        try:
            one = _auto_offset(state, candidate, min_confidence=0.0)
            tried.append((float(one[0].details["offset_confidence"]), candidate, one, ""))
        except ControlLogError as exc:
            tried.append((0.0, candidate, None, str(exc).split(": ")[-1]))
    listed = [{"log": c.info.get("log_index"), "confidence": conf,
               **({"offset_s": round(f[0].value, 6)} if f else {"refused": why})} for conf, c, f, why in tried]
    conf, chosen, best, _ = max(tried, key=lambda x: x[0])
    if best is None or conf < 0.5:
        shown = "; ".join(f"log {d['log']}: confidence {d['confidence']:.2f}" for d in listed)
        raise ControlLogError(f"{log.path}: no log of the file matches the video ({shown}; needs 0.5): choose one "
                              f"with --log N and give --controls-offset SECONDS")
    offset, controls = best
    details = {**dict(offset.details), "log_chosen": chosen.info.get("log_index"), "log_candidates": listed}
    reason = f"{offset.reason}, log {chosen.info.get('log_index')} of {chosen.info.get('log_count')} chosen"
    return Decided(offset.value, reason, details), controls, chosen


def gyro_offset(track: MotionTrack, log: LogInput, gyro: GyroSeries,
                min_confidence: float = 0.5) -> tuple[Decided[float], ControlSeries]:
    """``--controls-offset auto`` with a gyro in the log: offset and clock drift from the camera's
    rotation (``track``, the measured motion); the log's series moved onto the video's clock."""
    from stabcli.intention.gyro import frame_steps, sync_by_gyro  # scipy: only when asked for

    steps, valid = frame_steps(track.poses, track.valid, track.width, track.height)
    gt = gyro.t_us.astype(np.float64) / 1e6
    if log.sync_window_s is None:  # every offset at which the log meets the video
        span = float(gt[-1] - gt[0]) if len(gt) else 0.0
        window = (-span - 1.0, float(track.time_s[-1] - track.time_s[0]) + 1.0)
    else:
        window = (-log.sync_window_s, log.sync_window_s)
    res = sync_by_gyro(track.time_s, steps, gt, gyro.rates, window_s=window, valid=valid, source=str(log.path),
                       min_confidence=min_confidence)
    details = {"offset_source": "gyro", "offset_confidence": round(res.confidence, 4),
               "offset_correlation": round(res.correlation, 4), "drift_ms_per_min": round(res.drift_ms_per_min, 3),
               "sync_margins": {"z_side": round(res.z_side, 2), "z_chance": round(res.z_chance, 2),
                                "n_eff": round(res.n_eff, 1)},
               "sync_windows": [{"start_s": round(w.start_s, 3), "end_s": round(w.end_s, 3),
                                 "offset_s": round(w.offset_s, 6), "correlation": round(w.correlation, 4),
                                 "confidence": round(w.confidence, 4),
                                 "residual_ms": round(w.residual_s * 1e3, 3)} for w in res.windows],
               "camera_from_gyro": [[round(float(v), 5) for v in row] for row in res.mixing],
               "focal_px": round(res.focal_px, 1), "sync_window_s": [round(window[0], 3), round(window[1], 3)]}
    reason = (f"auto (gyro: drift {res.drift_ms_per_min:+.1f} ms/min, piecewise linear through {len(res.windows)} "
              f"windows)" if len(res.windows) > 1 else "auto (gyro, one window: drift not measured)")
    times_s = log.series.times_us.astype(np.float64) / 1e6
    moved = np.round(res.video_time(times_s) * 1e6).astype(np.int64)
    return Decided(res.offset_s, reason, details), ControlSeries(moved, log.series.values, log.series.source)


def fuse_gyro(state: PlanState) -> PlanState:
    """``fuse gyro``: with ``--gyro``, the first pass's estimates fused with the gyro
    (:mod:`stabcli.analysis.fusion`): synced, calibrated on the flight and validated, or refused
    with its reason (a warning; the run goes on with the image alone)."""
    from stabcli.analysis.fusion import fuse_measurement, gyro_refusal  # scipy: only with --gyro

    gyro, m = state.gyro, state.measurement
    if gyro is None or m is None or state.decisions.gyro.value.get("used") is not None:
        return state
    offset: float | None = None
    if gyro.kind == "log" and state.log is not None and gyro.path == state.log.path:
        offset = state.decisions.offset.value if state.decisions.offset is not None else 0.0
    fused, run = fuse_measurement(m, gyro, state.config, offset_s=offset)
    report = run.report()
    warnings = state.decisions.warnings if run.used else state.decisions.warnings + (gyro_refusal(run),)
    return replace(state, measurement=fused).decide(gyro=Decided(report, run.reason), warnings=warnings)


def _creation_time_offset(video: Path, log: LogInput) -> Decided[float]:
    """``--controls-offset creation-time``: the MP4's creation_time against the log's absolute start."""
    from stabcli.intention.sync import offset_from_creation_time

    start_ns = log.info.get("start_ns")
    if not start_ns:
        raise ControlLogError(f"{log.path}: --controls-offset creation-time needs a log with an absolute clock "
                              f"(MCAP, a ROS bag, or a flight-controller log with GPS or RTC time); this one has "
                              f"none: give --controls-offset SECONDS or auto")
    tag = creation_time_tag(video)
    if not tag:
        raise VideoError(f"{video}: no creation_time tag; give --controls-offset SECONDS or auto")
    try:
        created = datetime.fromisoformat(tag.replace("Z", "+00:00"))
    except ValueError:
        raise VideoError(f"{video}: unreadable creation_time {tag!r}") from None
    return Decided(offset_from_creation_time(created, int(start_ns)), f"creation-time ({tag})")


def identify(state: PlanState) -> PlanState:
    """``identify``: the model the filter runs: the one ``--model`` names, or (``--model auto``) the
    one identified on this flight's analysis pass, per channel where its fit validates."""
    if state.log is None or not state.method.uses_commands:
        return state.decide(model=Decided(None, NO_MODEL_SOURCE))
    if not state.auto_model:
        return state.decide(model=state.given_model)
    assert state.measurement is not None
    t0 = time.perf_counter()
    track = state.measurement.track
    if state.identifier is not None:
        auto = state.identifier(track, str(state.video), state.channels)
    else:
        from stabcli.intention.auto import self_identify  # scipy.optimize: only when asked for

        auto = self_identify(track, str(state.video), mapping=dict(state.channels) if state.channels else None)
    # The identification's own time: the analysis pass it reads is shared with sync, noise, horizon and
    # the fitted crop (summary timings.analysis_pass_s).
    seconds = time.perf_counter() - t0
    warnings = () if not auto.error else (
        f"--model auto: the flight could not be identified ({auto.error}); every channel ran the no-command filter",)
    model = Decided(auto.model, AUTO_SOURCE if auto.model is not None else AUTO_NONE_SOURCE)
    return replace(state, model_auto_s=seconds).decide(model=model, auto=auto,
                                                        warnings=state.decisions.warnings + warnings)


def _causal_pass(state: PlanState, config: StabilizerConfig, *, record: bool = False, bounds: Bounds | None = None,
                 tuning: FilterTuning[Any] | None = None,
                 keep_history: bool = False) -> tuple[CausalStabilizer, list[FrameResult]]:
    """The causal stabilizer over the analysis pass's estimates, with the commands as a one-pass run
    looks them up: every intended pose depends only on frames ``0..k`` and commands up to ``t_k``."""
    m = state.measurement
    assert m is not None
    width, height, dt_s = state.size()
    stab = CausalStabilizer(config, width, height, dt_s, state.filter_model, m.replay_estimator(),
                            commands=state.controls, bounds=bounds, record=record,
                            model_noise_factor=None if tuning is None else tuning.model_noise_factor,
                            model_jitter_factor=None if tuning is None else tuning.model_jitter_factor,
                            keep_history=keep_history)
    unused = np.zeros((1, 1), dtype=np.uint8)
    results = []
    controls = state.controls
    for r in m.results:
        if controls is not None:
            sample = controls.at(r.timestamp_us)
            cmd, in_log = sample.command.as_array(), sample.in_log
        else:
            cmd, in_log = np.zeros(4), False
        results.append(stab.step(unused, r.timestamp_us, cmd, in_log).result)
    return stab, results


def _first_pass(stab: CausalStabilizer, results: list[FrameResult]) -> FirstPass:
    return FirstPass(tuple(results), np.array([r.intended.as_array() for r in results]), stab.fallback_report())


def tune_noise(state: PlanState) -> PlanState:
    """``tune noise``: the jitter levels (``--noise``) and the model noise (``--model-noise``),
    measured on the first pass when the run has one (:func:`~stabcli.intention.tuning.tune_filter`)."""
    cfg = state.config
    if state.mode == "offline":
        name = state.method.name
        return state.decide(noise=Decided({"mode": cfg.filter.noise, "how": f"not used: the {name} smoother's own"},
                                          "offline method"))
    # A first pass to measure on: the causal mode's, or --model auto's analysis pass.
    first = state.measurement if state.mode == "causal" or state.auto_model else None

    def run_pass(filter_config: Any, record: bool) -> tuple[Any, FirstPass]:
        stab, results = _causal_pass(state, replace(cfg, filter=filter_config), record=record)
        return stab.intention, _first_pass(stab, results)

    tuning = tune_filter(cfg.filter, None if first is None else first.track, state.filter_model is not None,
                         run_pass)
    report = tuning.report()
    return replace(state, tuning=tuning).decide(noise=Decided(report, str(report.get("how", ""))))


def choose_horizon(state: PlanState) -> PlanState:
    """``choose horizon``: level or follow. ``auto`` needs the whole measured roll, so it is decided
    from the causal first pass (whose roll path is then levelled frame by frame, causally); one
    pass follows the roll."""
    f = state.config.filter
    if state.mode == "offline":
        return state.decide(horizon=Decided("method's own", f"the {state.method.name} smoother's path"))
    if state.mode == "stream":
        mode = "level" if f.horizon == "level" else "follow"
        return state.decide(horizon=Decided(mode, "set" if f.horizon != "auto" else
                                            "auto in one pass: the roll is followed"))
    tuning = state.tuning
    assert tuning is not None
    first = tuning.first_pass if tuning.first_pass is not None and not tuning.changed else None
    if first is None:
        # With the chosen model noise (or without a model: the pass tuning did not need).
        stab, results = _causal_pass(state, replace(state.config, filter=tuning.config), tuning=tuning)
        first = _first_pass(stab, results)
    poses, valid, time_s = _path_of(first.results)
    mode, reason = horizon_mode(poses[:, 0], valid, time_s, tuning.config, commanded="angle" in tuning.commanded,
                                noise_sd_rad=_angle_noise(state.measurement))
    if mode == "level" and f.horizon == "auto":
        restart = np.array([r.status is Status.CUT for r in first.results], dtype=bool)
        intended = first.intended.copy()
        intended[:, 0] = level_horizon(poses[:, 0], valid, time_s, restart, tuning.config)
        first = replace(first, intended=intended)
    return replace(state, first_pass=first).decide(horizon=Decided(mode, reason))


def _angle_noise(m: Measurement | None) -> float:
    """The estimator's per-frame noise of the angle (rad) from the noise probes (0 with too few of them)."""
    if m is None:
        return 0.0
    d = np.array([e.probe[0] for e in m.estimates if e.probe is not None], dtype=np.float64)
    return float(np.sqrt(np.mean(d**2) / 2.0)) if len(d) >= MIN_PROBES else 0.0


def _path_of(results: tuple[FrameResult, ...]) -> tuple[FloatArray, NDArray[np.bool_], FloatArray]:
    poses = np.array([r.accumulated.as_array() for r in results])
    valid = np.array([not r.status.failed for r in results], dtype=bool)
    time_s = np.array([r.timestamp_us for r in results], dtype=np.float64) / 1e6
    return poses, valid, time_s


def weigh_shake(state: PlanState) -> PlanState:
    """``weigh shake``: per channel, how much of the correction to apply: the share of the measured
    shake that is not the estimator's own noise (:func:`~stabcli.intention.noise.shake_gains`).
    Where the shake is below what the estimator can measure (a gimbal, in-camera stabilisation, a
    tripod), less is corrected, so the output is never less stable than the input. Needs the
    first pass: one pass corrects all."""
    m = state.measurement
    if state.mode == "stream" or m is None:
        return state.decide(shake=Decided({}, "one pass: full corrections (no first pass to measure the "
                                              "estimator's noise on)"))
    probes = np.array([e.probe for e in m.estimates if e.probe is not None], dtype=np.float64).reshape(-1, 4)
    # The causal first pass's intended path: its lag (the offline methods' path is made in fit crop; the
    # look-ahead's has no lag to weigh).
    first = state.first_pass if state.mode == "causal" and not state.config.filter.looks_ahead else None
    if first is not None and len(first.results) == m.track.n_frames:
        gains, report = shake_gains(m.track, probes, first.intended)
    else:
        gains, report = shake_gains(m.track, probes)
    return state.decide(shake=Decided(gains, str(report["how"]), report))


def _weighed(intended: FloatArray, poses: FloatArray, gains: Mapping[str, float]) -> FloatArray:
    """The intended path with each channel's correction scaled by its gain: ``M + g (N - M)``."""
    if not gains or all(g == 1.0 for g in gains.values()):
        return intended
    out = np.array(intended, dtype=np.float64, copy=True)
    for ch, g in gains.items():
        i = POSE_COLUMN[ch]
        out[:, i] = poses[:, i] + g * (intended[:, i] - poses[:, i])
    return out


def fit_crop(state: PlanState) -> PlanState:
    """``fit crop``: the correction bounds and the fixed zoom.

    One pass: the budget and the zoom that hides it. Two passes: bounded
    corrections of the whole path (:func:`~stabcli.compensation.crop.corrections_of`:
    by the budget, or with ``--crop fit`` by the bounds this video needs and the
    largest zoom any frame's correction needs); with ``--window project`` the
    causal filter runs again inside the window the jitter needs, so it
    follows the pilot's motion there instead of spending crop on it.
    """
    cfg, comp = state.config, state.config.compensation
    width, height, _ = state.size()
    level = state.decisions.horizon.value == "level"
    if state.mode == "stream":
        bounds = Bounds.from_config(comp, width, height, level=level)
        zoom = crop_zoom(bounds, width, height) if comp.border == "crop" else 1.0
        return state.decide(bounds=Decided(bounds, "the crop budget"),
                            zoom=Decided(zoom, "the zoom that hides the whole budget" if comp.border == "crop"
                                         else f"none (border {comp.border})"))
    if state.mode == "offline":
        assert state.measurement is not None and state.smoother is not None
        track = state.measurement.track
        intended = _weighed(state.smoother.smooth(track), track.poses, state.decisions.shake.value)
        corr = corrections_of(track.poses, intended, track.valid, cfg, width, height)
        state = replace(state, first_pass=FirstPass(state.measurement.results, intended, {}), corrections=corr)
        return state.decide(bounds=Decided(corr.bounds, _bounds_reason(cfg)), zoom=Decided(corr.zoom, _zoom_reason(cfg)))
    tuning = state.tuning
    first = state.first_pass
    assert first is not None and tuning is not None
    tuned = replace(cfg, filter=tuning.config)
    poses, valid, time_s = _path_of(first.results)
    gains = state.decisions.shake.value
    budget = Bounds.from_config(comp, width, height, level=level)
    if cfg.filter.looks_ahead:
        first = _looked_ahead(state, tuned, tuning)
        first = replace(first, intended=_weighed(first.intended, poses, gains))
        corr = corrections_of(poses, first.intended, valid, tuned, width, height, bounds=budget)
        reason = _zoom_reason(cfg)
        if comp.fitted and comp.zoom_window_s > 0:
            corr = dynamic_zooms(corr, time_s, comp.zoom_window_s, width, height)
            if corr.zooms is not None:
                reason = (f"dynamic (--zoom-window {comp.zoom_window_s:g}): per frame the largest any frame "
                          f"within {comp.zoom_window_s / 2:g} s needs, eased; the largest is shown")
        state = replace(state, first_pass=first, corrections=corr)
        return state.decide(bounds=Decided(corr.bounds, _bounds_reason(cfg)), zoom=Decided(corr.zoom, reason))
    first = replace(first, intended=_weighed(first.intended, poses, gains))
    corr = corrections_of(poses, first.intended, valid, tuned, width, height, bounds=budget)
    if comp.project and comp.fitted:
        window = tighter(corr.bounds, jitter_bounds(poses, valid, time_s, corr.bounds, comp.fit_percentile))
        if level:
            # A level horizon is meant to correct the slow roll too, not only its shake.
            window = replace(window, angle_rad=corr.bounds.angle_rad)
        horizon = cast("HorizonMode", state.decisions.horizon.value)
        inside = replace(tuned, filter=replace(tuned.filter, horizon=horizon))
        stab, results = _causal_pass(state, inside, bounds=window, tuning=tuning)
        first = _first_pass(stab, results)
        first = replace(first, intended=_weighed(first.intended, poses, gains))
        fixed = replace(tuned, compensation=replace(comp, crop="fixed"))
        corr = corrections_of(poses, first.intended, valid, fixed, width, height, bounds=window, fit_zoom=True)
    state = replace(state, first_pass=first, corrections=corr)
    return state.decide(bounds=Decided(corr.bounds, _bounds_reason(cfg)), zoom=Decided(corr.zoom, _zoom_reason(cfg)))


def _looked_ahead(state: PlanState, tuned: StabilizerConfig, tuning: FilterTuning[Any]) -> FirstPass:
    """The causal filter over the whole video with the horizon decided, then smoothed with
    ``--lookahead`` of the frames that follow (:mod:`stabcli.intention.lookahead`). The crop window
    only bounds the output: the smoother sees the whole path, so there is no lag to keep inside it."""
    horizon = cast("HorizonMode", state.decisions.horizon.value)
    run = replace(tuned, filter=replace(tuned.filter, horizon=horizon),
                  compensation=replace(tuned.compensation, project=False))
    stab, results = _causal_pass(state, run, tuning=tuning, keep_history=True)
    histories = stab.intention.histories
    assert histories is not None
    width, height, dt_s = state.size()
    lag = lag_frames(tuned.filter.lookahead, 1.0 / dt_s if dt_s > 0 else 30.0)
    intended = blended_path(histories, [r.control_weight for r in results], CHANNEL_NAMES, lag)
    return FirstPass(tuple(results), intended, stab.fallback_report())


def _bounds_reason(cfg: StabilizerConfig) -> str:
    comp = cfg.compensation
    if not comp.fitted:
        return "the crop budget"
    return (f"fitted: the {comp.fit_percentile:g} percentile of the corrections within the budget"
            + (", then the window the shake needs (--window project)" if comp.project else ""))


def _zoom_reason(cfg: StabilizerConfig) -> str:
    comp = cfg.compensation
    if comp.border != "crop":
        return f"none (border {comp.border})"
    return "the largest any frame's correction needs" if comp.fitted else "the zoom that hides the bounds"


def replay(state: PlanState) -> PlanState:
    """``replay``: what the encoding loop steps through: the causal stabilizer (one pass, over the
    analysis pass's estimates when there is one) or the first pass's outputs."""
    if state.mode != "stream":
        first, corr = state.first_pass, state.corrections
        assert first is not None and corr is not None and state.measurement is not None
        width, height, _ = state.size()
        stepper = Replay(first.results, first.intended, corr, width, height, first.fallback,
                         keep_weights=state.mode == "causal")
        return replace(state, stepper=stepper, decisions=replace(
            state.decisions, analysis_scale=state.measurement.analysis_scale))
    width, height, dt_s = state.size()
    tuning = state.tuning
    assert tuning is not None and state.decisions.bounds is not None
    cfg = replace(state.config, filter=tuning.config)
    estimator = None if state.measurement is None else state.measurement.replay_estimator()
    stab = CausalStabilizer(cfg, width, height, dt_s, state.filter_model, estimator, commands=state.controls,
                            bounds=state.decisions.bounds.value, zoom=state.decisions.zoom.value,
                            model_noise_factor=tuning.model_noise_factor,
                            model_jitter_factor=tuning.model_jitter_factor)
    return replace(state, stepper=stab, decisions=replace(state.decisions, analysis_scale=stab.analysis_scale))


@dataclass(frozen=True)
class Step:
    """One named step of the plan."""

    name: str
    run: Callable[[PlanState], PlanState]


#: Before the outputs are checked: the log and the model (inputs; their errors come first).
PREPARE_STEPS: tuple[Step, ...] = (Step("measure", measure), Step("sync", sync), Step("fuse gyro", fuse_gyro),
                                   Step("identify", identify))
#: Inside the output folder's lock, once the frame size is known.
RUN_STEPS: tuple[Step, ...] = (Step("measure", measure), Step("tune noise", tune_noise),
                               Step("choose horizon", choose_horizon), Step("weigh shake", weigh_shake),
                               Step("fit crop", fit_crop), Step("replay", replay))
#: The plan, in order (``measure`` runs in the stage whose steps first need it).
STEPS: tuple[str, ...] = ("measure", "sync", "fuse gyro", "identify", "tune noise", "choose horizon", "weigh shake", "fit crop",
                          "replay")


def run_steps(state: PlanState, steps: tuple[Step, ...]) -> PlanState:
    """Run ``steps`` in order, each on the state the one before returned."""
    for step in steps:
        state = step.run(state)
    return state


def prepare(state: PlanState) -> PlanState:
    """The plan's first stage (:data:`PREPARE_STEPS`): the log aligned and the model decided."""
    return run_steps(state, PREPARE_STEPS)


def finish(state: PlanState, width: int, height: int, nominal_dt_s: float) -> tuple[RunDecisions, FrameStepper]:
    """The plan's second stage (:data:`RUN_STEPS`) for a video of that frame size: the decisions and the stepper."""
    state = run_steps(replace(state, frame=(width, height, nominal_dt_s)), RUN_STEPS)
    assert state.stepper is not None
    return state.decisions, state.stepper


def causal_plan(config: StabilizerConfig, method: MethodSpec, measurement: Measurement,
                model: VehicleModel | None = None, controls: ControlSeries | None = None,
                video: Path | None = None) -> tuple[RunDecisions, Replay]:
    """The causal filter's first pass over ``measurement``, its crop and its replay, as a
    ``--crop fit`` run makes them (``compare`` and the tests use it with any crop)."""
    track = measurement.track
    state = PlanState(video or Path(), config, method, two_pass=True, controls=controls,
                      measurement=measurement if controls is None else measurement.with_controls(controls),
                      decisions=RunDecisions(model=Decided(model, "given")))
    decisions, stepper = finish(state, track.width, track.height, measurement.nominal_dt_s)
    assert isinstance(stepper, Replay)
    return decisions, stepper
