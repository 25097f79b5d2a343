"""Progress on a terminal (tqdm on stderr); nothing when quiet or not a terminal."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from stabcli.errors import StabcliError
from stabcli.types import ProgressCallback


class PassBar:
    """A tqdm bar that counts the frames of the current pass over a video, labelled with the pass
    (``flight.mp4: analysis (pass 1 of 2)``): each pass has its own count and its own rate, so the
    time left is the current pass's."""

    def __init__(self, bar: Any, label: str, frames: int | None, passes: int) -> None:
        self._bar, self._label, self._frames, self._passes, self._pass = bar, label, frames, passes, 0

    def begin(self, name: str) -> None:
        """A pass begins: the count starts again (a pass the plan did not count adds one)."""
        self._pass += 1
        self._passes = max(self._passes, self._pass)
        of = f" (pass {self._pass} of {self._passes})" if self._passes > 1 else ""
        self._bar.reset(total=self._frames)
        self._bar.set_description(f"{self._label}: {name}{of}", refresh=False)

    def __call__(self, n: int) -> None:
        self._bar.update(n)


@contextmanager
def frames_bar(label: str, quiet: bool, total: int | None = None, passes: int = 1) -> Iterator[ProgressCallback | None]:
    """A tqdm frame counter on a terminal (stderr), nothing otherwise: ``total`` frames per pass, each of
    the ``passes`` counted on its own (:class:`PassBar`)."""
    if quiet or not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="frame", desc=label, file=sys.stderr, leave=False) as bar:
        yield PassBar(bar, label, total, passes)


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
