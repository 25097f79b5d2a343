"""Bad video input (io/videoreader.py): negative pts, extreme aspect ratios, a size change
mid-stream, trimmed MP4s, pipes, and names FFmpeg could read as a protocol.

Every input is built here with PyAV; nothing comes from ../shared.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.config import EstimationConfig
from stabcli.io.videoreader import VideoReader, creation_time_tag, probe_timestamps
from stabcli.motion.estimation import MotionEstimator, downscale, photometric_cost
from stabcli.types import Status

from .videos import make_video, scene

TS_BASE = Fraction(1, 90000)
TS_STEP = 3600  # one frame at 25 fps in 90 kHz ticks


def _stab(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["stabilize", *args, "-q", "--no-side-by-side"])
    return r.exit_code, r.output


def _run_cli(args: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "stabcli", *args], capture_output=True, text=True, check=False,
                          timeout=60, **kwargs)  # type: ignore[call-overload,no-any-return]


def _player_pts(path: Path) -> list[int]:
    """The video frames a player shows: PyAV's default decode honours the MP4 edit list."""
    with av.open(str(path)) as c:
        return [int(f.pts) for f in c.decode(video=0)]


def _make_ts(path: Path, start: int, n: int, width: int = 160, height: int = 96, audio: bool = False,
             seed: int = 0) -> list[int]:
    """An MPEG-TS clip whose first frame has pts ``start`` (90 kHz); audio (AAC) covers the same times."""
    big = scene(width, height)
    rng = np.random.default_rng(seed)
    pts = [start + k * TS_STEP for k in range(n)]
    with av.open(str(path), "w", format="mpegts") as out:
        vs = out.add_stream("libx264", rate=25)
        vs.width, vs.height, vs.pix_fmt = width, height, "yuv420p"
        vs.time_base = TS_BASE
        vs.codec_context.time_base = TS_BASE
        vs.options = {"crf": "20", "preset": "ultrafast"}
        as_ = None
        if audio:
            as_ = out.add_stream("aac", rate=16000)
            as_.layout = "mono"
        a_next = int(start * 16000 / 90000)
        for k, p in enumerate(pts):
            dx, dy = 0.1 * width + rng.normal(0, 2), 0.1 * height + rng.normal(0, 2)
            m = np.array([[1.0, 0, dx], [0, 1.0, dy]])
            img = cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            frame = av.VideoFrame.from_ndarray(img, format="bgr24")
            frame.pts, frame.time_base = p, TS_BASE
            for packet in vs.encode(frame):
                out.mux(packet)
            while as_ is not None and a_next * 90000 / 16000 < p + TS_STEP:
                t = np.arange(a_next, a_next + 1024) / 16000
                af = av.AudioFrame.from_ndarray(np.sin(2 * np.pi * 440 * t).astype(np.float32)[None],
                                                format="fltp", layout="mono")
                af.sample_rate, af.pts, af.time_base = 16000, a_next, Fraction(1, 16000)
                for packet in as_.encode(af):
                    out.mux(packet)
                a_next += 1024
        for packet in vs.encode(None):
            out.mux(packet)
        if as_ is not None:
            for packet in as_.encode(None):
                out.mux(packet)
    return pts


# --------------------------------------------------------------------------- 1. negative pts


def test_negative_start_pts_keeps_every_frame_visible_and_audio_in_sync(tmp_path: Path) -> None:
    """A TS whose pts wrap (the first 70 of 120 frames come out negative) gives an MP4 a player shows whole."""
    src = tmp_path / "wrap.ts"
    _make_ts(src, 2**33 - 70 * TS_STEP, 120, audio=True)
    with av.open(str(src)) as c:
        v_in, a_in = c.streams.video[0], c.streams.audio[0]
        in_pts = [int(f.pts) for f in c.decode(v_in)]
        in_video_start = float(in_pts[0] * v_in.time_base)
        assert a_in.start_time is not None
        in_audio_lead = float(a_in.start_time * a_in.time_base) - in_video_start
    assert len(in_pts) == 120 and in_pts[0] < 0 < in_pts[-1]  # the wrap made the start negative

    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    stabilized = tmp_path / "o" / "wrap.stabilized.mp4"
    with av.open(str(stabilized)) as c:
        v_out = c.streams.video[0]
        shown = [float(f.pts * v_out.time_base) for f in c.decode(v_out)]
    # Every input frame, in order, at its own time counted from the first frame (which starts at 0).
    assert shown == pytest.approx([float((p - in_pts[0]) * TS_BASE) for p in in_pts], abs=1e-6)
    summary = json.loads((tmp_path / "o" / "wrap.summary.json").read_text())
    assert summary["frames"]["total"] == 120 and summary["complete"] is True
    assert "shifted by +2.800000 s" in summary["video"]["timestamps"]
    # The audio moved with the video: its packets keep their lead over the first frame.
    first: dict[str, float] = {}
    with av.open(str(stabilized), options={"advanced_editlist": "0"}) as c:
        for pkt in c.demux(c.streams.video[0], c.streams.audio[0]):
            if pkt.pts is not None and pkt.time_base is not None:
                t = float(pkt.pts * pkt.time_base)
                first[pkt.stream.type] = min(t, first.get(pkt.stream.type, t))
    assert first["video"] == 0.0
    assert first["audio"] - first["video"] == pytest.approx(in_audio_lead, abs=1e-3)


def test_positive_start_pts_is_kept(tmp_path: Path) -> None:
    """Only a negative start is shifted: a TS starting late keeps its times (and shows every frame)."""
    src = tmp_path / "late.ts"
    pts = _make_ts(src, 9000, 12)
    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    assert probe_timestamps(tmp_path / "o" / "late.stabilized.mp4") == pytest.approx(
        [float(p * TS_BASE) for p in pts], abs=1e-6)
    assert len(_player_pts(tmp_path / "o" / "late.stabilized.mp4")) == 12


# --------------------------------------------------------------------------- 2. very wide frames


@pytest.mark.parametrize("size", [(1280, 150), (4000, 200)])
def test_photometric_cost_of_a_very_wide_frame_is_defined(size: tuple[int, int]) -> None:
    w, h = size
    grey = np.asarray(cv2.cvtColor(scene(w, h)[:h, :w], cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    small, _ = downscale(grey, EstimationConfig().cost_width)
    margin = max(1, round(0.06 * small.shape[1]))
    cost = photometric_cost(small, np.roll(small, 1, axis=1), margin)
    assert np.isfinite(cost) and cost > 0
    assert photometric_cost(small, small, margin) == 0.0


@pytest.mark.parametrize("size", [(1280, 150), (4000, 200)])
def test_very_wide_frames_are_stabilized(tmp_path: Path, size: tuple[int, int]) -> None:
    w, h = size
    src = tmp_path / f"wide{w}.mp4"
    make_video(src, n=8, width=w, height=h)
    with VideoReader(src) as r:
        est = MotionEstimator(EstimationConfig(), r.info.out_width, r.info.out_height)
        statuses = [est.step(f.planes[0]).status for f in r.frames()]
    assert statuses[0] == Status.REFERENCE and statuses.count(Status.OK) >= 5
    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    summary = json.loads((tmp_path / "o" / f"wide{w}.summary.json").read_text())
    assert summary["frames"]["total"] == 8 and summary["complete"] is True


# --------------------------------------------------------------------------- 3. size change mid-stream


def test_resolution_change_stops_with_the_good_part_kept(tmp_path: Path) -> None:
    """Two TS segments of different sizes back to back: stop at the change, exit 3, keep the first 20."""
    a, b = tmp_path / "a.ts", tmp_path / "b.ts"
    _make_ts(a, 0, 20, 160, 96)
    _make_ts(b, 20 * TS_STEP, 20, 120, 72, seed=1)
    src = tmp_path / "resize.ts"
    src.write_bytes(a.read_bytes() + b.read_bytes())
    r = _run_cli(["stabilize", str(src), "-o", str(tmp_path / "o"), "-q", "--no-side-by-side"])
    assert r.returncode == 3, r.stderr
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr
    assert (f"warning: {src}: incomplete input, only the good part was written (frame size changes from 160x96 "
            f"to 120x72 at frame 20; stopped there") in r.stderr
    assert r.stderr.count("frame size changes") == 1
    summary = json.loads((tmp_path / "o" / "resize.summary.json").read_text())
    assert summary["complete"] is False
    assert "frame size changes from 160x96 to 120x72 at frame 20" in summary["decode_error"]
    assert summary["frames"]["total"] == 20
    assert len(_player_pts(tmp_path / "o" / "resize.stabilized.mp4")) == 20


# --------------------------------------------------------------------------- 4. trimmed MP4 (edit list)


def _trimmed(src: Path, dst: Path, start_s: float, faststart: bool = False) -> None:
    """What ``ffmpeg -ss START -c copy`` writes: every packet from the keyframe, the ones before
    START at negative times, and an edit list that hides them (the header still counts them)."""
    options = {"movflags": "+faststart"} if faststart else {}
    with av.open(str(src)) as inp, av.open(str(dst), "w", options=options) as out:
        streams = [inp.streams.video[0], *inp.streams.audio[:1]]
        outs = {s.index: out.add_stream_from_template(s) for s in streams}
        for pkt in inp.demux(*streams):
            if pkt.dts is None or pkt.pts is None:
                continue
            assert pkt.time_base is not None
            shift = round(start_s / pkt.time_base)
            pkt.pts, pkt.dts = pkt.pts - shift, pkt.dts - shift
            pkt.stream = outs[pkt.stream.index]
            out.mux(pkt)


def test_trimmed_mp4_with_an_edit_list_is_not_truncated(tmp_path: Path) -> None:
    full = tmp_path / "full.mp4"
    make_video(full, n=50, audio=True)
    trim = tmp_path / "trim.mp4"
    _trimmed(full, trim, 0.5)
    with av.open(str(trim)) as c:
        announced = c.streams.video[0].frames
    shown = _player_pts(trim)
    assert announced == 50 and len(shown) == 37  # the header counts the 13 hidden frames
    code, out = _stab(str(trim), "-o", str(tmp_path / "o"))
    assert code == 0, out
    assert "truncated" not in out
    summary = json.loads((tmp_path / "o" / "trim.summary.json").read_text())
    assert summary["complete"] is True and summary["decode_error"] is None
    assert summary["frames"]["total"] == 37
    assert _player_pts(tmp_path / "o" / "trim.stabilized.mp4") == shown


def test_truncated_trimmed_mp4_is_still_truncated(tmp_path: Path) -> None:
    full = tmp_path / "full.mp4"
    make_video(full, n=50)
    trim = tmp_path / "trim.mp4"
    _trimmed(full, trim, 0.5, faststart=True)
    data = trim.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    code, out = _stab(str(cut), "-o", str(tmp_path / "o"))
    assert code == 3, out
    summary = json.loads((tmp_path / "o" / "cut.summary.json").read_text())
    assert summary["complete"] is False and "truncated" in summary["decode_error"]
    assert 0 < summary["frames"]["total"] < 37


# --------------------------------------------------------------------------- 5. pipes and devices


def test_fifo_as_video_is_refused_without_opening_it(tmp_path: Path) -> None:
    fifo = tmp_path / "flight.mp4"
    os.mkfifo(fifo)
    r = _run_cli(["stabilize", str(fifo), "-o", str(tmp_path / "o"), "-q"])
    assert r.returncode == 1, r.stderr
    assert (f"{fifo}: not a regular file (a pipe or device); stabcli needs a seekable video file"
            in r.stderr), r.stderr
    assert "empty file" not in r.stderr


def test_dev_stdin_pipe_as_video_is_refused(tmp_path: Path, tiny_flight: Path) -> None:
    r = _run_cli(["stabilize", "/dev/stdin", "-o", str(tmp_path / "o"), "-q"],
                 input=(tiny_flight / "flight.mp4").read_bytes().decode("latin-1"))
    assert r.returncode == 1, r.stderr
    assert ("/dev/stdin: not a regular file (a pipe or device); stabcli needs a seekable video file"
            in r.stderr), r.stderr


def test_character_device_as_video_is_refused(tmp_path: Path) -> None:
    code, out = _stab("/dev/null", "-o", str(tmp_path / "o"))
    assert code == 1
    assert "/dev/null: not a regular file (a pipe or device); stabcli needs a seekable video file" in out


# --------------------------------------------------------------------------- 6. ':' in names


NAME = "2024-05-01T10:30:00.mp4"


def test_video_named_like_a_url_is_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    make_video(tmp_path / NAME, n=6)
    monkeypatch.chdir(tmp_path)
    with VideoReader(Path(NAME)) as r:
        assert sum(1 for _ in r.frames()) == 6
    assert len(probe_timestamps(Path(NAME))) == 6
    assert creation_time_tag(Path(NAME)) is None


def test_video_named_like_a_url_is_stabilized_in_the_current_folder(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Reading it, and writing ``<stem>.stabilized.mp4`` and ``<stem>.side_by_side.mp4`` (both with ':')."""
    make_video(tmp_path / NAME, n=6)
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(cli, ["stabilize", NAME, "-o", ".", "-q"])
    assert r.exit_code == 0, r.output
    stem = NAME.removesuffix(".mp4")
    for kind in ("stabilized", "side_by_side"):
        out = tmp_path / f"{stem}.{kind}.mp4"
        assert len(_player_pts(out)) == 6
    summary = json.loads((tmp_path / f"{stem}.summary.json").read_text())
    assert summary["frames"]["total"] == 6


@pytest.mark.parametrize(("pix_fmt", "range_name"), [("yuvj420p", "full"), ("yuv420p", "unspecified")])
def test_value_range_is_kept_and_tagged(tmp_path: Path, pix_fmt: str, range_name: str) -> None:
    # Full-range footage (GoPro, phones, MJPEG) must come out full range and
    # tagged so: written untagged, a decoder reads it as limited range and
    # stretches its contrast by 255/219 (ITF -1.3 dB, sharpness +16 %).
    src = tmp_path / f"in_{pix_fmt}.mp4"
    make_video(src, n=12, pix_fmt=pix_fmt)
    code, out = _stab(str(src), "-o", str(tmp_path / "out"), "--method", "none")
    assert code == 0, out
    dst = tmp_path / "out" / f"in_{pix_fmt}.stabilized.mp4"

    def greys(path: Path) -> tuple[list[float], int]:
        with av.open(str(path)) as c:
            frames = list(c.decode(video=0))
            return [float(f.to_ndarray(format="gray").std()) for f in frames], int(frames[0].color_range)

    std_in, range_in = greys(src)
    std_out, range_out = greys(dst)
    assert range_out == range_in
    summary = json.loads((tmp_path / "out" / f"in_{pix_fmt}.summary.json").read_text())
    assert summary["video"]["color_range"].startswith(range_name)
    # The same contrast as the input (a range mix-up changes it by 16 %).
    assert np.median(std_out) == pytest.approx(np.median(std_in), rel=0.03)
