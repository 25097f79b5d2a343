"""``stabcli compare``: every smoothing method on the same measured motion, one report."""

from __future__ import annotations

from pathlib import Path

import click

from stabcli.cli.options import (
    Commands,
    InputFile,
    ModelOption,
    commands_options,
    compensation_options,
    estimation_options,
)
from stabcli.cli.progress import steps_bar
from stabcli.cli.running import run
from stabcli.config import AUTO_MODEL, MODEL_NAMES, CompensationConfig, EstimationConfig, StabilizerConfig
from stabcli.errors import ConfigError
from stabcli.smoothers.registry import COMPARE_METHODS, auto_variant


@click.command(short_help="Compare smoothing methods on the same measured motion.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@commands_options(required=False, pattern_help=(
    "Control log of each input from its name, e.g. '{stem}.csv' (relative to the video's folder)."))
@click.option("--model", "model_path", type=ModelOption, default=None, metavar="|".join(MODEL_NAMES) + "|FILE",
              help="Vehicle model for kalman-control: a model JSON file or a shipped model (default, fpv; as in "
                   "stabilize) [default: default].")
@click.option("--truth", type=InputFile, default=None,
              help="truth.csv of a stabcli synth flight: adds RMSE (eq. 10 and view centre) and latency.")
@click.option("--truth-pattern", default=None, metavar="PATTERN",
              help="truth.csv of each input from its name, e.g. '{dir}/truth.csv' or '{stem}.truth.csv'.")
@click.option("--methods", default=None, metavar="A,B,...",
              help=f"Comma-separated smoothing methods [default: all: {', '.join(COMPARE_METHODS)}; "
                   f"{auto_variant().name}: kalman-control with the model identified on each video, as "
                   f"stabilize --model auto].")
@estimation_options
@compensation_options
@click.option("--plots/--no-plots", default=True, show_default=True,
              help="Write PNG plots of every method's intended path and correction per input (needs matplotlib).")
@click.option("--videos", "write_videos", is_flag=True,
              help="Also write each method's stabilized video (and params CSV) into DIR/videos/METHOD/.")
@click.option("-o", "--output-dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for compare.csv, compare.json, compare.md and the plots.")
@click.option("-q", "--quiet", is_flag=True, help="No progress lines and no table on stderr.")
def compare(videos: tuple[Path, ...], commands: Commands, model_path: Path | str | None, truth: Path | None,
            truth_pattern: str | None, methods: str | None, estimation: EstimationConfig,
            compensation: CompensationConfig, plots: bool, write_videos: bool, output_dir: Path,
            quiet: bool) -> None:
    """Compare smoothing methods on the same estimated motion (the paper's Tables 2-4).

    Estimates each VIDEO's motion once, smooths it with every method, bounds the
    corrections by the same crop budget and measures ITF, RMSE against the
    truth (with --truth), latency, stability, cropping, distortion and speed.
    Writes compare.csv, compare.json and compare.md (one row per method;
    several inputs give one table across videos) and PNG plots.
    """
    from stabcli.evaluate.compare import compare_videos
    from stabcli.jobs.settings import pattern_path

    controls = commands.controls
    chosen = list(COMPARE_METHODS) if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
    unknown = [m for m in chosen if m not in COMPARE_METHODS]
    if unknown or not chosen:
        raise click.BadParameter(f"unknown method(s) {', '.join(unknown) or '(none)'}; "
                                 f"choose from {', '.join(COMPARE_METHODS)}", param_hint="--methods")
    if controls.path is not None and (len(videos) > 1 or controls.pattern):
        raise click.UsageError("--controls names one log; for several videos use --controls-pattern")
    if truth is not None and len(videos) > 1:
        raise click.UsageError("--truth names one file; for several videos use --truth-pattern")
    if not isinstance(controls.offset, float):
        raise click.UsageError("compare needs --controls-offset SECONDS (stabilize --controls-offset auto finds it)")
    if model_path == AUTO_MODEL:
        raise click.BadParameter("compare takes one model for every video (a model JSON, default or fpv); the "
                                 f"model identified on each video is the method {auto_variant().name}",
                                 param_hint="--model")
    if controls.pattern is not None:
        try:
            pattern_path(controls.pattern, videos[0])
        except ConfigError as exc:
            raise click.UsageError(f"--controls-pattern {exc}") from None
    config = StabilizerConfig(estimation=estimation, compensation=compensation)

    def job() -> list[Path]:
        steps = len(videos) * (1 + len(chosen) * (2 if write_videos else 1))
        with steps_bar(quiet, steps) as step:
            return compare_videos(list(videos), output_dir, methods=chosen, config=config, controls=controls,
                                  model=commands.model(model_path), truth=truth, truth_pattern=truth_pattern,
                                  plots=plots, write_videos=write_videos, progress=step)

    paths = run(job)
    if not quiet:
        click.echo(paths[2].read_text(), err=True)
