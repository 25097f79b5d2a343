"""stabcli compare: one estimate, many methods, reports with the right shape and sane numbers."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from stabcli.cli import cli


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_compare_reports(small_flight: Path, tmp_path: Path) -> None:
    methods = "none,kalman-control,kalman,butterworth,gaussian,l1-optimal"
    r = CliRunner().invoke(cli, ["compare", str(small_flight / "flight.mp4"), "--controls",
                                 str(small_flight / "controls.csv"), "--truth", str(small_flight / "truth.csv"),
                                 "--methods", methods, "-o", str(tmp_path), "-q", "--no-plots"])
    assert r.exit_code == 0, r.output
    rows = list(csv.DictReader((tmp_path / "compare.csv").open()))
    assert [x["method"] for x in rows] == methods.split(",")
    by = {x["method"]: x for x in rows}
    # The paper's claim on a flight its model fits: lower RMSE than every other causal method and L1.
    for other in ("none", "kalman", "butterworth", "l1-optimal"):
        assert float(by["kalman-control"]["rmse_eq10"]) < float(by[other]["rmse_eq10"]), other
    assert float(by["kalman-control"]["itf_db"]) > float(by["none"]["itf_db"]) + 3
    assert float(by["none"]["distortion"]) == 1.0
    doc = json.loads((tmp_path / "compare.json").read_text())
    assert doc["videos"][0]["frames"] == 120
    assert "| kalman-control | yes |" in (tmp_path / "compare.md").read_text()


def test_unknown_method_is_a_usage_error(small_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["compare", str(small_flight / "flight.mp4"), "--methods", "magic", "-o",
                                 str(tmp_path)])
    assert r.exit_code == 2 and "unknown method(s) magic" in r.output


def test_stabilize_method_choices_are_the_registry() -> None:
    import click

    from stabcli.cli.stabilize import stabilize
    from stabcli.smoothers.registry import SMOOTHERS

    (method,) = [p for p in stabilize.params if p.name == "method"]
    assert isinstance(method.type, click.Choice)
    assert list(method.type.choices) == list(SMOOTHERS)


def test_stabilize_with_offline_methods(tiny_flight: Path, tmp_path: Path) -> None:
    from stabcli.io.records import read_params_poses

    for method in ("none", "gaussian", "l1-optimal", "butterworth"):
        out = tmp_path / method
        r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--method", method, "-o", str(out),
                                     "-q", "--no-side-by-side"])
        assert r.exit_code == 0, r.output
        summary = json.loads((out / "flight.summary.json").read_text())
        assert summary["method"] == method and summary["frames"]["total"] == 30
        corr = read_params_poses(out / "flight.params.csv")
        if method == "none":
            assert abs(corr).max() < 1e-6
        else:
            assert abs(corr).max() > 0.01
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--method", "kalman-control",
                                 "-o", str(tmp_path / "x"), "-q"])
    assert r.exit_code == 1 and "needs --controls" in r.output


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_metrics_command(small_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(small_flight / "flight.mp4"), "--controls",
                                 str(small_flight / "controls.csv"), "--model", "default", "-o", str(tmp_path), "-q",
                                 "--no-side-by-side"])
    assert r.exit_code == 0
    r = CliRunner().invoke(cli, ["metrics", str(small_flight / "flight.mp4"), str(tmp_path / "flight.stabilized.mp4"),
                                 "--truth", str(small_flight / "truth.csv"), "--json"])
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in r.output.splitlines()]
    src, out = rows
    assert out["itf_db"] > src["itf_db"] + 3
    assert out["rmse_centre"] < 0.3 * src["rmse_centre"]
    assert out["distortion"] == 1.0 and 0 < out["cropping"] < 1 and "stability" in out


def test_compare_writes_videos(tiny_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["compare", str(tiny_flight / "flight.mp4"), "--methods", "none,kalman,gaussian",
                                 "--videos", "--no-plots", "-o", str(tmp_path), "-q"])
    assert r.exit_code == 0, r.output
    for m in ("none", "kalman", "gaussian"):
        assert (tmp_path / "videos" / m / "flight.stabilized.mp4").exists()
        assert json.loads((tmp_path / "videos" / m / "flight.summary.json").read_text())["method"] == m


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_latency_column_exposes_phantom_delays(small_flight: Path, tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["compare", str(small_flight / "flight.mp4"), "--controls",
                                 str(small_flight / "controls.csv"), "--truth", str(small_flight / "truth.csv"),
                                 "--methods", "kalman-control,butterworth,gaussian", "-o", str(tmp_path), "-q",
                                 "--no-plots"])
    assert r.exit_code == 0, r.output
    by = {x["method"]: x for x in csv.DictReader((tmp_path / "compare.csv").open())}
    assert abs(float(by["kalman-control"]["latency_frames"])) < 1.5
    assert abs(float(by["gaussian"]["latency_frames"])) < 1.5
    assert float(by["butterworth"]["latency_frames"]) > 3


def test_the_kalman_columns_are_what_stabilize_writes(tiny_flight: Path, tmp_path: Path) -> None:
    """compare's causal Kalman column runs the filter exactly as stabilize does (the crop window's
    projection included): the same zoom and the same corrections, frame by frame."""
    from stabcli.evaluate.compare import evaluate

    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / "s"), "-q",
                                 "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "s" / "flight.summary.json").read_text())
    rows = list(csv.DictReader((tmp_path / "s" / "flight.params.csv").open()))
    results, _, _ = evaluate(tiny_flight / "flight.mp4", methods=["kalman"])
    res = results[0]
    assert res.metrics["zoom"] == round(summary["crop_factor"], 4)
    assert len(rows) == len(res.corrections)
    for row, corr in zip(rows, res.corrections):
        assert abs(float(row["corr_x_px"]) - corr[2]) < 1e-3 and abs(float(row["corr_y_px"]) - corr[3]) < 1e-3
