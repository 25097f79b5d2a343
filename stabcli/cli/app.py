"""The ``stabcli`` command group and the console-script entry point."""

from __future__ import annotations

import click

from stabcli import __version__
from stabcli.cli.compare import compare
from stabcli.cli.identify import identify
from stabcli.cli.metrics import metrics
from stabcli.cli.stabilize import stabilize
from stabcli.cli.synth import synth

#: ``--log-level`` names and Python's levels.
LOG_LEVELS = {"error": 40, "warning": 30, "info": 20, "debug": 10}


def _list_codecs(ctx: click.Context, param: click.Parameter, value: bool) -> None:
    """``--list-codecs``: every video encoder of the PyAV build, tried on a 256x144 frame."""
    if not value or ctx.resilient_parsing:
        return
    from stabcli.io.containers import list_encoders

    rows = list_encoders()
    click.echo("Video encoders of this PyAV/FFmpeg build, each opened on a 256x144 frame (--codec NAME):\n")
    for r in rows:
        if r.usable:
            where = ", ".join(r.formats) or "none of mp4, mov, mkv"
            click.echo(f"  {r.name:<22} usable   in {where:<14} {r.description}")
    click.echo("\nNot usable here:")
    for r in rows:
        if not r.usable:
            click.echo(f"  {r.name:<22} {r.reason}")
    ctx.exit(0)


def _log_level(ctx: click.Context, param: click.Parameter, value: str) -> str:
    """``--log-level``: stabcli's messages and the encoders' own (x265, SVT-AV1, FFmpeg's)."""
    import logging

    import av.logging

    # stabcli's messages, and with them the encoders' own logs (stabcli.io.containers.encoder_log_level).
    logging.getLogger().setLevel(LOG_LEVELS[value])
    if value in ("info", "debug"):
        # FFmpeg's messages through Python's logging (PyAV keeps them quiet otherwise).
        av.logging.set_level(av.logging.INFO if value == "info" else av.logging.DEBUG)
    return value


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="stabcli")
@click.option("--list-codecs", is_flag=True, expose_value=False, is_eager=True, callback=_list_codecs,
              help="List the video encoders of this build that open here (hardware ones need their device), "
                   "with the containers that take each, and exit.")
@click.option("--log-level", type=click.Choice(list(LOG_LEVELS)), default="warning", show_default=True,
              expose_value=False, callback=_log_level,
              help="What reaches the terminal besides the results: stabcli's messages and the encoders' own "
                   "(x265's and SVT-AV1's banners, FFmpeg's notes: info and debug).")
def cli() -> None:
    """Stabilize drone video with the pilot's control commands (Aguilar & Angulo).

    Run `stabcli COMMAND --help` for the options of each command.
    """


for command in (stabilize, identify, compare, metrics, synth):
    cli.add_command(command)


def main() -> None:
    """Console-script entry point (the library only logs; here warnings reach stderr)."""
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    for level in (logging.WARNING, logging.ERROR, logging.INFO, logging.DEBUG):
        logging.addLevelName(level, logging.getLevelName(level).lower())
    cli()
