"""Files in, files out: one stabilization job, and a batch of them.

This is where the pipeline meets the file system. :func:`prepare_job` turns
one input and the run's settings into a :class:`StabilizeJob` (its control
log read and synchronised, its model chosen); :func:`stabilize_file` opens the
video, streams frames through :class:`~stabcli.stabilizer.CausalStabilizer`
(or replays an :class:`~stabcli.analysis.OfflinePlan`), writes the stabilized
video, the side-by-side comparison, the params CSV and the summary JSON, each
under a temporary name in the output folder, and renames them all only when
everything succeeded. :func:`stabilize_many` runs inputs in worker processes.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import logging
import math
import os
import platform
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol, cast

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from stabcli import __version__
from stabcli.analysis import CausalPlan, Measurement, OfflinePlan, measure_motion, model_noise_of
from stabcli.compensation.compositing import side_by_side_planes, side_by_side_size
from stabcli.compensation.warping import Bounds, warp_yuv420
from stabcli.config import AUTO_MODEL, EncoderConfig, StabilizerConfig
from stabcli.errors import (
    ConfigError,
    ControlLogError,
    InputError,
    OutputError,
    OverwriteError,
    StabcliError,
    Terminated,
    VideoError,
)
from stabcli.intention.model_choice import ModelChoice, ModelSpec, model_file, resolve_model
from stabcli.intention.noise import choose_noise
from stabcli.intention.vehicle import VehicleModel
from stabcli.io.files import (
    clean_stale_temporaries,
    describe_os_error,
    folder_lock,
    publish,
    same_file,
    temporary_path,
)
from stabcli.io.logs.reader import read_controls
from stabcli.io.logs.series import ControlSeries
from stabcli.io.records import ParamsWriter, read_params_csv, read_params_poses
from stabcli.io.video import (
    THREADS,
    DecodedFrame,
    EncodeThread,
    VideoInfo,
    VideoReader,
    VideoWriter,
    copy_packet,
    creation_time_tag,
    prefetched,
    set_thread_budget,
)
from stabcli.smoothers.registry import STREAMING_METHODS, build_smoother
from stabcli.stabilizer import CausalStabilizer, StepOutput
from stabcli.types import MotionTrack, Planes, Status

if TYPE_CHECKING:
    from stabcli.intention.auto import AutoModel

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int], None]
OffsetSpec = float | Literal["auto", "creation-time"]


@dataclass(frozen=True)
class OutputPaths:
    """Final output names for one input (``<stem>.*`` in the output folder)."""

    stabilized: Path
    side_by_side: Path
    params: Path
    summary: Path
    plot: Path

    @classmethod
    def for_input(cls, video: Path, output_dir: Path) -> OutputPaths:
        stem = video.stem
        return cls(
            output_dir / f"{stem}.stabilized.mp4",
            output_dir / f"{stem}.side_by_side.mp4",
            output_dir / f"{stem}.params.csv",
            output_dir / f"{stem}.summary.json",
            output_dir / f"{stem}.paths.png",
        )

    def all(self) -> list[Path]:
        return [self.stabilized, self.side_by_side, self.params, self.summary, self.plot]

    def written(self, side_by_side: bool, plot: bool = False) -> list[Path]:
        """The outputs a run writes (the summary last)."""
        return [self.stabilized, *([self.side_by_side] if side_by_side else []), self.params,
                *([self.plot] if plot else []), self.summary]


@dataclass(frozen=True)
class ControlsOptions:
    """Where an input's control log is and how to read and align it.

    Attributes
    ----------
    path : Path or None
        One log for one video (``--controls``).
    pattern : str or None
        The log of each input from its name (``--controls-pattern``).
    offset : float or "auto" or "creation-time"
        Seconds added to the log's times, or how to find them.
    sync_window_s : float
        With ``offset="auto"``: offsets searched within +- this.
    topic, mapping : str, str or None
        MCAP/bag topic and the ``--map`` spec.
    """

    path: Path | None = None
    pattern: str | None = None
    offset: OffsetSpec = 0.0
    sync_window_s: float = 10.0
    topic: str = "/cmd_vel"
    mapping: str | None = None

    def log_for(self, video: Path) -> Path | None:
        """The control log of ``video`` (None: no commands)."""
        if self.pattern is None:
            return self.path
        log = pattern_path(self.pattern, video)
        if not log.exists():
            raise ControlLogError(f"{log}: no such control log (from --controls-pattern for {video})")
        return log


def pattern_path(pattern: str, video: Path) -> Path:
    """``{stem}``, ``{name}``, ``{dir}`` of the video; relative results are next to the video."""
    try:
        text = pattern.format(stem=video.stem, name=video.name, dir=str(video.parent))
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"pattern {pattern!r}: {exc} (use {{stem}}, {{name}} or {{dir}})") from None
    p = Path(text)
    return p if p.is_absolute() else video.parent / p


def read_log(path: Path, options: ControlsOptions, offset_s: float = 0.0) -> tuple[ControlSeries, dict[str, Any]]:
    """Read a control log with the run's topic and mapping, shifted by ``offset_s``."""
    return read_controls(path, topic=options.topic, mapping=options.mapping, offset_s=offset_s)


@dataclass(frozen=True)
class RunSettings:
    """Everything a ``stabilize`` run applies to each of its inputs.

    ``config.use_controls`` is decided per input (whether it has a log).
    """

    output_dir: Path
    config: StabilizerConfig = field(default_factory=StabilizerConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    controls: ControlsOptions = field(default_factory=ControlsOptions)
    model_path: ModelSpec = None  # a model file, a shipped model's name (--model), a ModelChoice (--map CHANNEL=...)
    method: str | None = None
    plot: bool = False


@dataclass(frozen=True)
class StabilizeJob:
    """Everything one run needs."""

    video: Path
    output_dir: Path
    config: StabilizerConfig = field(default_factory=StabilizerConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    controls: ControlSeries | None = None
    model: VehicleModel | None = None
    model_source: str = "none"
    controls_offset_s: float = 0.0
    controls_info: dict[str, Any] = field(default_factory=dict)
    #: Smoothing method (:mod:`stabcli.smoothers.registry`). The Kalman
    #: filters run streaming; the others read the whole motion first.
    method: str = "kalman-control"
    #: Files the run reads besides the video (control log, model): never
    #: written over, never cleaned up.
    other_inputs: tuple[Path, ...] = ()
    #: Also write ``<stem>.paths.png`` (needs matplotlib).
    plot: bool = False
    #: ``--model auto``: the analysis pass the model was identified on (the causal filter replays
    #: its estimates) and what was used per channel.
    measurement: Measurement | None = None
    auto: AutoModel | None = None
    #: Wall time of the analysis pass and the identification of ``--model auto`` (before the run's own timings).
    auto_s: float = 0.0

    @property
    def inputs(self) -> tuple[Path, ...]:
        return (self.video, *self.other_inputs)


def is_auto_model(spec: ModelSpec) -> bool:
    """Whether a run's ``--model`` means self-identification: ``auto``, or not given (the default with a log)."""
    if isinstance(spec, ModelChoice):
        return is_auto_model(spec.source)
    return spec is None or spec == AUTO_MODEL


def prepare_job(video: Path, settings: RunSettings, progress: ProgressCallback | None = None) -> StabilizeJob:
    """The job of one input: its log read and aligned (``--controls-offset``), its model and method.

    With ``--model auto`` (the default with a log and ``kalman-control``) the
    model is identified on this flight (:func:`auto_model`); the analysis pass
    that measured its motion is kept in the job, and the causal filter
    replays its estimates instead of estimating the motion again. ``progress``
    is called with 1 per frame of that pass (:func:`passes` counts it).
    """
    log = settings.controls.log_for(video)
    offset = settings.controls.offset
    offset_s = offset if isinstance(offset, float) else 0.0
    config = replace(settings.config, use_controls=log is not None)
    method = settings.method or ("kalman-control" if log is not None else "kalman")
    auto = is_auto_model(settings.model_path) and method == "kalman-control"
    # Forked before the analysis pass starts any thread (scipy is imported in the child meanwhile).
    identifier = IdentifyProcess() if auto else None
    try:
        return _prepare(video, settings, progress, log, offset, offset_s, config, method, auto, identifier)
    finally:
        if identifier is not None:
            identifier.close()


def _prepare(video: Path, settings: RunSettings, progress: ProgressCallback | None, log: Path | None,
             offset: Any, offset_s: float, config: StabilizerConfig, method: str, auto: bool,
             identifier: IdentifyProcess | None) -> StabilizeJob:
    series: ControlSeries | None = None
    info: dict[str, Any] = {}
    model: VehicleModel | None = None
    source = "none"
    measurement: Measurement | None = None
    auto_result: AutoModel | None = None
    auto_s = 0.0
    if log is not None:
        series, info = read_log(log, settings.controls, offset_s)
        # The shipped default model syncs the log (its gains and signs do not matter there) and
        # drives the methods other than kalman-control when --model is auto or not given.
        spec = settings.model_path
        if is_auto_model(spec):
            spec = ModelChoice(None, spec.channels) if isinstance(spec, ModelChoice) and not auto else None
        model, source = resolve_model(spec)
        info["offset_method"] = "given"
        if offset == "auto":
            measurement = measure_motion(video, config, controls=series, progress=progress if auto else None)
            series, offset_s, info = auto_offset(video, log, series, model, config, settings.controls.sync_window_s,
                                                 info, measurement)
        elif offset == "creation-time":
            series, offset_s, info = creation_time_offset(video, log, series, info)
        if auto:
            t0 = time.perf_counter()
            measurement = (measure_motion(video, config, controls=series, progress=progress) if measurement is None
                           else measurement.with_controls(series))
            auto_result = auto_model(video, measurement, settings.model_path, identifier)
            auto_s = time.perf_counter() - t0 + (measurement.seconds if offset == "auto" else 0.0)
            model = auto_result.model
            source = AUTO_SOURCE if model is not None else AUTO_NONE_SOURCE
    if method == "kalman-control" and series is None:
        raise ConfigError(f"{video}: --method kalman-control needs --controls")
    return StabilizeJob(video=video, output_dir=settings.output_dir, config=config, encoder=settings.encoder,
                        controls=series, model=model, model_source=source, controls_offset_s=offset_s,
                        controls_info=info, method=method, other_inputs=_other_inputs(log, settings),
                        plot=settings.plot, measurement=measurement if auto else None, auto=auto_result,
                        auto_s=auto_s)


class IdentifyProcess:
    """``--model auto``'s identification in a forked child process.

    Forked when the job starts (before the analysis pass starts its decode
    thread), the child imports scipy while the parent measures the motion,
    on the other core and without the GIL; then it identifies the track it is
    sent and sends back the :class:`~stabcli.intention.auto.AutoModel`. So the
    parent never imports ``scipy.signal`` (which imports ``scipy.stats``:
    about 66 MiB of resident memory) and its peak memory stays that of a run
    without identification. Where no child can be forked (no ``fork``, or a
    ``--jobs`` worker, which is daemonic) or the child fails to answer, the
    identification runs in this process: the result is the same either way.
    So it does where this process has imported scipy already (a child would
    only import it again).
    """

    def __init__(self) -> None:
        self._proc: Any = None
        self._conn: Any = None
        if not hasattr(os, "fork") or {"scipy.signal", "scipy.optimize"} <= sys.modules.keys():
            return  # no fork, or scipy's memory is spent already (a child would only re-import it)
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        parent_end, child_end = ctx.Pipe()
        proc = ctx.Process(target=_identify_child, args=(child_end,), name="stabcli-identify", daemon=True)
        # Objects whose C state does not survive a fork must not be collected in the child (see
        # stabilize_many): collect, then freeze what is left for the fork.
        gc.collect()
        gc.freeze()
        try:
            proc.start()
        except (AssertionError, OSError):  # a daemonic --jobs worker may not have children
            parent_end.close()
            return
        finally:
            gc.unfreeze()
            child_end.close()
        self._proc, self._conn = proc, parent_end

    def identify(self, track: MotionTrack, source: str, mapping: dict[str, tuple[str, ...]] | None) -> AutoModel:
        """:func:`~stabcli.intention.auto.self_identify` of ``track``, in the child when there is one."""
        answer: tuple[bool, Any] | None = None
        if self._conn is not None:
            try:
                self._conn.send((track, source, mapping))
                answer = self._conn.recv()
            except (EOFError, OSError):
                answer = None  # the child died: identify here
            finally:
                self.close()
        if answer is not None:
            ok, payload = answer
            if ok:
                return cast("AutoModel", payload)
            raise payload
        from stabcli.intention.auto import self_identify  # scipy: only when asked for

        return self_identify(track, source, mapping=mapping)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=2.0)
            self._proc = None


def _identify_child(conn: Any) -> None:
    """The child of :class:`IdentifyProcess`: import, wait for one track, identify it, answer."""
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)  # not the parent's clean-up handlers
    _die_with_parent()
    try:
        from stabcli.intention.auto import self_identify
        from stabcli.intention.identify import load_fitting_libraries

        load_fitting_libraries()  # while the parent measures the motion
        track, source, mapping = conn.recv()
    except (EOFError, OSError, KeyboardInterrupt):
        return
    try:
        answer: tuple[bool, Any] = (True, self_identify(track, source, mapping=mapping))
    except Exception as exc:  # noqa: BLE001  (raised again in the parent)
        answer = (False, exc)
    try:
        conn.send(answer)
    except (OSError, ValueError):
        pass


#: How the summary names the model of ``--model auto``.
AUTO_SOURCE = "auto (identified from this flight)"
AUTO_NONE_SOURCE = "auto: no channel's fit validated on this flight (no-input filter)"


def auto_model(video: Path, measurement: Measurement, spec: ModelSpec,
               identifier: IdentifyProcess | None = None) -> AutoModel:
    """``--model auto``: the model identified on the measured flight, per channel where it validates
    (:func:`stabcli.intention.auto.self_identify`, in ``identifier``'s child when given; ``--map``
    channel items fit exactly those commands)."""
    mapping = spec.channels if isinstance(spec, ModelChoice) else None
    if identifier is not None:
        return identifier.identify(measurement.track, str(video), mapping)
    from stabcli.intention.auto import self_identify  # scipy.optimize: only when asked for

    return self_identify(measurement.track, str(video), mapping=mapping)


def _other_inputs(log: Path | None, settings: RunSettings) -> tuple[Path, ...]:
    return tuple(p for p in (log, model_file(settings.model_path)) if p is not None)


def refuse_overwriting_inputs(outputs: list[Path], inputs: list[Path]) -> None:
    """Raise :class:`OverwriteError` when an output names (after symlinks) one of the inputs."""
    for out in outputs:
        for inp in inputs:
            if same_file(out, inp):
                raise OverwriteError(f"{out}: output would overwrite the input {inp}")


def check_batch(videos: list[Path], settings: RunSettings) -> None:
    """Before any work: no output of any input may be an input of the batch (exit 2 in the CLI)."""
    inputs: list[Path] = []
    for v in videos:
        log = settings.controls.path if settings.controls.pattern is None else \
            pattern_path(settings.controls.pattern, v)
        inputs += [v, *_other_inputs(log, settings)]
    for v in videos:
        refuse_overwriting_inputs(
            OutputPaths.for_input(v, settings.output_dir).written(settings.encoder.side_by_side, settings.plot), inputs)


def auto_offset(video: Path, log: Path, series: ControlSeries, model: VehicleModel, config: StabilizerConfig,
                window_s: float, info: dict[str, Any],
                measurement: Measurement | None = None) -> tuple[ControlSeries, float, dict[str, Any]]:
    """``--controls-offset auto``: one analysis pass (or ``measurement``, one made with ``series``),
    then cross-correlation (:mod:`stabcli.intention.sync`)."""
    from stabcli.intention.sync import estimate_offset  # scipy.optimize: only when asked for

    track = (measurement or measure_motion(video, config, controls=series)).track
    assert track.log_times_s is not None and track.log_commands is not None
    res = estimate_offset(track.time_s, track.poses, track.width, track.log_times_s, track.log_commands, model,
                          window_s=(-window_s, window_s), source=str(log), valid=track.valid)
    info = dict(info, offset_method="auto (cross-correlation of predicted and measured motion)",
                offset_confidence=round(res.confidence, 4), offset_correlation=round(res.correlation, 4),
                offset_channels=list(res.channels), sync_window_s=window_s)
    return series.shifted(res.offset_s), res.offset_s, info


def creation_time_offset(video: Path, log: Path, series: ControlSeries,
                         info: dict[str, Any]) -> tuple[ControlSeries, float, dict[str, Any]]:
    """``--controls-offset creation-time``: the MP4's creation_time against the log's absolute start."""
    from stabcli.intention.sync import offset_from_creation_time

    start_ns = info.get("start_ns")
    if not start_ns:
        raise ControlLogError(f"{log}: --controls-offset creation-time needs a log with an absolute clock "
                              f"(MCAP, a ROS bag, or a flight-controller log with GPS or RTC time); this one has "
                              f"none: give --controls-offset SECONDS or auto")
    tag = creation_time_tag(video)
    if not tag:
        raise VideoError(f"{video}: no creation_time tag; give --controls-offset SECONDS or auto")
    try:
        created = datetime.fromisoformat(tag.replace("Z", "+00:00"))
    except ValueError:
        raise VideoError(f"{video}: unreadable creation_time {tag!r}") from None
    offset = offset_from_creation_time(created, int(start_ns))
    info = dict(info, offset_method=f"creation-time ({tag})")
    return series.shifted(offset), offset, info


#: A channel whose command model was dropped for more of the flight than this is worth a warning.
DROPPED_WARNING_SHARE = 0.2


def run_warnings(controls: ControlSeries | None, video_span_s: float, frames: int,
                 fallback: dict[str, dict[str, Any]]) -> list[str]:
    """What a user should hear about a finished run (the summary's ``warnings``; the CLI prints them).

    * The log's time span does not fit the video's: times in milliseconds (the
      span is about a thousand times the video's), or the log of a longer (or
      another) flight, or a log that covers little of the video.
    * The command model was dropped (weight below 0.5) on a channel for more
      than :data:`DROPPED_WARNING_SHARE` of the frames: its commands did not
      explain the measured motion, so that channel ran as the no-input filter.
    """
    out: list[str] = []
    if controls is not None and len(controls.times_us) > 1 and video_span_s > 0:
        t0, t1 = controls.times_us[0] / 1e6, controls.times_us[-1] / 1e6
        span = t1 - t0
        overlap = max(0.0, min(t1, video_span_s) - max(t0, 0.0))
        if 300.0 <= span / video_span_s <= 3000.0:
            out.append(f"the control log spans {span:.0f} s against the video's {video_span_s:.1f} s: are its times "
                       f"in milliseconds? (--map 'time=0.001*t' reads them as seconds)")
        elif span > 3.0 * video_span_s:
            out.append(f"the control log spans {span:.1f} s, the video {video_span_s:.1f} s: the log of a longer or "
                       f"another flight? Check --controls-offset (or use --controls-offset auto)")
        elif overlap < 0.5 * video_span_s:
            out.append(f"the control log covers {overlap:.1f} s of the video's {video_span_s:.1f} s "
                       f"(log {t0:.2f}-{t1:.2f} s): check --controls-offset (or use --controls-offset auto)")
    for channel, report in fallback.items():
        share = report.get("frames_below_half", 0) / max(1, frames)
        if share > DROPPED_WARNING_SHARE:
            out.append(f"the command model was dropped on channel {channel} for {100 * share:.0f} % of the flight "
                       f"(its commands did not explain the measured motion there): identify the vehicle "
                       f"(stabcli identify) or check --map")
    return out


def _auto_warnings(job: StabilizeJob) -> list[str]:
    """``--model auto`` on a flight identification refuses: every channel ran without commands."""
    if job.auto is None or not job.auto.error:
        return []
    return [f"--model auto: the flight could not be identified ({job.auto.error}); every channel ran the "
            f"no-command filter"]


def _horizon_report(stab: FrameStepper) -> dict[str, str]:
    """Which roll model the run used and why (the summary's ``horizon``)."""
    return {"mode": stab.horizon, "how": stab.horizon_reason}


def _crop_report(job: StabilizeJob, stab: FrameStepper, info: VideoInfo) -> dict[str, Any]:
    """How the crop zoom was chosen, and the correction bounds it hides (the summary's ``crop``)."""
    comp = job.config.compensation
    bounds = stab.bounds
    mode = "fitted" if comp.fitted else ("fixed" if comp.border == "crop" else f"none (border {comp.border})")
    return {
        "mode": mode,
        "fit_percentile": comp.fit_percentile if comp.fitted else None,
        # The largest rotation correction allowed (--max-rotation, or its default for this horizon).
        "rotation_budget_deg": comp.rotation_budget_deg(level=stab.horizon == "level"),
        "window": "project" if comp.project else "clamp",
        "zoom": round(stab.zoom, 6),
        "cropped_fraction": round(1.0 - 1.0 / stab.zoom, 6),
        "bounds": {"angle_deg": round(math.degrees(bounds.angle_rad), 6), "scale": round(math.exp(bounds.log_scale), 6),
                   "x_px": round(bounds.shift_x_px, 4), "y_px": round(bounds.shift_y_px, 4)},
    }


def versions() -> dict[str, str]:
    """Versions of stabcli and the libraries that shape its output."""
    return {
        "stabcli": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "pyav": av.__version__,
        "ffmpeg_libavcodec": ".".join(str(x) for x in av.library_versions.get("libavcodec", ())),
    }


def check_outputs(job: StabilizeJob, paths: OutputPaths) -> None:
    """Refuse jobs that would overwrite an input, cannot write, or find a non-file at an output's name."""
    written = paths.written(job.encoder.side_by_side, job.plot)
    refuse_overwriting_inputs(written, list(job.inputs))
    for p in written:
        if p.exists() and not p.is_file():
            raise OutputError(f"{p}: exists and is not a file (a folder?); cannot write an output there")
    out = job.output_dir
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: output folder is a file")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create output folder ({describe_os_error(exc)})") from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise OutputError(f"{out}: output folder is not writable")


class FrameStepper(Protocol):
    """What the encoding loop needs: :class:`CausalStabilizer`, :class:`CausalPlan` or :class:`OfflinePlan`."""

    zoom: float
    bounds: Bounds
    model: VehicleModel | None
    horizon: str
    horizon_reason: str
    noise: dict[str, Any]

    @property
    def analysis_scale(self) -> float: ...

    def fallback_report(self) -> dict[str, dict[str, Any]]: ...

    def step(self, grey: NDArray[np.uint8], timestamp_us: int, command: NDArray[np.float64] | None = None,
             command_in_log: bool = True) -> StepOutput: ...


def passes(config: StabilizerConfig, method: str, auto_model: bool = False) -> int:
    """How often a run goes over the video (the progress bar's frames, per frame): once for a
    streaming method with a fixed crop, else twice (a first pass over the whole video for the
    fitted crop or the offline smoother); once more for the analysis pass of ``--model auto``
    (``auto_model``: a log, ``kalman-control`` and ``--model auto`` or none)."""
    return (1 if method in STREAMING_METHODS and not config.compensation.fitted else 2) + (
        1 if auto_model and method == "kalman-control" else 0)


def make_stepper(job: StabilizeJob, info: VideoInfo, progress: ProgressCallback | None = None) -> FrameStepper:
    """The causal stabilizer for a streaming method with a fixed crop (one pass); its first
    pass with a fitted crop (:class:`CausalPlan`); a two-pass plan for the offline methods."""
    w, h = info.out_width, info.out_height
    if job.method in STREAMING_METHODS:
        cfg = job.config if job.method == "kalman-control" else replace(job.config, use_controls=False)
        replay = job.measurement if job.method == "kalman-control" else None
        if cfg.compensation.fitted:
            return CausalPlan(job.video, cfg, job.model, job.controls, progress, measurement=replay)
        if replay is None:
            return CausalStabilizer(cfg, w, h, info.nominal_dt_s, job.model, commands=job.controls)
        # --model auto's analysis pass is a first pass: the jitter levels, and the model noise, are measured on it.
        filter_cfg, noise = choose_noise(cfg.filter, replay.track)
        cfg = replace(cfg, filter=filter_cfg)
        factors, jitter_factors, report = model_noise_of(replay, cfg, job.model, job.controls)
        if report is not None:
            noise = {**noise, "model_noise": report}
        return CausalStabilizer(cfg, w, h, info.nominal_dt_s, job.model, replay.replay_estimator(), noise=noise,
                                commands=job.controls, model_noise_factor=factors, model_jitter_factor=jitter_factors)
    smoother = build_smoother(job.method, model=job.model, filter_config=job.config.filter,
                              compensation=job.config.compensation)
    return OfflinePlan(job.video, smoother, job.config, job.controls, progress)


@dataclass
class _Tally:
    """Per-frame counts and stage timings of one run."""

    statuses: Counter[str] = field(default_factory=Counter)
    outside_log: int = 0
    bounded: int = 0
    frames: int = 0
    last_us: int = 0
    timings: dict[str, float] = field(default_factory=lambda: {
        "decode_s": 0.0, "analysis_s": 0.0, "warp_s": 0.0, "encode_s": 0.0, "side_by_side_s": 0.0})


class _Writers:
    """The two video writers of a job and the encode thread that feeds them."""

    def __init__(self, job: StabilizeJob, paths: OutputPaths, reader: VideoReader, tally: _Tally) -> None:
        enc, info = job.encoder, reader.info
        w, h = info.out_width, info.out_height
        meta = {"comment": f"stabilized by stabcli {__version__}"}
        self.all: list[VideoWriter] = []
        self.main = VideoWriter(paths.stabilized, w, h, info.time_base, info.rate, enc.codec, enc.crf, enc.preset,
                                audio_template=reader.audio, metadata=meta, rotation_deg=info.rotation_deg)
        self.all.append(self.main)
        self.sbs: VideoWriter | None = None
        if enc.side_by_side:
            sw, sh = side_by_side_size(w, h, enc.side_by_side_scale)
            self.sbs = VideoWriter(paths.side_by_side, sw, sh, info.time_base, info.rate, enc.codec,
                                   enc.side_by_side_crf, enc.side_by_side_preset, audio_template=reader.audio,
                                   metadata=meta,
                                   rotation_deg=info.rotation_deg)
            self.all.append(self.sbs)
        self._scale = enc.side_by_side_scale
        self._tally = tally
        # One thread per encoder: the side-by-side (its compositing and its
        # encoder) never holds up the stabilized video's encoder, and each
        # container is touched by one thread only.
        self.main_thread = EncodeThread(self._encode_main)
        self.sbs_thread = EncodeThread(self._encode_sbs) if self.sbs is not None else None

    def put_audio(self, packet: Any) -> None:
        if self.sbs_thread is not None:
            self.sbs_thread.put("audio", copy_packet(packet))
        self.main_thread.put("audio", packet)

    def put_video(self, warped: Planes, original: Planes, pts: int) -> None:
        self.main_thread.put("video", warped, pts)
        if self.sbs_thread is not None:
            self.sbs_thread.put("video", (original, warped), pts)

    def _encode_main(self, kind: str, payload: Any, pts: int = 0) -> None:
        if kind == "audio":
            self.main.mux_audio(payload)
            return
        t = time.perf_counter()
        self.main.write(payload, pts)
        self._tally.timings["encode_s"] += time.perf_counter() - t

    def _encode_sbs(self, kind: str, payload: Any, pts: int = 0) -> None:
        assert self.sbs is not None
        if kind == "audio":
            self.sbs.mux_audio(payload)
            return
        t = time.perf_counter()
        original, warped = payload
        self.sbs.write(side_by_side_planes(original, warped, self._scale), pts)
        self._tally.timings["side_by_side_s"] += time.perf_counter() - t

    def close(self) -> None:
        """Wait for both encoders' queued work; re-raise the first error."""
        threads = [self.main_thread] + ([self.sbs_thread] if self.sbs_thread is not None else [])
        errors = []
        for th in threads:
            try:
                th.close()
            except BaseException as exc:
                errors.append(exc)
        if errors:
            raise errors[0]

    def abort(self) -> None:
        """Stop the encode threads first, then delete every temporary."""
        self.main_thread.cancel()
        if self.sbs_thread is not None:
            self.sbs_thread.cancel()
        for wr in self.all:
            wr.abort()


@contextlib.contextmanager
def opencv_threads(n: int) -> Iterator[None]:
    """OpenCV's thread count set to ``n`` for the block, then restored.

    The encoding loop warps one frame while x264 keeps both cores busy: OpenCV's
    own pool of a thread per core would only wait for them (its idle threads
    spin before they sleep). Left alone in a ``--jobs`` worker, whose count the
    parent set before forking (``cv2.setNumThreads`` hangs in a forked child).
    """
    if THREADS.per_codec:
        yield
        return
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def _encode_frames(job: StabilizeJob, reader: VideoReader, stab: FrameStepper, writers: _Writers,
                   params: ParamsWriter, tally: _Tally, progress: ProgressCallback | None) -> None:
    """The per-frame loop: decode, step, warp, queue for encoding, record."""
    timings = tally.timings
    t0 = time.perf_counter()
    for item in prefetched(reader.items(audio=True)):
        if not isinstance(item, DecodedFrame):
            writers.put_audio(item)
            continue
        t1 = time.perf_counter()
        timings["decode_s"] += t1 - t0
        if job.controls is not None:
            sample = job.controls.at(item.timestamp_us)
            cmd = sample.command.as_array()
            in_log = sample.in_log
        else:
            cmd, in_log = np.zeros(4), False
        out = stab.step(item.planes[0], item.timestamp_us, cmd, in_log)
        t2 = time.perf_counter()
        warped = warp_yuv420(item.planes, out.matrix, job.config.compensation.border)
        t3 = time.perf_counter()
        writers.put_video(warped, item.planes, item.pts)
        params.write(out.result)
        timings["analysis_s"] += t2 - t1
        timings["warp_s"] += t3 - t2
        r = out.result
        tally.statuses[r.status.value] += 1
        tally.outside_log += int(job.controls is not None and not r.command_in_log)
        tally.bounded += int(r.bounded)
        tally.frames += 1
        tally.last_us = item.timestamp_us
        if progress is not None:
            progress(1)
        t0 = time.perf_counter()


def build_summary(job: StabilizeJob, paths: OutputPaths, reader: VideoReader, writers: _Writers,
                  stab: FrameStepper, tally: _Tally, t_start: float) -> dict[str, Any]:
    """The summary JSON of a finished run (see the README's summary section)."""
    info, enc = reader.info, job.encoder
    n = tally.frames
    pts_note = reader.timestamps_note
    failed = sum(c for s, c in tally.statuses.items() if Status(s).failed)
    elapsed = time.perf_counter() - t_start
    return {
        "input": str(job.video),
        "outputs": {
            "stabilized": str(paths.stabilized),
            "side_by_side": str(paths.side_by_side) if enc.side_by_side else None,
            "params": str(paths.params),
            "summary": str(paths.summary),
        },
        "complete": reader.decode_error is None,
        "decode_error": reader.decode_error,
        "video": {
            "width": info.width, "height": info.height, "output_width": info.out_width,
            "output_height": info.out_height, "codec": info.codec, "pix_fmt": info.pix_fmt,
            "output_pix_fmt": "yuv420p", "time_base": str(info.time_base), "average_rate": str(info.rate),
            "frames_in_container": info.frames,
            "audio": writers.main.audio_note if info.has_audio else "none in input",
            "timestamps": pts_note,
            "display_rotation_deg": info.rotation_deg,
        },
        "frames": {
            "total": n, "failed": failed, "by_status": dict(sorted(tally.statuses.items())),
            "bounded_by_crop_budget": tally.bounded,
            "commands_outside_log": tally.outside_log if job.controls is not None else None,
        },
        "controls": None if job.controls is None else {
            "source": job.controls.source, "offset_s": job.controls_offset_s, "offset_method": "given",
            **{k: v for k, v in job.controls_info.items() if k not in ("path", "offset_s")},
        },
        "model": {"source": job.model_source if stab.model is not None or job.auto is not None
                  else "none (no-input filter)",
                  "fallback": stab.fallback_report(),
                  **({"auto": job.auto.to_json()} if job.auto is not None else {}),
                  **({"identified": job.model.to_json()} if job.auto is not None and job.model is not None
                     else {})},
        "method": job.method,
        "crop_factor": round(stab.zoom, 6),
        "crop": _crop_report(job, stab, info),
        "warnings": run_warnings(job.controls, tally.last_us / 1e6, tally.frames, stab.fallback_report())
        + _auto_warnings(job),
        "horizon": _horizon_report(stab),
        "noise": stab.noise,
        "analysis_scale": round(stab.analysis_scale, 6),
        "settings": {"stabilizer": job.config.to_json(), "encoder": vars(enc)},
        "versions": versions(),
        "timings": {k: round(v, 3) for k, v in tally.timings.items()} | {
            "total_s": round(elapsed, 3),
            "frames_per_s": round(n / max(1e-9, elapsed), 2),
        } | ({"model_auto_s": round(job.auto_s, 3)} if job.auto is not None else {}),
    }


def stabilize_file(job: StabilizeJob, progress: ProgressCallback | None = None) -> dict[str, Any]:
    """Run one job; returns the summary (also written as ``<stem>.summary.json``).

    Raises
    ------
    StabcliError
        On broken input or output; no file is left under a final name.
    KeyboardInterrupt
        Re-raised after the temporaries were removed.
    """
    paths = OutputPaths.for_input(job.video, job.output_dir)
    check_outputs(job, paths)
    with folder_lock(job.output_dir):
        clean_stale_temporaries(job.output_dir, keep=job.inputs)
        return _run_job(job, paths, progress)


def _run_job(job: StabilizeJob, paths: OutputPaths, progress: ProgressCallback | None) -> dict[str, Any]:
    t_start = time.perf_counter()
    tmp_params = temporary_path(paths.params)
    tmp_summary = temporary_path(paths.summary)
    writers: _Writers | None = None
    tally = _Tally()
    try:
        with VideoReader(job.video) as reader:
            stab = make_stepper(job, reader.info, progress)
            writers = _Writers(job, paths, reader, tally)
            with tmp_params.open("w", newline="", encoding="utf-8") as fh:
                params = ParamsWriter(fh, {
                    "controls_offset_s": "" if job.controls is None else f"{job.controls_offset_s:.6f}",
                    "offset_method": "" if job.controls is None else
                    str(job.controls_info.get("offset_method", "given")).split(" ")[0],
                })
                with opencv_threads(1):
                    _encode_frames(job, reader, stab, writers, params, tally, progress)
            writers.close()
            if tally.frames == 0:
                raise InputError(f"{job.video}: no video frames could be decoded"
                                 + (f" ({reader.decode_error})" if reader.decode_error else ""))
            for wr in writers.all:
                wr.finish()
            files = [(wr.tmp_path, wr.final_path) for wr in writers.all] + [(tmp_params, paths.params)]
            if job.plot:
                files.append((_plot_run(job, tmp_params, paths, stab.bounds), paths.plot))
            summary = build_summary(job, paths, reader, writers, stab, tally, t_start)
        summary["output_bytes"] = {
            "stabilized": writers.main.tmp_path.stat().st_size,
            "side_by_side": writers.sbs.tmp_path.stat().st_size if writers.sbs is not None else None,
            "params": tmp_params.stat().st_size,
        }
        tmp_summary.write_text(json.dumps(summary, indent=2, default=str) + "\n", encoding="utf-8")
        # Everything is written: publish all outputs, the summary last (the
        # commit marker); a side-by-side video or plot of an earlier run goes
        # with the old set.
        obsolete = ([] if job.encoder.side_by_side else [paths.side_by_side]) + ([] if job.plot else [paths.plot])
        publish(files, (tmp_summary, paths.summary), obsolete)
        return summary
    except OSError as exc:
        _discard(writers, tmp_params, tmp_summary, temporary_path(paths.plot))
        raise OutputError(f"{job.output_dir}: cannot write the outputs ({describe_os_error(exc)})") from None
    except BaseException:
        _discard(writers, tmp_params, tmp_summary, temporary_path(paths.plot))
        raise


def _plot_run(job: StabilizeJob, params: Path, paths: OutputPaths, b: Bounds) -> Path:
    """``<stem>.paths.png`` (as a temporary) from the params CSV just written; ``b``: the run's
    correction bounds (the budget, or those fitted to the video)."""
    from stabcli.evaluate.plots import plot_run

    rows = read_params_csv(params)
    time_s = np.array([float(r["time_s"]) for r in rows])
    tmp = temporary_path(paths.plot)
    # plot_run saves atomically itself; here it writes the temporary that publish() renames.
    plot_run(tmp, time_s, read_params_poses(params, "acc"), read_params_poses(params, "intended"),
             read_params_poses(params, "corr"), (b.angle_rad, b.log_scale, b.shift_x_px, b.shift_y_px),
             f"{job.video.name}: measured and intended paths, corrections within the crop window ({job.method})")
    return tmp


def _discard(writers: _Writers | None, *temporaries: Path) -> None:
    if writers is not None:
        writers.abort()
    for tmp in temporaries:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------- batch


@dataclass(frozen=True)
class InputResult:
    """The outcome of one input of a batch: its summary, or the one-line error."""

    input: str
    ok: bool
    summary: dict[str, Any] | None = None
    error: str | None = None
    skipped: bool = False

    def json_line(self) -> str:
        """The ``--json-lines`` record of this input."""
        if not self.ok:
            return json.dumps({"input": self.input, "ok": False, "error": self.error})
        s = self.summary or {}
        if self.skipped:
            return json.dumps({"input": self.input, "ok": True, "skipped": True, "summary": s["summary"]})
        return json.dumps({
            "input": self.input, "ok": True, "complete": s["complete"], "frames": s["frames"]["total"],
            "failed_frames": s["frames"]["failed"], "crop_factor": s["crop_factor"],
            "stabilized": s["outputs"]["stabilized"], "summary": s["outputs"]["summary"],
            "seconds": s["timings"]["total_s"],
        })


def stabilize_input(video: Path, settings: RunSettings, progress: ProgressCallback | None = None) -> InputResult:
    """One input of a batch: a result, never an exception (but for Ctrl-C and signals).

    An unexpected error (a bug) is reported as this input's failure too, so it
    never stops the other inputs of a batch.
    """
    try:
        return InputResult(str(video), True, stabilize_file(prepare_job(video, settings, progress), progress))
    except StabcliError as exc:
        return InputResult(str(video), False, error=str(exc))
    except Exception as exc:
        logger.debug("%s: internal error", video, exc_info=True)
        return InputResult(str(video), False,
                           error=f"{video}: internal error ({type(exc).__name__}: {exc}); please report it")


def skipped_result(video: Path, settings: RunSettings) -> InputResult | None:
    """With ``--skip-existing``: the result of an input whose outputs are complete, None otherwise.

    Complete means the summary (written last) parses and every output it lists
    exists with the size it records; anything less is run again.
    """
    path = OutputPaths.for_input(video, settings.output_dir).summary
    if not _complete_set(path):
        return None
    return InputResult(str(video), True, {"skipped": True, "summary": str(path)}, skipped=True)


def _complete_set(summary_path: Path) -> bool:
    try:
        summary = json.loads(summary_path.read_text(encoding="utf-8"))
        outputs, sizes = summary["outputs"], summary["output_bytes"]
        for key, size in sizes.items():
            if size is None:
                continue
            if (summary_path.parent / Path(outputs[key]).name).stat().st_size != size:
                return False
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    return True


def stabilize_many(videos: list[Path], settings: RunSettings, workers: int) -> Iterator[InputResult]:
    """Inputs in ``workers`` processes; results in completion order.

    On Ctrl-C or a terminating signal, every queued input is cancelled, the
    running workers are stopped (each removes its temporaries and exits) and
    waited for, then the interruption is re-raised. Workers die with this
    process even when it is killed (``PR_SET_PDEATHSIG``, or a watchdog).
    """
    from concurrent.futures import ProcessPoolExecutor, as_completed  # only for --jobs > 1 (start-up)

    threads = max(1, (os.cpu_count() or 1) // workers)
    # The workers share the cores: OpenCV's count is inherited through fork
    # (set here, in the parent; restored afterwards), the codecs' is set in
    # each worker (_worker_init).
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    # The workers are forked: garbage of this process (an earlier run's decoder, codec or
    # OpenCV objects in a reference cycle) must not be collected in a worker, where their C
    # state (threads of this process) does not exist: it crashed workers of a process that
    # had run identification and decoding before. Collected here, the rest frozen while forking.
    gc.collect()
    gc.freeze()
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(os.getpid(), threads))
    try:
        try:
            futures = [pool.submit(_worker_run, v, settings) for v in videos]
        finally:
            gc.unfreeze()
        for fut in as_completed(futures):
            yield fut.result()
    except BaseException:
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(timeout=30)
        # A worker stopped before its own clean-up ran (a signal between creating a
        # temporary and entering the code that removes it) left files under a dead
        # run's lock: that lock is free now, so they are stale and go.
        clean_stale_temporaries(settings.output_dir, keep=videos)
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        cv2.setNumThreads(cv_threads)


def _worker_init(parent_pid: int, threads: int) -> None:
    """In each worker: die with the parent, end (after clean-up) on SIGTERM/SIGHUP, and use
    ``threads`` threads per codec (the cores shared among the workers)."""
    set_thread_budget(threads)

    def on_term(signum: int, frame: object) -> None:
        # Once: the clean-up this starts must not be cut short by the next SIGTERM, which
        # comes (the pool terminates its other workers when one exits; the parent's death
        # sends another), and would leave that worker's temporaries without their lock.
        for other in ("SIGTERM", "SIGHUP"):
            if hasattr(signal, other):
                signal.signal(getattr(signal, other), signal.SIG_IGN)
        raise Terminated(signum)

    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), on_term)
    if not _die_with_parent():
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="stabcli-watchdog", daemon=True).start()


def _die_with_parent() -> bool:
    """Linux: ask the kernel to send SIGTERM when the parent dies. False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        return bool(libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)


def _worker_run(video: Path, settings: RunSettings) -> InputResult:
    """A worker's input; on an interruption the worker exits (its temporaries already removed)
    instead of taking the next queued input."""
    try:
        return stabilize_input(video, settings)
    except KeyboardInterrupt:
        os._exit(130)
    except Terminated as exc:
        os._exit(128 + exc.signum)
