"""The final line tells the story (shake before and after, zoom, model, offset), and the progress bar
counts each pass on its own."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.cli.progress import PassBar
from stabcli.jobs.summary import model_words, offset_words, shake_before_after
from stabcli.types import begin_pass


def test_shake_before_after_measures_the_high_passed_paths() -> None:
    rng = np.random.default_rng(4)
    n = 300
    t = np.arange(n) / 30.0
    pan = 40.0 * np.sin(2 * np.pi * 0.1 * t)  # slow: intended, not shake
    shaky = np.column_stack([pan + rng.normal(0, 2.0, n), rng.normal(0, 2.0, n), rng.normal(0, 0.3, n)])
    steady = np.column_stack([pan, np.zeros(n), np.zeros(n)])
    report = shake_before_after([tuple(r) for r in shaky], [tuple(r) for r in steady], [True] * n, 30.0)
    before, after = report["input"], report["output"]
    # White shake of 2 px per axis: most of it is above the 0.15 s smoothing's cut-off.
    assert 1.8 < before["xy_px"] < 2.9 and 0.2 < before["angle_deg"] < 0.33
    # The pan alone: the smoothing bends a 40 px, 0.1 Hz sine by a tenth of a pixel.
    assert after["xy_px"] < 0.2 and after["angle_deg"] == 0.0


def test_model_and_offset_words() -> None:
    assert model_words({"source": "fpv (generic acro FPV, not identified)"}, {"offset_s": 0.0}) == (
        "model fpv (generic acro FPV, not identified)")
    assert model_words({"source": "none"}, None) == "no commands"
    assert offset_words({"offset_s": -1.25, "offset_method": "creation-time"}) == "offset -1.250 s (creation-time)"
    assert offset_words(None) == ""


class _FakeTqdm:
    def __init__(self) -> None:
        self.n, self.total, self.desc = 0, None, ""

    def reset(self, total: Any = None) -> None:
        self.n, self.total = 0, total

    def set_description(self, desc: str, refresh: bool = True) -> None:
        self.desc = desc

    def update(self, n: int) -> None:
        self.n += n


def test_the_bar_counts_each_pass_on_its_own() -> None:
    fake = _FakeTqdm()
    bar = PassBar(fake, "flight.mp4", 300, 2)
    begin_pass(bar, "analysis")
    for _ in range(300):
        bar(1)
    assert (fake.n, fake.total, fake.desc) == (300, 300, "flight.mp4: analysis (pass 1 of 2)")
    begin_pass(bar, "encoding")
    bar(1)
    assert (fake.n, fake.desc) == (1, "flight.mp4: encoding (pass 2 of 2)")
    begin_pass(lambda n: None, "encoding")  # a plain callback has no passes: nothing happens


def test_the_final_line_shows_shake_model_and_offset(tiny_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "--model", "default", "-o", str(tmp_path),
                                 "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    line = next(x for x in r.output.splitlines() if "frames," in x)
    summary = json.loads((tmp_path / "flight.summary.json").read_text())
    b, a = summary["shake_before_after"]["input"], summary["shake_before_after"]["output"]
    assert (f"shake {b['xy_px']:.2f} px {b['angle_deg']:.2f} deg -> {a['xy_px']:.2f} px {a['angle_deg']:.2f} deg"
            in line)
    assert a["xy_px"] < b["xy_px"]  # the synthetic flight's shake is corrected
    assert "; model default (generic, not identified); offset +0.000 s (given)" in line
