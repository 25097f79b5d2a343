"""What the CLI says to a new user at its rough edges: each behaviour as the CLI shows it."""

from __future__ import annotations

import csv
import json
import re
import shutil
from pathlib import Path

import av
import pytest
from click.testing import CliRunner

from stabcli.cli import cli


def _run(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, list(args), terminal_width=80)
    return r.exit_code, r.output


def test_an_output_named_like_a_video_is_that_video_for_one_input(tiny_flight: Path, tmp_path: Path) -> None:
    video = str(tiny_flight / "flight.mp4")
    code, out = _run("stabilize", video, video, "-o", str(tmp_path / "out.mp4"), "-q")
    assert code == 2 and "names one video file, and there are 2 inputs" in out, out
    code, out = _run("stabilize", video, "-o", str(tmp_path / "out.avi"), "-q")
    assert code == 2 and "writes .mp4, .mov or .mkv files, not .avi" in out, out
    code, out = _run("stabilize", video, "-o", str(tmp_path / "out.mkv"), "--output-format", "mov", "-q")
    assert code == 2 and "is a mkv file name and --output-format is mov" in out, out
    assert list(tmp_path.iterdir()) == []
    code, out = _run("stabilize", video, "-o", str(tmp_path / "out.mkv"), "-q")
    assert code == 0, out
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "out.mkv", "out.params.csv", "out.side_by_side.mkv", "out.summary.json"]
    with av.open(str(tmp_path / "out.mkv")) as c, av.open(video) as src:
        assert c.format.name == "matroska,webm"
        assert sum(1 for _ in c.decode(video=0)) == sum(1 for _ in src.decode(video=0))
    (tmp_path / "really.mp4").mkdir()  # an existing folder of that name is the user's choice
    code, out = _run("stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / "really.mp4"), "-q",
                     "--no-side-by-side")
    assert code == 0, out


def test_replacing_and_skipping_are_said(tiny_flight: Path, tmp_path: Path) -> None:
    args = ["stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / "o"), "--no-side-by-side"]
    code, out = _run(*args)
    assert code == 0 and "replaced" not in out
    code, out = _run(*args)
    assert code == 0 and "replaced existing outputs" in out, out
    code, out = _run(*args, "--skip-existing")
    assert code == 0 and "skipped: outputs exist" in out, out


def test_top_level_help_shows_whole_sentences() -> None:
    code, out = _run("--help")
    assert code == 0
    commands = out.split("Commands:")[1]
    for line in commands.strip().splitlines():
        assert not line.rstrip().endswith("..."), line
        assert "(eq." not in line or "eq. 8" in line
    assert "metrics" in commands and "ITF" in commands


def test_map_help_does_not_break_words() -> None:
    _, out = _run("stabilize", "--help")
    text = " ".join(out.split())
    for token in ("roll=-linear.y,", "yaw=-angular.z,", "altitude=linear.z)", "yaw=0.01*yaw_deg."):
        assert token in text, token


def test_synth_quiet_prints_nothing(tmp_path: Path) -> None:
    code, out = _run("synth", str(tmp_path / "s"), "--seconds", "0.3", "--width", "64", "--height", "48", "-q")
    assert code == 0 and out == ""


def test_weights_are_empty_without_commands(tiny_flight: Path, tmp_path: Path) -> None:
    code, out = _run("stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / "o"), "-q",
                     "--no-side-by-side")
    assert code == 0, out
    with (tmp_path / "o" / "flight.params.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {r["weight_x"] for r in rows} == {""}


def test_offline_methods_have_no_made_up_latency(tiny_flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    code, text = _run("compare", str(tiny_flight / "flight.mp4"), "-o", str(out), "--methods", "none,l1-optimal",
                      "--no-plots", "-q")
    assert code == 0, text
    with (out / "compare.csv").open() as fh:
        rows = {r["method"]: r for r in csv.DictReader(fh)}
    assert rows["l1-optimal"]["latency_frames_by_design"] == "" and rows["none"]["latency_frames_by_design"] == "0"
    results = {r["method"]: r for r in json.loads((out / "compare.json").read_text())["results"]}
    assert results["l1-optimal"]["latency_frames_by_design"] is None
    assert results["l1-optimal"]["look_ahead"] == "offline (whole clip)"
    assert "offline (whole clip)" in (out / "compare.md").read_text()
    assert "9223372036854775807" not in (out / "compare.csv").read_text()


def test_metrics_tells_runs_apart_and_states_units(tiny_flight: Path, tmp_path: Path) -> None:
    for run in ("a", "b"):
        code, out = _run("stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / run), "-q",
                         "--no-side-by-side")
        assert code == 0, out
    videos = [str(tmp_path / run / "flight.stabilized.mp4") for run in ("a", "b")]
    code, out = _run("metrics", *videos)
    assert code == 0, out
    rows = [line for line in out.splitlines() if line.startswith("| /")]
    assert [line.split(" | ")[0][2:] for line in rows] == videos
    assert "ITF in dB" in out and "fraction of the frame size" in out
    assert "stability" not in out.splitlines()[0]


@pytest.mark.parametrize("command", ["stabilize", "identify", "compare", "metrics", "synth"])
def test_every_command_has_a_short_help_of_its_own(command: str) -> None:
    code, out = _run("--help")
    line = next(x for x in out.splitlines() if re.match(rf"\s+{command}\s", x))
    assert len(line.split(None, 1)[1]) > 15 and not line.endswith("...")


def test_copy_of_flight_is_not_needed(tiny_flight: Path, tmp_path: Path) -> None:
    # --skip-existing with a folder given relative to another working folder still finds the set.
    d = tmp_path / "v"
    d.mkdir()
    shutil.copy(tiny_flight / "flight.mp4", d / "f.mp4")
    assert _run("stabilize", str(d / "f.mp4"), "-o", str(tmp_path / "o"), "-q", "--no-side-by-side")[0] == 0
    code, out = _run("stabilize", str(d / "f.mp4"), "-o", str(tmp_path / "o"), "--skip-existing", "--json-lines",
                     "-q", "--no-side-by-side")
    assert json.loads(out.splitlines()[0])["skipped"] is True


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_stabilize_plot_writes_the_paths_figure(tiny_flight: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    code, out = _run("stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(tiny_flight / "controls.csv"),
                     "-o", str(tmp_path / "o"), "-q", "--no-side-by-side", "--plot")
    assert code == 0, out
    png = tmp_path / "o" / "flight.paths.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not [p for p in (tmp_path / "o").iterdir() if p.name.startswith(".stabcli-tmp-")]
    # Without --plot a later run takes the old figure away with the old set.
    assert _run("stabilize", str(tiny_flight / "flight.mp4"), "-o", str(tmp_path / "o"), "-q",
                "--no-side-by-side")[0] == 0
    assert not png.exists()


def test_compare_plots_draw_truth_and_measurement_in_styles_of_their_own(tiny_flight: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from stabcli.io import figures

    assert figures._TRUTH["color"] != figures._MEASURED["color"]
    assert min(figures._TRUTH["zorder"], figures._MEASURED["zorder"]) > 2  # above every method's line
    assert all("(" in label for label in figures.POSE_LABELS)  # units on every axis


def test_wrong_columns_and_unscaled_values_suggest_map(tiny_flight: Path, tmp_path: Path) -> None:
    """The error points to the fix: --map with the columns the file has, and a factor that fits."""
    video = str(tiny_flight / "flight.mp4")
    log = tmp_path / "degrees.csv"
    log.write_text("time_s,roll_deg,pitch,yaw,altitude\n0,0,0,0,0\n")
    code, out = _run("stabilize", video, "--controls", str(log), "-o", str(tmp_path / "o"), "-q")
    assert code == 1 and "--map 'time=time_s,roll=roll_deg'" in out, out
    log.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n0.1,30,0,0,0\n")
    code, out = _run("stabilize", video, "--controls", str(log), "-o", str(tmp_path / "o"), "-q")
    assert code == 1 and "line 3" in out and "--map 'roll=0.02*roll'" in out, out
    # the suggestion works: with it, the same log is read
    code, out = _run("stabilize", video, "--controls", str(log), "--map", "roll=0.02*roll", "-o",
                     str(tmp_path / "o"), "-q", "--no-side-by-side")
    assert code == 0, out
    assert not list((tmp_path / "o").glob("*.stabcli-tmp*"))


def test_synth_offers_only_vehicles_it_can_fly(tmp_path: Path) -> None:
    """``synth --vehicle``: default, fpv or a file; ``auto`` (a model identified from a flight) is not one."""
    r = CliRunner().invoke(cli, ["synth", "--help"])
    assert "--vehicle default|fpv|FILE" in r.output and "auto|" not in r.output
    r = CliRunner().invoke(cli, ["synth", str(tmp_path / "s"), "--vehicle", "auto", "--seconds", "0.5"])
    assert r.exit_code == 2 and "give a vehicle: default, fpv or a model JSON file" in r.output, r.output


@pytest.mark.parametrize("spec", ["roll=roll/0", "x=banana", "roll=", "time=5"])
def test_every_map_spec_error_is_a_usage_error(tiny_flight: Path, tmp_path: Path, spec: str) -> None:
    """A ``--map`` spec that cannot parse is refused before any log is read, as a usage error (exit 2)."""
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls",
                                 str(tiny_flight / "controls.csv"), "--map", spec, "-o", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 2 and "--map" in r.output, r.output
    assert not (tmp_path / "o").exists()


def test_log_options_without_a_log_are_warned_about(tiny_flight: Path, tmp_path: Path) -> None:
    video = str(tiny_flight / "flight.mp4")
    r = CliRunner().invoke(cli, ["stabilize", video, "-o", str(tmp_path / "a"), "-q", "--no-side-by-side",
                                 "--model", "fpv", "--map", "x=roll"])
    assert r.exit_code == 0, r.output
    assert "warning: --model, --map have no effect without --controls" in r.output
    r = CliRunner().invoke(cli, ["stabilize", video, "-o", str(tmp_path / "c"), "-q", "--no-side-by-side", "--log", "2"])
    assert r.exit_code == 0 and "warning: --log has no effect without --controls" in r.output, r.output
    r = CliRunner().invoke(cli, ["stabilize", video, "-o", str(tmp_path / "b"), "-q", "--no-side-by-side"])
    assert r.exit_code == 0 and "no effect" not in r.output
