"""Output a pilot can publish: colour tags, metadata and data streams carried over; mov/mkv, ProRes,
10-bit; encoder problems caught before any work; the encoders' own logs kept off the terminal."""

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
from stabcli.io.containers import encoder_pix_fmts, is_hardware, list_encoders
from tests.videos import make_video, scene

METADATA = {"creation_time": "2024-05-01T10:30:00.000000Z", "location": "+46.5200+006.5600/",
            "make": "TestCam", "model": "T1 Pro", "firmware": "T1.02.03"}


def _camera_clip(path: Path, n: int = 24, width: int = 160, height: int = 96) -> list[bytes]:
    """A full-range, bt709-tagged clip with a camera's container metadata and a telemetry data stream
    (as a GoPro's GPMF track): returns the data packets written."""
    rng = np.random.default_rng(3)
    big = scene(width, height)
    written = []
    with av.open(str(path), "w", format="mp4", options={"movflags": "use_metadata_tags"}) as out:
        out.metadata.update(METADATA)
        vs = out.add_stream("libx264", rate=25, options={"crf": "20", "preset": "ultrafast"})
        vs.width, vs.height, vs.pix_fmt = width, height, "yuv420p"
        cc = vs.codec_context
        cc.color_range, cc.colorspace, cc.color_primaries, cc.color_trc = 2, 1, 1, 1  # pc, bt709
        vs.metadata["timecode"] = "11:12:47:22"
        ds = out.add_data_stream("bin_data")
        ds.metadata["handler_name"] = "TestCam MET"
        for k in range(n):
            m = np.array([[1.0, 0, 0.1 * width + rng.normal(0, 2)], [0, 1.0, 0.1 * height + rng.normal(0, 2)]])
            img = cv2.warpAffine(big, m, (width, height), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            frame = av.VideoFrame.from_ndarray(img, format="bgr24").reformat(
                format="yuv420p", dst_color_range=2)
            frame.color_range = 2
            frame.pts = k
            for packet in vs.encode(frame):
                out.mux(packet)
            if k % 5 == 0:
                payload = b"DEVC" + rng.bytes(28)
                pk = av.Packet(payload)
                pk.stream = ds
                pk.pts = pk.dts = k * 40
                pk.time_base = Fraction(1, 1000)
                pk.duration = 200
                out.mux(pk)
                written.append(payload)
        for packet in vs.encode(None):
            out.mux(packet)
    return written


def _run(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, list(args), terminal_width=100)
    return r.exit_code, r.output


def _data_packets(path: Path) -> list[bytes]:
    with av.open(str(path)) as c:
        return [bytes(p) for p in c.demux(c.streams.data[0]) if p.size]


def test_colour_metadata_and_data_streams_are_carried_over(tmp_path: Path) -> None:
    src = tmp_path / "cam.mp4"
    payloads = _camera_clip(src)
    code, out = _run("stabilize", str(src), "-o", str(tmp_path / "o"), "-q")
    assert code == 0, out
    result = tmp_path / "o" / "cam.stabilized.mp4"
    with av.open(str(result)) as c:
        v = c.streams.video[0]
        frame = next(c.decode(v))
        assert (frame.color_range, frame.colorspace, frame.color_primaries, frame.color_trc) == (2, 1, 1, 1)
        for key, value in METADATA.items():
            assert c.metadata.get(key) == value, key
        assert "stabilized by stabcli" in c.metadata["comment"]
        assert v.metadata.get("timecode") == "11:12:47:22"
        assert "encoder" not in v.metadata or "TestCam" not in v.metadata["encoder"]
        data = [s for s in c.streams.data if s.name == "bin_data"]
        assert len(data) == 1 and data[0].metadata["handler_name"] == "TestCam MET"
    assert _data_packets(result) == payloads
    summary = json.loads((tmp_path / "o" / "cam.summary.json").read_text())
    assert summary["video"]["data_streams"]["copied"] == ["#1 TestCam MET"]
    assert summary["video"]["container"] == "mp4" and summary["video"]["color_range"] == "full (pc)"
    # The side-by-side comparison keeps the metadata, not the telemetry.
    with av.open(str(tmp_path / "o" / "cam.side_by_side.mp4")) as c:
        assert c.metadata.get("creation_time") == METADATA["creation_time"]
        assert not [s for s in c.streams.data if s.name == "bin_data"]

    code, out = _run("stabilize", str(src), "-o", str(tmp_path / "n"), "-q", "--no-data-streams",
                     "--no-side-by-side")
    assert code == 0, out
    with av.open(str(tmp_path / "n" / "cam.stabilized.mp4")) as c:
        assert not [s for s in c.streams.data if s.name == "bin_data"]
        assert c.metadata.get("make") == "TestCam"
    summary = json.loads((tmp_path / "n" / "cam.summary.json").read_text())
    assert summary["video"]["data_streams"] == {"copied": [], "left_out": [
        {"stream": "#1 TestCam MET", "why": "--no-data-streams"},
        {"stream": "#2 TimeCodeHandler", "why": "a timecode track: written again from the video's timecode tag"}]}


def _times(path: Path) -> list[float]:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return [float(f.pts * s.time_base) for f in c.decode(s)]


def test_prores_mov_plays_back_with_the_input_frames_and_times(tmp_path: Path) -> None:
    src = tmp_path / "p.mp4"
    make_video(src, n=12)
    code, out = _run("stabilize", str(src), "--codec", "prores_ks", "-o", str(tmp_path / "edit.mov"), "-q")
    assert code == 0, out
    with av.open(str(tmp_path / "edit.mov")) as c:
        assert c.format.name.startswith("mov") and c.streams.video[0].codec_context.name == "prores"
        assert c.streams.video[0].codec_context.pix_fmt == "yuv422p10le"
    assert _times(tmp_path / "edit.mov") == pytest.approx(_times(src), abs=1e-6)
    assert (tmp_path / "edit.side_by_side.mov").exists() and (tmp_path / "edit.summary.json").exists()


def test_ten_bit_input_gives_ten_bit_hevc_with_its_precision(tmp_path: Path) -> None:
    if not encoder_pix_fmts("libx265"):
        pytest.skip("no libx265 in this build")
    src = tmp_path / "ten.mp4"
    make_video(src, n=10, pix_fmt="yuv420p10le")
    code, out = _run("stabilize", str(src), "--codec", "libx265", "-o", str(tmp_path / "o"), "-q",
                     "--no-side-by-side")
    assert code == 0, out
    result = tmp_path / "o" / "ten.stabilized.mp4"
    with av.open(str(result)) as c:
        assert c.streams.video[0].codec_context.name == "hevc"
        frame = next(c.decode(video=0))
        assert frame.format.name == "yuv420p10le"
        y = frame.to_ndarray()[: frame.height]
    # Carried at 10 bits, not 8 bits padded: most values are not multiples of 4.
    assert np.mean(y % 4 != 0) > 0.5
    assert _times(result) == pytest.approx(_times(src), abs=1e-6)
    # --pix-fmt overrides: an 8-bit output of the same input.
    code, out = _run("stabilize", str(src), "--codec", "libx265", "--pix-fmt", "yuv420p", "-o",
                     str(tmp_path / "e"), "-q", "--no-side-by-side")
    assert code == 0, out
    with av.open(str(tmp_path / "e" / "ten.stabilized.mp4")) as c:
        assert c.streams.video[0].codec_context.pix_fmt == "yuv420p"


@pytest.mark.parametrize(("args", "message"), [
    (("--codec", "prores_ks"), "the mp4 container cannot hold prores_ks video; use --output-format mov"),
    (("--codec", "dnxhd", "--output-format", "mkv"), "cannot hold dnxhd video; use --output-format mov"),
    (("--pix-fmt", "rgb24"), "--pix-fmt rgb24: libx264 encodes yuv420p"),
    (("--codec", "nosuchcodec"), "encoder 'nosuchcodec' is not available in this FFmpeg build"),
    (("--codec", "dnxhd", "--output-format", "mov"), "the side-by-side video (256x72): dnxhd: cannot encode"),
    (("--codec", "dnxhd", "--output-format", "mov", "--no-side-by-side"), None),
])
def test_unsupported_combinations_fail_before_any_work(tmp_path: Path, args: tuple[str, ...],
                                                       message: str | None) -> None:
    src = tmp_path / "u.mp4"
    make_video(src, n=4, width=256, height=144)  # DNxHR takes 256x120 and more
    code, out = _run("stabilize", str(src), "-o", str(tmp_path / "o"), *args)
    if message is None:  # the working choice named works
        assert code == 0, out
        return
    assert code == 2 and message in out, out
    assert not (tmp_path / "o").exists()


def test_a_hardware_encoder_without_its_device_says_so(tmp_path: Path) -> None:
    rows = {r.name: r for r in list_encoders(256, 144)}
    missing = [n for n, r in rows.items() if is_hardware(n) and not r.usable and n.startswith("h264_")]
    if not missing:
        pytest.skip("no unusable h264 hardware encoder in this build")
    src = tmp_path / "h.mp4"
    make_video(src, n=4)
    code, out = _run("stabilize", str(src), "-o", str(tmp_path / "o"), "--codec", missing[0])
    assert code == 2 and f"{missing[0]}: no usable device (" in out and "use --codec libx264" in out, out
    assert not (tmp_path / "o").exists()


def test_list_codecs_shows_what_opens_here() -> None:
    code, out = _run("--list-codecs")
    assert code == 0, out
    usable = [line.split()[0] for line in out.split("Not usable here:")[0].splitlines()[2:] if line.strip()]
    assert "libx264" in usable
    libx264 = next(line for line in out.splitlines() if line.split()[:1] == ["libx264"])
    assert "mp4, mov, mkv" in libx264


def test_encoder_logs_stay_off_the_terminal_unless_asked(tmp_path: Path) -> None:
    if not encoder_pix_fmts("libx265"):
        pytest.skip("no libx265 in this build")
    src = tmp_path / "x.mp4"
    make_video(src, n=6)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    env.pop("SVT_LOG", None)
    base = [sys.executable, "-m", "stabcli"]
    quiet = subprocess.run([*base, "stabilize", str(src), "--codec", "libx265", "-o", str(tmp_path / "q")],
                           capture_output=True, text=True, env=env, timeout=120)
    assert quiet.returncode == 0, quiet.stderr
    assert "x265 [info]" not in quiet.stderr and "-> " in quiet.stderr
    loud = subprocess.run([*base, "--log-level", "info", "stabilize", str(src), "--codec", "libx265", "-o",
                           str(tmp_path / "l"), "--no-side-by-side"], capture_output=True, text=True, env=env,
                          timeout=120)
    assert loud.returncode == 0, loud.stderr
    assert "x265 [info]" in loud.stderr


class _Stream:
    def __init__(self, index: int, handler: str) -> None:
        self.index, self.name, self.type, self.metadata = index, "bin_data", "data", {"handler_name": handler}


def test_a_data_stream_without_packets_is_reported_left_out() -> None:
    from stabcli.io.containers import DataStreamChoice

    met, sos = _Stream(3, "GoPro MET"), _Stream(4, "GoPro SOS")
    choice = DataStreamChoice((met, sos), ())
    assert choice.report({3: 11}) == {"copied": ["#3 GoPro MET"], "left_out": [
        {"stream": "#4 GoPro SOS", "why": "no packet to copy (FFmpeg reads none from it)"}]}
    assert choice.report()["copied"] == ["#3 GoPro MET", "#4 GoPro SOS"]
