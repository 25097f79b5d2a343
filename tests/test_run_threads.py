"""OpenCV's thread count around the encoding loop."""

from __future__ import annotations

import cv2

from stabcli.io.threads import THREADS
from stabcli.jobs.run import opencv_threads


def test_opencv_is_single_threaded_in_the_block_and_restored_after() -> None:
    before = cv2.getNumThreads()
    with opencv_threads(1):
        assert cv2.getNumThreads() == 1
    assert cv2.getNumThreads() == before


def test_a_jobs_worker_keeps_the_count_its_parent_set() -> None:
    before, budget = cv2.getNumThreads(), THREADS.per_codec
    THREADS.per_codec = 1  # as set_thread_budget does in a --jobs worker
    try:
        with opencv_threads(1):
            assert cv2.getNumThreads() == before
    finally:
        THREADS.per_codec = budget
