"""The README's FPV example runs as printed, on synthetic FPV flights with their flight-controller logs."""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.synth.config import SynthConfig
from stabcli.synth.fclog import FcLogConfig
from stabcli.synth.flight import synthesize

README = Path(__file__).resolve().parents[1] / "README.md"


def _fpv_commands() -> list[list[str]]:
    text = README.read_text()
    block = text[text.index("## FPV in two commands"):]
    code = re.search(r"```sh\n(.*?)```", block, re.S)
    assert code is not None
    return [shlex.split(line) for line in code.group(1).splitlines() if line.strip() and not line.startswith("#")]


def _to_binary(csv_log: Path, bbl: Path) -> None:
    """The synth's blackbox_decode CSV as the binary log a flight controller writes (500 Hz)."""
    import csv

    import numpy as np

    from tests.test_flightlog import bb_log

    rows = list(csv.reader(csv_log.open(), skipinitialspace=True))
    head, data = rows[0], np.array(rows[1:], dtype=np.int64)[::2]
    names = ["loopIteration", "time", *[f"rcCommand[{i}]" for i in range(4)], *[f"gyroADC[{i}]" for i in range(3)]]
    cols = [head.index(n if n != "time" else "time (us)") for n in names]
    bbl.write_bytes(bb_log(data[:, cols].tolist(), fields=names, signed=[0, 0, 1, 1, 1, 0, 1, 1, 1]))


@pytest.mark.slow
def test_the_readme_fpv_example_runs_as_printed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    commands = _fpv_commands()
    assert [c[:2] for c in commands] == [["stabcli", "identify"], ["stabcli", "stabilize"]]
    flights = {"train": (SynthConfig(seconds=40.0, width=320, height=180, seed=11, commands="rich"),
                         FcLogConfig(offset_s=-20.0, idle_s=8.0, drift_ms_per_min=20.0)),
               "flight": (SynthConfig(seconds=12.0, width=320, height=180, seed=12),
                          FcLogConfig(offset_s=-30.0, idle_s=10.0, drift_ms_per_min=-15.0))}
    for name, (cfg, fc) in flights.items():
        synthesize(tmp_path / name, cfg, "fpv", fc)
        (tmp_path / name / "flight.mp4").rename(tmp_path / f"{name}.mp4")
        _to_binary(tmp_path / name / "fc_log.csv", tmp_path / f"{name}.bbl")
    monkeypatch.chdir(tmp_path)
    for args in commands:
        r = CliRunner().invoke(cli, args[1:])
        assert r.exit_code == 0, (args, r.output)
        assert "by gyro (confidence" in r.output
    model = json.loads((tmp_path / "my_quad.json").read_text())
    assert abs(model["extra"]["controls_offset"]["offset_s"] + 20.0) < 0.002
    summary = json.loads((tmp_path / "stabilized" / "flight.summary.json").read_text())
    assert abs(summary["controls"]["offset_s"] + 30.0) < 0.002 and summary["model"]["source"].endswith("my_quad.json")
