"""stabcli stabilize on a synthetic flight: accuracy against the truth, ITF, outputs."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.evaluate.fidelity import itf
from stabcli.evaluate.path_error import intended_path_error
from stabcli.io.records import PARAMS_HEADER, read_params_poses, read_truth_csv
from stabcli.io.videoreader import probe_timestamps


def _greys(path: Path) -> Iterator[np.ndarray]:
    with av.open(str(path)) as c:
        for f in c.decode(video=0):
            yield f.to_ndarray(format="gray")


@pytest.fixture(scope="module")
def stabilized(small_flight: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("stab")
    # The generic model on the vehicle it was identified from (a 4 s flight is too short for --model auto).
    res = CliRunner().invoke(cli, ["stabilize", str(small_flight / "flight.mp4"), "--controls",
                                   str(small_flight / "controls.csv"), "--model", "default", "-o", str(out), "-q"])
    assert res.exit_code == 0, res.output
    return out


def test_error_against_intended_path_and_itf(small_flight: Path, stabilized: Path) -> None:
    true, intended = read_truth_csv(small_flight / "truth.csv")
    corr = read_params_poses(stabilized / "flight.params.csv")
    err_in = intended_path_error(true, intended, None, 480, 270)
    err_out = intended_path_error(true, intended, corr, 480, 270)
    assert err_out <= 0.3 * err_in, (err_out, err_in)
    itf_in = itf(_greys(small_flight / "flight.mp4"))
    itf_out = itf(_greys(stabilized / "flight.stabilized.mp4"))
    assert itf_out >= itf_in + 3.0, (itf_in, itf_out)


def test_commands_beat_the_no_input_filter(small_flight: Path, stabilized: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["stabilize", str(small_flight / "flight.mp4"), "-o", str(tmp_path), "-q",
                                   "--no-side-by-side"])
    assert res.exit_code == 0, res.output
    true, intended = read_truth_csv(small_flight / "truth.csv")
    with_cmd = intended_path_error(true, intended, read_params_poses(stabilized / "flight.params.csv"), 480, 270)
    without = intended_path_error(true, intended, read_params_poses(tmp_path / "flight.params.csv"), 480, 270)
    assert with_cmd < 0.7 * without
    assert not (tmp_path / "flight.side_by_side.mp4").exists()


def test_outputs_frames_timestamps_and_files(small_flight: Path, stabilized: Path) -> None:
    src_ts = probe_timestamps(small_flight / "flight.mp4")
    assert probe_timestamps(stabilized / "flight.stabilized.mp4") == pytest.approx(src_ts, abs=1e-6)
    assert probe_timestamps(stabilized / "flight.side_by_side.mp4") == pytest.approx(src_ts, abs=1e-6)
    with av.open(str(stabilized / "flight.side_by_side.mp4")) as c:
        s = c.streams.video[0]
        assert (s.codec_context.width, s.codec_context.height) == (480, 136)
    lines = (stabilized / "flight.params.csv").read_text().splitlines()
    assert lines[0].split(",")[: len(PARAMS_HEADER)] == PARAMS_HEADER
    assert len(lines) == 1 + len(src_ts)
    summary = json.loads((stabilized / "flight.summary.json").read_text())
    assert summary["frames"]["total"] == len(src_ts)
    assert summary["frames"]["failed"] == 0
    assert summary["frames"]["commands_outside_log"] == 0
    assert summary["crop_factor"] > 1.0
    assert set(summary["versions"]) >= {"stabcli", "opencv", "pyav", "ffmpeg_libavcodec"}
    assert summary["model"]["fallback"]["x"]["frames_below_half"] == 0
    leftovers = [p.name for p in stabilized.iterdir() if p.name.startswith(".")]
    assert leftovers == []


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_wrong_model_is_never_much_worse_than_no_commands(small_flight: Path, tmp_path: Path) -> None:
    """A model with every sign wrong (as the generic model may be on an unknown drone)."""
    from stabcli.io.models import default_model

    model = default_model().to_json()
    for ch in model["channels"].values():
        for inp in ch["inputs"]:
            inp["kp"] = -inp["kp"]
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps(model))
    runner = CliRunner()
    base = [str(small_flight / "flight.mp4"), "-q", "--no-side-by-side"]
    assert runner.invoke(cli, ["stabilize", *base, "-o", str(tmp_path / "free")]).exit_code == 0
    r = runner.invoke(cli, ["stabilize", *base, "--controls", str(small_flight / "controls.csv"), "--model",
                            str(wrong), "-o", str(tmp_path / "wrong")])
    assert r.exit_code == 0, r.output
    true, intended = read_truth_csv(small_flight / "truth.csv")
    free = intended_path_error(true, intended, read_params_poses(tmp_path / "free" / "flight.params.csv"), 480, 270)
    bad = intended_path_error(true, intended, read_params_poses(tmp_path / "wrong" / "flight.params.csv"), 480, 270)
    assert bad <= 1.15 * free, (bad, free)
    summary = json.loads((tmp_path / "wrong" / "flight.summary.json").read_text())
    dropped = [ch for ch, rep in summary["model"]["fallback"].items() if rep["frames_below_half"] > 0]
    assert dropped, summary["model"]


@pytest.mark.parametrize("border", ["crop", "black", "replicate", "reflect"])
def test_border_modes(tiny_flight: Path, tmp_path: Path, border: str) -> None:
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--border", border, "-o",
                                 str(tmp_path), "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "flight.summary.json").read_text())
    assert (summary["crop_factor"] > 1.0) == (border == "crop")
    first = next(_greys(tmp_path / "flight.stabilized.mp4"))
    # Black borders show up as (near) black pixels at the edges only when not cropped/filled.
    edge = np.concatenate([first[0], first[-1], first[:, 0], first[:, -1]])
    if border in ("crop", "replicate", "reflect"):
        assert (edge < 20).mean() < 0.5


@pytest.mark.slow
def test_an_already_smooth_flight_is_left_no_worse_than_its_input(tmp_path: Path) -> None:
    """Do no harm: a flight whose shake is at a gimbal's level (about 0.02 % of the width) is stabilized,
    with its commands, no farther from its intended path than the input already is (12 s: long enough
    for --model auto to identify the vehicle)."""
    from stabcli.synth.config import SynthConfig
    from stabcli.synth.flight import write_synthetic_flight

    write_synthetic_flight(tmp_path, SynthConfig(seconds=12.0, fps=30.0, width=320, height=240, seed=3, jitter=0.05))
    out = tmp_path / "out"
    r = CliRunner().invoke(cli, ["stabilize", str(tmp_path / "flight.mp4"), "--controls",
                                 str(tmp_path / "controls.csv"), "-o", str(out), "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["metrics", str(tmp_path / "flight.mp4"), str(out / "flight.stabilized.mp4"),
                                 "--truth", str(tmp_path / "truth.csv"), "--json"])
    assert r.exit_code == 0, r.output
    before, after = (json.loads(line)["rmse_centre"] for line in r.output.strip().splitlines())
    assert after <= before, (before, after)
