"""The ``stabcli`` command line: parse options, call the library, map errors.

Exit codes: 0 success, 1 a stabcli error (one line on stderr naming the file
and the problem), 2 usage error (click), 3 done but an input was incomplete
(truncated: what could be decoded was stabilized, the summary says where it
stopped), 130 interrupted (Ctrl-C) and 143 terminated (SIGTERM), in both cases
after the temporaries were removed.
"""

from __future__ import annotations

import math
import os
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from stabcli import __version__
from stabcli.config import (
    AUTO_MODEL,
    BORDERS,
    CROP_MODES,
    DEFAULT_MAX_ROTATION_DEG,
    FAILURE_POLICIES,
    FEATURES,
    HORIZON_MODES,
    LEVEL_MAX_ROTATION_DEG,
    MAX_HYPOTHESES,
    MODEL_NAMES,
    NOISE_MODES,
    RANSAC_VARIANTS,
    CompensationConfig,
    EncoderConfig,
    EstimationConfig,
    FilterConfig,
    StabilizerConfig,
)
from stabcli.errors import ConfigError, OverwriteError, StabcliError, Terminated
from stabcli.smoothers.registry import COMPARE_METHODS, METHOD_NAMES, auto_variant
from stabcli.synth.config import SHAKE_KINDS

if TYPE_CHECKING:
    from stabcli.jobs.batch import InputResult
    from stabcli.jobs.settings import ControlsOptions

F = TypeVar("F", bound=Callable[..., Any])

InputFile = click.Path(exists=True, dir_okay=False, readable=True, path_type=Path)
#: An output folder named like this is almost surely a mistyped output file.
VIDEO_SUFFIXES = (".mp4", ".mov", ".m4v", ".mkv", ".avi", ".webm", ".ts")


#: Exit code when every input was processed but some input was cut short
#: (a truncated file): the frames before the damage were stabilized and written.
EXIT_INCOMPLETE = 3


#: Signals that end a run cleanly (temporaries removed): exit 128 + the signal number.
TERMINATING_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


@contextmanager
def _signals() -> Iterator[None]:
    def on_term(signum: int, frame: object) -> None:
        raise Terminated(signum)

    previous = {sig: signal.signal(sig, on_term) for sig in TERMINATING_SIGNALS}
    # A file-size limit (ulimit -f) must fail the write with a clear error,
    # not kill the process and leave the temporaries behind.
    if hasattr(signal, "SIGXFSZ"):
        previous[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _run(fn: Callable[[], Any]) -> Any:
    """Run a library call with stabcli's error -> exit code mapping."""
    try:
        with _signals():
            return fn()
    except OverwriteError as exc:
        raise click.UsageError(str(exc)) from None
    except StabcliError as exc:
        raise click.ClickException(str(exc)) from None
    except KeyboardInterrupt:
        click.echo("stabcli: interrupted, partial outputs removed", err=True)
        sys.exit(130)
    except Terminated as exc:
        click.echo("stabcli: terminated, partial outputs removed", err=True)
        sys.exit(128 + exc.signum)


class FiniteFloatRange(click.FloatRange):
    """``click.FloatRange`` that also refuses NaN and infinities (a usage error, before any work)."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        out = super().convert(value, param, ctx)
        if isinstance(out, float) and not math.isfinite(out):
            self.fail(f"{value!r} is not a finite number", param, ctx)
        return out


if TYPE_CHECKING:
    _OffsetBase = click.ParamType[float | str]  # generic from click 8.4
else:
    _OffsetBase = click.ParamType


class OffsetType(_OffsetBase):
    """Seconds, ``auto`` (cross-correlation) or ``creation-time`` (absolute clocks)."""

    name = "SECONDS|auto|creation-time"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float | str:
        if isinstance(value, (int, float)):
            return float(value)
        text = str(value).strip().lower()
        if text in ("auto", "creation-time"):
            return text
        try:
            f = float(text)
        except ValueError:
            self.fail(f"{value!r} is not a number of seconds, 'auto' or 'creation-time'", param, ctx)
        if not math.isfinite(f) or abs(f) > 1e7:
            self.fail(f"{value!r} is not a finite offset", param, ctx)
        return f


ControlsPath = click.Path(exists=True, file_okay=True, dir_okay=True, readable=True, path_type=Path)


if TYPE_CHECKING:
    _ModelBase = click.ParamType[Path | str]
else:
    _ModelBase = click.ParamType


class ModelType(_ModelBase):
    """A shipped model's name (``default``, ``fpv``: :data:`stabcli.config.MODEL_NAMES`) or a model JSON file.

    A name wins over a file of that name in the working folder (write ``./fpv`` for the file).
    """

    name = "|".join((AUTO_MODEL, *MODEL_NAMES)) + "|FILE"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Path | str:
        if isinstance(value, Path):
            return value
        if str(value) in MODEL_NAMES or str(value) == AUTO_MODEL:
            return str(value)
        path = InputFile.convert(value, param, ctx)
        return Path(path)


ModelOption = ModelType()
MODEL_METAVAR = "|".join((AUTO_MODEL, *MODEL_NAMES)) + "|FILE"


def controls_options(required: bool) -> Callable[[F], F]:
    """--controls, --controls-offset, --topic, --map (CSV, MCAP, ROS 1 bag, ROS 2 bag folder)."""

    def deco(fn: F) -> F:
        opts = [
            click.option("--controls", type=ControlsPath, required=required, default=None,
                         help="Control commands: a CSV (header time,roll,pitch,yaw,altitude; time in s from the "
                              "first frame; commands in [-1, 1]), an MCAP file, a ROS 1 .bag, a ROS 2 bag folder, or "
                              "a flight-controller log: Betaflight/INAV blackbox (.bbl, .bfl, or the CSV of "
                              "blackbox_decode), PX4 ULog (.ulg), ArduPilot dataflash (.bin, .log), or an "
                              "EdgeTX/OpenTX radio log (.csv)."
                              + ("" if required else " Without it the no-input filter runs.")),
            click.option("--controls-offset", type=OffsetType(), default=0.0, show_default=True,
                         help="Seconds added to the log's times: CSV time t (or, for MCAP/bags, the time since the "
                              "log's first message) is video time t + offset. 'auto': found by cross-correlating the "
                              "motion the model predicts from the commands with the motion measured in the video "
                              "(refused when the correlation is too weak); 'creation-time': from the MP4's "
                              "creation_time and the log's absolute clock (MCAP, bags, flight-controller logs with GPS/RTC time)."),
            click.option("--sync-window", type=FiniteFloatRange(0.1, 3600.0), default=10.0, show_default=True,
                         help="With --controls-offset auto: search offsets within +-this many seconds."),
            click.option("--topic", default="/cmd_vel", show_default=True,
                         help="Topic of the commands in an MCAP file or ROS bag (geometry_msgs Twist or TwistStamped). "
                              "In a flight-controller log the sticks unless given: blackbox rcCommand or setpoint "
                              "(N or rcCommand:N: the N-th log of the file), ULog manual_control_setpoint, "
                              "vehicle_rates_setpoint, vehicle_attitude_setpoint or any topic with --map (NAME:I: "
                              "instance I), dataflash RCIN, ATT, RATE or any message with --map."),
            click.option("--map", "mapping", default=None, metavar="SPEC",
                         help="Where each command comes from: comma-separated NAME=SOURCE items. SOURCE is a "
                              "message field (ROS logs; default: roll=-linear.y, pitch=linear.x, yaw=-angular.z, "
                              "altitude=linear.z), a flight-log field (roll=rcCommand[0]/500, "
                              "pitch=-(C2-1500)/500; defaults in the README) or a CSV column (roll=ail, pitch=-ele, "
                              "time=t), with an optional sign, factor, divisor and offset: yaw=0.01*yaw_deg. "
                              "Items named after a motion channel say which commands drive it in the vehicle model: "
                              "angle=roll, x=roll+yaw, scale=none (stabilize, compare: the model's inputs of those "
                              "commands; identify: fit exactly those instead of searching)."),
        ]
        for opt in reversed(opts):
            fn = opt(fn)
        return fn

    return deco


def _split_map(mapping: str | None) -> tuple[str | None, dict[str, tuple[str, ...]]]:
    """``--map``'s log items and its channel items (``angle=roll``); a bad channel item is a usage error."""
    from stabcli.io.logs.mapping import split_channel_items

    try:
        return split_channel_items(mapping)
    except ConfigError as exc:
        raise click.BadParameter(str(exc), param_hint="--map") from None


def _with_channels(model_path: Path | str | None, channels: dict[str, tuple[str, ...]]) -> Any:
    """``--model`` with ``--map``'s channel items (a :class:`~stabcli.intention.model_choice.ModelChoice`)."""
    if not channels:
        return model_path
    from stabcli.intention.model_choice import ModelChoice

    return ModelChoice(model_path, channels)


def _estimation(features: str, ransac: str, hypotheses: int, analysis_scale: float | None,
                seed: int) -> EstimationConfig:
    return EstimationConfig(features=features, ransac=ransac, hypotheses=hypotheses,  # type: ignore[arg-type]
                            analysis_scale=analysis_scale, seed=seed)


def _compensation(margin: float, max_shift: float | None, max_rotation: float | None, max_zoom: float,
                  border: str, crop_mode: str, window: str) -> CompensationConfig:
    return CompensationConfig(margin=margin, max_shift_px=max_shift, max_rotation_deg=max_rotation,
                              max_zoom=max_zoom, border=border, crop=crop_mode,  # type: ignore[arg-type]
                              project=window == "project")


def _controls(controls: Path | None, pattern: str | None, offset: float | str, sync_window: float, topic: str,
              mapping: str | None, first_video: Path | None = None) -> ControlsOptions:
    """The controls options; a pattern that cannot be formatted is a usage error."""
    from stabcli.jobs.settings import ControlsOptions, pattern_path

    if pattern is not None and first_video is not None:
        try:
            pattern_path(pattern, first_video)
        except ConfigError as exc:
            raise click.UsageError(f"--controls-pattern {exc}") from None
    return ControlsOptions(path=controls, pattern=pattern, offset=offset,  # type: ignore[arg-type]
                           sync_window_s=sync_window, topic=topic, mapping=mapping)


@contextmanager
def _progress(label: str, quiet: bool, total: int | None = None) -> Iterator[Callable[[int], None] | None]:
    """A tqdm frame counter on a terminal (stderr), nothing otherwise."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="frame", desc=label, file=sys.stderr, leave=False) as bar:
        def update(n: int) -> None:
            bar.update(n)

        yield update


class _Stdout:
    """Lines for stdout that survive a closed pipe (``stabcli ... --json-lines | head -n1``).

    A reader that went away is not a failure of the inputs: the run goes on,
    the remaining lines are dropped, and the exit code is the run's own
    (what Unix tools do under the SIGPIPE convention, minus the dying).
    """

    def __init__(self) -> None:
        self.closed = False

    def line(self, text: str) -> None:
        if self.closed:
            return
        try:
            click.echo(text)
            sys.stdout.flush()
        except BrokenPipeError:
            self.closed = True
            # Python would report the broken pipe again when it flushes at exit.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)


@contextmanager
def _steps(quiet: bool, total: int) -> Iterator[Callable[[str], None] | None]:
    """A tqdm bar of named steps on a terminal (stderr), nothing otherwise."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="step", file=sys.stderr, leave=False) as bar:
        def step(message: str) -> None:
            bar.set_description(message[-50:])
            bar.update(1)

        yield step


def _frame_count(video: Path) -> int | None:
    """The container's frame count for a progress bar (None when unknown or unreadable)."""
    from stabcli.io.videoreader import VideoReader

    try:
        with VideoReader(video) as r:
            return r.info.frames or None
    except StabcliError:
        return None


def estimation_options(fn: F) -> F:
    """Options of the inter-frame motion estimation (paper section 2)."""
    d = EstimationConfig()
    opts = [
        click.option("--features", type=click.Choice(FEATURES), default=d.features, show_default=True,
                     help="Feature type: klt (GFTT corners + pyramidal Lucas-Kanade), orb or sift "
                          "(nearest neighbour with cross-check / ratio test). SURF is not in the OpenCV wheels."),
        click.option("--ransac", type=click.Choice(RANSAC_VARIANTS), default=d.ransac, show_default=True,
                     help="photometric: the paper's Algorithm 1 (minimum grey-level cost); "
                          "inliers: OpenCV's inlier-count RANSAC."),
        click.option("--hypotheses", type=click.IntRange(1, MAX_HYPOTHESES), default=d.hypotheses, show_default=True,
                     help="Number of 4-point homography hypotheses of the photometric RANSAC (with klt's adaptive "
                          "stop, up to 8x this many while the RANSAC bound asks for more)."),
        click.option("--analysis-scale", type=FiniteFloatRange(0.05, 1.0), default=None,
                     help="Scale of the frames the features are computed on "
                          "[default: 1.0 for klt, 0.5 for orb and sift; at most 1280 px wide]."),
        click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=d.seed, show_default=True,
                     help="Seed of RANSAC's sampling (the same input gives the same output)."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


def compensation_options(fn: F) -> F:
    """Options of the motion compensation (crop budget and borders)."""
    d = CompensationConfig()
    opts = [
        click.option("--margin", type=FiniteFloatRange(0.0, 0.3), default=d.margin, show_default=True,
                     help="Crop budget: largest shift correction as a fraction of the width (x) and height (y)."),
        click.option("--max-shift", type=FiniteFloatRange(0.0, 10000.0), default=None,
                     help="Largest shift correction in pixels for both axes (overrides --margin)."),
        click.option("--max-rotation", type=FiniteFloatRange(0.0, 30.0), default=None,
                     help=f"Largest rotation correction, degrees [default: {DEFAULT_MAX_ROTATION_DEG:g}; "
                          f"{LEVEL_MAX_ROTATION_DEG:g} for a level horizon with --crop fit, which takes only "
                          f"what the video needs]."),
        click.option("--max-zoom", type=FiniteFloatRange(0.0, 0.3), default=d.max_zoom, show_default=True,
                     help="Largest scale correction as a fraction (0.03 = 3 %)."),
        click.option("--border", type=click.Choice(BORDERS), default=d.border, show_default=True,
                     help="Uncovered borders: crop (one fixed zoom that hides them; its factor is in the summary), "
                          "black, replicate or reflect."),
        click.option("--crop", "crop_mode", type=click.Choice(CROP_MODES), default=d.crop, show_default=True,
                     help="With --border crop: fit (a first pass over the video sizes the bounds to the corrections "
                          "it needs, within the budget, and the zoom to the largest any frame's correction needs; "
                          "the filter stays causal) or fixed (the zoom of the whole budget, one pass, for "
                          "streaming)."),
        click.option("--window", type=click.Choice(("project", "clamp")), default="project" if d.project else "clamp",
                     show_default=True,
                     help="Where a correction reaches the crop window: project (the no-command filter continues "
                          "from the pose shown, so its lag never grows beyond the window) or clamp (only the "
                          "output is limited; the filter goes on from the pose it could not show)."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


def _check_codec(ctx: click.Context, param: click.Parameter, value: str) -> str:
    from stabcli.io.videowriter import video_encoder_problem

    problem = video_encoder_problem(value)
    if problem is not None:
        raise click.BadParameter(problem)
    return value


def encoder_options(fn: F) -> F:
    """Options of the video encoder."""
    d = EncoderConfig()
    opts = [
        click.option("--codec", default=d.codec, show_default=True, callback=_check_codec,
                     help="Video encoder of the PyAV/FFmpeg build (libx264, libx265, libvpx-vp9, mpeg4, ...)."),
        click.option("--crf", type=click.IntRange(0, 63), default=d.crf, show_default=True,
                     help="Constant rate factor (lower is better quality)."),
        click.option("--preset", default=d.preset, show_default=True, help="Encoder preset (x264/x265)."),
        click.option("--side-by-side/--no-side-by-side", default=d.side_by_side, show_default=True,
                     help="Also write <stem>.side_by_side.mp4 (original | stabilized)."),
        click.option("--side-by-side-scale", type=FiniteFloatRange(0.1, 1.0), default=d.side_by_side_scale,
                     show_default=True, help="Size of each half of the side-by-side video relative to the input."),
        click.option("--side-by-side-preset", default=d.side_by_side_preset, show_default=True,
                     help="Encoder preset of the side-by-side video (a fast one keeps its cost small)."),
        click.option("--side-by-side-crf", type=click.IntRange(0, 63), default=d.side_by_side_crf,
                     show_default=True, help="Constant rate factor of the side-by-side video."),
    ]
    for opt in reversed(opts):
        fn = opt(fn)
    return fn


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="stabcli")
def cli() -> None:
    """Stabilize drone video with the pilot's control commands (Aguilar & Angulo).

    Run `stabcli COMMAND --help` for the options of each command.
    """


def zoom_words(zoom: float) -> str:
    """The crop in plain words for the final line: ``zoom 1.050: 4.8 % of the width and height cropped``
    (the summary's ``crop.cropped_fraction``)."""
    cropped = 100.0 * (1.0 - 1.0 / zoom) if zoom > 0 else 0.0
    if cropped < 0.05:
        return f"zoom {zoom:.3f}: nothing cropped"
    return f"zoom {zoom:.3f}: {cropped:.1f} % of the width and height cropped"


@cli.command(short_help="Stabilize videos, with the pilot's commands when given.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@controls_options(required=False)
@click.option("--controls-pattern", default=None, metavar="PATTERN",
              help="Control log of each input from its name, e.g. '{stem}.mcap' or 'logs/{stem}.csv' "
                   "(relative to the video's folder; {stem}, {name}, {dir} are replaced). For batch runs.")
@click.option("--model", "model_path", type=ModelOption, default=None, metavar=MODEL_METAVAR,
              help="Vehicle model: auto (identified on this flight by an analysis pass, as stabcli identify does; "
                   "each channel uses its fitted commands only where their held-out error is clearly below no "
                   "input, else the no-command filter; the final line and the summary's model.auto say which), "
                   "a model JSON file (stabcli identify writes one) or a shipped model: default "
                   "(an angle-mode quadrotor with a forward camera, paper Table 1: scale <- pitch, x <- roll + yaw, "
                   "y <- altitude) or fpv (an acro FPV quad with a hard-mounted camera: angle <- roll, x <- yaw, "
                   "y <- pitch) [default: auto; other methods than kalman-control: default].")
@click.option("--fallback/--no-fallback", default=True, show_default=True,
              help="Lower the command model's weight on a channel while it keeps disagreeing with the measured motion.")
@click.option("--horizon", type=click.Choice(HORIZON_MODES), default="auto", show_default=True,
              help="The roll (no command drives it): level (hold the horizon; it only creeps), follow (follow slow "
                   "roll: handheld, banked turns) or auto (level unless the measured roll's 2 s average wanders "
                   "beyond 2 degrees; decided from the first pass of --crop fit, else follow).")
@click.option("--noise", type=click.Choice(NOISE_MODES), default="fixed", show_default=True,
              help="The filter's jitter levels: fixed (the built-in levels) or auto (measured on each video from "
                   "its first pass: the shake it should remove; a one-pass run, --crop fixed without --model "
                   "auto, keeps the built-in levels). auto smooths strong shake more but lags the intended path "
                   "more. The summary's noise section has both.")
@click.option("--model-noise", type=click.Choice(NOISE_MODES), default="auto", show_default=True,
              help="With commands: how far the filter trusts the command model. auto: per commanded channel, "
                   "the model noise (0.1-1x the built-in level) and the shake around the model's path (1-3x the "
                   "jitter level) under which the model predicts this flight's measured path best (maximum "
                   "likelihood on the first pass: --crop fit's or --model auto's): a model that fits the "
                   "flight removes more shake. fixed: the built-in levels. The summary's noise.model_noise has "
                   "the choice and its evidence.")
@click.option("--on-failure", type=click.Choice(FAILURE_POLICIES), default="predict", show_default=True,
              help="Policy for frames whose motion cannot be estimated: predict (use the filter's prediction) or "
                   "identity (assume no motion). Either way the frame's status is in the params CSV.")
@click.option("--method", type=click.Choice(METHOD_NAMES), default=None,
              help="Smoothing method [default: kalman-control with commands, kalman without]. The Kalman filters "
                   "run in one causal pass; the others (as in compare) read the whole motion first.")
@estimation_options
@compensation_options
@encoder_options
@click.option("-o", "--output-dir", type=click.Path(file_okay=False, path_type=Path), default=Path("stabilized"),
              show_default=True, help="Folder for <stem>.stabilized.mp4, .side_by_side.mp4, .params.csv, .summary.json.")
@click.option("-j", "--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Inputs processed in parallel (processes).")
@click.option("--skip-existing", is_flag=True,
              help="Skip inputs whose <stem>.summary.json already exists in the output folder (outputs are "
                   "published together, so an existing summary means a finished run).")
@click.option("--json-lines", is_flag=True,
              help="Print one JSON line per input on stdout (input, ok, frames, outputs, or the error).")
@click.option("--plot", "plot", is_flag=True,
              help="Also write <stem>.paths.png: per channel the measured and intended paths and the correction "
                   "within the crop budget (needs matplotlib: pip install 'stabcli[plot]').")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no final lines.")
def stabilize(videos: tuple[Path, ...], controls: Path | None, controls_offset: float | str, sync_window: float,
              topic: str,
              mapping: str | None, controls_pattern: str | None, model_path: Path | str | None, fallback: bool,
              horizon: str, noise: str, model_noise: str, on_failure: str, method: str | None, features: str, ransac: str, hypotheses: int, analysis_scale: float | None, seed: int,
              margin: float, max_shift: float | None, max_rotation: float | None, max_zoom: float, border: str, crop_mode: str, window: str,
              codec: str, crf: int, preset: str, side_by_side: bool, side_by_side_scale: float,
              side_by_side_preset: str, side_by_side_crf: int,
              output_dir: Path, jobs: int, skip_existing: bool, json_lines: bool, plot: bool, quiet: bool) -> None:
    """Stabilize each VIDEO, using the pilot's commands when --controls (or --controls-pattern) is given.

    Writes <stem>.stabilized.mp4 (same frame count and timestamps, audio
    copied), <stem>.side_by_side.mp4, <stem>.params.csv (one row per frame) and
    <stem>.summary.json into --output-dir. With several inputs, a failing one
    does not stop the others; the exit code is 1 if any failed.
    """
    from stabcli.jobs.batch import skipped_result, stabilize_input, stabilize_many
    from stabcli.jobs.prepare import check_batch, input_plan
    from stabcli.jobs.settings import OutputPaths, RunSettings

    if output_dir.suffix.lower() in VIDEO_SUFFIXES and not output_dir.is_dir():
        raise click.UsageError(f"-o {output_dir}: names the output folder, and this looks like a video file name "
                               f"(stabcli writes <stem>.stabilized.mp4 and the other outputs into the folder)")
    if controls is not None and controls_pattern is not None:
        raise click.UsageError("give --controls or --controls-pattern, not both")
    if controls is not None and len(videos) > 1:
        raise click.UsageError("--controls names one log; for several videos use --controls-pattern '{stem}.csv'")
    stems: dict[str, Path] = {}
    for v in videos:
        if v.stem in stems and stems[v.stem].resolve() != v.resolve():
            raise click.UsageError(f"{stems[v.stem]} and {v} would write the same outputs in {output_dir} "
                                   f"(same name): run them into different --output-dir folders")
        stems[v.stem] = v
    log_map, channel_map = _split_map(mapping)
    settings = RunSettings(
        output_dir=output_dir,
        config=StabilizerConfig(
            estimation=_estimation(features, ransac, hypotheses, analysis_scale, seed),
            filter=FilterConfig(fallback=fallback, horizon=horizon, noise=noise,  # type: ignore[arg-type]
                                model_noise=model_noise),  # type: ignore[arg-type]
            compensation=_compensation(margin, max_shift, max_rotation, max_zoom, border, crop_mode, window),
            on_failure=on_failure,  # type: ignore[arg-type]
        ),
        encoder=EncoderConfig(codec=codec, crf=crf, preset=preset, side_by_side=side_by_side,
                              side_by_side_scale=side_by_side_scale, side_by_side_preset=side_by_side_preset,
                              side_by_side_crf=side_by_side_crf),
        controls=_controls(controls, controls_pattern, controls_offset, sync_window, topic, log_map, videos[0]),
        model_path=_with_channels(model_path, channel_map),
        method=method,
        plot=plot,
    )
    if plot:
        from stabcli.io.figures import pyplot

        _run(pyplot)  # matplotlib missing: say so before any work
    _run(lambda: check_batch(list(videos), settings))
    results: list[InputResult] = []
    stdout = _Stdout()

    earlier = {str(v) for v in videos if OutputPaths.for_input(v, output_dir).summary.exists()}

    def report(res: InputResult) -> None:
        results.append(res)
        if json_lines:
            stdout.line(res.json_line())
        if res.skipped:
            if not quiet:
                click.echo(f"{res.input}: skipped: outputs exist in {output_dir}", err=True)
            return
        if res.ok and res.input in earlier and not quiet:
            click.echo(f"{res.input}: replaced existing outputs in {output_dir}", err=True)
        if not res.ok:
            click.echo(f"Error: {res.error}", err=True)
        elif not quiet and res.summary is not None:
            click.echo(res.summary.final_line(), err=True)
            for line in res.summary.warning_lines():
                click.echo(line, err=True)

    def run_all() -> None:
        todo: list[Path] = []
        for v in dict.fromkeys(videos):
            done = skipped_result(v, settings) if skip_existing else None
            if done is not None:
                report(done)
            else:
                todo.append(v)
        if jobs == 1 or len(todo) <= 1:
            for v in todo:
                frames = _frame_count(v) if not quiet and sys.stderr.isatty() else None
                total = frames * input_plan(settings, settings.controls.given).passes if frames else None
                with _progress(v.name, quiet, total) as bar:
                    report(stabilize_input(v, settings, bar))
            return
        for res in stabilize_many(todo, settings, jobs):
            report(res)

    _run(run_all)
    failed = [r for r in results if not r.ok]
    if failed:
        if len(videos) > 1 and not quiet:
            click.echo(f"{len(failed)} of {len(results)} inputs failed", err=True)
        sys.exit(1)
    if any(r.summary is not None and not r.summary.complete for r in results):
        sys.exit(EXIT_INCOMPLETE)


@cli.command(short_help="Learn a vehicle model from one flight and its commands.")
@click.argument("video", type=InputFile)
@controls_options(required=True)
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Model JSON to write (read by stabilize --model).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for PNG figures like the paper's Fig. 4 (static model) and Fig. 6 (measured vs model).")
@estimation_options
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no fit report.")
def identify(video: Path, controls: Path, controls_offset: float | str, sync_window: float, topic: str,
             mapping: str | None, output: Path,
             plot_dir: Path | None,
             features: str, ransac: str, hypotheses: int, analysis_scale: float | None, seed: int,
             quiet: bool) -> None:
    """Learn a vehicle model from one flight (VIDEO + its commands).

    Measures the camera path exactly as stabilize does, then finds which
    commands drive which channel (angle, scale, x, y: every pair is tried and
    kept where its error on held-out time blocks clearly improves on no input),
    fits each pair's first order plus dead time dynamics (Kp, Tp, Td) and
    chooses its static part (saturation L tanh(q/L), monotone 5-neuron network
    or the paper's 5th-degree polynomial) by held-out error. Prints the fit
    table with held-out errors, the mapping found and which kind of vehicle
    the flight looks like (angle-mode forward camera, Table 1; or acro FPV),
    and writes the model JSON.
    """
    from stabcli.intention.identify import format_report
    from stabcli.io.figures import identification_plot_paths
    from stabcli.jobs.identify import identify_file
    from stabcli.jobs.prepare import refuse_overwriting_inputs

    if not isinstance(controls_offset, float):
        raise click.UsageError("identify needs --controls-offset SECONDS (find it once with stabilize "
                               "--controls-offset auto; its summary has controls.offset_s)")
    log_map, channel_map = _split_map(mapping)
    options = _controls(controls, None, controls_offset, sync_window, topic, log_map)
    written = [output, *(identification_plot_paths(plot_dir) if plot_dir is not None else [])]
    _run(lambda: refuse_overwriting_inputs(written, [video, controls]))

    def job() -> Any:
        with _progress(video.name, quiet) as bar:
            return identify_file(video, controls, output, controls=options,
                                 estimation=_estimation(features, ransac, hypotheses, analysis_scale, seed),
                                 channels=channel_map or None, plot_dir=plot_dir, progress=bar)

    fits = _run(job)
    if not quiet:
        click.echo(format_report(fits), err=True)
        click.echo(f"wrote {output}", err=True)


@cli.command(short_help="Compare smoothing methods on the same measured motion.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@controls_options(required=False)
@click.option("--controls-pattern", default=None, metavar="PATTERN",
              help="Control log of each input from its name, e.g. '{stem}.csv' (relative to the video's folder).")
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
def compare(videos: tuple[Path, ...], controls: Path | None, controls_offset: float | str, sync_window: float,
            topic: str, mapping: str | None, controls_pattern: str | None, model_path: Path | str | None,
            truth: Path | None, truth_pattern: str | None, methods: str | None, features: str, ransac: str,
            hypotheses: int, analysis_scale: float | None, seed: int, margin: float, max_shift: float | None,
            max_rotation: float | None, max_zoom: float, border: str, crop_mode: str, window: str, plots: bool, write_videos: bool, output_dir: Path,
            quiet: bool) -> None:
    """Compare smoothing methods on the same estimated motion (the paper's Tables 2-4).

    Estimates each VIDEO's motion once, smooths it with every method, bounds the
    corrections by the same crop budget and measures ITF, RMSE against the
    truth (with --truth), latency, stability, cropping, distortion and speed.
    Writes compare.csv, compare.json and compare.md (one row per method;
    several inputs give one table across videos) and PNG plots.
    """
    from stabcli.evaluate.compare import compare_outputs, compare_videos
    from stabcli.intention.model_choice import resolve_model
    from stabcli.jobs.prepare import refuse_overwriting_inputs
    from stabcli.jobs.settings import pattern_path

    chosen = list(COMPARE_METHODS) if methods is None else [m.strip() for m in methods.split(",") if m.strip()]
    unknown = [m for m in chosen if m not in COMPARE_METHODS]
    if unknown or not chosen:
        raise click.BadParameter(f"unknown method(s) {', '.join(unknown) or '(none)'}; "
                                 f"choose from {', '.join(COMPARE_METHODS)}", param_hint="--methods")
    if controls is not None and (len(videos) > 1 or controls_pattern):
        raise click.UsageError("--controls names one log; for several videos use --controls-pattern")
    if truth is not None and len(videos) > 1:
        raise click.UsageError("--truth names one file; for several videos use --truth-pattern")
    if not isinstance(controls_offset, float):
        raise click.UsageError("compare needs --controls-offset SECONDS (stabilize --controls-offset auto finds it)")
    if model_path == AUTO_MODEL:
        raise click.BadParameter("compare takes one model for every video (a model JSON, default or fpv); the "
                                 f"model identified on each video is the method {auto_variant().name}",
                                 param_hint="--model")
    log_map, channel_map = _split_map(mapping)
    options = _controls(controls, controls_pattern, controls_offset, sync_window, topic, log_map, videos[0])
    config = StabilizerConfig(
        estimation=_estimation(features, ransac, hypotheses, analysis_scale, seed),
        compensation=_compensation(margin, max_shift, max_rotation, max_zoom, border, crop_mode, window),
    )

    def check() -> None:
        inputs = [*videos, *([model_path] if isinstance(model_path, Path) else []), *([truth] if truth else [])]
        for v in videos:
            log = options.path if options.pattern is None else pattern_path(options.pattern, v)
            inputs += [p for p in (log, pattern_path(truth_pattern, v) if truth_pattern else None) if p is not None]
        refuse_overwriting_inputs(compare_outputs(output_dir, list(videos), plots), inputs)

    _run(check)

    def job() -> list[Path]:
        model, source = resolve_model(_with_channels(model_path, channel_map))
        steps = len(videos) * (1 + len(chosen) * (2 if write_videos else 1))
        with _steps(quiet, steps) as step:
            return compare_videos(list(videos), output_dir, methods=chosen, config=config, controls=options,
                                  model=model, model_source=source, truth=truth, truth_pattern=truth_pattern,
                                  plots=plots, write_videos=write_videos, progress=step)

    paths = _run(job)
    if not quiet:
        click.echo(paths[2].read_text(), err=True)


@cli.command(short_help="ITF, RMSE and crop metrics of videos.")
@click.argument("videos", metavar="VIDEO...", nargs=-1, required=True, type=InputFile)
@click.option("--truth", type=InputFile, default=None,
              help="truth.csv of the stabcli synth flight the video(s) come from: adds RMSE (eq. 10 and view centre).")
@click.option("--json", "as_json", is_flag=True, help="One JSON line per video instead of a table.")
def metrics(videos: tuple[Path, ...], truth: Path | None, as_json: bool) -> None:
    """Quality metrics of videos: ITF (eq. 8-9, and ignoring black borders).

    For a stabcli output (<stem>.stabilized.mp4 next to its <stem>.params.csv
    and .summary.json) also Liu et al.'s stability, cropping and distortion
    from the corrections, and with --truth the RMSE against the intended path.
    """
    import json

    from stabcli.evaluate.compare import METRICS_COLUMNS, video_metrics
    from stabcli.io.records import read_truth_csv

    def job() -> list[dict[str, Any]]:
        tr = read_truth_csv(truth) if truth is not None else None
        return [video_metrics(v, tr, str(truth)) for v in videos]

    rows = _run(job)
    if as_json:
        for row in rows:
            click.echo(json.dumps(row))
        return
    cols = METRICS_COLUMNS
    click.echo("| video | " + " | ".join(cols) + " |")
    click.echo("|---|" + "---|" * len(cols))
    for row in rows:
        click.echo(f"| {row['video']} | " + " | ".join(str(row.get(c, "")) for c in cols) + " |")
    click.echo("\nITF in dB (eq. 8-9; masked: black border pixels ignored); RMSE as a fraction of the frame size "
               "(eq. 10: x / width, y / height; centre: view centre, mean offset removed); cropping: the share of "
               "the frame kept (1 / zoom); distortion: Liu et al.'s, 1 = none.")


@cli.command(short_help="Render a synthetic flight with ground truth.")
@click.argument("outdir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--seconds", type=FiniteFloatRange(0.2, 3600.0), default=10.0, show_default=True, help="Duration.")
@click.option("--fps", type=FiniteFloatRange(1.0, 240.0), default=30.0, show_default=True, help="Frame rate.")
@click.option("--width", type=click.IntRange(32, 7680), default=640, show_default=True, help="Frame width (even).")
@click.option("--height", type=click.IntRange(32, 4320), default=360, show_default=True, help="Frame height (even).")
@click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=0, show_default=True,
              help="Random seed (commands, jitter, noise).")
@click.option("--moving-objects", type=click.IntRange(0, 20), default=0, show_default=True,
              help="Number of independently moving objects in the scene.")
@click.option("--jitter", type=FiniteFloatRange(0.0, 10.0), default=1.0, show_default=True,
              help="Multiplier on the jitter amplitudes (0 = none).")
@click.option("--shake", type=click.Choice(SHAKE_KINDS), default="nominal", show_default=True,
              help="The jitter spectrum: nominal (fixed levels and bands) or random (levels 0.4-2.5x nominal, "
                   "bands and 0-4 narrow vibration lines drawn per flight from the seed; synth.json records them).")
@click.option("--commands", type=click.Choice(["pilot", "rich", "none"]), default="pilot", show_default=True,
              help="pilot: sparse teleoperation; rich: dense excitation for model identification; none: hover.")
@click.option("--crf", type=click.IntRange(0, 51), default=18, show_default=True, help="x264 quality of flight.mp4.")
@click.option("--vehicle", type=ModelOption, default=None, metavar=MODEL_METAVAR,
              help="The vehicle flown: default (an angle-mode quadrotor with a forward camera), fpv (an acro FPV "
                   "quad with a hard-mounted camera: the roll stick rotates the image, pitch moves it vertically, "
                   "yaw horizontally) or a model JSON file [default: default].")
@click.option("--force", is_flag=True, help="Write into OUTDIR even if it is not empty (replacing an earlier flight).")
@click.option("-q", "--quiet", is_flag=True, help="No final line.")
def synth(outdir: Path, seconds: float, fps: float, width: int, height: int, seed: int, moving_objects: int,
          jitter: float, shake: str, commands: str, crf: int, vehicle: Path | str | None, force: bool, quiet: bool) -> None:
    """Render a synthetic flight with ground truth into OUTDIR.

    Writes flight.mp4, controls.csv, truth.csv (true and intended pose of every
    frame) and synth.json.
    """
    from stabcli.io.models import load_model, synthetic_vehicle
    from stabcli.jobs.prepare import refuse_overwriting_inputs
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import SynthOutputs, write_synthetic_flight

    if outdir.is_dir() and not force:
        present = sorted(p.name for p in outdir.iterdir())
        if present:
            shown = ", ".join(present[:4]) + (", ..." if len(present) > 4 else "")
            raise click.UsageError(f"{outdir}: folder is not empty ({shown}); choose an empty folder or give --force "
                                   f"to replace an earlier flight there")
    _run(lambda: refuse_overwriting_inputs(SynthOutputs.in_folder(outdir).all(),
                                           [vehicle] if isinstance(vehicle, Path) else []))

    def job() -> Any:
        cfg = SynthConfig(seconds=seconds, fps=fps, width=width, height=height, seed=seed,
                          moving_objects=moving_objects, jitter=jitter, shake=shake,  # type: ignore[arg-type]
                          commands=commands,  # type: ignore[arg-type]
                          crf=crf)
        model = load_model(vehicle) if isinstance(vehicle, Path) else synthetic_vehicle(vehicle or "default")
        outdir.mkdir(parents=True, exist_ok=True)
        return write_synthetic_flight(outdir, cfg, model)

    out = _run(job)
    if not quiet:
        click.echo(f"wrote {out.video}, {out.controls}, {out.truth}", err=True)


def main() -> None:
    """Console-script entry point (the library only logs; here warnings reach stderr)."""
    import logging

    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s")
    cli()


__all__ = ["cli", "main"]
