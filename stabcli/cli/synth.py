"""``stabcli synth``: a synthetic flight with ground truth (video, commands, truth)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stabcli.cli.options import FiniteFloatRange, VehicleOption
from stabcli.cli.running import run
from stabcli.synth.config import SHAKE_KINDS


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
@click.option("--force", is_flag=True, help="Write into OUTDIR even if it is not empty (replacing an earlier flight).")
@click.option("-q", "--quiet", is_flag=True, help="No final line.")
def synth(outdir: Path, seconds: float, fps: float, width: int, height: int, seed: int, moving_objects: int,
          jitter: float, shake: str, commands: str, crf: int, vehicle: Path | str | None, force: bool, quiet: bool) -> None:
    """Render a synthetic flight with ground truth into OUTDIR.

    Writes flight.mp4, controls.csv, truth.csv (true and intended pose of every
    frame) and synth.json.
    """
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import synthesize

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
                          crf=crf)
        return synthesize(outdir, cfg, vehicle)

    out = run(job)
    if not quiet:
        click.echo(f"wrote {out.video}, {out.controls}, {out.truth}", err=True)
