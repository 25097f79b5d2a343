"""Kalman motion intention: model with input vs without, streaming vs reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stabcli.config import FilterConfig
from stabcli.motion.geometry import Similarity
from stabcli.intention.kalman import ChannelFilter, InputDynamics, IntentionEstimator, control_model, free_model, run_filter
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp

FPS = 30.0
DT = 1 / FPS
WIDTH = 640


def _model(kp: float = 0.25, tp: float = 0.3, td: float = 0.1) -> VehicleModel:
    return VehicleModel(channels={"x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.8), Fopdt(kp, tp, td)),))})


def _fine_response(model: VehicleModel, roll: np.ndarray, t_frames: np.ndarray) -> np.ndarray:
    """Ground truth position (px) from a 1 kHz simulation, sampled at the frames."""
    fine_dt = 1e-3
    t = np.arange(0, t_frames[-1] + fine_dt, fine_dt)
    idx = np.minimum((t / DT).astype(int), len(roll) - 1)  # zero-order hold of the per-frame command
    cmds = np.zeros((len(t), 4))
    cmds[:, 0] = roll[idx]
    v = model.channel_rate("x", cmds, fine_dt) * WIDTH
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * fine_dt)])
    return np.interp(t_frames, t, x)


def _step_flight(seed: int = 0, jitter_px: float = 2.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = int(6 * FPS)
    t = np.arange(n) * DT
    roll = np.where((t >= 1.0) & (t < 3.0), 0.6, 0.0)
    truth = _fine_response(_model(), roll, t)
    rng = np.random.default_rng(seed)
    z = truth + rng.normal(0, jitter_px, n)
    return t, roll, np.column_stack([truth, z])


def _run(model: VehicleModel | None, roll: np.ndarray, z: np.ndarray) -> np.ndarray:
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, model)
    out = [est.start(Similarity(0, 0, z[0], 0), np.array([roll[0], 0, 0, 0])).tx_px]
    for k in range(1, len(z)):
        est.predict(DT)
        out.append(est.update(Similarity(0, 0, z[k], 0), np.array([roll[k], 0, 0, 0]), DT).tx_px)
    return np.array(out)


def test_kalman_with_input_follows_a_commanded_step_without_lag() -> None:
    t, roll, data = _step_flight()
    truth, z = data[:, 0], data[:, 1]
    with_input = _run(_model(), roll, z)
    without = _run(None, roll, z)
    err_in = np.sqrt(np.mean((with_input - truth) ** 2))
    err_free = np.sqrt(np.mean((without - truth) ** 2))
    # The commanded filter tracks the truth to within the jitter; the
    # no-input filter lags behind the commanded motion.
    assert err_in < 1.5
    assert err_free > 2.0 * err_in
    # Lag by cross-correlation of the velocities: ~0 frames with input, > 1 without.
    def lag(sig: np.ndarray) -> int:
        a, b = np.diff(truth), np.diff(sig)
        cc = [np.dot(a[: len(a) - s], b[s:]) for s in range(0, 15)]
        return int(np.argmax(cc))
    assert lag(with_input) <= 1
    assert lag(without) >= 1


def test_wrong_model_falls_back_to_the_no_input_filter() -> None:
    t, roll, data = _step_flight()
    truth, z = data[:, 0], data[:, 1]
    wrong = _model(kp=-0.25)  # wrong sign
    est_out = _run(wrong, roll, z)
    free = _run(None, roll, z)
    err_wrong = np.sqrt(np.mean((est_out - truth) ** 2))
    err_free = np.sqrt(np.mean((free - truth) ** 2))
    assert err_wrong < 1.5 * err_free

    est = IntentionEstimator(FilterConfig(), WIDTH, DT, wrong)
    est.start(Similarity(0, 0, z[0], 0), np.zeros(4))
    for k in range(1, len(z)):
        est.predict(DT)
        est.update(Similarity(0, 0, z[k], 0), np.array([roll[k], 0, 0, 0]), DT)
    assert est.frames_dropped["x"] > 0 and est.first_drop_frame["x"] is not None


def test_no_fallback_when_model_is_right() -> None:
    t, roll, data = _step_flight()
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _model())
    est.start(Similarity(0, 0, data[0, 1], 0), np.zeros(4))
    for k in range(1, len(t)):
        est.predict(DT)
        est.update(Similarity(0, 0, data[k, 1], 0), np.array([roll[k], 0, 0, 0]), DT)
    assert est.weight["x"] > 0.9 and est.frames_dropped["x"] == 0


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.1, 0.2])
def test_control_model_matches_open_loop_fopdt(delay_s: float) -> None:
    fo = Fopdt(2.0, 0.3, delay_s)
    a, g0, g1, d = fo.discretise(DT)
    m = control_model(DT, [InputDynamics(a, g0, g1, d)], drift=1e-3, model_noise=1e-3, jitter=1.0)
    u = np.zeros(60)
    u[5:30] = 1.0
    x = np.zeros(m.F.shape[0])
    v_state = []
    for k in range(1, 60):
        x = m.F @ x + m.B @ np.array([u[k - 1]])
        v_state.append(x[2])
    np.testing.assert_allclose(v_state, fo.simulate(u, DT)[1:], atol=1e-12)


def test_fopdt_discretisation_is_exact_for_a_step() -> None:
    fo = Fopdt(1.5, 0.4, 0.1)
    u = np.ones(100)
    v = fo.simulate(u, DT)
    t = np.arange(100) * DT
    expected = np.where(t > 0.1, 1.5 * (1 - np.exp(-(t - 0.1) / 0.4)), 0.0)
    np.testing.assert_allclose(v, expected, atol=1e-9)


@pytest.mark.parametrize("kind", ["free", "control"])
def test_streaming_filter_matches_whole_array_reference(kind: str) -> None:
    rng = np.random.default_rng(3)
    n = 90
    z = np.cumsum(rng.normal(0, 1, n))
    u = rng.uniform(-1, 1, (n, 1))
    dt = np.full(n, DT)
    dt[40:] = 1 / 25  # variable frame rate
    valid = np.ones(n, bool)
    valid[[10, 11, 50]] = False
    fo = Fopdt(1.0, 0.3, 0.07)

    def model_at(step: float):  # noqa: ANN202
        if kind == "free":
            return free_model(step, 3.0, 1.5)
        # The delay line keeps its nominal length when the interval changes.
        d = fo.discretise(DT)[3]
        theta = min(max(0.0, fo.td_s - d * step), step * (1 - 1e-9))
        a = math.exp(-step / fo.tp_s)
        e = math.exp(-(step - theta) / fo.tp_s)
        g0, g1 = fo.kp * (1 - e), fo.kp * (e - a)
        return control_model(step, [InputDynamics(a, g0, g1, d)], 0.5, 0.5, 1.5)

    ref, innov = run_filter(model_at, z, u if kind == "control" else np.zeros((n, 0)), dt, valid, 1.5)
    f = ChannelFilter(model_at, 1.5, DT)
    out = [f.start(z[0])]
    for k in range(1, n):
        f.predict(dt[k], u[k - 1] if kind == "control" else np.zeros(0))
        if valid[k]:
            f.update(z[k])
        out.append(f.value())
    np.testing.assert_allclose(out, ref, atol=1e-9)


def test_constant_path_stays_constant() -> None:
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _model())
    p = Similarity(0.01, 0.02, 5.0, -3.0)
    est.start(p, np.zeros(4))
    for _ in range(50):
        est.predict(DT)
        out = est.update(p, np.zeros(4), DT)
    assert math.isclose(out.tx_px, 5.0, abs_tol=1e-9) and math.isclose(out.angle_rad, 0.01, abs_tol=1e-12)
