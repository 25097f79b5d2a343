"""One input made ready: which method, whether the model is identified, how many passes; its log and model.

:func:`input_plan` answers, without reading anything, what a run will do with
an input (the CLI sizes its progress bar with it). :func:`prepare_job` reads
the input's log, resolves ``--model`` and runs the plan's first stage
(:data:`~stabcli.analysis.plan.PREPARE_STEPS`: measure, sync, identify).
"""

from __future__ import annotations

import importlib
import logging
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from stabcli.analysis.decisions import Decided
from stabcli.analysis.plan import LogInput, PlanState, prepare
from stabcli.config import AUTO_MODEL
from stabcli.errors import ConfigError, ControlLogError, OverwriteError
from stabcli.intention.model_choice import ModelChoice, ModelSpec, model_file, resolve_model
from stabcli.io.files import same_file
from stabcli.io.logs.flightlog import split_topic
from stabcli.io.logs.gyro import GyroSource, read_camera_gyro, read_gyro
from stabcli.io.logs.reader import detect_format, read_controls, read_controls_and_gyro
from stabcli.io.logs.ros import DEFAULT_TOPIC
from stabcli.io.logs.series import ControlSeries
from stabcli.io.logs.stream import is_stream
from stabcli.jobs.processes import IdentifyProcess
from stabcli.jobs.settings import ControlsOptions, RunSettings, StabilizeJob
from stabcli.smoothers.registry import MethodSpec, default_method, method
from stabcli.types import ProgressCallback


@dataclass(frozen=True)
class InputPlan:
    """What a run does with one input, known before anything is read.

    Attributes
    ----------
    method : MethodSpec
        ``--method``, or the default with or without a log.
    auto : bool
        ``--model auto`` (the default with a log): the model is identified on this flight.
    passes : int
        How often the video is decoded: once while encoding, and once more
        for an analysis pass first (a fitted crop, an offline method,
        ``--model auto`` or ``--controls-offset auto``).
    """

    method: MethodSpec
    auto: bool
    passes: int


logger = logging.getLogger(__name__)

def is_auto_model(spec: ModelSpec) -> bool:
    """Whether a run's ``--model`` means self-identification: ``auto``, or not given (the default with a log)."""
    if isinstance(spec, ModelChoice):
        return is_auto_model(spec.source)
    return spec is None or spec == AUTO_MODEL


def input_plan(settings: RunSettings, has_log: bool) -> InputPlan:
    """The method, ``--model auto`` and the passes of an input with or without a log."""
    spec = method(settings.method) if settings.method is not None else default_method(has_log)
    auto = has_log and spec.uses_commands and is_auto_model(settings.model_path)
    analysis = (not spec.streaming or settings.config.compensation.fitted or settings.config.filter.looks_ahead
                or settings.gyro != "off" or (has_log and (auto or settings.controls.offset == "auto")))
    return InputPlan(spec, auto, 2 if analysis else 1)


def read_log(path: Path, options: ControlsOptions, offset_s: float = 0.0) -> tuple[ControlSeries, dict[str, Any]]:
    """Read a control log with the run's topic and mapping, shifted by ``offset_s``."""
    return read_controls(path, topic=options.topic, mapping=options.mapping, offset_s=offset_s,
                         log_number=options.log)


def _log_input(log: Path, options: ControlsOptions) -> LogInput:
    """The run's log. A file of several logs (a blackbox flash) without ``--log`` under
    ``--controls-offset auto``: its first log, with the others as alternatives the sync chooses from."""
    numbered = split_topic(options.topic, DEFAULT_TOPIC)[1] is not None  # --topic N, the older --log N
    if (options.offset == "auto" and options.log is None and not numbered and not is_stream(log)
            and detect_format(log) == "blackbox"):
        first = log_input(log, options, 1)
        count = int(first.info.get("log_count") or 1)
        others = []
        for n in range(2, count + 1):
            try:
                others.append(log_input(log, options, n))
            except ControlLogError as exc:  # a log without sticks or frames is no candidate
                logger.info("%s", exc)
        return replace(first, alternatives=tuple(others)) if count > 1 else first
    return log_input(log, options, options.log)


def log_input(log: Path, options: ControlsOptions, number: int | None) -> LogInput:
    """One log of a file (``number``; None: the file's only one) read with the run's topic, mapping and
    a given offset, and its gyro when it has one."""
    offset = options.offset
    series, info, gyro = read_controls_and_gyro(log, topic=options.topic, mapping=options.mapping,
                                                offset_s=offset if isinstance(offset, float) else 0.0,
                                                log_number=number)
    return LogInput(log, series, info, offset, options.sync_window_s, gyro=gyro)


def prepare_job(video: Path, settings: RunSettings, progress: ProgressCallback | None = None) -> StabilizeJob:
    """The job of one input: its log read and aligned (``--controls-offset``), its model and method.

    With ``--model auto`` (the default with a log and ``kalman-control``) the
    model is identified on this flight; the analysis pass that measured its
    motion is kept in the job, and the causal filter replays its estimates
    instead of estimating the motion again. ``progress`` is called with 1 per
    frame of that pass (:attr:`InputPlan.passes` counts it).
    """
    log = settings.controls.log_for(video)
    plan = input_plan(settings, log is not None)
    if plan.method.uses_commands and log is None:
        raise ConfigError(f"{video}: --method {plan.method.name} needs --controls")
    config = replace(settings.config, use_controls=log is not None)
    spec = settings.model_path
    channels = spec.channels if isinstance(spec, ModelChoice) else None
    # Forked before the analysis pass starts any thread (scipy is imported in the child meanwhile).
    identifier = IdentifyProcess() if plan.auto else None
    try:
        state = PlanState(video, config, plan.method, auto_model=plan.auto, channels=channels, progress=progress,
                          identifier=None if identifier is None else identifier.identify)
        if log is not None:
            state = replace(state, log=_log_input(log, settings.controls), given_model=_given_model(spec, plan.auto))
        if log is None and settings.controls.missing_log(video):
            state = state.decide(warnings=state.decisions.warnings + (_missing_log_warning(video, settings),))
        state = _with_gyro(state, video, settings.gyro)
        if state.gyro is not None:
            preload_modules(GYRO_MODULES)
        state = prepare(state)
    finally:
        if identifier is not None:
            identifier.close()
    return StabilizeJob(video=video, output_dir=settings.output_dir, plan=replace(state, identifier=None),
                        encoder=settings.encoder, other_inputs=other_inputs(log, settings), plot=settings.plot,
                        output_file=settings.output_file)




def _missing_log_warning(video: Path, settings: RunSettings) -> str:
    """An input of a ``--controls-pattern`` batch without its log runs without commands; the log
    options then do nothing, and the warning says which were given."""
    unused = [flag for flag, given in (("--model", settings.model_path is not None and not is_auto_model(
        settings.model_path)), ("--controls-offset", settings.controls.offset != 0.0),
        ("--map", settings.controls.mapping is not None)) if given]
    note = f" ({', '.join(unused)} not applied)" if unused else ""
    return (f"no control log {settings.controls.log_path(video)} (from --controls-pattern): stabilized without "
            f"commands{note}; --require-controls makes this an error")


def _with_gyro(state: PlanState, video: Path, spec: str | Path) -> PlanState:
    """``--gyro``: the source, read before any pass (a bad file fails first). ``auto``: the video's own
    gyro, else the log's; with neither, a warning and no gyro. A ``FILE`` that is the ``--controls``
    log is its gyro, on the clock the sync gives the log."""
    if spec == "off":
        return state
    if spec == "auto":
        source = read_camera_gyro(video) or _log_gyro(state.log)
        if source is None:
            where = f"{video}" + ("" if state.log is None else f" or {state.log.path}")
            return state.decide(warnings=state.decisions.warnings + (f"--gyro auto: no gyro in {where}; ran without",))
        return replace(state, gyro=source)
    path = Path(spec)
    own = _log_gyro(state.log) if state.log is not None and same_file(path, state.log.path) else None
    return replace(state, gyro=own or read_gyro(path))


#: What ``fuse gyro`` imports: about 1.5 s of imports, loaded while the analysis pass decodes.
GYRO_MODULES = ("scipy.signal", "scipy.optimize", "scipy.ndimage", "scipy.spatial.transform")


def preload_modules(names: tuple[str, ...]) -> threading.Thread:
    """Import ``names`` on a daemon thread (the analysis pass's decoding and OpenCV release the GIL,
    so the imports mostly overlap it); a later ``import`` of one waits for it to finish."""
    def load() -> None:
        for name in names:
            try:
                importlib.import_module(name)
            except ImportError:  # the step that needs it raises its own error
                logger.info("preloading %s failed", name)
    thread = threading.Thread(target=load, name="stabcli-preload", daemon=True)
    thread.start()
    return thread


def _log_gyro(log: LogInput | None) -> GyroSource | None:
    """The gyro of the run's control log, when it has one."""
    if log is None or log.gyro is None:
        return None
    return GyroSource(log.gyro, log.path, "log", log.gyro.source)


def _given_model(spec: ModelSpec, auto: bool) -> Decided[Any]:
    """The model ``--model`` names. With ``auto`` (or none given) the shipped default: it syncs the
    log (its gains and signs do not matter there) and drives the methods other than the model's own."""
    if is_auto_model(spec):
        spec = ModelChoice(None, spec.channels) if isinstance(spec, ModelChoice) and not auto else None
    model, source = resolve_model(spec)
    return Decided(model, source)


def other_inputs(log: Path | None, settings: RunSettings) -> tuple[Path, ...]:
    """The files a run reads besides the video: its log, its model file and its ``--gyro`` file."""
    gyro = settings.gyro if isinstance(settings.gyro, Path) else None
    return tuple(p for p in (log, model_file(settings.model_path), gyro) if p is not None)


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
        inputs += [v, *other_inputs(settings.controls.log_path(v), settings)]
    for v in videos:
        refuse_overwriting_inputs(
            settings.paths(v).written(settings.encoder.side_by_side, settings.plot), inputs)

