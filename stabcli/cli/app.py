"""The ``stabcli`` command group and the console-script entry point."""

from __future__ import annotations

import click

from stabcli import __version__
from stabcli.cli.compare import compare
from stabcli.cli.identify import identify
from stabcli.cli.metrics import metrics
from stabcli.cli.stabilize import stabilize
from stabcli.cli.synth import synth


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="stabcli")
def cli() -> None:
    """Stabilize drone video with the pilot's control commands (Aguilar & Angulo).

    Run `stabcli COMMAND --help` for the options of each command.
    """


for command in (stabilize, identify, compare, metrics, synth):
    cli.add_command(command)


def main() -> None:
    """Console-script entry point (the library only logs; here warnings reach stderr)."""
    import logging

    logging.basicConfig(level=logging.WARNING, format="warning: %(message)s")
    cli()
