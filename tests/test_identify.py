"""Model identification: FOPDT and static fits, JSON round trip, transfer, errors."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from stabcli.errors import InputError
from stabcli.intention.identify import (
    fit_static_network,
    fit_static_polynomial,
    format_report,
    identify_channel,
    identify_model,
)
from stabcli.intention.vehicle import (
    CHANNEL_INPUTS,
    ChannelModel,
    Fopdt,
    InputModel,
    PolynomialStatic,
    TanhStatic,
    VehicleModel,
    saturation_mlp,
)
from stabcli.io.models import load_model, save_model
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig
from stabcli.synth.simulate import intended_pose
from stabcli.types import MotionTrack

TRUE = VehicleModel(channels={
    "scale": ChannelModel("scale", (InputModel("pitch", saturation_mlp(0.7), Fopdt(-0.45, 0.3, 0.12)),)),
    "x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.6), Fopdt(0.4, 0.5, 0.15)),
                            InputModel("yaw", saturation_mlp(0.9), Fopdt(-0.2, 0.2, 0.05)))),
    "y": ChannelModel("y", (InputModel("altitude", saturation_mlp(0.8), Fopdt(-0.25, 0.45, 0.1)),)),
})


def _log(seconds: float = 40.0, fps: float = 30.0, width: int = 640, noise_px: float = 1.0, seed: int = 4,
         commands: str = "rich", vehicle: VehicleModel = TRUE) -> MotionTrack:
    """A flight's path straight from the vehicle model (no video), with measurement noise."""
    cfg = SynthConfig(seconds=seconds, fps=fps, width=width, height=width * 9 // 16 // 2 * 2, seed=seed,
                      commands=commands)  # type: ignore[arg-type]
    ct, cv = generate_commands(cfg, np.random.default_rng(seed))
    t = np.arange(int(seconds * fps)) / fps
    poses = intended_pose(ct, cv, t, width, vehicle)
    rng = np.random.default_rng(seed + 1)
    poses[:, 2:] += rng.normal(0, noise_px, (len(t), 2))
    poses[:, 1] += rng.normal(0, noise_px / width, len(t))
    poses[:, 0] += rng.normal(0, noise_px / width, len(t))
    return MotionTrack(t, poses, np.ones(len(t), bool), None, width, cfg.height, log_times_s=ct, log_commands=cv)


@pytest.fixture(scope="module")
def log30() -> MotionTrack:
    return _log()


@pytest.fixture(scope="module")
def model30(log30: MotionTrack) -> VehicleModel:
    return identify_model(log30, "flight")[0]


@pytest.fixture(scope="module")
def model16() -> VehicleModel:
    """A quick identification (16 s flight), for tests of what is written, not of accuracy."""
    return identify_model(_log(seconds=16.0), "flight")[0]


@pytest.mark.parametrize("channel", [pytest.param("scale", marks=pytest.mark.slow),
                                     pytest.param("x", marks=pytest.mark.slow), "y"])
def test_fopdt_fit_recovers_known_parameters(log30: MotionTrack, channel: str) -> None:
    fit = identify_channel(log30, channel)
    for f, truth in zip(fit.inputs, TRUE.channels[channel].inputs):
        d = truth.dynamics
        assert f.kp == pytest.approx(d.kp, rel=0.05), (channel, f.command)
        assert f.tp_s == pytest.approx(d.tp_s, rel=0.08), (channel, f.command)
        assert f.td_s == pytest.approx(d.td_s, abs=0.015), (channel, f.command)
        assert f.kp_std < 0.05 * abs(f.kp)
    assert fit.r2 > 0.9


def test_network_fits_a_saturation_better_than_the_polynomial() -> None:
    rng = np.random.default_rng(0)
    q = np.sort(np.concatenate([rng.uniform(-1, 1, 60), [0.0]]))
    v = 0.3 * np.tanh(q / 0.3) + rng.normal(0, 0.003, q.shape)
    _, net_rmse = fit_static_network(q, v)
    _, poly_rmse = fit_static_polynomial(q, v)
    assert net_rmse < 0.7 * poly_rmse
    assert net_rmse < 0.006
    # Reproducible: a convex fit, the same network every time.
    assert fit_static_network(q, v)[0] == fit_static_network(q, v)[0]


def test_model_json_round_trip(model16: VehicleModel, tmp_path: Path) -> None:
    model = model16
    p = tmp_path / "m.json"
    save_model(model, p)
    back = load_model(p)
    assert back.channels == model.channels
    assert back.identified_fps == 30.0 and back.identified_width == 640
    assert "identification" in back.extra
    # The mapping found is Table 1's; each input's static part is one of the validated forms
    # and its held-out errors are in the file.
    assert back.extra["mapping"] == {ch: list(c) for ch, c in CHANNEL_INPUTS.items()}
    assert back.extra["kind"] == "default"
    for cm in back.channels.values():
        for inp in cm.inputs:
            assert inp.validation is not None and inp.validation["folds"] == 5
            assert inp.validation["static"] in ("tanh", "mlp", "polynomial")
            assert inp.validation["channel_rmse"] < 0.5 * inp.validation["no_input_rmse"]
            if inp.validation["static"] == "tanh":
                assert isinstance(inp.static, TanhStatic)


@pytest.mark.slow
def test_model_transfers_across_resolution_and_frame_rate(model30: VehicleModel) -> None:
    other = _log(fps=15.0, width=320, noise_px=0.5)
    a = model30
    b, _ = identify_model(other, "b")
    for ch in ("scale", "x", "y"):
        for ia, ib in zip(a.channels[ch].inputs, b.channels[ch].inputs):
            assert ia.dynamics.kp == pytest.approx(ib.dynamics.kp, rel=0.08)
            assert ia.dynamics.tp_s == pytest.approx(ib.dynamics.tp_s, rel=0.12)
            assert ia.dynamics.td_s == pytest.approx(ib.dynamics.td_s, abs=0.03)


def test_filter_rescales_the_model_to_the_video() -> None:
    from stabcli.config import FilterConfig
    from stabcli.intention.kalman import IntentionEstimator

    fo = TRUE.channels["x"].inputs[0].dynamics
    small = IntentionEstimator(FilterConfig(), 320, 1 / 15, TRUE)._dynamics("x", 1 / 15)[0]
    big = IntentionEstimator(FilterConfig(), 1280, 1 / 60, TRUE)._dynamics("x", 1 / 60)[0]
    # px/s gains scale with the width; the delay in frames with the frame rate.
    a15, g15, _, d15 = fo.discretise(1 / 15)
    assert small.g0 == pytest.approx(g15 * 320) and small.delay == d15
    assert big.delay == fo.discretise(1 / 60)[3] and big.delay > small.delay
    assert math.isclose(big.a, math.exp(-(1 / 60) / fo.tp_s))


def test_too_little_excitation_names_channel_and_command() -> None:
    log = _log(seconds=20.0)
    cmds = log.log_commands.copy()
    cmds[:, 2] = 0.0  # yaw never used
    bad = replace(log, log_commands=cmds)
    # A mapping given (Table 1): each of its commands must be excited.
    with pytest.raises(InputError, match=r"flight: too little excitation on channel x: command 'yaw'"):
        identify_model(bad, "flight", mapping=dict(CHANNEL_INPUTS))
    # Searched: a command never used is no candidate; no command used at all is an error.
    with pytest.raises(InputError, match=r"flight: too little excitation: no command is used enough"):
        identify_model(replace(log, log_commands=np.zeros_like(cmds)), "flight")


def test_monotone_network_stays_monotone_and_flat_outside_its_range() -> None:
    rng = np.random.default_rng(3)
    for trial in range(4):
        q = np.concatenate([[0.0], rng.uniform(-0.8, 0.9, 25)])
        # Noisy, saturating, with a wiggle an unconstrained network would chase.
        v = -0.4 * np.tanh(q / 0.5) + 0.05 * np.sin(9 * q) + rng.normal(0, 0.02, q.shape)
        net, _ = fit_static_network(q, v)
        grid = np.linspace(-1.5, 1.5, 601)
        f = net(grid)
        assert np.all(np.diff(f) <= 1e-12), trial  # decreasing, like the data
        assert abs(float(net(np.zeros(1))[0])) < 1e-12
        assert net.q_range == (pytest.approx(q.min()), pytest.approx(q.max()))
        assert np.all(f[grid <= q.min()] == f[0]) and np.all(f[grid >= q.max()] == f[-1])


def test_correlation_factor_of_an_ar1_sequence() -> None:
    from stabcli.intention.identify.dynamics import _correlation_factor

    rng = np.random.default_rng(0)
    rho = 0.8
    e = rng.normal(size=20000)
    x = np.empty_like(e)
    x[0] = e[0]
    for k in range(1, len(e)):
        x[k] = rho * x[k - 1] + e[k]
    # Variance inflation of a mean of AR(1): (1 + rho) / (1 - rho) = 9.
    assert _correlation_factor(x) == pytest.approx((1 + rho) / (1 - rho), rel=0.25)
    assert _correlation_factor(e) == pytest.approx(1.0, abs=0.1)


@pytest.mark.slow
def test_validation_picks_the_saturation_for_a_saturation_and_not_for_a_convex_curve() -> None:
    convex = PolynomialStatic((1.2, 0.0, 0.0, 0.0, 0.2, 0.0))  # 1.2 q^5 + 0.2 q: flat, then steep
    truth = VehicleModel(channels={
        "y": ChannelModel("y", (InputModel("altitude", saturation_mlp(0.5), Fopdt(-0.25, 0.3, 0.1)),)),
        "x": ChannelModel("x", (InputModel("roll", convex, Fopdt(0.3, 0.3, 0.1)),)),
    })
    log = _log(seconds=40.0, vehicle=truth)
    y = identify_channel(log, "y", commands=("altitude",), search=False)
    x = identify_channel(log, "x", commands=("roll",), search=False)
    assert y.inputs[0].static_kind == "tanh", y.inputs[0].validation
    assert x.inputs[0].static_kind in ("mlp", "polynomial"), x.inputs[0].validation
    v = x.inputs[0].validation
    assert v[f"rmse_{x.inputs[0].static_kind}"] < 0.98 * v["rmse_tanh"]


@pytest.mark.slow
def test_the_mapping_of_an_acro_fpv_vehicle_is_found() -> None:
    from stabcli.intention.vehicle import FPV_CHANNEL_INPUTS
    from stabcli.io.models import synthetic_vehicle

    log = _log(seconds=30.0, vehicle=synthetic_vehicle("fpv"))
    model, fits = identify_model(log, "flight")
    found = {ch: tuple(i.command for i in cm.inputs) for ch, cm in model.channels.items()}
    assert found == FPV_CHANNEL_INPUTS
    assert model.extra["kind"] == "fpv"
    assert "acro FPV" in format_report(fits)
    truth = synthetic_vehicle("fpv").channels["angle"].inputs[0].dynamics
    got = model.channels["angle"].inputs[0].dynamics
    assert got.kp == pytest.approx(truth.kp, rel=0.05) and got.td_s == pytest.approx(truth.td_s, abs=0.015)


def test_mismatched_durations_and_short_videos() -> None:
    log = _log(seconds=20.0)
    short_log = replace(log, log_times_s=log.log_times_s[:200], log_commands=log.log_commands[:200])
    with pytest.raises(InputError, match="covers only .* of the video"):
        identify_model(short_log, "flight")
    n = 100
    with pytest.raises(InputError, match="video too short"):
        identify_model(replace(log, time_s=log.time_s[:n], poses=log.poses[:n], valid=log.valid[:n]), "flight")


@pytest.mark.slow
def test_plots_are_written(log30: MotionTrack, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from stabcli.io.figures import plot_identification

    fits = [identify_channel(log30, "y")]
    written = plot_identification(fits, tmp_path / "plots")
    assert sorted(p.name for p in written) == ["dynamic_y.png", "static_y.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in written)


@pytest.mark.slow
def test_standard_errors_cover_the_error_under_coloured_jitter() -> None:
    """Low-passed residuals are correlated: standard errors from the Jacobian alone (independent
    residuals) are ~2.4x too small here (z-scores of Tp, Td with RMS 1.7); scaled by the
    residuals' autocorrelation they cover the actual errors (RMS z below 1.25)."""
    from scipy import signal

    truth = TRUE.channels["y"].inputs[0].dynamics
    z = []
    for seed in range(8):
        log = _log(seconds=20.0, seed=10 + seed, noise_px=0.0)
        b, a = signal.butter(2, 3.0 / 15)  # jitter below 3 Hz, 6 px: correlated over many frames
        poses = log.poses.copy()
        poses[:, 3] += signal.lfilter(b, a, np.random.default_rng(100 + seed).normal(0, 6.0, len(log.time_s)))
        f = identify_channel(replace(log, poses=poses), "y", commands=("altitude",), search=False).inputs[0]
        z += [(f.tp_s - truth.tp_s) / f.tp_std, (f.td_s - truth.td_s) / f.td_std]
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.3 < rms < 1.25, z



def _stopped_at(path: np.ndarray, limit: float) -> np.ndarray:
    """``path`` kept within ``path[0] +- limit`` (a zoom or altitude limit, the ground):
    increments that would take it beyond are lost; the commands do not move it there."""
    out = np.empty_like(path)
    level = path[0]
    for k in range(len(path)):
        level = float(np.clip(level + (path[k] - path[k - 1] if k else 0.0), path[0] - limit, path[0] + limit))
        out[k] = level
    return out


def _held_at_a_limit(log: MotionTrack, clean: MotionTrack, column: int, share: float) -> MotionTrack:
    """``log`` (``clean`` without its noise) with pose ``column`` held at the limit that
    takes the motion of about ``share`` of the frames."""
    path = clean.poses[:, column]
    for limit in np.linspace(1.0, 0.05, 96) * np.ptp(path):
        stopped = _stopped_at(path, float(limit))
        if np.mean(np.abs(np.diff(stopped) - np.diff(path)) > 1e-12) >= share:
            break
    poses = log.poses.copy()
    poses[:, column] += stopped - path
    return replace(log, poses=poses)


@pytest.mark.slow
def test_a_stretch_where_the_camera_stops_following_the_commands_is_left_out(
        monkeypatch: pytest.MonkeyPatch) -> None:
    log = _log(seconds=40.0, seed=7)
    stuck = _held_at_a_limit(log, _log(seconds=40.0, seed=7, noise_px=0.0), 1, 0.25)
    frames_stuck = float(np.mean(np.abs(np.diff(stuck.poses[:, 1]) - np.diff(log.poses[:, 1])) > 1e-12))
    assert 0.15 < frames_stuck < 0.6, frames_stuck
    true = TRUE.channels["scale"].inputs[0].dynamics

    def errors(fit: object) -> tuple[float, float]:
        f = fit.inputs[0]  # type: ignore[attr-defined]
        return abs(f.gain_at(1.0) / (true.kp * TRUE.channels["scale"].inputs[0].static(np.array([1.0]))[0]) - 1), \
            abs(f.tp_s / true.tp_s - 1)

    fit = identify_channel(stuck, "scale")
    assert fit.stalled_s > 0.5 * frames_stuck * 40
    assert max(errors(fit)) < 0.1, errors(fit)
    monkeypatch.setattr("stabcli.intention.identify.channel.STALL_PASSES", 0)
    kept = identify_channel(stuck, "scale")
    assert kept.stalled_s == 0
    assert max(errors(kept)) > 2 * max(errors(fit)), (errors(kept), errors(fit))


def test_nothing_is_left_out_of_a_flight_that_follows_its_commands(log30: MotionTrack) -> None:
    for channel in ("scale", "x", "y"):
        assert identify_channel(log30, channel).stalled_s == 0, channel


@pytest.mark.slow
def test_the_path_is_turned_into_the_level_axes_before_the_fit() -> None:
    """Frame 0 rolled by 2 degrees: the path is measured in its axes, so the commanded sideways
    motion shows 3.5 % of itself in y. Turned by the median measured roll (the level axes in
    frame 0's, where the horizon is level on average), y's gain is that of the level flight; left
    in frame 0's axes, the leak moves it by more than twice as much."""
    from stabcli.intention.identify import level_axes

    level = _log(seconds=24.0, seed=5)
    roll_0 = math.radians(2.0)
    c, s = math.cos(roll_0), math.sin(roll_0)
    poses = level.poses.copy()
    poses[:, 2] = c * level.poses[:, 2] - s * level.poses[:, 3]
    poses[:, 3] = s * level.poses[:, 2] + c * level.poses[:, 3]
    poses[:, 0] += roll_0  # the level roll, as frame 0's axes measure it
    rolled = replace(level, poses=poses)
    np.testing.assert_allclose(level_axes(rolled).poses[:, 2:], level.poses[:, 2:], atol=0.2)

    def kp(log: MotionTrack) -> float:
        return identify_channel(log, "y", commands=("altitude",), search=False).inputs[0].kp

    reference = kp(level)
    turned = abs(kp(level_axes(rolled)) / reference - 1)
    unturned = abs(kp(rolled) / reference - 1)
    assert turned < 0.01 and unturned > 2 * turned + 0.01, (turned, unturned)
    from_model = identify_model(rolled, "flight")[0].channels["y"].inputs[0].dynamics.kp  # identify turns it
    assert from_model == pytest.approx(reference, rel=0.01), (from_model, reference)


def _held_once_log() -> MotionTrack:
    """20 s at 10 fps of a pilot who moves roll often but holds pitch, yaw and altitude once each
    (each in one of the five validation blocks)."""
    fps, seconds, width = 10.0, 20.0, 640
    ct = np.arange(0.0, seconds, 0.02)
    cv = np.zeros((len(ct), 4))
    for a, b, q in ((3.5, 6.1, 0.6), (6.6, 8.9, -0.5), (9.7, 12.5, 0.8), (13.3, 15.2, -0.4), (16.2, 17.4, 0.5)):
        cv[(ct >= a) & (ct < b), 0] = q
    for col, (a, b, q) in ((1, (0.6, 2.4, 0.7)), (2, (13.3, 15.2, -0.84)), (3, (18.7, 20.0, 0.6))):
        cv[(ct >= a) & (ct < b), col] = q
    t = np.arange(int(seconds * fps)) / fps
    poses = intended_pose(ct, cv, t, width, TRUE)
    rng = np.random.default_rng(7)
    poses[:, 2:] += rng.normal(0, 1.0, (len(t), 2))
    poses[:, :2] += rng.normal(0, 1.0 / width, (len(t), 2))
    return MotionTrack(t, poses, np.ones(len(t), bool), None, width, 360, log_times_s=ct, log_commands=cv)


def test_a_command_held_once_gets_a_held_out_error_not_a_blown_up_gain() -> None:
    """A command in one time block only is absent from the training data of the fold that holds
    that block out: its gain there must shrink to 0 (GRID_RIDGE), not fit the low-pass filter's
    leakage, so no candidate's held-out RMSE is far above the error with no input."""
    log = _held_once_log()
    grids: dict[str, np.ndarray] = {}
    fits = {ch: identify_channel(log, ch, min_levels=1, response_grids=grids) for ch in ("angle", "x")}
    for channel, fit in fits.items():
        screened = {c: r["rmse"] for c, r in fit.candidates.items() if isinstance(r, dict)}
        assert len(screened) == 4, channel
        assert max(screened.values()) < 2 * fit.none_rmse, (channel, screened, fit.none_rmse)
    assert not fits["angle"].inputs
    assert "roll" in [f.command for f in fits["x"].inputs]
    assert fits["x"].validation_rmse < 0.7 * fits["x"].none_rmse


def test_an_input_at_a_bound_is_no_fit() -> None:
    from stabcli.intention.identify.channel import InputFit, input_doubt

    assert input_doubt(InputFit("roll", 0.4, 0.35, 0.1, tp_std=0.05)) == ""
    assert "at the fit's bound" in input_doubt(InputFit("yaw", 0.4, 3.0, 0.1, tp_std=0.05))
    assert "dead time" in input_doubt(InputFit("yaw", 0.4, 0.3, 0.6, tp_std=0.05))
    # a short flight's real response often has a time constant known to no better than +-100 %: still a fit
    assert input_doubt(InputFit("yaw", 0.4, 0.3, 0.15, tp_std=0.4)) == ""


def test_commands_that_explain_the_motion_best_elsewhere_are_a_chance_fit() -> None:
    from stabcli.intention.identify.model import alignment_doubt

    log = _log(seconds=20.0, seed=5, commands="pilot")
    x = TRUE.channels["x"]
    assert alignment_doubt(log, x) == ""
    late = ChannelModel("x", tuple(replace(i, dynamics=Fopdt(i.dynamics.kp, i.dynamics.tp_s, i.dynamics.td_s + 0.4))
                                   for i in x.inputs))
    assert "away from the log's alignment" in alignment_doubt(log, late)


@pytest.mark.parametrize("seed, other_seed, seconds, level, why", [
    pytest.param(6, 13, 30.0, 0.02, "bound", marks=pytest.mark.slow),
    pytest.param(108, 109, 20.0, None, "away from the log's alignment", marks=pytest.mark.slow)])
def test_another_flights_log_is_refused_by_model_auto(seed: int, other_seed: int, seconds: float,
                                                      level: float | None, why: str) -> None:
    """The path of one flight (with a slow wander) against the commands of another: before, ``--model auto``
    used x <- roll+pitch on the first (a time constant on the fit's 3 s bound) and x <- roll on the second
    (held-out R2 0.34, its best alignment 2 frames away)."""
    from stabcli.intention.auto import self_identify

    log = _log(seconds=seconds, seed=seed, commands="pilot")
    other = _log(seconds=seconds, seed=other_seed, commands="pilot")
    rng = np.random.default_rng(seed)
    sd = level if level is not None else rng.uniform(0.005, 0.04)
    wander = np.cumsum(np.cumsum(rng.normal(0, sd, (len(log.time_s), 4)), axis=0), axis=0)
    mixed = replace(log, poses=log.poses + wander * np.array([1e-4, 1e-4, 1.0, 1.0]),
                    log_times_s=other.log_times_s, log_commands=other.log_commands)
    auto = self_identify(mixed, "flight")
    assert auto.model is None and all(not o["used"] for o in auto.channels.values())
    assert auto.error is not None and "no credible fit" in auto.error and why in auto.error
