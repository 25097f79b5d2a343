"""Batch runs: many inputs, control logs by pattern, jobs, skip-existing, JSON lines, failures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli


@pytest.fixture()
def flights(tiny_flight: Path, tmp_path: Path) -> Path:
    d = tmp_path / "flights"
    d.mkdir()
    for name in ("a", "b"):
        shutil.copy(tiny_flight / "flight.mp4", d / f"{name}.mp4")
        shutil.copy(tiny_flight / "controls.csv", d / f"{name}.csv")
    (d / "broken.mp4").write_bytes(b"not a video" * 50)
    (d / "broken.csv").write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n")
    return d


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_batch_with_pattern_json_lines_and_a_failure(flights: Path, tmp_path: Path, jobs: str) -> None:
    out = tmp_path / "out"
    vids = [str(flights / n) for n in ("a.mp4", "broken.mp4", "b.mp4")]
    r = CliRunner().invoke(cli, ["stabilize", *vids, "--controls-pattern", "{stem}.csv", "-o", str(out), "-q",
                                 "--no-side-by-side", "--json-lines", "--jobs", jobs])
    assert r.exit_code == 1
    lines = [json.loads(x) for x in r.stdout.splitlines() if x.startswith("{")]
    by_input = {Path(x["input"]).name: x for x in lines}
    assert set(by_input) == {"a.mp4", "b.mp4", "broken.mp4"}
    assert by_input["a.mp4"]["ok"] and by_input["b.mp4"]["ok"]
    assert not by_input["broken.mp4"]["ok"] and "not a readable video" in by_input["broken.mp4"]["error"]
    for stem in ("a", "b"):
        summary = json.loads((out / f"{stem}.summary.json").read_text())
        assert summary["controls"]["source"].endswith(f"{stem}.csv")
    assert not list(out.glob("broken.*"))


def test_skip_existing(flights: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["stabilize", str(flights / "a.mp4"), "-o", str(out), "-q", "--no-side-by-side", "--json-lines"]
    assert CliRunner().invoke(cli, args).exit_code == 0
    before = (out / "a.params.csv").stat().st_mtime_ns
    r = CliRunner().invoke(cli, [*args, "--skip-existing"])
    assert r.exit_code == 0
    assert json.loads(r.stdout.splitlines()[0])["skipped"] is True
    assert (out / "a.params.csv").stat().st_mtime_ns == before


def test_usage_errors(flights: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(flights / "a.mp4"), str(flights / "b.mp4"), "--controls",
                                 str(flights / "a.csv")])
    assert r.exit_code == 2 and "--controls-pattern" in r.output
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(flights / "a.mp4", other / "a.mp4")
    r = CliRunner().invoke(cli, ["stabilize", str(flights / "a.mp4"), str(other / "a.mp4"), "-o", str(tmp_path)])
    assert r.exit_code == 2 and "same outputs" in r.output


def test_missing_log_from_pattern(flights: Path, tmp_path: Path) -> None:
    # A clip of a batch without its log is stabilized without commands, with a warning.
    r = CliRunner().invoke(cli, ["stabilize", str(flights / "a.mp4"), "--controls-pattern", "{stem}.mcap",
                                 "--model", "default", "-o", str(tmp_path / "o"), "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    assert "a.mcap (from --controls-pattern): stabilized without commands (--model not applied)" in r.output
    assert "; no commands" in r.output
    summary = json.loads((tmp_path / "o" / "a.summary.json").read_text())
    assert summary["controls"] is None and any("a.mcap" in w for w in summary["warnings"])
    # --require-controls restores the error, before any output.
    r = CliRunner().invoke(cli, ["stabilize", str(flights / "a.mp4"), "--controls-pattern", "{stem}.mcap",
                                 "--require-controls", "-o", str(tmp_path / "r"), "-q"])
    assert r.exit_code == 1 and "a.mcap: no such control log" in r.output
    assert not list((tmp_path / "r").glob("a.*"))
    r = CliRunner().invoke(cli, ["stabilize", str(flights / "a.mp4"), "--require-controls", "-q"])
    assert r.exit_code == 2 and "--require-controls goes with --controls-pattern" in r.output
