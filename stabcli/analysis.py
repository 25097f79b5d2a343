"""The analysis pass: a video's camera path measured once, the way ``stabilize`` measures it.

:func:`measure_motion` runs the causal pipeline without commands over a whole
video and returns the measured path as a :class:`~stabcli.types.MotionTrack`
(with the commands at each frame's time and the raw log samples when a log is
given, and KLT feature tracks when asked for). ``identify``, the automatic
time sync, ``compare`` and the offline smoothing methods all use it, so they
see exactly the motion ``stabilize`` sees.

:class:`OfflinePlan` is the first pass of a two-pass (offline) method: it
measures the path, smooths it with the method, bounds the corrections and
then replays them frame by frame with the interface of
:class:`~stabcli.stabilizer.CausalStabilizer`, so the encoding loop is the same
for every method.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from stabcli.compensation.warping import (
    Bounds,
    bounded_corrections,
    crop_zoom,
    fitted_bounds,
    needed_zoom,
    output_matrix,
)
from stabcli.config import HorizonMode, StabilizerConfig
from stabcli.errors import ConfigError, InputError
from stabcli.geometry import Similarity
from stabcli.intention.horizon import horizon_mode, level_horizon
from stabcli.intention.noise import HIGH_PASS_S, choose_model_noise, choose_noise, gaussian_smooth
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.logs.series import ControlSeries
from stabcli.io.video import VideoReader
from stabcli.motion.estimation import MotionEstimator
from stabcli.smoothers.base import Smoother
from stabcli.stabilizer import CausalStabilizer, RecordingEstimator, ReplayEstimator, StepOutput
from stabcli.types import BoolArray, FloatArray, FrameResult, MotionEstimate, MotionTrack, Status

ProgressCallback = Callable[[int], None]


@dataclass(frozen=True)
class Measurement:
    """What one analysis pass gives.

    Attributes
    ----------
    track : MotionTrack
        The measured path (and commands, log samples, feature tracks).
    results : tuple of FrameResult
        The no-input pipeline's record of every frame (status, estimate, poses).
    zoom : float
        The crop zoom of the pipeline's compensation settings.
    analysis_scale : float
        Scale of the frames the features were computed on.
    seconds : float
        Wall time of the pass (decode and estimation; feature tracks excluded).
    estimates : tuple of MotionEstimate
        What the motion estimator returned for each frame, as it returned it
        (a :class:`~stabcli.stabilizer.ReplayEstimator` replays them: the
        causal filter of ``--model auto`` runs on them without estimating the
        motion again).
    nominal_dt_s : float
        The video's nominal frame interval.
    """

    track: MotionTrack
    results: tuple[FrameResult, ...]
    zoom: float
    analysis_scale: float
    seconds: float
    estimates: tuple[MotionEstimate, ...] = ()
    nominal_dt_s: float = 0.0

    def replay_estimator(self) -> ReplayEstimator:
        """A phase 1 that hands out this pass's estimates again, frame by frame."""
        return ReplayEstimator(self.estimates, self.analysis_scale)

    def with_controls(self, controls: ControlSeries) -> Measurement:
        """The same measurement with the commands of ``controls`` (e.g. after a time shift)."""
        t_us = np.array([r.timestamp_us for r in self.results], dtype=np.int64)
        commands, _ = controls.values_at(t_us)
        track = replace(self.track, commands=commands, log_times_s=controls.times_us / 1e6,
                        log_commands=np.asarray(controls.values, dtype=np.float64))
        return replace(self, track=track)


def measure_motion(
    video: Path,
    config: StabilizerConfig | None = None,
    *,
    controls: ControlSeries | None = None,
    with_tracks: bool = False,
    progress: ProgressCallback | None = None,
) -> Measurement:
    """Measure the camera path of ``video`` with the estimator and accumulation of ``stabilize``.

    Parameters
    ----------
    config : StabilizerConfig, optional
        Estimation and compensation settings (its filter is not used for the
        path; commands never are).
    controls : ControlSeries, optional
        When given, the track carries the commands held at each frame's time
        and the log's own samples (for identification and time sync).
    with_tracks : bool
        Also follow KLT feature tracks (the ``subspace`` method needs them);
        keeps every grey frame in memory.
    progress : callable, optional
        Called with 1 after each frame.

    Raises
    ------
    InputError
        When no frame can be decoded.
    """
    cfg = replace(config or StabilizerConfig(), use_controls=False)
    t0 = time.perf_counter()
    times_us: list[int] = []
    results: list[FrameResult] = []
    greys: list[NDArray[np.uint8]] = []
    with VideoReader(video) as reader:
        info = reader.info
        recorder = RecordingEstimator(MotionEstimator(cfg.estimation, info.out_width, info.out_height))
        stab = CausalStabilizer(cfg, info.out_width, info.out_height, info.nominal_dt_s, None, recorder)
        for frame in reader.frames():
            results.append(stab.step(frame.planes[0], frame.timestamp_us).result)
            times_us.append(frame.timestamp_us)
            if with_tracks:
                greys.append(frame.planes[0].copy())
            if progress is not None:
                progress(1)
    seconds = time.perf_counter() - t0
    if not results:
        raise InputError(f"{video}: no video frames could be decoded")
    t_us = np.array(times_us, dtype=np.int64)
    commands = log_times_s = log_commands = None
    if controls is not None:
        commands, _ = controls.values_at(t_us)
        log_times_s = controls.times_us / 1e6
        log_commands = np.asarray(controls.values, dtype=np.float64)
    track = MotionTrack(
        time_s=t_us / 1e6,
        poses=np.array([r.accumulated.as_array() for r in results]),
        valid=np.array([not r.status.failed for r in results], dtype=bool),
        commands=commands,
        width=info.out_width,
        height=info.out_height,
        tracks=_tracks(greys) if greys else None,
        log_times_s=log_times_s,
        log_commands=log_commands,
    )
    return Measurement(track, tuple(results), stab.zoom, stab.analysis_scale, seconds, tuple(recorder.estimates),
                       info.nominal_dt_s)


def _tracks(greys: list[NDArray[np.uint8]]) -> NDArray[np.float32]:
    from stabcli.smoothers.subspace import track_features  # scipy.linalg: only for the subspace method

    return track_features(iter(greys))


def with_command(out: StepOutput, command: NDArray[np.float64] | None, in_log: bool) -> StepOutput:
    """``out`` with the command actually looked up for the frame (recorded, not used)."""
    cmd = np.zeros(4) if command is None else np.asarray(command, dtype=np.float64)
    return StepOutput(replace(out.result, command=cmd.copy(), command_in_log=in_log), out.matrix)


@dataclass(frozen=True)
class Corrections:
    """The corrections of a whole intended path, as ``stabilize`` applies them.

    Attributes
    ----------
    values : array, shape (n, 4)
        Bounded corrections ``C_k = N_k^{-1} M_k``.
    limited : array of bool, shape (n,)
        Where the bounds limited the correction.
    bounds : Bounds
        The bounds used: the crop budget, or with a fitted crop the bounds this
        video needs (:func:`~stabcli.compensation.warping.fitted_bounds`).
    zoom : float
        The fixed crop zoom: with a fitted crop the largest any frame's own correction needs
        (:func:`~stabcli.compensation.warping.needed_zoom`; the corrections are known), else
        the one that hides every correction within the bounds; 1 without ``border=crop``.
    """

    values: FloatArray
    limited: BoolArray
    bounds: Bounds
    zoom: float


def corrections_of(poses: FloatArray, intended: FloatArray, valid: BoolArray, config: StabilizerConfig,
                   width: int, height: int, bounds: Bounds | None = None,
                   fit_zoom: bool | None = None) -> Corrections:
    """Bound the corrections of an intended path by the budget, or by bounds fitted to them.

    With a fitted crop (``config.compensation.fitted``) each bound is the
    ``fit_percentile`` of its correction's magnitude over the measured frames,
    never beyond the budget (``bounds``, if given, is that budget). The zoom
    (``fit_zoom``, default: with a fitted crop) is the largest that any frame's own
    bounded correction needs: no frame shows a border, and the extremes of the
    four bounds, which rarely meet in one frame, do not set it together.
    Otherwise it is the zoom that hides every correction within the bounds.
    """
    comp = config.compensation
    if bounds is None:
        bounds = Bounds.from_config(comp, width, height)
    if comp.fitted:
        raw, _ = bounded_corrections(poses, intended, None, width, height)
        bounds = fitted_bounds(raw[np.asarray(valid, dtype=bool)], bounds, comp.fit_percentile)
    values, limited = bounded_corrections(poses, intended, bounds, width, height)
    zoom = crop_zoom(bounds, width, height) if comp.border == "crop" else 1.0
    if comp.border == "crop" and (comp.fitted if fit_zoom is None else fit_zoom) and len(values):
        # Every correction lies within the bounds, so the box's zoom covers it; a frame
        # whose need is not finite (a degenerate correction) leaves the zoom to the box.
        need = needed_zoom(values, width, height)
        if np.all(np.isfinite(need)):
            zoom = min(float(np.max(need)), zoom)
    return Corrections(values, limited, bounds, zoom)


def jitter_bounds(poses: FloatArray, valid: BoolArray, time_s: FloatArray, budget: Bounds,
                  percentile: float) -> Bounds:
    """The crop window the jitter needs: per parameter the ``percentile`` of the measured path's
    high-pass residual over the valid frames, within ``budget``.

    The residual is the path minus its zero-phase Gaussian smoothing over
    :data:`~stabcli.intention.noise.HIGH_PASS_S` (the shake, as ``--noise auto``
    measures it): what a smoother without lag would correct. A causal filter
    also lags the pilot's motion; kept inside this window (``--window project``)
    it follows that motion there instead of spending crop on it.
    """
    ok = np.asarray(valid, dtype=bool)
    t = np.asarray(time_s, dtype=np.float64)
    if ok.sum() < 2 or len(t) < 2:
        return budget
    dt = float(np.median(np.diff(t)))
    sigma = HIGH_PASS_S / dt if dt > 0 else HIGH_PASS_S * 30.0
    p = np.asarray(poses, dtype=np.float64)
    residual = np.column_stack([p[:, i] - gaussian_smooth(p[:, i], sigma) for i in range(p.shape[1])])
    return fitted_bounds(residual[ok], budget, percentile)


def tighter(a: Bounds, b: Bounds) -> Bounds:
    """Per parameter the smaller of two windows (``a``'s knee)."""
    return Bounds(min(a.shift_x_px, b.shift_x_px), min(a.shift_y_px, b.shift_y_px), min(a.angle_rad, b.angle_rad),
                  min(a.log_scale, b.log_scale), a.knee)


class _Replay:
    """Precomputed outputs handed out frame by frame with the interface of :class:`CausalStabilizer`."""

    zoom: float
    analysis_scale: float
    model: VehicleModel | None
    horizon: str
    horizon_reason: str
    _outputs: list[StepOutput]
    _k: int

    def _replay(self, results: tuple[FrameResult, ...], intended: FloatArray, corr: Corrections, width: int,
                height: int, keep_weights: bool) -> None:
        self.zoom = corr.zoom
        self._outputs = [
            StepOutput(
                replace(r, intended=Similarity.from_array(it), correction=Similarity.from_array(c),
                        control_weight=r.control_weight if keep_weights else {}, bounded=bool(b)),
                output_matrix(Similarity.from_array(c), width, height, corr.zoom),
            )
            for r, it, c, b in zip(results, intended, corr.values, corr.limited)
        ]
        self._k = 0

    @property
    def outputs(self) -> tuple[StepOutput, ...]:
        """Every frame's precomputed output, in order (what :meth:`step` hands out)."""
        return tuple(self._outputs)

    def step(self, grey: NDArray[np.uint8], timestamp_us: int, command: NDArray[np.float64] | None = None,
             command_in_log: bool = True) -> StepOutput:
        """The precomputed output of the next frame (``grey`` is not looked at again)."""
        if self._k >= len(self._outputs):
            raise InputError("the video decoded differently on the second pass")
        out = self._outputs[self._k]
        self._k += 1
        return with_command(out, command, command_in_log)


def model_noise_of(measurement: Measurement, config: StabilizerConfig, model: VehicleModel | None,
                   controls: ControlSeries | None) -> tuple[dict[str, float], dict[str, float], dict[str, Any] | None]:
    """``--model-noise auto`` for a one-pass run that has an analysis pass (``--crop fixed`` with
    ``--model auto``): the causal filter replayed over it once, recording, then
    :func:`~stabcli.intention.noise.choose_model_noise`. The model noise and jitter factors per
    channel and the report (None: no commanded channel, nothing to choose)."""
    if not config.use_controls or model is None:
        return {}, {}, None
    record = config.filter.model_noise == "auto"
    stab = CausalStabilizer(config, measurement.track.width, measurement.track.height, measurement.nominal_dt_s,
                            model, measurement.replay_estimator(), commands=controls, record=record)
    if not stab.intention.filters_model:
        return {}, {}, None
    if record:
        unused = np.zeros((1, 1), dtype=np.uint8)
        for r in measurement.results:
            if controls is not None:
                sample = controls.at(r.timestamp_us)
                stab.step(unused, r.timestamp_us, sample.command.as_array(), sample.in_log)
            else:
                stab.step(unused, r.timestamp_us, np.zeros(4), False)
    return choose_model_noise(stab.intention, config.filter.model_noise if record else "fixed")


class CausalPlan(_Replay):
    """The causal stabilizer over the whole video, then its corrections bounded by a fitted crop.

    Pass 1 (the constructor) runs :class:`CausalStabilizer` with the commands
    exactly as a one-pass run would: every intended pose depends only on frames
    ``0..k`` and commands up to ``t_k``. Only the crop (the bounds and the zoom)
    uses the whole video (:func:`corrections_of`). Pass 2 replays the outputs.

    Parameters
    ----------
    video : Path
    config : StabilizerConfig
    model : VehicleModel or None
        The command model (None, or ``config.use_controls`` False: the no-input filter).
    controls : ControlSeries, optional
    measurement : Measurement, optional
        An analysis pass over this video with the same estimation settings:
        pass 1 then replays its motion estimates into the filter
        (:class:`~stabcli.stabilizer.ReplayEstimator`) instead of decoding and
        estimating again. The intended path is the same either way. With
        ``noise="auto"`` (the default) pass 1 is always such an analysis pass
        (made here when not given), and the filter's jitter levels are
        measured on its path (:func:`~stabcli.intention.noise.choose_noise`).
    """

    def __init__(self, video: Path, config: StabilizerConfig, model: VehicleModel | None,
                 controls: ControlSeries | None = None, progress: ProgressCallback | None = None,
                 measurement: Measurement | None = None) -> None:
        results: list[FrameResult] = []

        def run(stab: CausalStabilizer, frames: Iterable[tuple[NDArray[np.uint8], int]],
                progress: ProgressCallback | None) -> None:
            for grey, t_us in frames:
                if controls is not None:
                    sample = controls.at(t_us)
                    cmd, in_log = sample.command.as_array(), sample.in_log
                else:
                    cmd, in_log = np.zeros(4), False
                results.append(stab.step(grey, t_us, cmd, in_log).result)
                if progress is not None:
                    progress(1)

        replay_progress = progress
        if measurement is None and config.filter.noise == "auto":
            measurement = measure_motion(video, config, progress=progress)
            replay_progress = None  # one pass over the video, counted by the analysis
        filter_config, self.noise = choose_noise(config.filter, None if measurement is None else measurement.track)
        config = replace(config, filter=filter_config)
        # --model-noise auto: the first pass also records what the commanded filters are given.
        record = config.use_controls and model is not None and config.filter.model_noise == "auto"
        if measurement is not None:
            width, height = measurement.track.width, measurement.track.height
            dt_s = measurement.nominal_dt_s
            stab = CausalStabilizer(config, width, height, dt_s, model, measurement.replay_estimator(),
                                    commands=controls, record=record)
            unused = np.zeros((1, 1), dtype=np.uint8)
            run(stab, ((unused, r.timestamp_us) for r in measurement.results), replay_progress)
            estimates: list[MotionEstimate] = list(measurement.estimates)
        else:
            with VideoReader(video) as reader:
                info = reader.info
                width, height = info.out_width, info.out_height
                dt_s = info.nominal_dt_s
                recorder = RecordingEstimator(MotionEstimator(config.estimation, width, height))
                stab = CausalStabilizer(config, width, height, dt_s, model, recorder, commands=controls,
                                        record=record)
                run(stab, ((frame.planes[0], frame.timestamp_us) for frame in reader.frames()), progress)
            estimates = recorder.estimates
        if not results:
            raise InputError(f"{video}: no video frames could be decoded")
        stamps = [r.timestamp_us for r in results]
        factors: dict[str, float] = {}
        jitter_factors: dict[str, float] = {}
        if stab.intention.filters_model:
            factors, jitter_factors, report = choose_model_noise(stab.intention,
                                                                 config.filter.model_noise if record else "fixed")
            self.noise = {**self.noise, "model_noise": report}
        if any(f != 1.0 for f in (*factors.values(), *jitter_factors.values())):
            # Pass 1 again with the chosen model noise (the crop is fitted to its path).
            results.clear()
            stab = CausalStabilizer(config, width, height, dt_s, model, ReplayEstimator(estimates, stab.analysis_scale),
                                    commands=controls, model_noise_factor=factors,
                                    model_jitter_factor=jitter_factors)
            run(stab, ((np.zeros((1, 1), dtype=np.uint8), t_us) for t_us in stamps), None)
        poses = np.array([r.accumulated.as_array() for r in results])
        intended = np.array([r.intended.as_array() for r in results])
        valid = np.array([not r.status.failed for r in results], dtype=bool)
        time_s = np.array([r.timestamp_us for r in results], dtype=np.float64) / 1e6
        # The horizon: only the choice of its model uses the whole video; the
        # level filter itself runs frame by frame like the streaming one.
        self.horizon, self.horizon_reason = horizon_mode(poses[:, 0], valid, time_s, config.filter,
                                                         commanded="angle" in stab.intention.filters_model)
        if self.horizon == "level" and config.filter.horizon == "auto":
            restart = np.array([r.status is Status.CUT for r in results], dtype=bool)
            intended[:, 0] = level_horizon(poses[:, 0], valid, time_s, restart, config.filter)
        budget = Bounds.from_config(config.compensation, width, height, level=self.horizon == "level")
        corr = corrections_of(poses, intended, valid, config, width, height, bounds=budget)
        if config.compensation.project and config.compensation.fitted:
            # The filter again, now kept inside the window the jitter needs (not clamped after it).
            window = tighter(corr.bounds, jitter_bounds(poses, valid, time_s, corr.bounds,
                                                        config.compensation.fit_percentile))
            if self.horizon == "level":
                # A level horizon is meant to correct the slow roll too, not only its shake.
                window = replace(window, angle_rad=corr.bounds.angle_rad)
            results.clear()
            horizon = cast("HorizonMode", self.horizon)  # "level" or "follow", as chosen above
            inside = replace(config, filter=replace(config.filter, horizon=horizon))
            again = CausalStabilizer(inside, width, height, dt_s, model, ReplayEstimator(estimates, stab.analysis_scale),
                                     noise=stab.noise, commands=controls, bounds=window, model_noise_factor=factors,
                                     model_jitter_factor=jitter_factors)
            unused = np.zeros((1, 1), dtype=np.uint8)
            run(again, ((unused, t_us) for t_us in stamps), None)
            intended = np.array([r.intended.as_array() for r in results])
            fixed = replace(config, compensation=replace(config.compensation, crop="fixed"))
            corr = corrections_of(poses, intended, valid, fixed, width, height, bounds=window, fit_zoom=True)
            stab = again
        self.bounds = corr.bounds
        self.analysis_scale = stab.analysis_scale
        self.model = stab.model
        self._report = stab.fallback_report()
        self._replay(tuple(results), intended, corr, width, height, keep_weights=True)

    def fallback_report(self) -> dict[str, dict[str, Any]]:
        """The command model's fallback report of pass 1 (the same as a one-pass run's)."""
        return self._report


class OfflinePlan(_Replay):
    """A two-pass method's corrections, replayed with the interface of :class:`CausalStabilizer`.

    Pass 1 (the constructor) measures the motion with :func:`measure_motion`,
    turns the whole path into the intended path with ``smoother`` and bounds
    the corrections ``C_k = N_k^{-1} M_k`` (:func:`corrections_of`: by the crop
    budget, or a crop fitted to them). Pass 2 (the normal encoding loop) calls
    :meth:`step` frame by frame and gets the precomputed outputs.

    Parameters
    ----------
    video : Path
    smoother : Smoother
        Any registered method (:mod:`stabcli.smoothers.registry`).
    config : StabilizerConfig
        Estimation and compensation settings.
    controls : ControlSeries, optional
        Commands, for methods that need them.
    """

    def __init__(self, video: Path, smoother: Smoother, config: StabilizerConfig,
                 controls: ControlSeries | None = None, progress: ProgressCallback | None = None) -> None:
        if smoother.needs_commands and controls is None:
            raise ConfigError(f"method {smoother.name} needs --controls")
        m = measure_motion(video, config, controls=controls, with_tracks=smoother.needs_tracks, progress=progress)
        track = m.track
        intended = smoother.smooth(track)
        corr = corrections_of(track.poses, intended, track.valid, config, track.width, track.height)
        self.bounds = corr.bounds
        self.analysis_scale = m.analysis_scale
        #: Offline methods use no vehicle model.
        self.model = None
        self.horizon, self.horizon_reason = "method's own", f"the {smoother.name} smoother's path"
        self.noise = {"mode": config.filter.noise, "how": f"not used: the {smoother.name} smoother's own"}
        self.latency_frames = smoother.latency_at(track.fps)
        self.causal = smoother.causal
        self._replay(m.results, intended, corr, track.width, track.height, keep_weights=False)

    def fallback_report(self) -> dict[str, dict[str, Any]]:
        """No command model, no fallback: an empty report."""
        return {}
