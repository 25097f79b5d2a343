"""Issue 27 end to end: a flight controller's log on its own clock, synced by its gyro or its sticks."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.synth.config import SynthConfig
from stabcli.synth.fclog import FcLogConfig
from stabcli.synth.flight import synthesize

OFFSET, DRIFT = -25.0, 30.0


@pytest.fixture(scope="module")
def fpv_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """12 s of an acro quad, its log started 25 s before the video (8 s of it on the ground), its clock
    running 30 ms/min fast, the camera tilted up 25 degrees; and the same log without its gyro."""
    d = tmp_path_factory.mktemp("fpvlog")
    synthesize(d, SynthConfig(seconds=12.0, fps=30.0, width=320, height=180, seed=3), "fpv",
               FcLogConfig(offset_s=OFFSET, idle_s=8.0, drift_ms_per_min=DRIFT, uptilt_deg=25.0))
    rows = list(csv.reader((d / "fc_log.csv").open(), skipinitialspace=True))
    keep = [i for i, h in enumerate(rows[0]) if not h.startswith("gyroADC")]
    (d / "sticks_only.csv").write_text("".join(", ".join(r[i] for i in keep) + "\n" for r in rows))
    return d


def _stabilize(flight: Path, out: Path, log: str, *extra: str) -> tuple[dict, str]:
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "--controls", str(flight / log),
                                 "--controls-offset", "auto", "-o", str(out), "--no-side-by-side", *extra])
    assert r.exit_code == 0, r.output
    return json.loads((out / "flight.summary.json").read_text())["controls"], r.output


@pytest.mark.slow
def test_the_gyro_syncs_offset_and_drift_without_a_window(fpv_flight: Path, tmp_path: Path) -> None:
    controls, output = _stabilize(fpv_flight, tmp_path / "g", "fc_log.csv", "--model", "default")
    # the generic angle-mode model: the gyro sync needs no model (the command sync would need fpv's)
    assert controls["offset_source"] == "gyro"
    assert abs(controls["offset_s"] - OFFSET) < 0.002  # the whole log searched: no --sync-window needed
    assert abs(controls["drift_ms_per_min"] - DRIFT) < 2.0
    assert controls["airborne_from_s"] == pytest.approx(8.0, abs=0.01)
    assert "by gyro (confidence" in output and "drift +" in output  # on the final line


@pytest.mark.slow
def test_without_gyro_the_sticks_sync_within_a_frame(fpv_flight: Path, tmp_path: Path) -> None:
    controls, output = _stabilize(fpv_flight, tmp_path / "c", "sticks_only.csv", "--model", "fpv",
                                  "--sync-window", "30")
    assert controls["offset_source"] == "commands"
    centre = OFFSET - DRIFT / 60_000.0 * 6.0  # one offset fits the drifting clock best at the video's centre
    assert abs(controls["offset_s"] - centre) < 1.0 / 30.0
    assert "by commands (confidence" in output


@pytest.mark.slow
def test_identify_syncs_by_the_gyro(fpv_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "quad.json"
    r = CliRunner().invoke(cli, ["identify", str(fpv_flight / "flight.mp4"), "--controls",
                                 str(fpv_flight / "fc_log.csv"), "--controls-offset", "auto", "-o", str(out)])
    assert r.exit_code == 0, r.output
    synced = json.loads(out.read_text())["extra"]["controls_offset"]
    assert abs(synced["offset_s"] - OFFSET) < 0.002 and "by gyro" in r.output
    r = CliRunner().invoke(cli, ["identify", str(fpv_flight / "flight.mp4"), "--controls",
                                 str(fpv_flight / "sticks_only.csv"), "--controls-offset", "auto", "-o",
                                 str(tmp_path / "no.json")])
    assert r.exit_code != 0 and "has none" in r.output and not (tmp_path / "no.json").exists()


def test_the_ground_idle_before_take_off_commands_nothing(fpv_flight: Path) -> None:
    """Throttle at idle centred on the hover point reads as a hard descent; on the ground it moves nothing."""
    import numpy as np

    from stabcli.io.logs.reader import read_controls

    series, info = read_controls(fpv_flight / "fc_log.csv")
    t = series.times_us / 1e6
    assert info["airborne_from_s"] == pytest.approx(8.0, abs=0.01) and info["ground_commands_zeroed_s"]
    assert np.all(series.values[t < 7.9] == 0.0)
    assert np.any(series.values[t > 8.1, 3] != 0.0)  # in the air the altitude command is the throttle's


@pytest.mark.slow
def test_the_log_whose_gyro_matches_the_video_is_chosen(fpv_flight: Path, tmp_path: Path) -> None:
    """A flash with two logs and no --log: log 1 another flight's (its gyro unrelated), log 2 this one's."""
    import numpy as np

    from tests.test_flightlog import bb_log

    rows = list(csv.reader((fpv_flight / "fc_log.csv").open(), skipinitialspace=True))
    head, data = rows[0], np.array(rows[1:], dtype=np.int64)[::2]  # 500 Hz
    names = ["loopIteration", "time", *[f"rcCommand[{i}]" for i in range(4)], *[f"gyroADC[{i}]" for i in range(3)]]
    cols = [head.index("loopIteration"), head.index("time (us)"), *[head.index(f"rcCommand[{i}]") for i in range(4)],
            *[head.index(f"gyroADC[{i}]") for i in range(3)]]
    signed = [0, 0, 1, 1, 1, 0, 1, 1, 1]
    this = data[:, cols]
    other = this.copy()
    other[:, 6:] = np.random.default_rng(0).normal(0, 30, (len(other), 3)).round()  # another flight's rotation
    other[:, 1] -= other[0, 1] - 1_000_000  # flown after another boot
    flash = tmp_path / "flash.bbl"
    flash.write_bytes(bb_log(other.tolist(), fields=names, signed=signed)
                      + bb_log(this.tolist(), fields=names, signed=signed))
    controls, _ = _stabilize(fpv_flight, tmp_path / "o", str(flash))  # an absolute path joins as itself
    assert controls["log_chosen"] == 2 and controls["log_index"] == 2
    assert [c["log"] for c in controls["log_candidates"]] == [1, 2]
    assert abs(controls["offset_s"] - OFFSET) < 0.003 and "log 2 of 2 chosen" in controls["offset_method"]
