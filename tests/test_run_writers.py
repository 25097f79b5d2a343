"""The side-by-side video has its own encoder settings (and thread)."""

from __future__ import annotations

import json
from pathlib import Path

from click.testing import CliRunner

from stabcli.cli import cli

from .videos import make_video


def test_side_by_side_preset_and_crf_reach_its_encoder(tmp_path: Path) -> None:
    video = tmp_path / "v.mp4"
    make_video(video, n=20, width=192, height=112, audio=True)
    sizes = {}
    for crf in (8, 40):
        out = tmp_path / f"out{crf}"
        r = CliRunner().invoke(cli, ["stabilize", str(video), "-o", str(out), "-q", "--side-by-side-preset",
                                     "ultrafast", "--side-by-side-crf", str(crf)])
        assert r.exit_code == 0, r.output
        summary = json.loads((out / "v.summary.json").read_text())
        enc = summary["settings"]["encoder"]
        assert (enc["side_by_side_preset"], enc["side_by_side_crf"]) == ("ultrafast", crf)
        assert enc["crf"] == 18  # the stabilized video keeps its own settings
        sizes[crf] = summary["output_bytes"]["side_by_side"]
    assert sizes[40] < sizes[8] / 2
