"""``stabcli stabilize``: check the arguments, build the run's settings, report each input's result."""

from __future__ import annotations

import sys
from contextlib import AbstractContextManager
from dataclasses import replace
from pathlib import Path

import click

from stabcli.cli.options import (
    MODEL_METAVAR,
    Commands,
    InputFile,
    ModelOption,
    OutputOptions,
    commands_options,
    encoder_options,
    estimation_options,
    filter_options,
    output_options,
    stabilize_compensation_options,
)
from stabcli.cli.progress import frame_count, frames_bar, on_terminal
from stabcli.cli.running import EXIT_INCOMPLETE, run
from stabcli.config import (
    FAILURE_POLICIES,
    CompensationConfig,
    EncoderConfig,
    EstimationConfig,
    FilterConfig,
    StabilizerConfig,
)
from stabcli.errors import ConfigError
from stabcli.smoothers.registry import METHOD_NAMES
from stabcli.types import ProgressCallback

#: An output folder named like this is almost surely a mistyped output file.
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".ts")


@click.command(short_help="Stabilize videos, with the pilot's commands when given.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@commands_options(required=False, pattern_help=(
    "Control log of each input from its name, e.g. '{stem}.mcap' or 'logs/{stem}.csv' "
    "(relative to the video's folder; {stem}, {name}, {dir} are replaced). For batch runs."))
@click.option("--require-controls", is_flag=True,
              help="With --controls-pattern: an input whose log is missing fails [default: it is stabilized "
                   "without commands, with a warning].")
@click.option("--model", "model_path", type=ModelOption, default=None, metavar=MODEL_METAVAR,
              help="Vehicle model: auto (identified on this flight by an analysis pass, as stabcli identify does; "
                   "each channel uses its fitted commands only where their held-out error is clearly below no "
                   "input, else the no-command filter; the final line and the summary's model.auto say which), "
                   "a model JSON file (stabcli identify writes one) or a shipped model: default "
                   "(an angle-mode quadrotor with a forward camera, paper Table 1: scale <- pitch, x <- roll + yaw, "
                   "y <- altitude) or fpv (an acro FPV quad with a hard-mounted camera: angle <- roll, x <- yaw, "
                   "y <- pitch) [default: auto; other methods than kalman-control: default].")
@filter_options
@click.option("--on-failure", type=click.Choice(FAILURE_POLICIES), default="predict", show_default=True,
              help="Policy for frames whose motion cannot be estimated: predict (use the filter's prediction) or "
                   "identity (assume no motion). Either way the frame's status is in the params CSV.")
@click.option("--gyro", "gyro", default="off", show_default=True, metavar="auto|off|FILE",
              help="Fuse a gyro with the image's motion (the camera's rotation between frames): auto uses the "
                   "video's own (GoPro GPMF, DJI, Insta360, Sony: telemetry-parser), else the --controls log's "
                   "(blackbox gyroADC, ULog sensor_combined, dataflash IMU); FILE names another source. It is "
                   "synced, and its orientation, uptilt, focal length and bias are fitted on the flight; a gyro "
                   "that does not explain the image (in-camera stabilisation) is refused with a warning. The "
                   "summary's gyro says what was used.")
@click.option("--method", type=click.Choice(METHOD_NAMES), default=None,
              help="Smoothing method [default: kalman-control with commands, kalman without]. The Kalman filters "
                   "run in one causal pass; the others (as in compare) read the whole motion first.")
@estimation_options
@stabilize_compensation_options
@encoder_options
@output_options
def stabilize(videos: tuple[Path, ...], commands: Commands, require_controls: bool, model_path: Path | str | None,
              filter_config: FilterConfig,
              on_failure: str, gyro: str, method: str | None, estimation: EstimationConfig, compensation: CompensationConfig,
              encoder: EncoderConfig, output: OutputOptions) -> None:
    """Stabilize each VIDEO, using the pilot's commands when --controls (or --controls-pattern) is given.

    Writes <stem>.stabilized.mp4 (same frame count and timestamps; audio, data
    streams such as GoPro's GPMF, metadata and colour tags copied),
    <stem>.side_by_side.mp4, <stem>.params.csv (one row per frame) and
    <stem>.summary.json into --output-dir (or, for one input, -o NAME.mov: the
    video NAME.mov and NAME.params.csv, ... beside it). With several inputs, a
    failing one does not stop the others; the exit code is 1 if any failed.
    """
    from stabcli.io.stdout import StdoutLines
    from stabcli.jobs.batch import InputResult, stabilize_batch
    from stabcli.jobs.settings import RunSettings, pattern_path

    quiet, controls = output.quiet, replace(commands.controls, require=require_controls)
    if require_controls and controls.pattern is None:
        raise click.UsageError("--require-controls goes with --controls-pattern")
    out_dir, output_file, encoder = _output_names(videos, output.output_dir, encoder)
    _check_arguments(videos, controls.path, controls.pattern, out_dir)
    if not controls.given:
        _warn_unused_log_options()
    if controls.pattern is not None:
        try:
            pattern_path(controls.pattern, videos[0])
        except ConfigError as exc:
            raise click.UsageError(f"--controls-pattern {exc}") from None
    try:
        config = StabilizerConfig(estimation=estimation, filter=filter_config, compensation=compensation,
                                  on_failure=on_failure)  # type: ignore[arg-type]
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    settings = RunSettings(output_dir=out_dir, config=config, encoder=encoder, controls=controls,
                           model_path=commands.model(model_path), method=method, plot=output.plot,
                           gyro=_gyro_spec(gyro), output_file=output_file)
    _check_encoder(videos[0], encoder)
    earlier = {str(v) for v in videos if settings.paths(v).summary.exists()}
    stdout = StdoutLines()
    results: list[InputResult] = []

    def report(res: InputResult) -> None:
        results.append(res)
        if output.json_lines:
            stdout.line(res.json_line())
        if res.skipped:
            if not quiet:
                click.echo(f"{res.input}: skipped: outputs exist in {out_dir}", err=True)
            return
        if res.ok and res.input in earlier and not quiet:
            click.echo(f"{res.input}: replaced existing outputs in {out_dir}", err=True)
        if not res.ok:
            click.echo(f"Error: {res.error}", err=True)
        elif res.summary is not None:
            if not quiet:
                click.echo(res.summary.final_line(), err=True)
            for line in res.summary.warning_lines():  # warnings even with -q
                click.echo(line, err=True)

    def bar(video: Path, passes: int) -> AbstractContextManager[ProgressCallback | None]:
        frames = frame_count(video) if on_terminal(quiet) else None
        return frames_bar(video.name, quiet, frames, passes)

    def run_all() -> None:
        for res in stabilize_batch(list(videos), settings, workers=output.jobs, skip_existing=output.skip_existing,
                                   progress=bar):
            report(res)

    run(run_all)
    failed = [r for r in results if not r.ok]
    if failed:
        if len(videos) > 1 and not quiet:
            click.echo(f"{len(failed)} of {len(results)} inputs failed", err=True)
        sys.exit(1)
    if any(r.summary is not None and r.summary.incomplete for r in results):
        sys.exit(EXIT_INCOMPLETE)


#: The options that only mean something with a control log (the parameter names click gives them).
_LOG_OPTIONS = {"model_path": "--model", "controls_offset": "--controls-offset", "sync_window": "--sync-window",
                "topic": "--topic", "log": "--log", "mapping": "--map"}


def _gyro_spec(value: str) -> str | Path:
    """``--gyro``: auto, off or an existing file."""
    if value in ("auto", "off"):
        return value
    path = Path(value)
    if not path.is_file():
        raise click.BadParameter(f"{value}: no such file (give auto, off or a file with a gyro)", param_hint="--gyro")
    return path


def _warn_unused_log_options() -> None:
    """A log option given without ``--controls`` is a mistake a user should hear about, not a silent no-op."""
    ctx = click.get_current_context()
    given = [flag for name, flag in _LOG_OPTIONS.items()
             if ctx.get_parameter_source(name) == click.core.ParameterSource.COMMANDLINE]
    if given:
        click.echo(f"warning: {', '.join(given)} {'has' if len(given) == 1 else 'have'} no effect without "
                   f"--controls (or --controls-pattern): no control log is read", err=True)


def _output_names(videos: tuple[Path, ...], out: Path, encoder: EncoderConfig) -> tuple[Path, Path | None, EncoderConfig]:
    """``-o``: the output folder, or with one input a video file name (NAME.mp4, .mov, .mkv) whose suffix is
    the container unless ``--output-format`` says otherwise. Returns the folder, the file (or None) and the
    encoder settings with the container decided."""
    from stabcli.io.containers import SUFFIX_FORMATS

    ctx = click.get_current_context()
    given = ctx.get_parameter_source("output_format") == click.core.ParameterSource.COMMANDLINE
    ext = out.suffix.lower()
    if out.is_dir() or ext not in VIDEO_SUFFIXES:
        if out.exists() and not out.is_dir():
            raise click.UsageError(f"-o {out}: exists and is not a folder")
        return out, None, encoder
    if ext not in SUFFIX_FORMATS:
        raise click.UsageError(f"-o {out}: stabcli writes .mp4, .mov or .mkv files, not {ext}")
    if len(videos) > 1:
        raise click.UsageError(f"-o {out}: names one video file, and there are {len(videos)} inputs: give a folder")
    fmt = SUFFIX_FORMATS[ext]
    if given and encoder.output_format != fmt:
        raise click.UsageError(f"-o {out} is a {fmt} file name and --output-format is {encoder.output_format}: "
                               f"give one of them")
    return out.parent, out, replace(encoder, output_format=fmt)


def _check_encoder(video: Path, encoder: EncoderConfig) -> None:
    """Open the encoder once on a frame of the first input's size, in the run's container and pixel format
    (:func:`~stabcli.jobs.run.encoder_problem`): an encoder, container and pixel format that do not work
    together fail here, before any work."""
    from stabcli.errors import StabcliError
    from stabcli.io.videoreader import VideoReader
    from stabcli.jobs.run import encoder_problem

    try:
        with VideoReader(video) as reader:  # its first frame is looked at once per file: the run reuses it
            info = reader.info
    except StabcliError:
        return  # the run reports the unreadable video (or the pipe) itself
    problem = encoder_problem(encoder, info)
    if problem is not None:
        raise click.UsageError(problem)


def _check_arguments(videos: tuple[Path, ...], controls: Path | None, pattern: str | None, out_dir: Path) -> None:
    """Usage errors a run would only find later: two ways to the logs, one log for several videos, two
    inputs writing the same outputs."""
    if controls is not None and pattern is not None:
        raise click.UsageError("give --controls or --controls-pattern, not both")
    if controls is not None and len(videos) > 1:
        raise click.UsageError("--controls names one log; for several videos use --controls-pattern '{stem}.csv'")
    stems: dict[str, Path] = {}
    for v in videos:
        if v.stem in stems and stems[v.stem].resolve() != v.resolve():
            raise click.UsageError(f"{stems[v.stem]} and {v} would write the same outputs in {out_dir} "
                                   f"(same name): run them into different --output-dir folders")
        stems[v.stem] = v
