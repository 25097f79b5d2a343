"""Render ``man/stabcli.1`` from the click commands (so the two cannot disagree).

``python man/make_manpage.py > man/stabcli.1`` (a development script, not part of
the installed package); ``tests/test_cli.py`` checks the committed page equals
this output.
"""

from __future__ import annotations

import inspect

import click

from stabcli import __version__
from stabcli.cli import cli

_DESCRIPTION = """\
stabcli stabilizes on-board video from micro aerial vehicles offline, in batch,
with the method of Aguilar & Angulo, "Real-time model-based video stabilization
for micro aerial vehicles": the inter-frame motion is a similarity taken from a
homography chosen by a photometric RANSAC; the motion intention comes from a
Kalman filter whose process model is a learned model of the vehicle driven by
the pilot's control commands (roll, pitch, yaw, altitude); and each frame is
warped by one similarity, causally, with no delay beyond one frame.
"""

_FILES = [
    ("<stem>.stabilized.mp4", "the stabilized video: same frame count and timestamps, audio copied"),
    ("<stem>.side_by_side.mp4", "original | stabilized, labelled, each half at --side-by-side-scale"),
    ("<stem>.params.csv", "one row per frame: status, matches, raw, accumulated, intended and correction "
                          "motion, commands used (columns in README.md)"),
    ("<stem>.summary.json", "settings, versions, frame counts, failed frames, timings, crop factor"),
]

_EXIT = [
    ("0", "success"),
    ("1", "a stabcli error: one line naming the file and the problem; no output left under its final name"),
    ("2", "usage error (bad option or argument)"),
    ("3", "done, but an input was incomplete (truncated): the frames before the damage were stabilized and "
          "written, and the summary says where decoding stopped"),
    ("130", "interrupted (Ctrl-C); temporaries removed"),
    ("143", "terminated (SIGTERM); temporaries removed"),
]


def _esc(text: str) -> str:
    text = text.replace("\\", "\\\\").replace("-", "\\-")
    lines = []
    for line in text.splitlines():
        if line.startswith((".", "'")):
            line = "\\&" + line
        lines.append(line)
    return "\n".join(lines)


def _option_line(opt: click.Option) -> str:
    names = ", ".join(opt.opts)
    if opt.secondary_opts:
        names += " / " + ", ".join(opt.secondary_opts)
    if not opt.is_flag:
        if isinstance(opt.type, click.Choice):
            names += " " + "|".join(str(c) for c in opt.type.choices)
        else:
            names += " " + (opt.metavar or opt.type.name.upper())
    return names


def render_man_page() -> str:
    """The roff source of stabcli(1)."""
    out = [
        '.TH STABCLI 1 "" "stabcli ' + __version__ + '" "User Commands"',
        ".SH NAME",
        "stabcli \\- model\\-based video stabilization for drone footage using the pilot's commands",
        ".SH SYNOPSIS",
    ]
    commands = cli.commands  # type: ignore[attr-defined]
    for name, cmd in commands.items():
        args = " ".join(p.human_readable_name.upper() for p in cmd.params if isinstance(p, click.Argument))
        out.append(f".B stabcli {name}\n[\\fIOPTIONS\\fR] {args}\n.br")
    out += [".SH DESCRIPTION", _esc(_DESCRIPTION)]
    for name, cmd in commands.items():
        out.append(f".SH COMMAND: {name.upper()}")
        paragraphs = inspect.cleandoc(cmd.help or "").split("\n\n")
        out.append("\n.PP\n".join(_esc(" ".join(par.split())) for par in paragraphs))
        for p in cmd.params:
            if not isinstance(p, click.Option) or p.name == "help":
                continue
            out.append(".TP")
            out.append(f"\\fB{_esc(_option_line(p))}\\fR")
            text = p.help or ""
            if p.show_default and p.default is not None and not p.is_flag:
                text += f" [default: {p.default}]"
            elif p.is_flag and p.secondary_opts:
                text += f" [default: {'--' + p.opts[0].lstrip('-') if p.default else p.secondary_opts[0]}]"
            out.append(_esc(text))
    out.append(".SH FILES")
    for f, d in _FILES:
        out += [".TP", f"\\fB{_esc(f)}\\fR", _esc(d)]
    out.append(".SH EXIT STATUS")
    for code, d in _EXIT:
        out += [".TP", f"\\fB{code}\\fR", _esc(d)]
    out += [
        ".SH EXAMPLES",
        ".nf",
        _esc("stabcli synth flight --seconds 10\n"
             "stabcli stabilize flight/flight.mp4 --controls flight/controls.csv -o out\n"
             "for f in flights/*.mp4; do stabcli stabilize \"$f\" --controls \"${f%.mp4}.csv\" -q; done"),
        ".fi",
        ".SH SEE ALSO",
        "ffmpeg(1); README.md of stabcli for the CSV schemas, the model JSON and the limitations.",
        "",
    ]
    return "\n".join(out)


if __name__ == "__main__":
    print(render_man_page(), end="")
