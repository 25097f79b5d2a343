"""Threads around the codecs: each codec's thread budget, decoding ahead and encoding behind.

:data:`THREADS` (set by :func:`set_thread_budget`) is how many threads each
decoder and encoder may use; :func:`prefetched` runs a producer (the decoder)
in a background thread, a bounded number of items ahead; :class:`EncodeThread`
runs the encoders in a background thread behind the analysis.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar


@dataclass
class ThreadBudget:
    """Threads each decoder and encoder of this process may use (0: FFmpeg's own choice, by the cores).

    Set by :func:`set_thread_budget` in the workers of a batch (``--jobs N``):
    N processes whose codecs each start a thread per core would oversubscribe
    the machine.
    """

    per_codec: int = 0


THREADS = ThreadBudget()


def set_thread_budget(threads: int) -> None:
    """Give each codec of this process ``threads`` threads (OpenCV's count is set by the
    parent before it forks the workers: ``cv2.setNumThreads`` hangs in a forked child)."""
    THREADS.per_codec = max(1, threads)


_T = TypeVar("_T")
_END = object()


def prefetched(items: Iterable[_T], depth: int = 4) -> Iterator[_T]:
    """``items`` produced by a background thread, at most ``depth`` ahead.

    Decoding (FFmpeg releases the GIL) then runs on the other core while this
    thread analyses or warps the previous frame. The order, the items and the
    exceptions are those of ``items`` (an exception is re-raised here, at the
    point where the item would have come). Closing this generator early (a
    ``break``, an error in the consumer, Ctrl-C) stops the producer after at
    most one more item and waits for it, so the reader can be closed safely.
    """
    q: queue.Queue[Any] = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()
    failure: list[BaseException] = []

    def produce() -> None:
        try:
            for item in items:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
        except BaseException as exc:
            failure.append(exc)
        finally:
            close = getattr(items, "close", None)
            if stop.is_set() and close is not None:
                close()  # finish the source generator in its own thread
            while not stop.is_set():
                try:
                    q.put(_END, timeout=0.1)
                    break
                except queue.Full:
                    continue

    thread = threading.Thread(target=produce, name="stabcli-decode", daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is _END:
                break
            yield item
        if failure:
            raise failure[0]
    finally:
        stop.set()
        thread.join()


class EncodeThread:
    """Runs the encoders in a background thread while the next frame is analysed.

    PyAV releases the GIL while encoding, so analysis (OpenCV, also GIL-free)
    and encoding overlap. The queue is bounded: memory does not grow with the
    video. The writers are touched only by this thread until :meth:`close` or
    :meth:`cancel` returns, and the first exception raised here is re-raised in
    the caller.

    Parameters
    ----------
    work : callable
        Called with each item given to :meth:`put`.
    maxsize : int
        Items queued at most (frames in flight).
    """

    def __init__(self, work: Callable[..., None], maxsize: int = 4) -> None:
        self._work = work
        self._queue: queue.Queue[tuple[Any, ...] | None] = queue.Queue(maxsize=maxsize)
        self.error: BaseException | None = None
        self._cancelled = False
        self._thread = threading.Thread(target=self._loop, name="stabcli-encode", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self.error is not None or self._cancelled:
                continue  # drain after a failure or a cancel
            try:
                self._work(*item)
            except BaseException as exc:
                self.error = exc

    def put(self, *item: Any) -> None:
        """Queue one item (blocks while the queue is full); re-raises the thread's error."""
        if self.error is not None:
            raise self.error
        self._queue.put(item)

    def close(self) -> None:
        """Wait for the queued work; re-raise its first error."""
        self._queue.put(None)
        self._thread.join()
        if self.error is not None:
            raise self.error

    def cancel(self) -> None:
        """Drop the queued work and wait until the thread has stopped.

        Called on the way out of an error or a signal, before the writers are
        aborted: closing a container while this thread still encodes into it
        crashes FFmpeg. A second Ctrl-C or SIGTERM during the wait does not
        cut it short (the wait is at most one frame's encoding).
        """
        self._cancelled = True
        while self._thread.is_alive():
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
            try:
                self._queue.put_nowait(None)
                self._thread.join()
            except queue.Full:
                continue
            except BaseException:
                continue
