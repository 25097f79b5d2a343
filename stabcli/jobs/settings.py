"""The nouns of a ``stabilize`` run: its settings, one input's job, and the names of its outputs.

:class:`RunSettings` is what a run applies to each of its inputs (the CLI
builds it from its option bundles); :class:`StabilizeJob` is one input made
ready (its log read and aligned, its model decided: the plan's first stage);
:class:`OutputPaths` is the naming scheme of the outputs, in one place.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from stabcli.analysis.decisions import RunDecisions
from stabcli.analysis.plan import OffsetSpec, PlanState
from stabcli.config import EncoderConfig, StabilizerConfig
from stabcli.errors import ConfigError, ControlLogError
from stabcli.intention.model_choice import ModelSpec
from stabcli.io.containers import suffix
from stabcli.io.logs.series import ControlSeries
from stabcli.smoothers.registry import MethodSpec


@dataclass(frozen=True)
class OutputPaths:
    """Final output names for one input (``<stem>.*`` in the output folder)."""

    stabilized: Path
    side_by_side: Path
    params: Path
    summary: Path
    plot: Path

    @classmethod
    def for_input(cls, video: Path, output_dir: Path, output_format: str = "mp4",
                  output_file: Path | None = None) -> OutputPaths:
        """``<stem>.stabilized.<format>`` and the others in ``output_dir``; with ``output_file`` (``-o
        NAME.mov`` for one input) the stabilized video is that file and the others are named after it."""
        if output_file is not None:
            folder, stem, ext = output_file.parent, output_file.stem, output_file.suffix
            stabilized = output_file
        else:
            folder, stem, ext = output_dir, video.stem, suffix(output_format)
            stabilized = folder / f"{stem}.stabilized{ext}"
        return cls(
            stabilized,
            folder / f"{stem}.side_by_side{ext}",
            folder / f"{stem}.params.csv",
            folder / f"{stem}.summary.json",
            folder / f"{stem}.paths.png",
        )

    def all(self) -> list[Path]:
        return [self.stabilized, self.side_by_side, self.params, self.summary, self.plot]

    def written(self, side_by_side: bool, plot: bool = False) -> list[Path]:
        """The outputs a run writes (the summary last)."""
        return [self.stabilized, *([self.side_by_side] if side_by_side else []), self.params,
                *([self.plot] if plot else []), self.summary]


def pattern_path(pattern: str, video: Path) -> Path:
    """``{stem}``, ``{name}``, ``{dir}`` of the video; relative results are next to the video."""
    try:
        text = pattern.format(stem=video.stem, name=video.name, dir=str(video.parent))
    except (KeyError, IndexError, ValueError) as exc:
        raise ConfigError(f"pattern {pattern!r}: {exc} (use {{stem}}, {{name}} or {{dir}})") from None
    p = Path(text)
    return p if p.is_absolute() else video.parent / p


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
    sync_window_s : float or None
        With ``offset="auto"``: offsets searched within +- this.
    topic, mapping : str, str or None
        MCAP/bag topic and the ``--map`` spec (its log items).
    log : int or None
        The log of a file holding several (``--log N``, blackbox), from 1.
    require : bool
        ``--require-controls``: an input whose pattern log is missing fails (else it runs without
        commands, with a warning).
    """

    path: Path | None = None
    pattern: str | None = None
    offset: OffsetSpec = 0.0
    sync_window_s: float | None = None
    topic: str = "/cmd_vel"
    mapping: str | None = None
    log: int | None = None
    require: bool = False

    @property
    def given(self) -> bool:
        """Whether the run has logs at all (``--controls`` or ``--controls-pattern``)."""
        return self.path is not None or self.pattern is not None

    def log_path(self, video: Path) -> Path | None:
        """The control log ``video`` would read (None: no commands), whether or not it exists."""
        return self.path if self.pattern is None else pattern_path(self.pattern, video)

    def log_for(self, video: Path) -> Path | None:
        """The control log of ``video`` (None: no commands, also when the pattern's log is missing and
        logs are not required: :meth:`missing_log` says so)."""
        log = self.log_path(video)
        if self.missing_log(video):
            if self.require:
                raise ControlLogError(f"{log}: no such control log (from --controls-pattern for {video}; "
                                      f"--require-controls)")
            return None
        return log

    def missing_log(self, video: Path) -> bool:
        """Whether ``--controls-pattern`` names a log for ``video`` that does not exist."""
        log = self.log_path(video)
        return self.pattern is not None and log is not None and not log.exists()


@dataclass(frozen=True)
class RunSettings:
    """Everything a ``stabilize`` run applies to each of its inputs.

    ``config.use_controls`` is decided per input (whether it has a log).
    """

    output_dir: Path
    config: StabilizerConfig = field(default_factory=StabilizerConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    controls: ControlsOptions = field(default_factory=ControlsOptions)
    #: A model file, a shipped model's name (--model), a ModelChoice (--map CHANNEL=...), "auto" or None.
    model_path: ModelSpec = None
    #: ``--method`` (None: the registry's default with or without commands).
    method: str | None = None
    plot: bool = False
    #: ``--gyro``: "off", "auto" (the video's own gyro, else the log's) or a file's path.
    gyro: str | Path = "off"
    #: ``-o NAME.mp4|.mov|.mkv`` for one input: the stabilized video's name (None: ``output_dir``'s naming).
    output_file: Path | None = None

    def paths(self, video: Path) -> OutputPaths:
        """The outputs of ``video`` in this run."""
        return OutputPaths.for_input(video, self.output_dir, self.encoder.output_format, self.output_file)


@dataclass(frozen=True)
class StabilizeJob:
    """One input made ready: the plan after its first stage (log aligned, model decided).

    Attributes
    ----------
    video, output_dir : Path
    plan : PlanState
        The run's settings, method, aligned log and decisions so far
        (:func:`stabcli.jobs.prepare.prepare_job`).
    encoder : EncoderConfig
    other_inputs : tuple of Path
        Files the run reads besides the video (control log, model): never
        written over, never cleaned up.
    plot : bool
        Also write ``<stem>.paths.png`` (needs matplotlib).
    """

    video: Path
    output_dir: Path
    plan: PlanState
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    other_inputs: tuple[Path, ...] = ()
    plot: bool = False
    #: ``-o NAME.mov`` for one input (see :meth:`OutputPaths.for_input`).
    output_file: Path | None = None

    @property
    def paths(self) -> OutputPaths:
        """This job's outputs."""
        return OutputPaths.for_input(self.video, self.output_dir, self.encoder.output_format, self.output_file)

    @property
    def config(self) -> StabilizerConfig:
        return self.plan.config

    @property
    def method(self) -> MethodSpec:
        return self.plan.method

    @property
    def controls(self) -> ControlSeries | None:
        """The log, aligned with the video (None: no commands)."""
        return self.plan.controls

    @property
    def decisions(self) -> RunDecisions:
        return self.plan.decisions

    @property
    def inputs(self) -> tuple[Path, ...]:
        return (self.video, *self.other_inputs)
