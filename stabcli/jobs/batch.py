"""A batch of inputs: each one's result (never an exception), ``--skip-existing``, and ``--jobs`` workers.

:func:`stabilize_input` runs one input and turns its failure into a result,
so a failing input never stops the others; :func:`stabilize_many` runs inputs
in worker processes (:mod:`stabcli.jobs.processes`) and yields results in
completion order.
"""

from __future__ import annotations

import json
import logging
import os
import signal
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2

from stabcli.errors import StabcliError, Terminated
from stabcli.io.files import clean_stale_temporaries, read_small_text
from stabcli.io.reports import strict_json
from stabcli.jobs.prepare import check_batch, input_plan, prepare_job
from stabcli.jobs.processes import TERMINATING_SIGNALS, frozen_for_fork, worker_init
from stabcli.jobs.run import stabilize_file
from stabcli.jobs.settings import RunSettings
from stabcli.jobs.summary import Summary
from stabcli.types import ProgressCallback

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class InputResult:
    """The outcome of one input of a batch: its summary, the one-line error, or where the outputs of an
    earlier run are (``--skip-existing``)."""

    input: str
    ok: bool
    summary: Summary | None = None
    error: str | None = None
    #: ``--skip-existing``: the earlier run's summary file (its outputs are complete).
    skipped_summary: Path | None = None

    @property
    def skipped(self) -> bool:
        return self.skipped_summary is not None

    def json_line(self) -> str:
        """The ``--json-lines`` record of this input."""
        if not self.ok:
            return strict_json({"input": self.input, "ok": False, "error": self.error})
        if self.skipped_summary is not None:
            return strict_json({"input": self.input, "ok": True, "skipped": True, "summary": str(self.skipped_summary)})
        s = self.summary
        assert s is not None
        return strict_json({
            "input": self.input, "ok": True, "complete": s.complete, "frames": s.frames.total,
            "failed_frames": s.frames.failed, "crop_factor": s.crop_factor,
            "stabilized": s.outputs["stabilized"], "summary": s.outputs["summary"],
            "seconds": s.timings["total_s"],
        })


def stabilize_input(video: Path, settings: RunSettings, progress: ProgressCallback | None = None) -> InputResult:
    """One input of a batch: a result, never an exception (but for Ctrl-C and signals).

    An unexpected error (a bug) is reported as this input's failure too, so it
    never stops the other inputs of a batch.
    """
    try:
        return InputResult(str(video), True, stabilize_file(prepare_job(video, settings, progress), progress))
    except StabcliError as exc:
        return InputResult(str(video), False, error=str(exc))
    except Exception as exc:
        logger.debug("%s: internal error", video, exc_info=True)
        return InputResult(str(video), False,
                           error=f"{video}: internal error ({type(exc).__name__}: {exc}); please report it")


def skipped_result(video: Path, settings: RunSettings) -> InputResult | None:
    """With ``--skip-existing``: the result of an input whose outputs are complete, None otherwise.

    Complete means the summary (written last) parses and every output it lists
    exists with the size it records; anything less is run again.
    """
    path = settings.paths(video).summary
    if not _complete_set(path):
        return None
    return InputResult(str(video), True, skipped_summary=path)


def _complete_set(summary_path: Path) -> bool:
    """Whether the summary at ``summary_path`` is a regular file of bounded size that parses, and every
    output it lists has the size it records (a FIFO, a device or a huge file there is not a summary)."""
    text = read_small_text(summary_path)
    if text is None:
        return False
    try:
        summary = json.loads(text)
        outputs, sizes = summary["outputs"], summary["output_bytes"]
        for key, size in sizes.items():
            if size is None:
                continue
            if (summary_path.parent / Path(outputs[key]).name).stat().st_size != size:
                return False
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    return True


#: A progress bar for one input: ``(video, passes over it) -> context giving the per-frame callback``.
ProgressFor = Callable[[Path, int], AbstractContextManager[ProgressCallback | None]]


def stabilize_batch(videos: list[Path], settings: RunSettings, *, workers: int = 1, skip_existing: bool = False,
                    progress: ProgressFor | None = None) -> Iterator[InputResult]:
    """Every input of a ``stabilize`` run, each one's result as it ends.

    Before any work, no output of any input may be an input of the batch
    (:func:`~stabcli.jobs.prepare.check_batch`: an :class:`~stabcli.errors.OverwriteError`),
    and ``--plot`` needs matplotlib. With ``skip_existing``, an input whose
    outputs are complete is not run again (:func:`skipped_result`). The rest
    run here one by one (``progress`` draws a bar for each), or in ``workers``
    processes (:func:`stabilize_many`).
    """
    check_batch(videos, settings)
    if settings.plot:
        from stabcli.io.figures import pyplot

        pyplot()  # matplotlib missing: say so before any work
    todo: list[Path] = []
    for v in dict.fromkeys(videos):
        done = skipped_result(v, settings) if skip_existing else None
        if done is not None:
            yield done
        else:
            todo.append(v)
    if workers > 1 and len(todo) > 1:
        yield from stabilize_many(todo, settings, workers)
        return
    passes = input_plan(settings, settings.controls.given).passes
    for v in todo:
        with progress(v, passes) if progress is not None else nullcontext() as bar:
            yield stabilize_input(v, settings, bar)


def stabilize_many(videos: list[Path], settings: RunSettings, workers: int) -> Iterator[InputResult]:
    """Inputs in up to ``workers`` processes at a time; results in completion order.

    Each input runs in a process of its own, forked for it, which sends back
    its result through a pipe and exits: no queue or lock is shared, so a
    worker that dies cannot leave another one blocked. Workers ignore Ctrl-C
    (a terminal sends it to the whole process group); this process decides:
    on Ctrl-C or a terminating signal the queued inputs are dropped, the
    running workers are stopped with SIGTERM (each removes its temporaries
    and exits; SIGKILL after 30 s), their leftovers are cleaned up, and the
    interruption is re-raised. Workers die with this process even when it is
    killed (``PR_SET_PDEATHSIG``, or a watchdog).
    """
    import multiprocessing
    from multiprocessing.connection import wait

    ctx = multiprocessing.get_context("fork")
    threads = max(1, (os.cpu_count() or 1) // workers)
    # The workers share the cores: OpenCV's count is inherited through fork (set here, in the
    # parent; restored afterwards), the codecs' is set in each worker (worker_init).
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    pending = list(videos)
    running: dict[Any, tuple[Any, Path]] = {}
    try:
        while pending or running:
            while pending and len(running) < workers:
                video = pending.pop(0)
                conn, proc = _start_worker(ctx, video, settings, threads)
                running[conn] = (proc, video)
            for conn in wait(list(running)):
                proc, video = running.pop(conn)
                yield _worker_result(conn, proc, video)
    except BaseException:
        stop_workers([proc for proc, _ in running.values()])
        # A worker stopped before its own clean-up ran left files under a dead run's lock:
        # that lock is free now, so they are stale and go.
        clean_stale_temporaries(settings.output_dir, keep=videos)
        raise
    finally:
        for conn in running:
            conn.close()
        cv2.setNumThreads(cv_threads)


#: Signals held back while a worker is forked: it installs its own handlers before it takes them.
_HELD_SIGNALS = {signal.SIGINT, *TERMINATING_SIGNALS}


def _start_worker(ctx: Any, video: Path, settings: RunSettings, threads: int) -> tuple[Any, Any]:
    parent_end, child_end = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_worker_main, args=(child_end, video, settings, os.getpid(), threads),
                       name=f"stabcli-{video.name}", daemon=True)
    held = signal.pthread_sigmask(signal.SIG_BLOCK, _HELD_SIGNALS)
    try:
        with frozen_for_fork():
            proc.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, held)
        child_end.close()
    return parent_end, proc


def _worker_result(conn: Any, proc: Any, video: Path) -> InputResult:
    try:
        result: InputResult = conn.recv()
    except (EOFError, OSError):
        proc.join()
        result = InputResult(str(video), False, error=f"{video}: the worker process ended without a result "
                                                      f"(exit code {proc.exitcode})")
    finally:
        conn.close()
    proc.join()
    return result


def stop_workers(procs: list[Any], grace_s: float = 30.0) -> None:
    """SIGTERM to each (it removes its temporaries and exits), SIGKILL to any still there after ``grace_s``."""
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=grace_s)
        if proc.is_alive():
            proc.kill()
            proc.join()


def _worker_main(conn: Any, video: Path, settings: RunSettings, parent_pid: int, threads: int) -> None:
    """A worker: one input, its result through ``conn``; on an interruption it exits (its temporaries
    already removed)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    worker_init(parent_pid, threads)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _HELD_SIGNALS)
    try:
        result = stabilize_input(video, settings)
        conn.send(result)
    except Terminated as exc:
        os._exit(128 + exc.signum)
    except (KeyboardInterrupt, BrokenPipeError, OSError):
        os._exit(130)
    finally:
        conn.close()
