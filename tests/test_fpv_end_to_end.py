"""Any command on any channel: the angle driven by the roll stick (acro FPV),
the horizon modes with such a model, shipped models by name, and the judged case end to end:
an FPV synth flight identified on another flight of the same vehicle, then stabilized."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.config import FilterConfig
from stabcli.geometry import Similarity
from stabcli.intention.horizon import horizon_mode
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.model_choice import model_kind, resolve_model
from stabcli.intention.vehicle import FPV_CHANNEL_INPUTS
from stabcli.io.models import builtin_model, synthetic_vehicle
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig
from stabcli.synth.simulate import intended_pose

FPS = 30.0


def _fpv_roll(seconds: float = 20.0, seed: int = 7) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Frame times, the FPV vehicle's intended angle, that angle with roll jitter, and the commands per frame."""
    cfg = SynthConfig(seconds=seconds, fps=FPS, seed=seed, commands="pilot")
    ct, cv = generate_commands(cfg, np.random.default_rng(seed))
    t = np.arange(cfg.n_frames) / FPS
    intended = intended_pose(ct, cv, t, 640, synthetic_vehicle("fpv"))[:, 0]
    rng = np.random.default_rng(seed + 1)
    measured = intended + np.radians(0.6) * rng.standard_normal(len(t))
    idx = np.searchsorted(ct, t, side="right") - 1
    return t, intended, measured, cv[np.clip(idx, 0, None)]


def _run(est: IntentionEstimator, angle: np.ndarray, commands: np.ndarray) -> np.ndarray:
    out = [est.start(Similarity(float(angle[0]), 0.0, 0.0, 0.0), commands[0]).angle_rad]
    for k in range(1, len(angle)):
        est.predict(1 / FPS)
        out.append(est.update(Similarity(float(angle[k]), 0.0, 0.0, 0.0), commands[k], 1 / FPS).angle_rad)
    return np.array(out)


def test_a_model_on_the_angle_replaces_follow_and_level_keeps_level() -> None:
    fpv = synthetic_vehicle("fpv")
    follow = IntentionEstimator(FilterConfig(horizon="follow"), 640, 1 / FPS, fpv)
    assert set(follow.filters_model) == {"angle", "x", "y"} and "angle" in follow.fallback
    level = IntentionEstimator(FilterConfig(horizon="level"), 640, 1 / FPS, fpv)
    assert set(level.filters_model) == {"x", "y"}  # the horizon is held level; no angle model
    # The default model (Table 1) leaves the angle to the no-input filter.
    assert "angle" not in IntentionEstimator(FilterConfig(), 640, 1 / FPS, builtin_model("default")).filters_model
    t = np.arange(300) / FPS
    flat = np.zeros(300)
    assert horizon_mode(flat, np.ones(300, bool), t, FilterConfig(), commanded=True) == (
        "follow", "auto: the command model drives the angle")
    assert horizon_mode(flat, np.ones(300, bool), t, FilterConfig(horizon="level"), commanded=True)[0] == "level"


def test_the_commanded_angle_filter_beats_the_free_one_on_commanded_rolls() -> None:
    _, intended, measured, commands = _fpv_roll()
    assert np.degrees(np.ptp(intended)) > 20  # the pilot really rolls
    with_model = _run(IntentionEstimator(FilterConfig(horizon="follow"), 640, 1 / FPS, synthetic_vehicle("fpv")),
                      measured, commands)
    free = _run(IntentionEstimator(FilterConfig(horizon="follow"), 640, 1 / FPS, None), measured, commands)

    def rms_deg(x: np.ndarray) -> float:
        d = x - intended
        return float(np.degrees(np.sqrt(np.mean((d - d.mean()) ** 2))))

    # The commanded filter follows the rolls the commands explain and leaves the jitter out.
    assert rms_deg(with_model) < 0.5 * rms_deg(free), (rms_deg(with_model), rms_deg(free))
    assert rms_deg(with_model) < 0.5 * 0.6


def test_shipped_models_by_name_and_their_kinds() -> None:
    fpv, source = resolve_model("fpv")
    assert source.startswith("fpv")
    assert {ch: tuple(i.command for i in cm.inputs) for ch, cm in fpv.channels.items()} == FPV_CHANNEL_INPUTS
    assert model_kind({ch: tuple(i.command for i in cm.inputs) for ch, cm in fpv.channels.items()}) == "fpv"
    default, source = resolve_model(None)
    assert resolve_model("default")[0] == default and source.startswith("default")
    assert model_kind({ch: tuple(i.command for i in cm.inputs) for ch, cm in default.channels.items()}) == "default"
    assert model_kind({"angle": ("yaw",)}) == "other"


def test_synth_flies_the_fpv_vehicle_by_name(tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["synth", str(tmp_path / "f"), "--vehicle", "fpv", "--commands", "rich", "--seconds", "3", "--width", "96",
                                   "--height", "64", "--seed", "4", "-q"])
    assert res.exit_code == 0, res.output
    meta = json.loads((tmp_path / "f" / "synth.json").read_text())
    assert set(meta["model"]["channels"]) == {"angle", "x", "y"}
    rows = (tmp_path / "f" / "truth.csv").read_text().splitlines()
    header = rows[0].split(",")
    angle = [float(r.split(",")[header.index("intended_angle_deg")]) for r in rows[1:]]
    assert np.ptp(angle) > 1.0  # the roll stick rotates the intended view
    bad = CliRunner().invoke(cli, ["synth", str(tmp_path / "g"), "--vehicle", "acro", "-q"])
    assert bad.exit_code == 2 and "acro" in bad.output


@pytest.mark.slow
def test_fpv_flight_identified_on_another_flight_halves_the_no_command_error(tmp_path: Path) -> None:
    """Issue 12's Done-when: rmse_center at most 0.5x the no-command run (stabcli's own metric on synth truth)."""
    from stabcli.evaluate.path_error import intended_path_error
    from stabcli.io.records import read_params_poses, read_truth_csv

    runner = CliRunner()
    size = ["--width", "480", "--height", "270"]

    def ok(*args: str) -> str:
        res = runner.invoke(cli, list(args))
        assert res.exit_code == 0, res.output
        return res.output

    ok("synth", str(tmp_path / "train"), "--vehicle", "fpv", "--commands", "rich", "--seconds", "40", "--seed", "21",
       *size, "-q")
    ok("synth", str(tmp_path / "test"), "--vehicle", "fpv", "--commands", "pilot", "--seconds", "12", "--seed", "22",
       *size, "-q")
    report = ok("identify", str(tmp_path / "train" / "flight.mp4"), "--controls", str(tmp_path / "train" / "controls.csv"),
                "-o", str(tmp_path / "fpv.json"))
    assert "angle <- roll" in report and "acro FPV" in report, report
    model = json.loads((tmp_path / "fpv.json").read_text())
    assert model["extra"]["kind"] == "fpv" and model["extra"]["mapping"] == {
        ch: list(c) for ch, c in FPV_CHANNEL_INPUTS.items()}
    test = tmp_path / "test"
    true, intended = read_truth_csv(test / "truth.csv")
    errors = {}
    for name, extra in {"model": ["--controls", str(test / "controls.csv"), "--model", str(tmp_path / "fpv.json")],
                        "none": []}.items():
        ok("stabilize", str(test / "flight.mp4"), "-o", str(tmp_path / name), "-q", "--no-side-by-side", *extra)
        corr = read_params_poses(tmp_path / name / "flight.params.csv")
        errors[name] = intended_path_error(true, intended, corr, 480, 270)
    assert errors["model"] <= 0.5 * errors["none"], errors
    assert math.isfinite(errors["model"])


def test_map_channel_items_choose_the_models_pairs() -> None:
    from stabcli.errors import ConfigError, ModelError
    from stabcli.intention.model_choice import ModelChoice, route_channels
    from stabcli.io.logs.mapping import split_channel_items

    assert split_channel_items("roll=ail,angle=roll,x=roll+yaw,scale=none,time=t") == (
        "roll=ail,time=t", {"angle": ("roll",), "x": ("roll", "yaw"), "scale": ()})
    assert split_channel_items("angle=roll") == (None, {"angle": ("roll",)})
    assert split_channel_items(None) == (None, {})
    for bad in ("angle=rol", "x=roll+roll", "angle=roll,angle=yaw", "y="):
        with pytest.raises(ConfigError, match="control mapping"):
            split_channel_items(bad)
    default = builtin_model("default")
    only_roll = route_channels(default, {"x": ("roll",), "scale": ()}, "default")
    assert [i.command for i in only_roll.channels["x"].inputs] == ["roll"] and "scale" not in only_roll.channels
    assert only_roll.channels["y"] == default.channels["y"]
    with pytest.raises(ModelError, match=r"--map angle=roll: the model \(default\) has no roll -> angle input.*--model fpv"):
        route_channels(default, {"angle": ("roll",)}, "default")
    model, source = resolve_model(ModelChoice("fpv", {"y": ()}))
    assert set(model.channels) == {"angle", "x"} and source.endswith("with y=none")


def test_map_channel_item_errors_on_the_command_line(tmp_path: Path) -> None:
    csv = tmp_path / "c.csv"
    csv.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n")
    video = tmp_path / "v.mp4"
    video.write_bytes(b"")
    res = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(csv), "--map", "angle=spin"])
    assert res.exit_code == 2 and "--map" in res.output and "angle='spin'" in res.output, res.output
