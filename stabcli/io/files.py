"""Output files appear whole or not at all: temporary names in the target folder, then a rename.

Every output of stabcli (videos, CSVs, JSON, model files, plots) is written
under :func:`temporary_path` in its final folder and renamed to its final name
only once complete, so a crash, a full disk or a signal never leaves a
half-written file under a final name. :func:`clean_stale_temporaries` removes
what killed runs left behind.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

TMP_PREFIX = ".stabcli-tmp-"


def temporary_path(final_path: Path) -> Path:
    """A temporary name in the target folder, recognisable for clean-up."""
    return final_path.with_name(f"{TMP_PREFIX}{os.getpid()}-{final_path.name}")


def clean_stale_temporaries(folder: Path) -> list[Path]:
    """Remove temporaries left by killed stabcli processes (pid no longer alive)."""
    removed: list[Path] = []
    if not folder.is_dir():
        return removed
    for p in folder.glob(f"{TMP_PREFIX}*"):
        try:
            pid = int(p.name[len(TMP_PREFIX):].split("-", 1)[0])
        except ValueError:
            continue
        if pid == os.getpid() or _pid_alive(pid):
            continue
        p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def describe_os_error(exc: BaseException) -> str:
    """The short reason of an OS (or FFmpeg) error for a one-line message ("No space left on device").

    >>> describe_os_error(OSError(28, "No space left on device"))
    'No space left on device'
    """
    msg = getattr(exc, "strerror", None) or str(exc)
    return str(msg).strip().rstrip(".") or type(exc).__name__


@contextmanager
def atomic_write(path: Path) -> Iterator[TextIO]:
    """Write text to a temporary file next to ``path``; rename it to ``path`` when the block ends cleanly.

    On any exception the temporary is removed and ``path`` is left as it was.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     with atomic_write(Path(d) / "a.txt") as fh:
    ...         _ = fh.write("done")
    ...     (Path(d) / "a.txt").read_text()
    'done'
    """
    tmp = temporary_path(path)
    try:
        with tmp.open("w", encoding="utf-8", newline="") as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
