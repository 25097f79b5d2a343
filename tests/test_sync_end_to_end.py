"""A flight's commands as MCAP / ROS 1 bag on another clock, synced with --controls-offset auto,
give the same stabilized result as its CSV."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight

from .test_ros import write_bag1, write_mcap

pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

LEAD = 69  # the log starts 69 samples (1.38 s) before the video


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("syncflight")
    write_synthetic_flight(d, SynthConfig(seconds=12.0, fps=30.0, width=320, height=180, seed=16))
    return d


def _twists(flight: Path) -> list[tuple[float, float, float, float]]:
    rows = list(csv.DictReader((flight / "controls.csv").open()))
    cmds = [(0.0, 0.0, 0.0, 0.0)] * LEAD
    # roll=-linear.y, pitch=linear.x, yaw=-angular.z, altitude=linear.z
    cmds += [(float(r["pitch"]), -float(r["roll"]), float(r["altitude"]), -float(r["yaw"])) for r in rows]
    return cmds


def _params(path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(path.open()))


def _run(video: Path, out: Path, *extra: str) -> dict:
    r = CliRunner().invoke(cli, ["stabilize", str(video), "-o", str(out), "-q", "--no-side-by-side", *extra])
    assert r.exit_code == 0, r.output
    return json.loads((out / f"{video.stem}.summary.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["mcap", "bag"])
def test_auto_offset_log_gives_the_same_result_as_the_csv(flight: Path, tmp_path: Path, kind: str) -> None:
    log = tmp_path / ("cmd.mcap" if kind == "mcap" else "cmd.bag")
    (write_mcap(log, _twists(flight), extra_topics=True) if kind == "mcap" else write_bag1(log, _twists(flight)))
    base = _run(flight / "flight.mp4", tmp_path / "csv", "--controls", str(flight / "controls.csv"))
    auto = _run(flight / "flight.mp4", tmp_path / "auto", "--controls", str(log), "--controls-offset", "auto")
    assert base["controls"]["offset_method"] == "given"
    assert auto["controls"]["offset_method"].startswith("auto")
    assert auto["controls"]["offset_s"] == pytest.approx(-LEAD * 0.02, abs=1 / 30)
    assert auto["controls"]["offset_confidence"] >= 0.5
    a, b = _params(tmp_path / "csv" / "flight.params.csv"), _params(tmp_path / "auto" / "flight.params.csv")
    assert len(a) == len(b)
    assert all(r["offset_method"] == "auto" for r in b)
    for col in ("intended_x_px", "intended_y_px", "corr_x_px", "corr_y_px"):
        da = np.array([float(r[col]) for r in a])
        db = np.array([float(r[col]) for r in b])
        assert np.max(np.abs(da - db)) < 0.5, col
    same_cmd = np.mean([all(ra[c] == rb[c] for c in ("cmd_roll", "cmd_pitch", "cmd_yaw", "cmd_altitude"))
                        for ra, rb in zip(a, b)])
    assert same_cmd > 0.9


@pytest.mark.slow
def test_auto_offset_refuses_unrelated_commands(flight: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    cmds = [tuple(rng.choice([-0.6, 0.0, 0.6], size=4)) for _ in range(700)]
    cmds = [c for c in cmds for _ in range(5)]  # held 0.1 s each
    log = write_mcap(tmp_path / "other.mcap", cmds)  # type: ignore[arg-type]
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "--controls", str(log),
                                 "--controls-offset", "auto", "-o", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 1
    assert "cannot find the log-to-video offset" in r.output and str(log) in r.output


def test_creation_time_needs_an_absolute_log(flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "--controls", str(flight / "controls.csv"),
                                 "--controls-offset", "creation-time", "-o", str(tmp_path), "-q"])
    assert r.exit_code == 1 and "needs a log with an absolute clock" in r.output


def test_bad_offset_value_is_a_usage_error(flight: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "--controls", str(flight / "controls.csv"),
                                 "--controls-offset", "soon"])
    assert r.exit_code == 2 and "'auto' or 'creation-time'" in r.output
