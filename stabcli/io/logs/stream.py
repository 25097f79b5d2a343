"""Control logs that are not regular files: a FIFO, a pipe, ``/dev/stdin``, a device.

Such a log can be read only once, front to back: the bytes read to tell its
format cannot be read again. :func:`is_stream` tells such a path from a file
or a folder, and :class:`LogStream` wraps the one open stream so that its
first bytes can be looked at (:meth:`LogStream.peek`) and then still read by
the parser. CSV logs and MCAP files are read this way; ROS bags need seeking
and are refused with a message saying so (:mod:`stabcli.io.logs.reader`).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path
from typing import BinaryIO, Protocol

__all__ = ["LogStream", "Readable", "is_stream"]


class Readable(Protocol):
    """What the parsers read a log from: an open binary file, or a :class:`LogStream`."""

    def read(self, n: int = -1, /) -> bytes:
        """Up to ``n`` bytes (fewer only at the end); ``b""`` at the end."""
        ...


def is_stream(path: Path) -> bool:
    """True when ``path`` is neither a regular file nor a directory (a FIFO, a pipe, a device).

    ``/dev/stdin`` redirected from a file (``< log.csv``) is a regular file;
    piped into (``cat log.csv |``) it is a stream. A path that cannot be
    looked at is not a stream: opening it reports the problem.
    """
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


class LogStream:
    """A binary stream read once, whose first bytes can be looked at before it is read.

    Parameters
    ----------
    fh : BinaryIO
        The open stream (buffered: ``read(n)`` returns ``n`` bytes unless the
        stream ends).
    name : str
        The path, for messages.
    """

    def __init__(self, fh: BinaryIO, name: str) -> None:
        self._fh = fh
        self.name = name
        self._head = b""
        self._head_pos = 0
        self.count = 0
        """Bytes handed out by :meth:`read` so far."""

    def peek(self, n: int) -> bytes:
        """The first ``n`` bytes (fewer if the stream is shorter), without consuming them.

        Only before the first :meth:`read`.
        """
        if self.count:
            raise ValueError("peek() only before the first read()")
        while len(self._head) < n:
            more = self._fh.read(n - len(self._head))
            if not more:
                break
            self._head += more
        return self._head[:n]

    def read(self, n: int = -1, /) -> bytes:
        """Up to ``n`` bytes (all that is left for ``n < 0``); ``b""`` at the end."""
        head = b""
        if self._head_pos < len(self._head):
            end = len(self._head) if n < 0 else min(len(self._head), self._head_pos + n)
            head = self._head[self._head_pos:end]
            self._head_pos = end
            if n >= 0:
                n -= len(head)
        rest = self._fh.read(n) if n != 0 else b""
        out = head + rest if head else rest
        self.count += len(out)
        return out

    def readable(self) -> bool:
        return True
