"""``stabilize --model auto``: self-identification per channel, estimates replayed, the filter still causal."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.analysis.measure import measure_motion
from stabcli.cli import cli
from stabcli.config import StabilizerConfig
from stabcli.intention.auto import (
    BAD_FIT,
    LITTLE_EXCITATION,
    NOT_IDENTIFIED,
    UNEXPLAINED,
    USED,
    _channel_outcome,
    auto_line,
    self_identify,
)
from stabcli.intention.identify import ChannelFit, InputFit, identify_model
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp
from stabcli.io.logs.csvlog import read_controls_csv
from stabcli.io.models import default_model, model_from_json
from stabcli.io.records import PARAMS_COLUMNS, params_row
from stabcli.io.videoreader import VideoReader
from stabcli.jobs.prepare import input_plan, is_auto_model
from stabcli.jobs.settings import ControlsOptions, RunSettings
from stabcli.stabilizer import CausalStabilizer
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight
from stabcli.synth.simulate import intended_pose
from stabcli.types import COMMANDED_CHANNELS, MotionTrack

#: scale <- pitch, x <- roll; nothing drives y (altitude is flown, but moves nothing) or the angle.
VEHICLE = VehicleModel(channels={
    "scale": ChannelModel("scale", (InputModel("pitch", saturation_mlp(0.7), Fopdt(-0.45, 0.3, 0.12)),)),
    "x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.6), Fopdt(0.4, 0.5, 0.15)),)),
})


def _track(seconds: float, seed: int = 4, vehicle: VehicleModel = VEHICLE,
           sticks: Callable[[np.ndarray], np.ndarray] | None = None) -> MotionTrack:
    """A flight's path straight from the vehicle model (no video), with measurement noise
    (``sticks``: changes the generated commands first)."""
    width = 640
    cfg = SynthConfig(seconds=seconds, fps=30.0, width=width, height=360, seed=seed, commands="rich")
    ct, cv = generate_commands(cfg, np.random.default_rng(seed))
    if sticks is not None:
        cv = sticks(cv)
    t = np.arange(int(seconds * 30)) / 30
    poses = intended_pose(ct, cv, t, width, vehicle)
    rng = np.random.default_rng(seed + 1)
    poses[:, 2:] += rng.normal(0, 1.0, (len(t), 2))
    poses[:, :2] += rng.normal(0, 1.0 / width, (len(t), 2))
    return MotionTrack(t, poses, np.ones(len(t), bool), None, width, 360, log_times_s=ct, log_commands=cv)


def test_auto_keeps_the_channels_the_commands_drive_and_says_why_not_the_others() -> None:
    auto = self_identify(_track(16.0), "flight.mp4")
    ch = auto.channels
    assert auto.error is None and auto.model is not None
    assert ch["scale"]["used"] == ["pitch"] and ch["x"]["used"] == ["roll"]
    assert ch["scale"]["status"] == USED and ch["scale"]["held_out_rmse"] < 0.9 * ch["scale"]["no_input_rmse"]
    for free in ("angle", "y"):
        assert ch[free]["used"] == [] and ch[free]["status"] == UNEXPLAINED, ch[free]
        assert "held-out" in ch[free]["reason"]
    assert set(auto.model.channels) == {"scale", "x"}
    assert auto.model.extra["auto"] == ch
    line = auto_line(json.loads(json.dumps(auto.to_json())))
    assert line.startswith("model auto: scale <- pitch; x <- roll; ") and "angle, y: no commands" in line


def test_auto_uses_a_command_held_at_only_two_amplitudes_which_identify_does_not() -> None:
    # The pilot holds roll at 0.4 or 0.9 (never negative): too few amplitudes to tell a
    # saturation from a gain, so `identify` (a model for other flights) leaves roll out, but the
    # flight's own model only meets those two amplitudes and uses them.
    def two_levels(cv: np.ndarray) -> np.ndarray:
        cv = cv.copy()
        cv[:, 0] = np.where(cv[:, 0] > 0.3, 0.9, np.where(cv[:, 0] > 0.1, 0.4, 0.0))
        return cv

    track = _track(16.0, sticks=two_levels)
    assert track.log_commands is not None
    assert set(np.round(track.log_commands[:, 0], 1)) == {0.0, 0.4, 0.9}
    auto = self_identify(track, "flight.mp4")
    assert auto.channels["x"]["used"] == ["roll"] and auto.channels["x"]["status"] == USED, auto.channels["x"]
    assert auto.channels["x"]["held_out_rmse"] < 0.5 * auto.channels["x"]["no_input_rmse"]
    _, fits = identify_model(track, "flight.mp4")
    x = next(cf for cf in fits if cf.channel == "x")
    assert [f.command for f in x.inputs] == [] and x.candidates["roll"] == "too little excitation"


def test_a_map_channel_without_excitation_runs_without_commands_and_the_others_are_identified() -> None:
    track = _track(16.0)
    assert track.log_commands is not None
    cmds = track.log_commands.copy()
    cmds[:, 3] = 0.0  # the altitude stick never moves
    track = replace(track, log_commands=cmds)
    auto = self_identify(track, "flight.mp4", mapping={"y": ("altitude",)})
    assert auto.error is None and auto.model is not None and set(auto.model.channels) == {"scale", "x"}
    assert auto.channels["y"]["status"] == LITTLE_EXCITATION and "'altitude'" in auto.channels["y"]["reason"]


def test_a_flight_identify_refuses_runs_every_channel_without_commands() -> None:
    auto = self_identify(_track(5.0), "short.mp4")
    assert auto.model is None and auto.error is not None and "too short" in auto.error
    assert {c: r["status"] for c, r in auto.channels.items()} == {c: NOT_IDENTIFIED for c in COMMANDED_CHANNELS}


def test_a_fit_not_clearly_better_than_no_input_is_not_used() -> None:
    fit = InputFit("roll", 0.4, 0.5, 0.1)
    good = _channel_outcome(ChannelFit("x", [fit], validation_rmse=0.5, none_rmse=1.0))
    bad = _channel_outcome(ChannelFit("x", [fit], validation_rmse=0.95, none_rmse=1.0))
    nan = _channel_outcome(ChannelFit("x", [fit], validation_rmse=math.nan, none_rmse=1.0))
    assert good["used"] == ["roll"] and good["status"] == USED
    assert bad["used"] == [] and bad["status"] == BAD_FIT and bad["fitted"] == ["roll"]
    assert nan["used"] == [] and nan["status"] == BAD_FIT


def test_auto_is_the_default_model_spec() -> None:
    assert is_auto_model(None) and is_auto_model("auto")
    assert not is_auto_model("default") and not is_auto_model(Path("m.json"))


def test_replayed_estimates_give_the_same_plan_as_estimating_again(tiny_flight: Path) -> None:
    video = tiny_flight / "flight.mp4"
    series = read_controls_csv(tiny_flight / "controls.csv")
    config = StabilizerConfig()
    m = measure_motion(video, config, controls=series)
    assert len(m.estimates) == len(m.results) > 10
    fresh = CausalStabilizer(config, m.track.width, m.track.height, m.nominal_dt_s, default_model(), commands=series)
    replayed = CausalStabilizer(config, m.track.width, m.track.height, m.nominal_dt_s, default_model(),
                                m.replay_estimator(), commands=series)
    with VideoReader(video) as reader:
        for frame in reader.frames():
            sample = series.at(frame.timestamp_us)
            a = fresh.step(frame.planes[0], frame.timestamp_us, sample.command.as_array(), sample.in_log)
            b = replayed.step(frame.planes[0], frame.timestamp_us, sample.command.as_array(), sample.in_log)
            assert a.result.intended == b.result.intended and a.result.correction == b.result.correction
            assert a.result.control_weight == b.result.control_weight and np.array_equal(a.matrix, b.matrix)
    # A replay longer than its pass is an error, not a silent reuse.
    stab = CausalStabilizer(config, m.track.width, m.track.height, m.nominal_dt_s, None,
                            replace(m, estimates=m.estimates[:3]).replay_estimator())
    grey = np.zeros((m.track.height, m.track.width), np.uint8)
    for k in range(3):
        stab.step(grey, k * 50_000)
    with pytest.raises(Exception, match="decoded differently"):
        stab.step(grey, 150_000)


@pytest.fixture(scope="module")
def rich_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 9 s, 256x144 flight with rich commands: long enough to be identified."""
    out = tmp_path_factory.mktemp("rich")
    write_synthetic_flight(out, SynthConfig(seconds=9.0, fps=30.0, width=256, height=144, seed=7, commands="rich"))
    return out


def _greys(path: Path) -> tuple[list[np.ndarray], list[int], float]:
    """The luma planes and times as stabilize decodes them."""
    greys, ts = [], []
    with VideoReader(path) as reader:
        for f in reader.frames():
            greys.append(f.planes[0].copy())
            ts.append(f.timestamp_us)
        return greys, ts, reader.info.nominal_dt_s


@pytest.mark.slow
def test_auto_is_causal_given_its_model(rich_flight: Path, tmp_path: Path) -> None:
    """Only the model's parameters (and the jitter levels and the model noise, measured on the same
    analysis pass) come from the whole flight: with them, frame k's intended pose is what a one-pass
    filter that has seen frames 0..k only gives (the filter replayed estimates)."""
    video, log = rich_flight / "flight.mp4", rich_flight / "controls.csv"
    r = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(log), "-o", str(tmp_path),
                                 "--no-side-by-side", "--crop", "fixed", "--horizon", "follow", "--noise", "auto"])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "flight.summary.json").read_text())
    auto = summary["model"]["auto"]
    assert summary["model"]["source"].startswith("auto") and any(c["used"] for c in auto.values()), auto
    assert "model auto: " in r.output and auto_line(auto) in r.output
    # The model the run used, as the summary keeps it (stabilize --model accepts it as a file).
    model = model_from_json(summary["model"]["identified"], "summary")
    assert {ch for ch, c in auto.items() if c["used"]} == set(model.channels)
    series = read_controls_csv(log)
    greys, ts, dt = _greys(video)
    base = StabilizerConfig()
    noise = summary["noise"]
    assert noise["mode"] == "auto" and noise["measured"] is not None, noise
    config = replace(base, filter=replace(base.filter, horizon="follow", noise="fixed", **noise["used"]),
                     compensation=replace(base.compensation, crop="fixed"))
    cut = len(greys) // 2
    h, w = greys[0].shape
    chosen = noise["model_noise"]["channels"]
    assert chosen and all(c["factor"] <= 1.0 <= c["jitter_factor"] for c in chosen.values()), chosen
    # Some channel moved off the configured levels (else the replay below would not test them).
    assert any(c["factor"] != 1.0 or c["jitter_factor"] != 1.0 for c in chosen.values()), chosen
    stab = CausalStabilizer(config, w, h, dt, model, commands=series,
                            model_noise_factor={ch: c["factor"] for ch, c in chosen.items()},
                            model_jitter_factor={ch: c["jitter_factor"] for ch, c in chosen.items()})
    names = [c.name for c in PARAMS_COLUMNS]
    cols = [i for i, n in enumerate(names) if n.startswith(("intended_", "weight_", "acc_"))]
    rows = []
    for g, t in zip(greys[:cut], ts[:cut]):
        row = params_row(stab.step(g, t, series.at(t).command.as_array()).result)
        rows.append([str(row[i]) for i in cols])
    with (tmp_path / "flight.params.csv").open() as fh:
        written = [[r[names[i]] for i in cols] for r in csv.DictReader(fh)]
    assert len(rows) == cut and len(written) == len(greys)
    assert rows == written[:cut]


@pytest.mark.slow
def test_compare_has_a_column_for_kalman_control_with_model_auto(rich_flight: Path, tmp_path: Path) -> None:
    methods = "kalman-control,kalman-control-auto,kalman"
    r = CliRunner().invoke(cli, ["compare", str(rich_flight / "flight.mp4"), "--controls",
                                 str(rich_flight / "controls.csv"), "--truth", str(rich_flight / "truth.csv"),
                                 "--methods", methods, "-o", str(tmp_path), "-q", "--no-plots"])
    assert r.exit_code == 0, r.output
    rows = {x["method"]: x for x in csv.DictReader((tmp_path / "compare.csv").open())}
    assert list(rows) == methods.split(",") and not rows["kalman-control-auto"]["error"]
    auto, free = (float(rows[m]["rmse_centre"]) for m in ("kalman-control-auto", "kalman"))
    # The rich flight's commands drive its vehicle: identified on it, the commands help.
    assert auto < 0.9 * free, (auto, free)
    md = (tmp_path / "compare.md").read_text()
    assert "kalman-control-auto: model auto: " in md and "| kalman-control-auto | yes |" in md
    r = CliRunner().invoke(cli, ["compare", str(rich_flight / "flight.mp4"), "--model", "auto", "-o",
                                 str(tmp_path / "x")])
    assert r.exit_code == 2 and "kalman-control-auto" in r.output


@pytest.mark.slow
def test_auto_offset_and_auto_model_share_one_analysis_pass(rich_flight: Path, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    from stabcli.analysis import plan
    from stabcli.jobs.prepare import prepare_job

    calls = []
    real = plan.measure_motion

    def counting(*args: object, **kwargs: object) -> object:
        calls.append(args)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(plan, "measure_motion", counting)
    ticks: list[int] = []
    job = prepare_job(rich_flight / "flight.mp4", RunSettings(
        tmp_path, controls=ControlsOptions(path=rich_flight / "controls.csv", offset="auto", sync_window_s=2.0)),
        ticks.append)
    assert len(calls) == 1
    # The progress bar counts that pass (InputPlan.passes counts it).
    m = job.plan.measurement
    assert m is not None and sum(ticks) == len(m.results) == 270
    offset, decisions = job.decisions.offset, job.decisions
    assert offset is not None and abs(offset.value) < 0.02
    assert decisions.auto is not None and decisions.model.value is not None
    assert m.track.log_times_s is not None and job.controls is not None
    # The identification saw the log shifted by the offset found.
    assert m.track.log_times_s[0] == pytest.approx(job.controls.times_us[0] / 1e6)


def test_the_passes_over_the_video_are_counted_for_the_progress_bar(tmp_path: Path) -> None:
    log = ControlsOptions(path=tmp_path / "c.csv")
    fixed = replace(StabilizerConfig(), compensation=replace(StabilizerConfig().compensation, crop="fixed"))
    assert input_plan(RunSettings(tmp_path, controls=log), True).passes == 2  # analysis pass, then encoding
    assert input_plan(RunSettings(tmp_path, fixed, controls=log), True).passes == 2  # --model auto's pass
    assert input_plan(RunSettings(tmp_path, fixed, controls=log, model_path="default"), True).passes == 1
    assert input_plan(RunSettings(tmp_path, fixed, controls=log, method="kalman"), True).passes == 1
    assert input_plan(RunSettings(tmp_path, fixed), False).passes == 1
    offset_auto = ControlsOptions(path=tmp_path / "c.csv", offset="auto")
    assert input_plan(RunSettings(tmp_path, fixed, controls=offset_auto, method="kalman"), True).passes == 2
    assert input_plan(RunSettings(tmp_path, fixed, method="gaussian"), False).passes == 2


def _rich_track(rich_flight: Path) -> MotionTrack:
    series = read_controls_csv(rich_flight / "controls.csv")
    return measure_motion(rich_flight / "flight.mp4", StabilizerConfig(), controls=series).track


@pytest.mark.slow
def test_identification_in_a_child_process_gives_the_same_model(rich_flight: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """--model auto identifies in a forked child (scipy stays out of the parent's memory): the same
    model and outcome as in this process; the child is gone afterwards."""
    import pickle
    import subprocess
    import sys

    from stabcli.jobs.processes import IdentifyProcess

    track = _rich_track(rich_flight)
    here = self_identify(track, "flight")
    assert IdentifyProcess()._proc is None  # scipy is imported here now: no child would save anything
    monkeypatch.delitem(sys.modules, "scipy.signal")  # as in a parent that never imported it
    process = IdentifyProcess()
    child = process._proc
    assert child is not None and child.is_alive()
    there = process.identify(track, "flight", None)
    assert there.channels == here.channels and there.line() == here.line()
    assert there.model is not None and here.model is not None
    assert json.dumps(there.model.to_json()) == json.dumps(here.model.to_json())  # (nan != nan in a dict)
    assert not child.is_alive() and process._proc is None
    # The parent itself never imports scipy for it (a fresh interpreter, so nothing else did).
    code = ("import pickle, sys; from stabcli.jobs.processes import IdentifyProcess; "
            f"t = pickle.load(open({str(rich_flight / 'track.pkl')!r}, 'rb')); "
            "IdentifyProcess().identify(t, 'flight', None); "
            "print(any(m.startswith('scipy.signal') or m.startswith('scipy.optimize') for m in sys.modules))")
    (rich_flight / "track.pkl").write_bytes(pickle.dumps(track))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr


@pytest.mark.slow  # a few seconds; the fast run is kept under 90 s
def test_identification_without_a_child_runs_here(rich_flight: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No fork (another OS, or a daemonic --jobs worker): the same result, in this process."""
    import os

    from stabcli.jobs.processes import IdentifyProcess

    track = _rich_track(rich_flight)
    monkeypatch.delattr(os, "fork")
    process = IdentifyProcess()
    assert process._proc is None
    assert process.identify(track, "flight", None).line() == self_identify(track, "flight").line()
