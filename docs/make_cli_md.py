"""Render ``docs/cli.md`` from the click commands' ``--help`` (so the two cannot disagree).

``python docs/make_cli_md.py > docs/cli.md`` (a development script, not part of
the installed package); ``tests/test_cli.py`` checks the committed page equals
this output, as sqlite-utils checks its CLI reference with cog.
"""

from __future__ import annotations

import click

from stabcli.cli import cli

#: Help is wrapped at this width whatever the terminal (the page must not depend on it).
WIDTH = 100

_INTRO = """\
# stabcli command reference

Generated from `--help` by `python docs/make_cli_md.py > docs/cli.md`; a test fails when it is
stale. `man -l man/stabcli.1` has the same text.
"""


def _help(command: click.Command, name: str, parent: click.Context | None) -> str:
    ctx = click.Context(command, info_name=name, parent=parent, terminal_width=WIDTH, max_content_width=WIDTH)
    return command.get_help(ctx)


def render_cli_md() -> str:
    """The page: the group's help, then each command's."""
    root = click.Context(cli, info_name="stabcli", terminal_width=WIDTH, max_content_width=WIDTH,
                         **cli.context_settings)
    parts = [_INTRO, "## stabcli\n", "```text", cli.get_help(root), "```\n"]
    for name, command in cli.commands.items():  # in the order the group lists them
        parts += [f"## stabcli {name}\n", "```text", _help(command, name, root), "```\n"]
    return "\n".join(parts)


if __name__ == "__main__":
    print(render_cli_md(), end="")
