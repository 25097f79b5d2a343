"""Every real video in ../shared/videos stabilizes (optional: skipped when the folder is absent).

Each keeps its frame count, timestamps and audio, and gets an ITF at least as
high as the input's: ITF as ``benchmarks/bench_videos.py`` and the issues
measure it, with 10 % cut from each side (a crop zoom magnifies the whole
frame, and the borders would otherwise decide it). Two kinds get a 0.5 dB
tolerance instead: the static
tripod clip (a stabilizer must not add motion to it) and the clips the
MANIFEST marks "not for stabilization scoring" (the scene-cut montage: there
the test is that its cuts are found and the shots are not made worse).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.evaluate.fidelity import itf
from stabcli.io.videoreader import probe_timestamps

from .conftest import SHARED_VIDEOS

VIDEOS = sorted(p for p in SHARED_VIDEOS.rglob("*") if p.suffix.lower() in (".mp4", ".avi", ".mov")) \
    if SHARED_VIDEOS.is_dir() else []

def _not_for_scoring() -> set[str]:
    """Names of the clips whose MANIFEST note says they are not for stabilization scoring."""
    manifest = SHARED_VIDEOS / "MANIFEST.tsv"
    if not manifest.is_file():
        return set()
    lines = manifest.read_text(encoding="utf-8").splitlines()
    header = lines[0].split("\t")
    notes = header.index("notes") if "notes" in header else len(header) - 1
    names = set()
    for line in lines[1:]:
        cols = line.split("\t")
        if len(cols) > notes and "not for stabilization scoring" in cols[notes]:
            names.add(Path(cols[0]).name)
    return names


NOT_FOR_SCORING = _not_for_scoring()

#: Clips on which the causal default does not yet meet its ITF target (issue
#: 26, open), with the measured miss: an expected failure, strict, so that
#: the day it is met the mark has to go.
KNOWN_MISSES = {
    "phone_handheld_gray_960x540.mp4": (
        "issue 26 open: very strong handheld motion with blur, 43 of 944 frames without a usable "
        "measurement; ITF 29.75 against the input's 29.78 dB (bench_videos.py, 10 % cut)"),
}

#: Each clip's ITF is measured with this share cut from each side (bench_videos.py's).
ITF_CROP = 0.1

pytestmark = [pytest.mark.slow, pytest.mark.realvideo,
              pytest.mark.skipif(not VIDEOS, reason="../shared/videos is not present")]


def _greys(path: Path) -> Iterator[np.ndarray]:
    with av.open(str(path)) as c:
        for f in c.decode(video=0):
            yield f.to_ndarray(format="gray")


def _has_audio(path: Path) -> bool:
    with av.open(str(path)) as c:
        return bool(c.streams.audio)


@pytest.mark.parametrize("video", [
    pytest.param(p, marks=pytest.mark.xfail(strict=True, reason=KNOWN_MISSES[p.name])) if p.name in KNOWN_MISSES
    else p for p in VIDEOS], ids=[p.name for p in VIDEOS])
def test_real_video(video: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(video), "-o", str(tmp_path), "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    out = tmp_path / f"{video.stem}.stabilized.mp4"
    summary = json.loads((tmp_path / f"{video.stem}.summary.json").read_text())
    ts_out = probe_timestamps(out)
    if video.suffix.lower() == ".avi":  # AVI has no presentation times: rebuilt from the rate
        rate = float(av.open(str(video)).streams.video[0].average_rate)
        expected = [k / rate for k in range(summary["frames"]["total"])]
    else:
        expected = probe_timestamps(video)
    assert len(ts_out) == len(expected) == summary["frames"]["total"]
    assert ts_out == pytest.approx(expected, abs=2e-3)
    assert _has_audio(out) == _has_audio(video)
    before, after = itf(_greys(video), crop=ITF_CROP), itf(_greys(out), crop=ITF_CROP)
    print(f"{video.name}: ITF {before:.2f} -> {after:.2f} dB")
    if video.name in NOT_FOR_SCORING:
        assert summary["frames"]["by_status"].get("cut", 0) >= 1, "the montage's cuts were not found"
        assert after >= before - 0.5
    elif "static" in video.name:
        assert after >= before - 0.5
    else:
        assert after >= before
