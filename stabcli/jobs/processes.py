"""Process safety, written once: the identification child, batch workers, signals and forking.

* :class:`IdentifyProcess`: ``--model auto``'s identification in a forked child.
* :func:`worker_init`: what each ``--jobs`` worker does first (die with the
  parent, end cleanly on SIGTERM/SIGHUP, share the cores).
* :func:`raise_on_termination`: SIGTERM and SIGHUP raise
  :class:`~stabcli.errors.Terminated` (the clean-up then runs as for Ctrl-C);
  the CLI and the workers both use it.
* :func:`frozen_for_fork`: garbage collected, and the rest frozen, while forking.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any, cast

from stabcli.errors import Terminated
from stabcli.types import MotionTrack

if TYPE_CHECKING:
    from stabcli.intention.auto import AutoModel

#: Signals that end a run cleanly (temporaries removed): exit 128 + the signal number.
TERMINATING_SIGNALS: tuple[signal.Signals, ...] = tuple(
    getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))


@contextlib.contextmanager
def frozen_for_fork() -> Iterator[None]:
    """Collect, then freeze what is left while forking.

    Objects whose C state does not survive a fork (an earlier run's decoder,
    codec or OpenCV objects in a reference cycle, whose threads exist only in
    this process) must not be collected in a child: collected here, the rest
    frozen for the fork, unfrozen after it.
    """
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


def raise_on_termination(once: bool = False, ignore_file_size: bool = False) -> dict[int, Any]:
    """Make SIGTERM and SIGHUP raise :class:`~stabcli.errors.Terminated`; returns the handlers replaced.

    ``once``: the first such signal ignores the next ones, so the clean-up it
    starts is not cut short (a batch worker gets one from the pool and another
    from the parent's death). ``ignore_file_size``: a file-size limit
    (``ulimit -f``) fails the write with a clear error instead of killing the
    process and leaving the temporaries behind.
    """
    def on_term(signum: int, frame: object) -> None:
        if once:
            for sig in TERMINATING_SIGNALS:
                signal.signal(sig, signal.SIG_IGN)
        raise Terminated(signum)

    previous: dict[int, Any] = {sig: signal.signal(sig, on_term) for sig in TERMINATING_SIGNALS}
    if ignore_file_size and hasattr(signal, "SIGXFSZ"):
        previous[signal.SIGXFSZ] = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    return previous


@contextlib.contextmanager
def terminating_signals(ignore_file_size: bool = False) -> Iterator[None]:
    """:func:`raise_on_termination` within the block, the earlier handlers restored after it."""
    previous = raise_on_termination(ignore_file_size=ignore_file_size)
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def die_with_parent() -> bool:
    """Linux: ask the kernel to send SIGTERM when the parent dies. False where unavailable."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        return bool(libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0) == 0)
    except (OSError, AttributeError):
        return False


def _watch_parent(parent_pid: int) -> None:
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGTERM)


def worker_init(parent_pid: int, threads: int) -> None:
    """In each ``--jobs`` worker: die with the parent, end (after clean-up) on SIGTERM/SIGHUP, and use
    ``threads`` threads per codec (the cores shared among the workers)."""
    from stabcli.io.threads import set_thread_budget

    set_thread_budget(threads)
    raise_on_termination(once=True)  # for the worker's whole life
    if not die_with_parent():
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="stabcli-watchdog", daemon=True).start()


class IdentifyProcess:
    """``--model auto``'s identification in a forked child process.

    Forked when the job starts (before the analysis pass starts its decode
    thread), the child imports scipy while the parent measures the motion,
    on the other core and without the GIL; then it identifies the track it is
    sent and sends back the :class:`~stabcli.intention.auto.AutoModel`. So the
    parent never imports ``scipy.signal`` (which imports ``scipy.stats``:
    about 66 MiB of resident memory) and its peak memory stays that of a run
    without identification. Where no child can be forked (no ``fork``, or a
    ``--jobs`` worker, which is daemonic) or the child fails to answer, the
    identification runs in this process: the result is the same either way.
    So it does where this process has imported scipy already (a child would
    only import it again).
    """

    def __init__(self) -> None:
        self._proc: Any = None
        self._conn: Any = None
        if not hasattr(os, "fork") or {"scipy.signal", "scipy.optimize"} <= sys.modules.keys():
            return  # no fork, or scipy's memory is spent already (a child would only re-import it)
        import multiprocessing

        ctx = multiprocessing.get_context("fork")
        parent_end, child_end = ctx.Pipe()
        proc = ctx.Process(target=_identify_child, args=(child_end,), name="stabcli-identify", daemon=True)
        with frozen_for_fork():
            try:
                proc.start()
            except (AssertionError, OSError):  # a daemonic --jobs worker may not have children
                parent_end.close()
                return
            finally:
                child_end.close()
        self._proc, self._conn = proc, parent_end

    def identify(self, track: MotionTrack, source: str, mapping: Mapping[str, tuple[str, ...]] | None) -> AutoModel:
        """:func:`~stabcli.intention.auto.self_identify` of ``track``, in the child when there is one."""
        channels = dict(mapping) if mapping else None
        answer: tuple[bool, Any] | None = None
        if self._conn is not None:
            try:
                self._conn.send((track, source, channels))
                answer = self._conn.recv()
            except (EOFError, OSError):
                answer = None  # the child died: identify here
            finally:
                self.close()
        if answer is not None:
            ok, payload = answer
            if ok:
                return cast("AutoModel", payload)
            raise payload
        from stabcli.intention.auto import self_identify  # scipy: only when asked for

        return self_identify(track, source, mapping=channels)

    def close(self) -> None:
        """Stop the child (idempotent)."""
        if self._conn is not None:
            self._conn.close()
            self._conn = None
        if self._proc is not None:
            self._proc.join(timeout=2.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=2.0)
            self._proc = None


def _identify_child(conn: Any) -> None:
    """The child of :class:`IdentifyProcess`: import, wait for one track, identify it, answer."""
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), signal.SIG_DFL)  # not the parent's clean-up handlers
    die_with_parent()
    try:
        from stabcli.intention.auto import self_identify
        from stabcli.intention.identify import load_fitting_libraries

        load_fitting_libraries()  # while the parent measures the motion
        track, source, mapping = conn.recv()
    except (EOFError, OSError, KeyboardInterrupt):
        return
    try:
        answer: tuple[bool, Any] = (True, self_identify(track, source, mapping=mapping))
    except Exception as exc:  # noqa: BLE001  (raised again in the parent)
        answer = (False, exc)
    try:
        conn.send(answer)
    except (OSError, ValueError):
        pass
