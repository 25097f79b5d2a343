"""Output files appear whole or not at all: temporary names in the target folder, then a rename.

Every output of stabcli (videos, CSVs, JSON, model files, plots) is written
under :func:`temporary_path` in its final folder and renamed to its final name
only once complete, so a crash, a full disk or a signal never leaves a
half-written file under a final name. :func:`clean_stale_temporaries` removes
what killed runs left behind: a run holds a lock file in every folder it
writes to (:func:`folder_lock`), and only the temporaries of a run whose lock
can be taken (a dead run, on any host) are removed. :func:`publish` renames a
set of outputs all or nothing, its marker (the summary) last.
"""

from __future__ import annotations

import fcntl
import glob
import os
import re
import secrets
import socket
import stat
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

from stabcli.errors import OutputError

TMP_PREFIX = ".stabcli-tmp-"
LOCK_SUFFIX = ".lock"

_token: tuple[int, str] | None = None
_held: dict[Path, tuple[int, int, Path]] = {}


def run_token() -> str:
    """This process's token: host name, pid and a random part, e.g. ``node7.4242.9f3ab2c1``.

    Temporaries and lock files carry it, so runs on different hosts (or PID
    namespaces) sharing an output folder never take each other's files for
    their own. A forked worker gets a token of its own.
    """
    global _token
    if _token is None or _token[0] != os.getpid():
        host = re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())[:40] or "host"
        _token = (os.getpid(), f"{host}.{os.getpid()}.{secrets.token_hex(4)}")
    return _token[1]


def temporary_path(final_path: Path) -> Path:
    """A temporary name in the target folder: ``.stabcli-tmp-<token>-<name>``."""
    return final_path.with_name(f"{TMP_PREFIX}{run_token()}-{final_path.name}")


def _lock_path(folder: Path, token: str) -> Path:
    return folder / f"{TMP_PREFIX}{token}{LOCK_SUFFIX}"


@contextmanager
def folder_lock(folder: Path) -> Iterator[None]:
    """Hold this run's advisory lock (``fcntl.flock``) in ``folder`` while writing there.

    The lock file is created locked under a temporary name and renamed into
    place, so no other run ever sees it unlocked while this one lives. The
    kernel drops the lock when the process dies, however it dies: a lock that
    can be taken belongs to a dead run, whose temporaries are stale.
    Re-entrant within one process.
    """
    folder = Path(folder)
    key = folder.resolve()
    if key in _held and _held[key][0] == os.getpid():
        pid, count, path = _held[key]
        _held[key] = (pid, count + 1, path)
        try:
            yield
        finally:
            pid, count, path = _held[key]
            _held[key] = (pid, count - 1, path)
        return
    path = _lock_path(folder, run_token())
    staging = path.with_name(path.name + ".new")
    fd = os.open(staging, os.O_CREAT | os.O_RDWR, 0o644)
    # One try from the open on: a signal raised (as an exception) anywhere after
    # the rename, before the body, still removes the lock file under its final name.
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.replace(staging, path)
        _held[key] = (os.getpid(), 1, path)
        yield
    finally:
        entry = _held.pop(key, None)
        if entry is not None and entry[1] > 1:  # pragma: no cover - unbalanced nesting
            _held[key] = (entry[0], entry[1] - 1, entry[2])
        else:
            staging.unlink(missing_ok=True)
            path.unlink(missing_ok=True)
            os.close(fd)


def _lock_is_free(lock: Path) -> bool:
    """True when nobody holds ``lock`` (its run is dead); False when it is held or gone."""
    try:
        fd = os.open(lock, os.O_RDWR)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    finally:
        os.close(fd)
    return True


def clean_stale_temporaries(folder: Path, keep: Iterable[Path] = ()) -> list[Path]:
    """Remove the temporaries of dead runs in ``folder``; returns what was removed.

    A temporary is stale only when the lock file of its run (same token) can
    be locked, i.e. that run is dead, wherever it ran. Temporaries of live
    runs (on this host or another), names without a lock file, and the files
    in ``keep`` (the inputs of the current run) are never touched.
    """
    removed: list[Path] = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    keep_ids = {(st.st_dev, st.st_ino) for st in (_stat(p) for p in keep) if st is not None}
    own = run_token()
    for lock in folder.glob(f"{TMP_PREFIX}*{LOCK_SUFFIX}"):
        token = lock.name[len(TMP_PREFIX):-len(LOCK_SUFFIX)]
        if token == own or "-" in token or not _lock_is_free(lock):
            continue
        for tmp in folder.glob(f"{glob.escape(TMP_PREFIX + token)}-*"):
            st = _stat(tmp)
            if st is None or (st.st_dev, st.st_ino) in keep_ids:
                continue
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
        lock.unlink(missing_ok=True)
        removed.append(lock)
    return removed


def _stat(path: Path) -> os.stat_result | None:
    try:
        return os.stat(path)
    except OSError:
        return None


def same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` name the same file (after symlinks; ``os.path.samefile`` when both exist)."""
    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except OSError:
        return False


def publish(files: Sequence[tuple[Path, Path]], marker: tuple[Path, Path], obsolete: Sequence[Path] = ()) -> None:
    """Rename finished temporaries to their final names, all or nothing, the marker last.

    1. The old marker (a previous run's summary), if any, is moved aside first:
       from then on the folder holds no set that claims to be complete.
    2. Each old file at a final name is moved aside and the new one renamed
       into place; ``obsolete`` files of the old set (e.g. a side-by-side video
       the new run does not write) are moved aside too.
    3. The new marker is renamed into place, then the old files are deleted.

    On any failure every step is undone in reverse (old files and the old
    marker back under their names, the new files back to temporaries, then
    removed) and the ``OSError`` is re-raised: a reader sees the complete old
    set or the complete new one.
    """
    aside: list[tuple[Path, Path]] = []  # old files moved aside: (final, backup)
    renamed: list[tuple[Path, Path]] = []  # (temporary, final) renamed into place
    try:
        for final in (marker[1], *(f for _, f in files), *obsolete):
            if final.is_file() or final.is_symlink():
                backup = temporary_path(final.with_name(final.name + ".old"))
                os.replace(final, backup)
                aside.append((final, backup))
        for tmp, final in (*files, marker):
            os.replace(tmp, final)
            renamed.append((tmp, final))
    except OSError:
        for tmp, final in reversed(renamed):
            try:
                os.replace(final, tmp)
            except OSError:
                pass
            tmp.unlink(missing_ok=True)
        for final, backup in reversed(aside):
            try:
                os.replace(backup, final)
            except OSError:
                pass
        raise
    for _, backup in aside:
        backup.unlink(missing_ok=True)


def describe_os_error(exc: BaseException) -> str:
    """The short reason of an OS (or FFmpeg) error for a one-line message ("No space left on device").

    >>> describe_os_error(OSError(28, "No space left on device"))
    'No space left on device'
    """
    msg = getattr(exc, "strerror", None) or str(exc)
    return str(msg).strip().rstrip(".") or type(exc).__name__


def text_output(path: Path) -> TextIO:
    """Open ``path`` to write a text output: UTF-8, ``\\n`` line ends (the caller closes it).

    Outputs are written under a temporary name (:func:`temporary_path`) and
    published when complete (:func:`publish`); this is where they are opened.
    """
    return path.open("w", encoding="utf-8", newline="\n")


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def refuse_special(outputs: Iterable[Path]) -> None:
    """Refuse output names that hold anything but a regular file: a folder, a device (``/dev/null``),
    a FIFO, a socket, or a symlink to one. Publishing renames over the name, which would replace
    the device itself (as root, the system's ``/dev/null``).

    Raises
    ------
    OutputError
        Naming the output and what is there.
    """
    for path in outputs:
        try:
            mode = os.stat(path).st_mode  # through symlinks: what a write would reach
        except OSError:
            continue  # nothing there (or a dangling link, which the rename replaces)
        if not stat.S_ISREG(mode):
            raise OutputError(f"{path}: exists and is not a file ({_kind(mode)}); cannot write an output there")


def make_folder(folder: Path) -> None:
    """Create an output folder (and its parents), or raise :class:`OutputError` saying why not."""
    if folder.exists() and not folder.is_dir():
        raise OutputError(f"{folder}: output folder is a file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create output folder ({describe_os_error(exc)})") from None


#: The most a small record file (a summary) may hold to be read back (``--skip-existing``).
SMALL_FILE_BYTES = 16 << 20


def read_small_text(path: Path, limit: int = SMALL_FILE_BYTES) -> str | None:
    """The text of a regular file of at most ``limit`` bytes; None for anything else (missing,
    a FIFO, a device, a folder, larger, unreadable, not UTF-8). Never blocks, never reads more."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):  # replaced meanwhile
                return None
            data = os.read(fd, limit + 1)
        finally:
            os.close(fd)
    except OSError:
        return None
    if len(data) > limit:
        return None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return None


@contextmanager
def atomic_write(path: Path) -> Iterator[TextIO]:
    """Write text to a temporary file next to ``path``; rename it to ``path`` when the block ends cleanly.

    On any exception the temporary is removed and ``path`` is left as it was. A
    special file at ``path`` is refused (:func:`refuse_special`) and a failed
    write is an :class:`~stabcli.errors.OutputError` naming ``path``.

    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     with atomic_write(Path(d) / "a.txt") as fh:
    ...         _ = fh.write("done")
    ...     (Path(d) / "a.txt").read_text()
    'done'
    """
    refuse_special([path])
    tmp = temporary_path(path)
    try:
        with tmp.open("w", encoding="utf-8", newline="") as fh:
            yield fh
        os.replace(tmp, path)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({describe_os_error(exc)})") from None
    finally:
        tmp.unlink(missing_ok=True)
