"""Progress on a terminal (tqdm on stderr); nothing when quiet or not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from stabcli.errors import StabcliError
from stabcli.types import ProgressCallback


@contextmanager
def frames_bar(label: str, quiet: bool, total: int | None = None) -> Iterator[ProgressCallback | None]:
    """A tqdm frame counter on a terminal (stderr), nothing otherwise."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="frame", desc=label, file=sys.stderr, leave=False) as bar:
        def update(n: int) -> None:
            bar.update(n)

        yield update


@contextmanager
def steps_bar(quiet: bool, total: int) -> Iterator[Callable[[str], None] | None]:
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


def frame_count(video: Path) -> int | None:
    """The container's frame count for a progress bar (None when unknown or unreadable)."""
    from stabcli.io.videoreader import VideoReader

    try:
        with VideoReader(video) as r:
            return r.info.frames or None
    except StabcliError:
        return None


def on_terminal(quiet: bool) -> bool:
    """Whether a progress bar would be drawn."""
    return not quiet and sys.stderr.isatty()
