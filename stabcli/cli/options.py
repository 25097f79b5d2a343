"""The CLI's option types and option bundles: each bundle adds its options and builds one config.

A bundle (:func:`estimation_options`, :func:`compensation_options`,
:func:`filter_options`, :func:`encoder_options`, :func:`commands_options`,
:func:`output_options`) is written once and shared by the commands that take
it; the command receives one object (an ``EstimationConfig``, a
``ControlsOptions`` ...) instead of the options one by one, as sqlite-utils'
``output_options`` does. A setting the config refuses is a usage error (exit 2).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

from stabcli.config import (
    AUTO_MODEL,
    BORDERS,
    CROP_MODES,
    DEFAULT_MAX_ROTATION_DEG,
    FEATURES,
    HORIZON_MODES,
    INTERPOLATIONS,
    LEVEL_MAX_ROTATION_DEG,
    LOOKAHEAD_ALL,
    MAX_HYPOTHESES,
    MAX_LOOKAHEAD_S,
    MAX_SMOOTHNESS_S,
    MIN_SMOOTHNESS_S,
    MODEL_NAMES,
    NOISE_MODES,
    RANSAC_VARIANTS,
    CompensationConfig,
    EncoderConfig,
    EstimationConfig,
    FilterConfig,
)
from stabcli.errors import ConfigError

if TYPE_CHECKING:
    from stabcli.jobs.settings import ControlsOptions

F = TypeVar("F", bound=Callable[..., Any])

InputFile = click.Path(exists=True, dir_okay=False, readable=True, path_type=Path)
ControlsPath = click.Path(exists=True, file_okay=True, dir_okay=True, readable=True, path_type=Path)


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

    def __init__(self, allow_auto: bool = True) -> None:
        self.allow_auto = allow_auto
        self.name = "|".join(((AUTO_MODEL,) if allow_auto else ()) + MODEL_NAMES) + "|FILE"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Path | str:
        if isinstance(value, Path):
            return value
        if str(value) == AUTO_MODEL and not self.allow_auto:
            self.fail(f"{AUTO_MODEL!r} identifies a model from a flight; here give a vehicle: "
                      f"{', '.join(MODEL_NAMES)} or a model JSON file", param, ctx)
        if str(value) in MODEL_NAMES or str(value) == AUTO_MODEL:
            return str(value)
        path = InputFile.convert(value, param, ctx)
        return Path(path)


ModelOption = ModelType()
MODEL_METAVAR = ModelOption.name
#: A vehicle to fly (``synth --vehicle``): a shipped model or a file, never ``auto``.
VehicleOption = ModelType(allow_auto=False)



def bundle(target: str, options: Sequence[Callable[[Any], Any]], build: Callable[..., Any]) -> Callable[[F], F]:
    """A decorator adding ``options`` to a command and passing it ``target=build(**their values)``."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            values = {name: kwargs.pop(name) for name in names}
            try:
                kwargs[target] = build(**values)
            except ConfigError as exc:
                raise click.UsageError(str(exc)) from None
            return fn(*args, **kwargs)

        before = list(getattr(wrapper, "__click_params__", []))
        decorated: Any = wrapper
        for opt in reversed(options):
            decorated = opt(decorated)
        names = [p.name for p in decorated.__click_params__ if not any(p is q for q in before)]
        return decorated  # type: ignore[no-any-return]

    return deco


def _estimation(features: str, ransac: str, hypotheses: int, analysis_scale: float | None,
                seed: int) -> EstimationConfig:
    return EstimationConfig(features=features, ransac=ransac, hypotheses=hypotheses,  # type: ignore[arg-type]
                            analysis_scale=analysis_scale, seed=seed)


_d_est = EstimationConfig()
#: Options of the inter-frame motion estimation (paper section 2): ``estimation``.
estimation_options = bundle("estimation", [
    click.option("--features", type=click.Choice(FEATURES), default=_d_est.features, show_default=True,
                 help="Feature type: klt (GFTT corners + pyramidal Lucas-Kanade), orb or sift "
                      "(nearest neighbour with cross-check / ratio test). SURF is not in the OpenCV wheels."),
    click.option("--ransac", type=click.Choice(RANSAC_VARIANTS), default=_d_est.ransac, show_default=True,
                 help="photometric: the paper's Algorithm 1 (minimum grey-level cost); "
                      "inliers: OpenCV's inlier-count RANSAC."),
    click.option("--hypotheses", type=click.IntRange(1, MAX_HYPOTHESES), default=_d_est.hypotheses, show_default=True,
                 help="Number of 4-point homography hypotheses of the photometric RANSAC (with klt's adaptive "
                      "stop, up to 8x this many while the RANSAC bound asks for more)."),
    click.option("--analysis-scale", type=FiniteFloatRange(0.05, 1.0), default=None,
                 help="Scale of the frames the features are computed on "
                      "[default: 1.0 for klt, 0.5 for orb and sift; at most 1280 px wide]."),
    click.option("--seed", type=click.IntRange(0, 2**32 - 1), default=_d_est.seed, show_default=True,
                 help="Seed of RANSAC's sampling (the same input gives the same output)."),
], lambda **v: _estimation(**v))


def _compensation(margin: float, max_shift: float | None, max_rotation: float | None, max_zoom: float,
                  border: str, crop_mode: str, window: str, interpolation: str,
                  zoom_window: float = CompensationConfig.zoom_window_s) -> CompensationConfig:
    return CompensationConfig(margin=margin, max_shift_px=max_shift, max_rotation_deg=max_rotation,
                              max_zoom=max_zoom, border=border, crop=crop_mode,  # type: ignore[arg-type]
                              project=window == "project", interpolation=interpolation,  # type: ignore[arg-type]
                              zoom_window_s=zoom_window)


_d_comp = CompensationConfig()
_COMPENSATION = [
    click.option("--margin", type=FiniteFloatRange(0.0, 0.3), default=_d_comp.margin, show_default=True,
                 help="Crop budget: largest shift correction as a fraction of the width (x) and height (y)."),
    click.option("--max-shift", type=FiniteFloatRange(0.0, 10000.0), default=None,
                 help="Largest shift correction in pixels for both axes (overrides --margin)."),
    click.option("--max-rotation", type=FiniteFloatRange(0.0, 30.0), default=None,
                 help=f"Largest rotation correction, degrees [default: {DEFAULT_MAX_ROTATION_DEG:g}; "
                      f"{LEVEL_MAX_ROTATION_DEG:g} for a level horizon with --crop fit, which takes only "
                      f"what the video needs]."),
    click.option("--max-zoom", type=FiniteFloatRange(0.0, 0.3), default=_d_comp.max_zoom, show_default=True,
                 help="Largest scale correction as a fraction (0.03 = 3 %)."),
    click.option("--border", type=click.Choice(BORDERS), default=_d_comp.border, show_default=True,
                 help="Uncovered borders: crop (one fixed zoom that hides them; its factor is in the summary), "
                      "black, replicate or reflect."),
    click.option("--crop", "crop_mode", type=click.Choice(CROP_MODES), default=_d_comp.crop, show_default=True,
                 help="With --border crop: fit (a first pass over the video sizes the bounds to the corrections "
                      "it needs, within the budget, and the zoom to the largest any frame's correction needs; "
                      "the filter stays causal) or fixed (the zoom of the whole budget, one pass, for "
                      "streaming)."),
    click.option("--window", type=click.Choice(("project", "clamp")), default="project" if _d_comp.project else "clamp",
                 show_default=True,
                 help="Where a correction reaches the crop window: project (the no-command filter continues "
                      "from the pose shown, so its lag never grows beyond the window) or clamp (only the "
                      "output is limited; the filter goes on from the pose it could not show)."),
    click.option("--interpolation", type=click.Choice(INTERPOLATIONS), default=_d_comp.interpolation,
                 show_default=True,
                 help="How the warp resamples each frame: linear (bilinear: fastest, softens a little), cubic "
                      "(bicubic) or lanczos (Lanczos-4: sharpest, slowest)."),
]
_ZOOM_WINDOW = click.option("--zoom-window", type=FiniteFloatRange(0.0, 600.0), default=_d_comp.zoom_window_s,
                 show_default=True, metavar="SECONDS",
                 help="With --lookahead and --crop fit: a dynamic zoom, per frame the largest any frame within "
                      "this many seconds around it needs, eased over them (a fast pan crops its own stretch, "
                      "not the whole clip; per frame in the params CSV's zoom column). 0: one fixed zoom. "
                      "The causal default keeps one fixed zoom.")
#: Options of the motion compensation (crop budget and borders): ``compensation``.
compensation_options = bundle("compensation", _COMPENSATION, lambda **v: _compensation(**v))
#: ``stabilize``'s: with the dynamic zoom of its look-ahead (``compare`` has no look-ahead).
stabilize_compensation_options = bundle("compensation", [*_COMPENSATION, _ZOOM_WINDOW],
                                        lambda **v: _compensation(**v))


def _filter(fallback: bool, horizon: str, noise: str, model_noise: str, lookahead: float | str,
            smoothness_s: float | None) -> FilterConfig:
    return FilterConfig(fallback=fallback, horizon=horizon, noise=noise,  # type: ignore[arg-type]
                        model_noise=model_noise, lookahead=lookahead, smoothness_s=smoothness_s)  # type: ignore[arg-type]


if TYPE_CHECKING:
    _LookaheadBase = click.ParamType[float | str]
else:
    _LookaheadBase = click.ParamType


class LookaheadType(_LookaheadBase):
    """Seconds of look-ahead (0 to :data:`~stabcli.config.MAX_LOOKAHEAD_S`) or ``all``."""

    name = "SECONDS|all"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float | str:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            text = str(value)
        else:
            text = str(value).strip().lower()
        if text == LOOKAHEAD_ALL:
            return LOOKAHEAD_ALL
        try:
            seconds = float(text)
        except ValueError:
            self.fail(f"{value!r} is not a number of seconds or 'all'", param, ctx)
        if not (math.isfinite(seconds) and 0.0 <= seconds <= MAX_LOOKAHEAD_S):
            self.fail(f"{value!r} is not within 0-{MAX_LOOKAHEAD_S:g} s (or 'all')", param, ctx)
        return seconds


#: Options of the motion intention filter: ``filter_config``.
filter_options = bundle("filter_config", [
    click.option("--fallback/--no-fallback", default=True, show_default=True,
              help="Lower the command model's weight on a channel while it keeps disagreeing with the measured motion."),
    click.option("--horizon", type=click.Choice(HORIZON_MODES), default="auto", show_default=True,
              help="The roll (no command drives it): level (hold the horizon; it only creeps), follow (follow slow "
                   "roll: handheld, banked turns) or auto (level unless the measured roll's 2 s average wanders "
                   "beyond 2 degrees; decided from the first pass of --crop fit, else follow)."),
    click.option("--noise", type=click.Choice(NOISE_MODES), default="fixed", show_default=True,
              help="The filter's jitter levels: fixed (the built-in levels) or auto (measured on each video from "
                   "its first pass: the shake it should remove; a one-pass run, --crop fixed without --model "
                   "auto, keeps the built-in levels). auto smooths strong shake more but lags the intended path "
                   "more. The summary's noise section has both."),
    click.option("--model-noise", type=click.Choice(NOISE_MODES), default="auto", show_default=True,
              help="With commands: how far the filter trusts the command model. auto: per commanded channel, "
                   "the model noise (0.1-1x the built-in level) and the shake around the model's path (1-3x the "
                   "jitter level) under which the model predicts this flight's measured path best (maximum "
                   "likelihood on the first pass: --crop fit's or --model auto's): a model that fits the "
                   "flight removes more shake. fixed: the built-in levels. The summary's noise.model_noise has "
                   "the choice and its evidence."),
    click.option("--lookahead", type=LookaheadType(), default=0.0, show_default=True, metavar="SECONDS|all",
                 help="Seconds of look-ahead: 0, the causal filter (frame k depends only on frames 0..k: one frame "
                      "of lag, for live use); more smooths each frame with the frames and commands that follow "
                      "(a Rauch-Tung-Striebel smoother of the same model, over a first pass: the best picture "
                      "offline); all: the whole video."),
    click.option("--smoothness", "smoothness_s", type=FiniteFloatRange(MIN_SMOOTHNESS_S, MAX_SMOOTHNESS_S),
                 default=None,
                 help="Time constant of the intended path, seconds: larger is smoother and follows slow motion "
                      "later (the no-input filters' bandwidth; with commands, how fast the intended path follows "
                      "what the commands do not explain) [default: the built-in levels, about 0.2 s]."),
], lambda **v: _filter(**v))


def _check_codec(ctx: click.Context, param: click.Parameter, value: str) -> str:
    from stabcli.io.containers import video_encoder_problem

    problem = video_encoder_problem(value)
    if problem is not None:
        raise click.BadParameter(problem)
    return value



_d_enc = EncoderConfig()
#: Options of the video encoder: ``encoder``.
encoder_options = bundle("encoder", [
    click.option("--codec", default=_d_enc.codec, show_default=True, callback=_check_codec,
                 help="Video encoder of the PyAV/FFmpeg build: libx264, libx265, libvpx-vp9, libsvtav1, "
                      "prores_ks and dnxhd (DNxHR; both in --output-format mov), a hardware encoder "
                      "(h264_nvenc, hevc_qsv, ...) or any other `stabcli --list-codecs` shows as usable. It is "
                      "opened once on a frame of the output's size before any work."),
    click.option("--output-format", type=click.Choice(["mp4", "mov", "mkv"]), default=None,
                 help="Container of the videos [default: the suffix of -o NAME.mp4|.mov|.mkv, else mp4]. "
                      "mov takes ProRes and DNxHR and every data stream of a GoPro file."),
    click.option("--pix-fmt", default=None, metavar="FORMAT",
                 help="Pixel format of the stabilized video (yuv420p, yuv420p10le, yuv422p10le, ...) "
                      "[default: the input's depth (a 10-bit input stays 10-bit) in a format the encoder takes: "
                      "4:2:0, or 4:2:2 for ProRes and DNxHR]."),
    click.option("--data-streams/--no-data-streams", default=_d_enc.data_streams, show_default=True,
                 help="Copy the input's data streams (GoPro's GPMF telemetry and other metadata tracks) into "
                      "the stabilized video, as ffmpeg -map 0 -c:d copy does; a stream the container cannot "
                      "hold is left out (the summary's video.data_streams says which). The copied gyro "
                      "describes the camera before stabilization."),
    click.option("--crf", type=click.IntRange(0, 63), default=_d_enc.crf, show_default=True,
                 help="Constant rate factor (lower is better quality; the constant quality of nvenc/qsv/vaapi; "
                      "ProRes and DNxHR have fixed profiles: HQ)."),
    click.option("--preset", default=_d_enc.preset, show_default=True, help="Encoder preset (x264/x265)."),
    click.option("--side-by-side/--no-side-by-side", default=_d_enc.side_by_side, show_default=True,
                 help="Also write <stem>.side_by_side.mp4 (original | stabilized)."),
    click.option("--side-by-side-scale", type=FiniteFloatRange(0.1, 1.0), default=_d_enc.side_by_side_scale,
                 help="Size of each half of the side-by-side video relative to the input [default: 0.5, at most "
                      "640 px wide per half: a 1080p or 4K comparison costs what a 720p one does]."),
    click.option("--side-by-side-preset", default=_d_enc.side_by_side_preset, show_default=True,
                 help="Encoder preset of the side-by-side video (a fast one keeps its cost small)."),
    click.option("--side-by-side-crf", type=click.IntRange(0, 63), default=_d_enc.side_by_side_crf,
                 show_default=True, help="Constant rate factor of the side-by-side video."),
], lambda output_format, **v: EncoderConfig(output_format=output_format or "mp4", **v))


@dataclass(frozen=True)
class Commands:
    """What the commands options give: where the logs are and how to read them, and ``--map``'s
    channel items (which commands drive which motion channel)."""

    controls: ControlsOptions
    channels: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def model(self, spec: Path | str | None) -> Any:
        """``--model`` with ``--map``'s channel items (a :class:`~stabcli.intention.model_choice.ModelChoice`)."""
        if not self.channels:
            return spec
        from stabcli.intention.model_choice import ModelChoice

        return ModelChoice(spec, self.channels)


def _commands(controls: Path | None, controls_offset: float | str, sync_window: float | None, topic: str,
              mapping: str | None, log: int | None = None, controls_pattern: str | None = None) -> Commands:
    from stabcli.io.logs.mapping import check_map_spec
    from stabcli.jobs.settings import ControlsOptions

    try:
        log_map, channels = check_map_spec(mapping)
    except ConfigError as exc:
        raise click.BadParameter(str(exc), param_hint="--map") from None
    return Commands(ControlsOptions(path=controls, pattern=controls_pattern, offset=controls_offset,  # type: ignore[arg-type]
                                    sync_window_s=sync_window, topic=topic, mapping=log_map, log=log),
                    channels)


def commands_options(required: bool, pattern_help: str | None = None) -> Callable[[F], F]:
    """--controls, --controls-offset, --sync-window, --topic, --log, --map (and with ``pattern_help``,
    --controls-pattern): ``commands``."""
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
        click.option("--sync-window", type=FiniteFloatRange(0.1, 3600.0), default=None,
                     help="With --controls-offset auto: search offsets within +-this many seconds [default: 10; "
                          "a log with gyro: every offset at which the log covers the video]."),
        click.option("--topic", default="/cmd_vel", show_default=True,
                     help="Topic of the commands in an MCAP file or ROS bag (geometry_msgs Twist or TwistStamped). "
                          "In a flight-controller log the sticks unless given: blackbox rcCommand or setpoint "
                          "(N or rcCommand:N, the older spelling of --log N), ULog manual_control_setpoint, "
                          "vehicle_rates_setpoint, vehicle_attitude_setpoint or any topic with --map (NAME:I: "
                          "instance I), dataflash RCIN, ATT, RATE or any message with --map."),
        click.option("--log", "log", type=click.IntRange(1, 1_000_000), default=None, metavar="N",
                     help="The N-th log of a file holding several (a Betaflight/INAV blackbox file from the "
                          "flash: one log per arming). Without it such a file is refused with the list of its "
                          "logs, each with its duration and start time."),
        click.option("--map", "mapping", default=None, metavar="SPEC",
                     help="Where each command comes from: comma-separated NAME=SOURCE items. SOURCE is a "
                          "message field (ROS logs; default: roll=-linear.y, pitch=linear.x, yaw=-angular.z, "
                          "altitude=linear.z), a flight-log field (roll=rcCommand[0]/500, "
                          "pitch=-(C2-1500)/500; defaults in docs/guide.md) or a CSV column (roll=ail, pitch=-ele, "
                          "time=t), with an optional sign, factor, divisor and offset: yaw=0.01*yaw_deg. "
                          "Items named after a motion channel say which commands drive it in the vehicle model: "
                          "angle=roll, x=roll+yaw, scale=none (stabilize, compare: the model's inputs of those "
                          "commands; identify: fit exactly those instead of searching)."),
    ]
    if pattern_help is not None:
        opts.append(click.option("--controls-pattern", default=None, metavar="PATTERN", help=pattern_help))
    return bundle("commands", opts, _commands)


@dataclass(frozen=True)
class OutputOptions:
    """``stabilize``'s outputs and batch options."""

    output_dir: Path
    jobs: int = 1
    skip_existing: bool = False
    json_lines: bool = False
    plot: bool = False
    quiet: bool = False


#: ``stabilize``'s -o, -j, --skip-existing, --json-lines, --plot, -q: ``output``.
output_options = bundle("output", [
    click.option("-o", "--output-dir", type=click.Path(path_type=Path), default=Path("stabilized"),
              show_default=True, help="Folder for <stem>.stabilized.mp4, .side_by_side.mp4, .params.csv, "
                                      ".summary.json; with one input also a video file name (NAME.mp4, .mov, "
                                      ".mkv): the stabilized video, the others beside it as NAME.params.csv, ..."),
    click.option("-j", "--jobs", type=click.IntRange(1, 64), default=1, show_default=True,
              help="Inputs processed in parallel (processes)."),
    click.option("--skip-existing", is_flag=True,
              help="Skip inputs whose <stem>.summary.json already exists in the output folder (outputs are "
                   "published together, so an existing summary means a finished run)."),
    click.option("--json-lines", is_flag=True,
              help="Print one JSON line per input on stdout (input, ok, frames, outputs, or the error)."),
    click.option("--plot", "plot", is_flag=True,
              help="Also write <stem>.paths.png: per channel the measured and intended paths and the correction "
                   "within the crop budget (needs matplotlib: pip install 'stabcli[plot]')."),
    click.option("-q", "--quiet", is_flag=True, help="No progress bar and no final lines."),
], lambda **v: OutputOptions(**v))
