"""The README's quick start prints the final line the README shows (slow: the whole 10 s sample)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_quick_start_prints_the_readmes_final_line(tmp_path: Path) -> None:
    text = (ROOT / "README.md").read_text()
    shown = re.search(r"^(sample_videos/flight\.mp4: 300 frames, .*)$", text, flags=re.M)
    assert shown is not None, "the README shows no final line of the quick start"
    out = tmp_path / "stabilized"
    run = subprocess.run([sys.executable, "-m", "stabcli", "stabilize", "sample_videos/flight.mp4", "--controls",
                          "sample_videos/controls.csv", "-o", str(out)], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr
    printed = next(line for line in run.stderr.splitlines() if line.startswith("sample_videos/flight.mp4: "))
    assert printed.replace(str(out), "stabilized") == shown.group(1)
