"""``stabcli synth``: a synthetic flight with ground truth (video, commands, truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stabcli.cli.options import FiniteFloatRange, VehicleOption
from stabcli.cli.running import run
from stabcli.motion.gyro_fusion import ORIENTATIONS
from stabcli.synth.config import SHAKE_KINDS
from stabcli.synth.fclog import (
    FC_FORMATS,
    GYRO_RATE_RANGE,
    HFOV_RANGE,
    HOVER_RANGE,
    MAX_BIAS_DEG_S,
    MAX_DRIFT_MS_PER_MIN,
    MAX_IDLE_S,
    MAX_NOISE_DEG_S,
    MAX_OFFSET_S,
    UPTILT_RANGE,
)

_FC_OPTIONS = ("fc_offset", "fc_idle", "fc_hover_throttle", "fc_drift", "fc_gyro_rate", "fc_gyro_noise", "fc_gyro_bias",
               "fc_uptilt", "fc_hfov", "fc_gyro_orientation")


@click.command(short_help="Render a synthetic flight with ground truth.")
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
@click.option("--vehicle", type=VehicleOption, default=None, metavar=VehicleOption.name,
              help="The vehicle flown: default (an angle-mode quadrotor with a forward camera), fpv (an acro FPV "
                   "quad with a hard-mounted camera: the roll stick rotates the image, pitch moves it vertically, "
                   "yaw horizontally) or a model JSON file [default: default].")
@click.option("--fc-log", type=click.Choice(FC_FORMATS), default=None,
              help="Also write the flight controller's log on its own clock: blackbox (fc_log.csv, as blackbox_decode "
                   "writes it: rcCommand, setpoint, gyroADC), ulog (fc_log_manual_control_setpoint_0.csv and "
                   "fc_log_sensor_combined_0.csv, as PX4's ulog2csv writes them) or both; synth.json's fc_log "
                   "records its true offset, drift and conventions. Not written by default.")
@click.option("--fc-offset", type=FiniteFloatRange(-MAX_OFFSET_S, MAX_OFFSET_S), default=-15.0, show_default=True,
              metavar="SECONDS", help="The --controls-offset that puts the log on the video's clock at its start "
                                      "(negative: the log starts first; positive: it starts in flight, during the "
                                      "video, and needs --fc-idle 0).")
@click.option("--fc-idle", type=FiniteFloatRange(0.0, MAX_IDLE_S), default=10.0, show_default=True, metavar="SECONDS",
              help="Time idle on the ground at the log's start (sticks centred, idle throttle, gyro only noise); "
                   "take-off is before the video starts, so at most -OFFSET.")
@click.option("--fc-hover-throttle", type=FiniteFloatRange(*HOVER_RANGE), default=1350.0, show_default=True,
              metavar="RC", help="Throttle (RC units, 1000-2000) at which the vehicle hovers; the altitude command "
                                 "moves it by up to min(500, hover-1000, 2000-hover).")
@click.option("--fc-drift", type=FiniteFloatRange(-MAX_DRIFT_MS_PER_MIN, MAX_DRIFT_MS_PER_MIN), default=0.0,
              show_default=True, metavar="MS_PER_MIN", help="The flight controller's clock runs fast by this much.")
@click.option("--fc-gyro-rate", type=FiniteFloatRange(*GYRO_RATE_RANGE), default=1000.0, show_default=True,
              metavar="HZ", help="Log and gyro sample rate.")
@click.option("--fc-gyro-noise", type=FiniteFloatRange(0.0, MAX_NOISE_DEG_S), default=0.5, show_default=True,
              metavar="DEG_S", help="Gyro white noise per sample (standard deviation).")
@click.option("--fc-gyro-bias", type=FiniteFloatRange(0.0, MAX_BIAS_DEG_S), default=0.5, show_default=True,
              metavar="DEG_S", help="Largest gyro bias; each axis's is drawn in +-DEG_S.")
@click.option("--fc-uptilt", type=FiniteFloatRange(*UPTILT_RANGE), default=0.0, show_default=True, metavar="DEG",
              help="Camera tilted up relative to the flight controller (its yaw mixes into the camera's roll).")
@click.option("--fc-hfov", type=FiniteFloatRange(*HFOV_RANGE), default=90.0, show_default=True, metavar="DEG",
              help="The camera's horizontal field of view: the focal length that turns image speed into yaw and "
                   "pitch rates.")
@click.option("--fc-gyro-orientation", type=click.Choice(ORIENTATIONS), default="XYZ", show_default=True,
              metavar="XYZ", help="Which flight-controller axis (X roll, Y pitch, Z yaw; FLU) each gyroADC column "
                                  "reads, lower case when negated: a gyro mounted turned or flipped.")
@click.option("--textureless", nargs=2, type=FiniteFloatRange(0.0, 3600.0), default=None, metavar="START SECONDS",
              help="A stretch of frames showing a textureless sky (no feature to track) from START for SECONDS: "
                   "what a gyro (--fc-log) bridges.")
@click.option("--readout", type=FiniteFloatRange(0.0, 1.0), default=0.0, show_default=True, metavar="FRACTION",
              help="A rolling shutter: the rows are read top to bottom over this share of the frame interval "
                   "(0: a global shutter). Each row's pose lies between the frames around it.")
@click.option("--force", is_flag=True, help="Write into OUTDIR even if it is not empty (replacing an earlier flight).")
@click.option("-q", "--quiet", is_flag=True, help="No final line.")
def synth(outdir: Path, seconds: float, fps: float, width: int, height: int, seed: int, moving_objects: int,
          jitter: float, shake: str, commands: str, crf: int, vehicle: Path | str | None, fc_log: str | None,
          fc_offset: float, fc_idle: float, fc_hover_throttle: float, fc_drift: float, fc_gyro_rate: float,
          fc_gyro_noise: float, fc_gyro_bias: float, fc_uptilt: float, fc_hfov: float, fc_gyro_orientation: str,
          textureless: tuple[float, float] | None, readout: float, force: bool,
          quiet: bool) -> None:
    """Render a synthetic flight with ground truth into OUTDIR.

    Writes flight.mp4, controls.csv, truth.csv (true and intended pose of every
    frame) and synth.json; with --fc-log also the flight controller's log.
    """
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.fclog import FcLogConfig
    from stabcli.synth.flight import synthesize

    ctx = click.get_current_context()
    if fc_log is None:
        given = [n for n in _FC_OPTIONS if ctx.get_parameter_source(n) is not click.core.ParameterSource.DEFAULT]
        if given:
            raise click.UsageError(f"--{given[0].replace('_', '-')} describes the flight controller's log: "
                                   f"give --fc-log blackbox, ulog or both")

    if outdir.is_dir() and not force:
        present = sorted(p.name for p in outdir.iterdir())
        if present:
            shown = ", ".join(present[:4]) + (", ..." if len(present) > 4 else "")
            raise click.UsageError(f"{outdir}: folder is not empty ({shown}); choose an empty folder or give --force "
                                   f"to replace an earlier flight there")

    def job() -> Any:
        cfg = SynthConfig(seconds=seconds, fps=fps, width=width, height=height, seed=seed,
                          moving_objects=moving_objects, jitter=jitter, shake=shake,  # type: ignore[arg-type]
                          commands=commands,  # type: ignore[arg-type]
                          crf=crf, textureless=tuple(textureless) if textureless else None,  # type: ignore[arg-type]
                          readout=readout)
        fc = None if fc_log is None else FcLogConfig(
            formats=("blackbox", "ulog") if fc_log == "both" else (fc_log,), offset_s=fc_offset, idle_s=fc_idle,
            hover_throttle=fc_hover_throttle, drift_ms_per_min=fc_drift, gyro_rate_hz=fc_gyro_rate,
            gyro_noise_deg_s=fc_gyro_noise, gyro_bias_deg_s=fc_gyro_bias, uptilt_deg=fc_uptilt, hfov_deg=fc_hfov,
            gyro_orientation=fc_gyro_orientation)
        return synthesize(outdir, cfg, vehicle, fc)

    out = run(job)
    if not quiet:
        click.echo(f"wrote {', '.join(str(p) for p in [out.video, out.controls, out.truth, *out.fc_logs])}", err=True)
