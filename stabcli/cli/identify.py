"""``stabcli identify``: one flight's video and log in, a vehicle model file out."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from stabcli.cli.options import Commands, InputFile, commands_options, estimation_options
from stabcli.cli.progress import frames_bar
from stabcli.cli.running import run
from stabcli.config import EstimationConfig


@click.command(short_help="Learn a vehicle model from one flight and its commands.")
@click.argument("video", type=InputFile)
@commands_options(required=True)
@click.option("-o", "--output", "output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Model JSON to write (read by stabilize --model).")
@click.option("--plot", "plot_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Folder for PNG figures like the paper's Fig. 4 (static model) and Fig. 6 (measured vs model).")
@estimation_options
@click.option("-q", "--quiet", is_flag=True, help="No progress bar and no fit report.")
def identify(video: Path, commands: Commands, output: Path, plot_dir: Path | None, estimation: EstimationConfig,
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
    from stabcli.jobs.identify import identify_file

    controls = commands.controls
    if controls.offset == "creation-time":
        raise click.UsageError("identify needs --controls-offset SECONDS, or auto with a log that has a gyro "
                               "(find it once with stabilize --controls-offset auto; its summary has "
                               "controls.offset_s)")
    log = controls.path
    assert log is not None  # --controls is required

    def job() -> Any:
        with frames_bar(video.name, quiet) as bar:
            return identify_file(video, log, output, controls=controls, estimation=estimation,
                                 channels=commands.channels or None, plot_dir=plot_dir, progress=bar)

    from stabcli.jobs.summary import sync_words

    fits, synced = run(job)
    if not quiet:
        click.echo(format_report(fits), err=True)
        click.echo(f"wrote {output}" + (f"; {sync_words(synced)}" if synced else ""), err=True)
