"""Hostile and broken input: one clear line, the right exit code, nothing half-written."""

from __future__ import annotations

import json
import subprocess
import sys
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli

from .videos import make_video


def _stab(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["stabilize", *args, "-q", "--no-side-by-side"])
    return r.exit_code, r.output


def _final_outputs(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def _remux(src: Path, dst: Path, faststart: bool) -> None:
    """Copy the video packets; the index (moov) at the front with ``faststart``, else at the end."""
    options = {"movflags": "+faststart"} if faststart else {}
    with av.open(str(src)) as inp, av.open(str(dst), "w", options=options) as out:
        s = inp.streams.video[0]
        o = out.add_stream_from_template(s)
        for pkt in inp.demux(s):
            if pkt.dts is None:
                continue
            pkt.stream = o
            out.mux(pkt)


def test_truncated_mp4_without_index_is_a_clear_error(tiny_flight: Path, tmp_path: Path) -> None:
    tail = tmp_path / "tail.mp4"
    _remux(tiny_flight / "flight.mp4", tail, faststart=False)
    data = tail.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    code, out = _stab(str(cut), "-o", str(tmp_path / "o"))
    assert code == 1 and f"{cut}: not a readable video" in out
    assert _final_outputs(tmp_path / "o") == []


def test_truncated_faststart_mp4_keeps_the_good_part(tiny_flight: Path, tmp_path: Path) -> None:
    fs = tmp_path / "fs.mp4"
    _remux(tiny_flight / "flight.mp4", fs, faststart=True)
    data = fs.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    code, out = _stab(str(cut), "-o", str(tmp_path / "o"))
    assert code == 3, out
    summary = json.loads((tmp_path / "o" / "cut.summary.json").read_text())
    assert summary["complete"] is False and "truncated" in summary["decode_error"]
    assert 0 < summary["frames"]["total"] < summary["video"]["frames_in_container"]


@pytest.mark.parametrize("n", [1, 2])
def test_one_and_two_frame_videos(tmp_path: Path, n: int) -> None:
    src = tmp_path / f"v{n}.mp4"
    make_video(src, n=n)
    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    with av.open(str(tmp_path / "o" / f"v{n}.stabilized.mp4")) as c:
        assert sum(1 for _ in c.decode(video=0)) == n


def test_audio_only_file(tmp_path: Path) -> None:
    p = tmp_path / "audio.m4a"
    with av.open(str(p), "w", format="mp4") as out:
        s = out.add_stream("aac", rate=16000)
        s.layout = "mono"
        for i in range(10):
            f = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            f.sample_rate, f.pts, f.time_base = 16000, i * 1024, Fraction(1, 16000)
            for pk in s.encode(f):
                out.mux(pk)
        for pk in s.encode(None):
            out.mux(pk)
    code, out = _stab(str(p), "-o", str(tmp_path / "o"))
    assert code == 1 and f"{p}: contains no video stream" in out


def test_output_folder_that_cannot_be_created(tiny_flight: Path) -> None:
    code, out = _stab(str(tiny_flight / "flight.mp4"), "-o", "/proc/stabcli-cannot-exist")
    assert code == 1 and "/proc/stabcli-cannot-exist: cannot create output folder" in out


@pytest.mark.parametrize("pix_fmt", ["yuv420p10le", "yuv422p", "yuv444p"])
def test_high_bit_depth_and_chroma_formats(tmp_path: Path, pix_fmt: str) -> None:
    src = tmp_path / f"{pix_fmt}.mp4"
    make_video(src, n=6, width=160, height=96, pix_fmt=pix_fmt)
    with av.open(str(src)) as c:
        assert c.streams.video[0].codec_context.pix_fmt == pix_fmt
    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    summary = json.loads((tmp_path / "o" / f"{pix_fmt}.summary.json").read_text())
    # A 10-bit input stays 10-bit (libx264 takes it); the pipeline is 4:2:0, so 4:2:2 and 4:4:4 become 4:2:0.
    expected = "yuv420p10le" if pix_fmt == "yuv420p10le" else "yuv420p"
    assert summary["video"]["pix_fmt"] == pix_fmt and summary["video"]["output_pix_fmt"] == expected
    with av.open(str(tmp_path / "o" / f"{pix_fmt}.stabilized.mp4")) as c:
        assert c.streams.video[0].codec_context.pix_fmt == expected


def test_file_size_limit_is_a_clear_error_and_leaves_nothing(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "o"
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000)); "
            "from stabcli.cli import main; sys.argv = ['stabcli'] + sys.argv[1:]; main()")
    r = subprocess.run([sys.executable, "-c", code, "stabilize", str(tiny_flight / "flight.mp4"), "-o", str(out),
                        "-q"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    assert "cannot write" in r.stderr and r.stderr.count("\n") <= 3
    assert _final_outputs(out) == []


def test_display_rotation_is_carried_over(tmp_path: Path) -> None:
    src = tmp_path / "phone.mp4"
    with av.open(str(src), "w") as out:
        s = out.add_stream("libx264", rate=25)
        s.width, s.height, s.pix_fmt = 160, 96, "yuv420p"
        s.set_display_rotation(90)
        rng = np.random.default_rng(0)
        base = rng.integers(0, 255, (120, 200, 3), dtype=np.uint8)
        for i in range(8):
            f = av.VideoFrame.from_ndarray(np.ascontiguousarray(base[i:i + 96, i:i + 160]), format="rgb24")
            f.pts = i
            for p in s.encode(f):
                out.mux(p)
        for p in s.encode(None):
            out.mux(p)
    code, out = _stab(str(src), "-o", str(tmp_path / "o"))
    assert code == 0, out
    with av.open(str(tmp_path / "o" / "phone.stabilized.mp4")) as c:
        f = next(c.decode(video=0))
        assert f.rotation == 90 and (f.width, f.height) == (160, 96)
    summary = json.loads((tmp_path / "o" / "phone.summary.json").read_text())
    assert summary["video"]["display_rotation_deg"] == 90


@pytest.mark.parametrize("fill", [b"\x00", b"\xff", b"A"])
def test_one_gigabyte_garbage_control_log(tmp_path: Path, fill: bytes) -> None:
    """A 1 GB file (sparse or a few MB written) is refused quickly with stabcli's own error."""
    from stabcli.errors import ControlLogError
    from stabcli.io.logs.csvlog import read_controls_csv

    p = tmp_path / "garbage.csv"
    with p.open("wb") as fh:
        fh.write(fill * (4 * 1024 * 1024))
        fh.truncate(1024**3)
    with pytest.raises(ControlLogError) as info:
        read_controls_csv(p)
    assert str(info.value).startswith(str(p))
