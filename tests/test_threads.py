"""Decoding ahead in a background thread keeps the order, the errors and the reader's state."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from stabcli.io.threads import prefetched
from stabcli.io.videoreader import VideoReader

from .videos import make_video


def test_order_and_end() -> None:
    assert list(prefetched(iter(range(100)), depth=3)) == list(range(100))
    assert list(prefetched(iter([]))) == []


def test_an_error_comes_where_the_item_would_have() -> None:
    def items():
        yield 1
        yield 2
        raise ValueError("damaged")

    got = []
    with pytest.raises(ValueError, match="damaged"):
        for x in prefetched(items()):
            got.append(x)
    assert got == [1, 2]


def test_closing_early_stops_and_closes_the_source() -> None:
    closed = threading.Event()

    def items():
        try:
            yield from range(10_000)
        finally:
            closed.set()

    gen = prefetched(items(), depth=2)
    assert [next(gen) for _ in range(5)] == [0, 1, 2, 3, 4]
    gen.close()
    assert closed.is_set()
    assert not any(t.name == "stabcli-decode" and t.is_alive() for t in threading.enumerate())


def test_reader_frames_prefetched_equal_the_plain_ones(tmp_path: Path) -> None:
    video = tmp_path / "v.mp4"
    make_video(video, n=12)
    with VideoReader(video) as r:
        plain = [(f.index, f.timestamp_us, f.planes[0].copy()) for f in r.frames(prefetch=False)]
    with VideoReader(video) as r:
        ahead = [(f.index, f.timestamp_us, f.planes[0]) for f in r.frames()]
        assert r.decode_error is None
    assert [a[:2] for a in ahead] == [p[:2] for p in plain]
    assert all((a[2] == p[2]).all() for a, p in zip(ahead, plain))
