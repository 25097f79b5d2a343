"""The summary's warnings (jobs/summary.py): a log whose times do not fit the video, and a command model dropped for much of the
flight, are said (summary 'warnings', a 'warning:' line), not only buried in the summary."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.io.logs.series import ControlSeries
from stabcli.jobs.summary import run_warnings


def _series(t0_s: float, t1_s: float, n: int = 50) -> ControlSeries:
    t = np.linspace(t0_s, t1_s, n)
    return ControlSeries((t * 1e6).astype(np.int64), np.zeros((n, 4)), source="log.csv")


def test_a_log_in_milliseconds_is_said() -> None:
    (w,) = run_warnings(_series(0.0, 10_000.0), 10.0, 300, {})
    assert "milliseconds" in w and "time=0.001*t" in w


def test_the_log_of_a_longer_flight_is_said() -> None:
    (w,) = run_warnings(_series(0.0, 120.0), 10.0, 300, {})
    # found by --controls-offset auto: the video lies in the longer log, nothing to check
    assert run_warnings(_series(-40.0, 21.0), 10.0, 300, {}, offset_found=True) == []
    assert "longer or another flight" in w


def test_a_log_that_covers_little_of_the_video_is_said() -> None:
    (w,) = run_warnings(_series(8.0, 11.0), 10.0, 300, {})
    assert "covers 2.0 s of the video's 10.0 s" in w


def test_a_fitting_log_and_a_trusted_model_say_nothing() -> None:
    fallback = {"x": {"final_weight": 1.0, "frames_below_half": 10, "first_frame_below_half": 5}}
    assert run_warnings(_series(-0.5, 10.2), 10.0, 300, fallback) == []
    assert run_warnings(None, 10.0, 300, {}) == []


def test_a_model_dropped_for_much_of_the_flight_is_said() -> None:
    fallback = {"x": {"final_weight": 0.1, "frames_below_half": 150, "first_frame_below_half": 20},
                "y": {"final_weight": 1.0, "frames_below_half": 0, "first_frame_below_half": None}}
    (w,) = run_warnings(_series(0.0, 10.0), 10.0, 300, fallback)
    assert "channel x for 50 %" in w
    assert "time offset first (--controls-offset auto)" in w  # the first suspect of a given offset
    (w,) = run_warnings(_series(0.0, 10.0), 10.0, 300, fallback, offset_found=True)
    assert "--controls-offset" not in w and "stabcli identify" in w


def test_the_cli_prints_the_millisecond_warning(tiny_flight: Path, tmp_path: Path) -> None:
    ms = tmp_path / "ms.csv"
    with (tiny_flight / "controls.csv").open() as src, ms.open("w", newline="") as dst:
        rows = list(csv.reader(src))
        writer = csv.writer(dst)
        writer.writerow(rows[0])
        for row in rows[1:]:
            writer.writerow([f"{float(row[0]) * 1000:.3f}", *row[1:]])
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(ms), "-o",
                                 str(tmp_path / "o"), "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    assert "warning:" in r.output and "milliseconds" in r.output
    summary = json.loads((tmp_path / "o" / "flight.summary.json").read_text())
    assert any("milliseconds" in w for w in summary["warnings"])


def test_a_control_log_cut_short_is_said_and_exits_3(tiny_flight: Path, tmp_path: Path) -> None:
    """A .bbl without its end marker: the frames up to the cut are used, the summary's warnings say it,
    and the run ends with exit 3 (an input was incomplete), as a truncated video does."""

    from tests.test_flightlog import bb_log, bb_rows, write_bbl

    rows = list(csv.DictReader((tiny_flight / "controls.csv").open()))
    cmds = [(float(r["roll"]), float(r["pitch"]), float(r["yaw"]), float(r["altitude"])) for r in rows]
    full = bb_log(bb_rows(cmds[: len(cmds) // 2]), end=False)
    log = write_bbl(tmp_path / "cut.bbl", full[:-3])
    out = tmp_path / "o"
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(log),
                                 "--controls-offset", "-5", "-o", str(out), "--no-side-by-side", "--model", "default"])
    assert r.exit_code == 3, r.output
    summary = json.loads((out / "flight.summary.json").read_text())
    assert summary["complete"] is True and summary["controls"]["complete"] is False
    assert any("control log ends early" in w for w in summary["warnings"]), summary["warnings"]
    assert "control log ends early" in r.output
