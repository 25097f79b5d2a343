"""Video in/out: frame count and timestamps kept, VFR, odd sizes, audio, codecs."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest

from stabcli.config import EncoderConfig
from stabcli.errors import OutputError, VideoError
from stabcli.io.containers import available_encoders
from stabcli.io.videoreader import VideoReader, probe_timestamps
from stabcli.jobs.prepare import prepare_job
from stabcli.jobs.run import stabilize_file
from stabcli.jobs.settings import RunSettings, StabilizeJob

from .videos import make_video


def _job(video: Path, out: Path, **enc: object) -> StabilizeJob:
    return prepare_job(video, RunSettings(output_dir=out, encoder=EncoderConfig(**enc)))  # type: ignore[arg-type]


def test_variable_frame_rate_timestamps_are_kept(tmp_path: Path) -> None:
    pts = [0, 40, 80, 150, 190, 230, 300, 333, 366, 400, 480, 520, 560, 600]  # ms, irregular
    src = tmp_path / "vfr.mp4"
    make_video(src, pts=pts)
    summary = stabilize_file(_job(src, tmp_path / "out"))
    assert summary.frames.total == len(pts)
    got = probe_timestamps(tmp_path / "out" / "vfr.stabilized.mp4")
    assert got == pytest.approx([p / 1000 for p in pts], abs=1e-6)
    rows = (tmp_path / "out" / "vfr.params.csv").read_text().splitlines()[1:]
    assert [float(r.split(",")[1]) for r in rows] == pytest.approx([p / 1000 for p in pts], abs=1e-6)


def test_odd_size_is_padded_to_even(tmp_path: Path) -> None:
    src = tmp_path / "odd.mp4"
    make_video(src, n=8, width=161, height=97, codec="mpeg4", pix_fmt="yuv420p")
    with VideoReader(src) as r:
        assert (r.info.width, r.info.height) == (161, 97)
        frames = list(r.frames())
    assert frames[0].planes[0].shape == (98, 162)
    assert frames[0].planes[1].shape == (49, 81)
    summary = stabilize_file(_job(src, tmp_path / "out"))
    assert summary.video["output_width"] == 162 and summary.video["output_height"] == 98
    with av.open(str(tmp_path / "out" / "odd.stabilized.mp4")) as c:
        s = c.streams.video[0]
        assert (s.codec_context.width, s.codec_context.height) == (162, 98)
        assert sum(1 for _ in c.decode(s)) == 8


def test_audio_is_remuxed_unchanged(tmp_path: Path) -> None:
    src = tmp_path / "audio.mp4"
    make_video(src, n=25, audio=True)

    def audio_packets(p: Path) -> list[bytes]:
        with av.open(str(p)) as c:
            return [bytes(pk) for pk in c.demux(c.streams.audio[0]) if pk.size]

    summary = stabilize_file(_job(src, tmp_path / "out"))
    assert summary.video["audio"] == "remuxed"
    out = tmp_path / "out" / "audio.stabilized.mp4"
    assert audio_packets(out) == audio_packets(src)
    with av.open(str(out)) as c:
        assert c.streams.audio[0].codec_context.name == "aac"
    # The side-by-side video carries the same audio (issue 12).
    assert audio_packets(tmp_path / "out" / "audio.side_by_side.mp4") == audio_packets(src)


@pytest.mark.parametrize("codec", sorted({"mpeg4", "libx265", "libvpx-vp9"} & available_encoders()))
def test_other_codecs(tmp_path: Path, codec: str) -> None:
    src = tmp_path / "c.mp4"
    make_video(src, n=6)
    stabilize_file(_job(src, tmp_path / "out", codec=codec, side_by_side=False))
    with av.open(str(tmp_path / "out" / "c.stabilized.mp4")) as c:
        assert c.streams.video[0].codec_context.name in (codec, codec.removeprefix("lib"), "hevc", "vp9")
        assert sum(1 for _ in c.decode(video=0)) == 6


def test_unknown_codec_is_a_clear_error_and_leaves_nothing(tmp_path: Path) -> None:
    src = tmp_path / "c.mp4"
    make_video(src, n=4)
    with pytest.raises(OutputError, match="encoder 'nosuchcodec'"):
        stabilize_file(_job(src, tmp_path / "out", codec="nosuchcodec"))
    assert list((tmp_path / "out").iterdir()) == []


def test_interrupt_leaves_no_output_and_no_temporaries(tmp_path: Path) -> None:
    src = tmp_path / "i.mp4"
    make_video(src, n=20)
    calls = []

    def progress(k: int) -> None:
        calls.append(k)
        if len(calls) == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        stabilize_file(_job(src, tmp_path / "out"), progress=progress)
    assert list((tmp_path / "out").iterdir()) == []


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "empty file"), (b"this is not a video at all" * 10, "not a readable video")],
)
def test_unreadable_inputs(tmp_path: Path, content: bytes, message: str) -> None:
    p = tmp_path / "bad.mp4"
    p.write_bytes(content)
    with pytest.raises(VideoError, match=message):
        VideoReader(p)


def test_reader_streams_planes_with_pts(tmp_path: Path) -> None:
    src = tmp_path / "s.mp4"
    pts = make_video(src, n=5, time_base=Fraction(1, 90000))
    with VideoReader(src) as r:
        got = [(f.index, f.pts, f.timestamp_us) for f in r.frames()]
    assert [g[1] for g in got] == pts
    assert [g[2] for g in got] == [round(p / 90000 * 1e6) for p in pts]
    assert np.all(np.diff([g[0] for g in got]) == 1)


def test_first_reader_hands_out_what_it_read_to_find_the_first_frame(tmp_path: Path) -> None:
    # The first reader of a file decodes its first frame itself (rotation, first pts) and
    # keeps the packets it demuxed on the way; later readers only look the answer up.
    # Either way every frame and every audio packet comes out once, in demux order.
    import stabcli.io.videoreader as video

    src = tmp_path / "a.mp4"
    make_video(src, n=12, audio=True)

    def read() -> tuple[list[object], list[bytes]]:
        with VideoReader(src) as r:
            items = list(r.items(audio=True))
        frames = [(i.index, i.pts, i.planes[0].tobytes()) for i in items if isinstance(i, video.DecodedFrame)]
        audio = [bytes(i) for i in items if not isinstance(i, video.DecodedFrame)]
        return frames, audio

    video._FIRST_FRAMES.clear()
    first = read()
    assert len(video._FIRST_FRAMES) == 1
    later = read()
    with av.open(str(src)) as c:
        audio = [bytes(p) for p in c.demux(c.streams.audio[0]) if p.size]
    with av.open(str(src)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert first == later
    assert len(first[0]) == n == 12
    assert first[1] == audio and audio
    video._FIRST_FRAMES.clear()
    with VideoReader(src) as r:  # frames only: the audio read on the way is dropped
        assert [f.index for f in r.frames()] == list(range(12))
