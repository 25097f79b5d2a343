"""Kalman motion intention: model with input vs without, streaming vs reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stabcli.config import FilterConfig
from stabcli.errors import ModelError
from stabcli.geometry import Similarity
from stabcli.intention.kalman import ChannelFilter, IntentionEstimator
from stabcli.intention.state_space import (
    MAX_DELAY_FRAMES,
    DelayedInputs,
    InputDynamics,
    StateModel,
    control_model,
    free_model,
    measurement_noise,
    run_filter,
)
from stabcli.intention.vehicle import ChannelModel, Fopdt, InputModel, VehicleModel, saturation_mlp

FPS = 30.0
DT = 1 / FPS
WIDTH = 640


def _model(kp: float = 0.25, tp: float = 0.3, td: float = 0.1) -> VehicleModel:
    return VehicleModel(channels={"x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.8), Fopdt(kp, tp, td)),))})


def _scale_model(*fopdts: Fopdt) -> VehicleModel:
    """A model of the scale channel (unit 1: no frame-width factor) driven by pitch."""
    inputs = tuple(InputModel("pitch", saturation_mlp(0.8), fo) for fo in fopdts)
    return VehicleModel(channels={"scale": ChannelModel("scale", inputs)})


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
    _, roll, data = _step_flight()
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
        cc = [np.dot(a[: len(a) - s], b[s:]) for s in range(15)]
        return int(np.argmax(cc))
    assert lag(with_input) <= 1
    assert lag(without) >= 1


def test_wrong_model_falls_back_to_the_no_input_filter() -> None:
    _, roll, data = _step_flight()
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
    assert est.fallback["x"].frames_dropped > 0 and est.fallback["x"].first_drop_frame is not None


def test_no_fallback_when_model_is_right() -> None:
    t, roll, data = _step_flight()
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _model())
    est.start(Similarity(0, 0, data[0, 1], 0), np.zeros(4))
    for k in range(1, len(t)):
        est.predict(DT)
        est.update(Similarity(0, 0, data[k, 1], 0), np.array([roll[k], 0, 0, 0]), DT)
    assert est.fallback["x"].weight > 0.9 and est.fallback["x"].frames_dropped == 0


@pytest.mark.parametrize(("delay_s", "n"), [(0.0, 60), (0.05, 60), (0.1, 60), (0.2, 60), (10.0, 400)])
def test_control_model_matches_open_loop_fopdt(delay_s: float, n: int) -> None:
    fo = Fopdt(2.0, 0.3, delay_s)
    a, g0, g1, d = fo.discretise(DT)
    m = control_model(DT, [InputDynamics(a, g0, g1, d)], drift=1e-3, model_noise=1e-3, jitter=1.0)
    assert m.F.shape == (4, 4) and m.B.shape == (4, 1) and m.delays == (d,)  # no delay-line states
    held = DelayedInputs(m.delays)
    u = np.zeros(n)
    u[5:30] = 1.0
    x = np.zeros(m.F.shape[0])
    v_state = []
    for k in range(1, n):
        x = m.F @ x + m.B @ held.push(np.array([u[k - 1]]))[0]
        v_state.append(x[2])
    np.testing.assert_allclose(v_state, fo.simulate(u, DT)[1:], atol=1e-12)
    assert np.ptp(v_state) > 1.0  # the response is inside the window


def _delay_line_model(dt_s: float, inputs: list[InputDynamics], drift: float, model_noise: float,
                      jitter: float) -> StateModel:
    """The former representation: each input's dead time as a line of ``d + 1`` states
    ``[p, b, v_1, L_1[0..d_1], ...]`` (``L_i[j]`` holds ``u_{i, k-2-j}`` at step ``k - 1``)."""
    n = 2 + sum(2 + inp.delay for inp in inputs)
    F, B, Q = np.zeros((n, n)), np.zeros((n, len(inputs))), np.zeros((n, n))
    F[0, 0] = F[1, 1] = 1.0
    Q[1, 1] = drift**2 * dt_s
    pos = 2
    for i, inp in enumerate(inputs):
        iv, line, length = pos, pos + 1, inp.delay + 1
        F[iv, iv] = inp.a
        if inp.delay == 0:
            B[iv, i] += inp.g0
        else:
            F[iv, line + inp.delay - 1] += inp.g0
        F[iv, line + inp.delay] += inp.g1
        F[0, :] += 0.5 * dt_s * F[iv, :]
        B[0, :] += 0.5 * dt_s * B[iv, :]
        F[0, iv] += 0.5 * dt_s
        B[line, i] = 1.0
        for j in range(1, length):
            F[line + j, line + j - 1] = 1.0
        Q[iv, iv] = model_noise**2 * dt_s
        pos += 1 + length
    H = np.zeros((1, n))
    H[0, :2] = 1.0
    return StateModel(F=F, B=B, H=H, Q=Q, R=measurement_noise(jitter, dt_s))


def test_delayed_inputs_equal_the_former_delay_line_states() -> None:
    """The ring buffer of delayed inputs (with the inputs before the first frame unknown, see
    ``step_noise``) is the former filter exactly, whose dead time was a line of ``d + 1``
    states per input, all starting with the initial variance: the production streaming filter
    and the whole-array reference against a Kalman filter of that augmented state, with two
    inputs (7 frames and no dead time), missing measurements and a variable frame rate."""
    from filterpy.kalman import predict, update

    rng = np.random.default_rng(11)
    n, j = 120, 1.5
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _scale_model(Fopdt(1.0, 0.3, 0.25), Fopdt(-0.5, 0.2, 0.0)))
    assert [d.delay for d in est._dynamics("scale", DT)] == [7, 0]
    z = np.cumsum(rng.normal(0, 1, n))
    u = rng.uniform(-1, 1, (n, 2))
    dt = np.full(n, DT)
    dt[60:] = 1 / 25
    valid = np.ones(n, bool)
    valid[[3, 20, 21, 70]] = False

    def new_at(step: float) -> StateModel:
        return control_model(step, est._dynamics("scale", step), 0.5, 0.5, j)

    got, _ = run_filter(new_at, z, u, dt, valid, j)
    f = ChannelFilter(new_at, j, DT)
    assert f.kf.x.shape[0] == 6  # p, b and (v, s) per input
    streamed = [f.start(z[0])]
    for k in range(1, n):
        f.predict(dt[k], u[k - 1])
        if valid[k]:
            f.update(z[k])
        streamed.append(f.value())

    x = np.zeros(_delay_line_model(DT, est._dynamics("scale", DT), 0.5, 0.5, j).F.shape[0])
    assert x.shape[0] == 2 + (2 + 7) + (2 + 0)
    x[0] = z[0]
    P = np.eye(x.shape[0]) * j**2 * 1e-2
    P[0, 0] = _delay_line_model(DT, est._dynamics("scale", DT), 0.5, 0.5, j).R[0, 0]  # one measurement's variance
    want = [z[0]]
    for k in range(1, n):
        old = _delay_line_model(dt[k], est._dynamics("scale", dt[k]), 0.5, 0.5, j)
        x, P = predict(x, P, old.F, old.Q, u=u[k - 1], B=old.B)
        if valid[k]:
            x, P = update(x, P, z[k], old.R, old.H)
        want.append(float((old.H @ x)[0]))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(streamed, want, rtol=0, atol=1e-9)


def test_delayed_inputs_ring_buffer() -> None:
    held = DelayedInputs((0, 2))
    out = [held.push(np.array([k + 1.0, 10.0 * (k + 1)])) for k in range(5)]
    # input 0, no dead time: u_{k-1}; input 1, 2 frames: u_{k-3}, unknown (0) before the first frame
    assert [w.tolist() for w, _ in out] == [[1, 0], [2, 0], [3, 10], [4, 20], [5, 30]]
    assert [b.tolist() for _, b in out] == [[False, True], [False, True], [False, False], [False, False],
                                            [False, False]]
    with pytest.raises(ValueError, match="delays must be in"):
        DelayedInputs((MAX_DELAY_FRAMES + 1,))


def test_implausible_frame_rate_for_the_dead_time_is_a_model_error() -> None:
    """10 s of dead time at a (bogus) 1 MHz frame rate would be 10 million frames of delay."""
    with pytest.raises(ModelError, match=r"channels\.scale input pitch: td_s = 10 s is 10000000 frames"):
        IntentionEstimator(FilterConfig(), WIDTH, 1e-6, _scale_model(Fopdt(0.3, 0.3, 10.0)))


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
    # The production matrices: the estimator's per-interval FOPDT discretisation
    # (the "scale" channel has unit 1, so the numbers stay O(1)).
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _scale_model(Fopdt(1.0, 0.3, 0.07)))

    def model_at(step: float) -> StateModel:
        if kind == "free":
            return free_model(step, 3.0, 1.5)
        return control_model(step, est._dynamics("scale", step), 0.5, 0.5, 1.5)

    ref, _ = run_filter(model_at, z, u if kind == "control" else np.zeros((n, 0)), dt, valid, 1.5)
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


@pytest.mark.parametrize(("td_s", "dt_s"), [(0.1, DT), (0.07, DT), (0.0, 0.05), (0.23, 1 / 60)])
def test_discretise_with_the_fractional_delay_given(td_s: float, dt_s: float) -> None:
    """``Fopdt.discretise(dt, theta_s)``: given the default part of the dead time within the frame it
    is the default discretisation exactly; given another, the recursion of that fractional delay,
    with the steady-state gain ``kp`` and all of it in ``g0`` at ``theta_s = 0``."""
    fo = Fopdt(0.4, 0.25, td_s)
    a, g0, g1, d = fo.discretise(dt_s)
    assert fo.discretise(dt_s, max(0.0, td_s - d * dt_s)) == (a, g0, g1, d)
    for theta in (0.0, 0.3 * dt_s, 0.9 * dt_s):
        a_t, g0_t, g1_t, d_t = fo.discretise(dt_s, theta)
        assert a_t == a and d_t == d
        assert g0_t + g1_t == pytest.approx(0.4 * (1 - a), rel=1e-12)
        assert g0_t == pytest.approx(0.4 * (1 - math.exp(-(dt_s - theta) / 0.25)), rel=1e-12)
    assert fo.discretise(dt_s, 0.0)[2] == pytest.approx(0.0, abs=1e-15)


@pytest.mark.parametrize(("channel", "unit"), [("scale", 1.0), ("x", float(WIDTH))])
def test_dynamics_at_the_nominal_interval_is_the_exact_discretisation(channel: str, unit: float) -> None:
    """``_dynamics`` at the nominal interval: ``Fopdt.discretise`` in channel units per input."""
    fast, slow = Fopdt(0.25, 0.3, 0.1), Fopdt(-0.1, 0.8, 0.0)
    inputs = (InputModel("roll", saturation_mlp(0.8), fast), InputModel("yaw", saturation_mlp(0.8), slow))
    model = VehicleModel(channels={channel: ChannelModel(channel, inputs)})
    got = IntentionEstimator(FilterConfig(), WIDTH, DT, model)._dynamics(channel, DT)
    assert len(got) == 2
    for dyn, fo in zip(got, (fast, slow), strict=True):
        a, g0, g1, d = fo.discretise(DT)
        assert dyn.delay == d
        np.testing.assert_allclose([dyn.a, dyn.g0, dyn.g1], [a, g0 * unit, g1 * unit], rtol=1e-12, atol=0)
    # Whole frames of delay: 0.1 s at 30 fps is 3 frames (no fractional part), 0 s none.
    assert [dyn.delay for dyn in got] == [3, 0]
    assert got[0].g1 == pytest.approx(0.0, abs=1e-9 * unit)


@pytest.mark.parametrize(
    ("fps", "td_s", "td_eff"),
    [
        # The dead time fits the nominal-length delay line at the actual interval: exact.
        (25.0, 0.05, 0.05),
        (30.0, 0.05, 0.05),
        (40.0, 0.07, 0.07),
        (28.0, 0.0, 0.0),
        # It does not (2 whole frames at 30 fps): clipped to the line, [2 dt, 3 dt].
        (20.0, 0.07, 0.10),
        (60.0, 0.07, 0.05),
    ],
)
def test_dynamics_at_another_interval_keeps_the_exact_step_response(fps: float, td_s: float, td_eff: float) -> None:
    """Variable frame rate: the delay line keeps its nominal length, the remainder of
    the dead time is taken at the actual interval (clipped to ``[0, dt)``), so the
    filter's velocity state is the continuous FOPDT response with that dead time, sampled."""
    kp, tp = 0.4, 0.25
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _scale_model(Fopdt(kp, tp, td_s)))
    dt = 1.0 / fps
    (dyn,) = est._dynamics("scale", dt)
    assert dyn.delay == Fopdt(kp, tp, td_s).discretise(DT)[3]  # nominal length
    assert dyn.g0 >= 0 and dyn.g1 >= 0
    assert dyn.g0 + dyn.g1 == pytest.approx(kp * (1 - dyn.a), rel=1e-12)  # steady-state gain kp
    m = control_model(dt, [dyn], drift=1e-3, model_noise=1e-3, jitter=1.0)
    held = DelayedInputs(m.delays)
    n, on, off = 40, 4, 20
    u = np.zeros(n)
    u[on:off] = 1.0  # held from t = on * dt to off * dt
    x = np.zeros(m.F.shape[0])
    v = [0.0]
    for k in range(1, n):
        x = m.F @ x + m.B @ held.push(np.array([u[k - 1]]))[0]
        v.append(x[2])
    t = np.arange(n) * dt

    def step(t0: float) -> np.ndarray:
        tau = t - t0 - td_eff
        return np.where(tau > 0, kp * (1.0 - np.exp(-np.maximum(tau, 0.0) / tp)), 0.0)

    np.testing.assert_allclose(v, step(on * dt) - step(off * dt), atol=1e-9)
    # The pose state integrates the velocity by the trapezoid rule.
    assert x[0] == pytest.approx(float(np.sum(0.5 * (np.asarray(v[1:]) + np.asarray(v[:-1])) * dt)), abs=1e-12)


def test_estimator_channel_matches_whole_array_reference_of_its_own_matrices() -> None:
    """The streaming estimator (no fallback blending) is the reference filter run on the
    matrices the production code builds: ``control_model`` of ``_dynamics``, with the
    configured noise levels and the static nonlinearity applied to the held command."""
    rng = np.random.default_rng(7)
    n = 90
    cfg = FilterConfig(fallback=False)
    static = saturation_mlp(0.8)
    est = IntentionEstimator(cfg, WIDTH, DT, _scale_model(Fopdt(0.5, 0.3, 0.07)))
    z = np.cumsum(rng.normal(0, 0.01, n))
    pitch = np.clip(np.cumsum(rng.normal(0, 0.2, n)), -1, 1)
    dt = np.full(n, DT)
    dt[40:] = 1 / 25
    valid = np.ones(n, bool)
    valid[[10, 11, 50]] = False
    cmd = np.zeros((n, 4))
    cmd[:, 1] = pitch

    out = [est.start(Similarity(0, z[0], 0, 0), cmd[0]).log_scale]
    for k in range(1, n):
        est.predict(float(dt[k]))
        out.append(est.update(Similarity(0, z[k], 0, 0) if valid[k] else None, cmd[k], float(dt[k])).log_scale)

    j = cfg.jitter_log_scale
    ref, _ = run_filter(
        lambda step: control_model(step, est._dynamics("scale", step), cfg.drift_log_scale, cfg.model_log_scale, j),
        z, static(pitch).reshape(-1, 1), dt, valid, j,
    )
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
    assert np.ptp(ref) > 0.05  # the input moved the intended path: not a trivially flat case


def test_a_falling_weight_never_moves_the_output_by_more_than_the_jitter_in_one_frame() -> None:
    """A model that keeps disagreeing is dropped, but the weight's share of each frame's output
    change, ``dw * (model - free)``, stays within the jitter level (issue 10: the weight used to
    drop 0.42 per frame, a 3-6 px step)."""
    cfg = FilterConfig()
    est = IntentionEstimator(cfg, WIDTH, DT, _scale_model(Fopdt(8.0, 0.2, 0.0)))  # far too strong
    cmd = np.zeros(4)
    cmd[1] = 0.8  # pitch drives scale
    est.start(Similarity(), cmd)
    weights, gaps = [1.0], [0.0]
    for _ in range(1, 150):
        est.predict(DT)
        est.update(Similarity(), cmd, DT)  # the camera does not move
        weights.append(est.fallback["scale"].weight)
        gaps.append(est.filters_model["scale"].value() - est.filters_free["scale"].value())
    assert weights[-1] < 0.5 and max(abs(g) for g in gaps) > 10 * cfg.jitter_log_scale  # dropped, far apart
    jumps = np.abs(np.diff(weights)) * np.abs(np.array(gaps[1:]))
    assert np.max(jumps) <= cfg.jitter_log_scale * (1 + 1e-9)


def test_a_scene_cut_keeps_the_fallback_and_starts_its_evidence_over() -> None:
    """``restart``: the filters start again at the new pose; the model's weight, its drop counts and
    both filters' calibration carry over the cut, the evidence starts from 0."""
    est = IntentionEstimator(FilterConfig(), WIDTH, DT, _scale_model(Fopdt(8.0, 0.2, 0.0)))  # far too strong
    cmd = np.zeros(4)
    cmd[1] = 0.8
    est.start(Similarity(), cmd)
    for _ in range(1, 90):
        est.predict(DT)
        est.update(Similarity(), cmd, DT)
    fb = est.fallback["scale"]
    kept = (fb.weight, fb.frames_dropped, fb.first_drop_frame, fb.calibration_model, fb.calibration_free)
    assert fb.weight < 0.5 and fb.evidence > 0.0
    out = est.restart(Similarity(0.0, 0.1, 0.0, 0.0), cmd)
    assert est.fallback["scale"] is fb and fb.evidence == 0.0
    assert (fb.weight, fb.frames_dropped, fb.first_drop_frame, fb.calibration_model, fb.calibration_free) == kept
    assert out.log_scale == pytest.approx(0.1, abs=1e-12)
    est.predict(DT)
    est.update(Similarity(0.0, 0.1, 0.0, 0.0), cmd, DT)
    assert fb.frames_dropped == kept[1] + 1  # the frame count goes on across the cut


def test_evidence_uses_innovations_normalised_by_their_predicted_variance() -> None:
    from stabcli.intention.fallback import evidence_against

    for dof in (math.inf, 4.0):
        assert evidence_against(0.3, 0.04, 0.3, 0.04, dof) == 0.0
        # Twice the error, but the model filter predicted twice the spread: the same normalised
        # innovation; only the likelihood's log-det term (a wider prediction is less sharp) counts.
        assert evidence_against(0.4, 0.16, 0.2, 0.04, dof) == pytest.approx(0.5 * math.log(4.0))
        # The raw squared innovations would have said 4x; the normalised ones say much less.
        assert evidence_against(0.4, 0.16, 0.2, 0.04, dof) < evidence_against(0.4, 0.04, 0.2, 0.04, dof)
    # Gaussian: a larger innovation of the model, same predicted variance, is evidence against it.
    assert evidence_against(0.4, 0.04, 0.2, 0.04, math.inf) == pytest.approx(0.5 * (4.0 - 1.0))


def test_evidence_is_robust_to_outlying_measurements() -> None:
    from stabcli.intention.fallback import EVIDENCE_DOF, evidence_against

    assert EVIDENCE_DOF == 4.0
    # Within about two standard deviations the Student-t ratio is close to the Gaussian one...
    gauss = evidence_against(0.2, 0.01, 0.1, 0.01, math.inf)  # 2 sigma against 1 sigma
    assert 0.6 * gauss < evidence_against(0.2, 0.01, 0.1, 0.01) < gauss
    # ...but one 20-sigma innovation (a moving object) is not worth 200 nats against the model:
    # it counts about as much as ten frames that are two sigma off.
    assert evidence_against(2.0, 0.01, 0.1, 0.01, math.inf) > 190.0
    assert evidence_against(2.0, 0.01, 0.1, 0.01) < 10 * evidence_against(0.2, 0.01, 0.1, 0.01)
    # A model whose every innovation is a few sigma off still loses.
    assert evidence_against(0.3, 0.01, 0.1, 0.01) > 1.0


def _stick_flight(fps: float, seed: int, jitter_px: float = 3.0) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """20 s of held roll steps through :func:`_model` (1 kHz truth), with white jitter of the
    same per-frame RMS at every frame rate (a camera shake is a displacement: its sample RMS
    does not depend on how often it is sampled): dt, roll, the true path, the measured one."""
    dt = 1 / fps
    n = int(20 * fps)
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    levels = rng.choice([-0.6, -0.3, 0.0, 0.0, 0.3, 0.6], 10)
    roll = levels[np.minimum((t / 2.0).astype(int), 9)]
    fine = 1e-3
    t_fine = np.arange(0, t[-1] + fine, fine)
    cmds = np.zeros((len(t_fine), 4))
    cmds[:, 0] = roll[np.minimum((t_fine / dt).astype(int), n - 1)]
    v = _model().channel_rate("x", cmds, fine) * WIDTH
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * fine)])
    truth = np.interp(t, t_fine, x)
    return dt, roll, truth, truth + rng.normal(0, jitter_px, n)


def _share_dropped_on(dt: float, roll: np.ndarray, z: np.ndarray, model: VehicleModel) -> float:
    """The share of the frames on which the fallback dropped ``model`` on the measured path ``z``."""
    est = IntentionEstimator(FilterConfig(), WIDTH, dt, model)
    est.start(Similarity(0, 0, z[0], 0), np.array([roll[0], 0, 0, 0]))
    for k in range(1, len(z)):
        est.predict(dt)
        est.update(Similarity(0, 0, z[k], 0), np.array([roll[k], 0, 0, 0]), dt)
    return est.fallback["x"].frames_dropped / len(z)


def _dropped_share(fps: float, seed: int, model: VehicleModel) -> float:
    dt, roll, _, z = _stick_flight(fps, seed)
    return _share_dropped_on(dt, roll, z, model)


@pytest.mark.parametrize("fps", [10.0, pytest.param(30.0, marks=pytest.mark.slow)])
def test_the_fallback_evidence_is_a_rate_a_right_model_is_kept_at_10_fps(fps: float) -> None:
    """The evidence against the model is per second, not per frame: at 10 fps a 0.3 s window
    holds 3 frames, whose mean log-likelihood ratio crossed the per-frame thresholds by chance
    (a right model was dropped on 14-40 % of the frames of these flights at 10 fps, on none at
    30 fps). A wrong model (sign flipped) is still dropped at both rates."""
    right = [_dropped_share(fps, seed, _model()) for seed in range(4)]
    wrong = [_dropped_share(fps, seed, _model(kp=-0.25)) for seed in range(4)]
    assert max(right) <= 0.05, right
    assert min(wrong) >= 0.6, wrong


def _dropped_share_coloured(fps: float, seed: int, model: VehicleModel, rms_px: float = 5.0,
                            rho: float = 0.5) -> float:
    """:func:`_dropped_share` under coloured shake (AR(1), ``rho`` per frame) of ``rms_px`` per
    frame: about twice the configured jitter (0.004 of the width, 2.6 px)."""
    dt, roll, truth, _ = _stick_flight(fps, seed, jitter_px=0.0)
    rng = np.random.default_rng(1000 + seed)
    w = rng.normal(0.0, rms_px * math.sqrt(1.0 - rho**2), len(truth))
    shake = np.empty(len(truth))
    shake[0] = rng.normal(0.0, rms_px)
    for k in range(1, len(shake)):
        shake[k] = rho * shake[k - 1] + w[k]
    return _share_dropped_on(dt, roll, truth + shake, model)


@pytest.mark.parametrize("fps", [10.0, pytest.param(30.0, marks=pytest.mark.slow)])
def test_the_evidence_compares_calibrated_filters_a_right_model_is_kept_under_strong_shake(
        fps: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """Under shake twice the configured level both filters' predicted variances understate their
    innovations, the no-input filter's more: overconfident, it wins the frames where correlated
    shake follows its constant velocity by a large likelihood. The evidence scales each filter's
    variance by its running mean of e^2/S, so a right model is kept (measured: dropped on 0-11 %
    of the frames, 2-6 % on average, against 13-39 % and 22-28 % without the calibration), and a
    wrong one (sign flipped) is still dropped on most."""
    from stabcli.intention import fallback

    right = [_dropped_share_coloured(fps, seed, _model()) for seed in range(4)]
    wrong = [_dropped_share_coloured(fps, seed, _model(kp=-0.25)) for seed in range(4)]
    assert max(right) <= 0.15 and np.mean(right) <= 0.1, right
    assert min(wrong) >= 0.6, wrong
    monkeypatch.setattr(fallback, "EVIDENCE_CALIBRATION_S", 0.0)  # no calibration
    uncalibrated = [_dropped_share_coloured(fps, seed, _model()) for seed in range(4)]
    assert np.mean(uncalibrated) > 2 * np.mean(right) + 0.05, (uncalibrated, right)


@pytest.mark.parametrize("with_model", [False, True])
def test_the_first_frame_s_shake_is_averaged_out_not_kept_as_an_offset(with_model: bool) -> None:
    """The first measurement is the intention plus that frame's jitter: the filter starts unsure of
    the intended position by one measurement's variance, so over the next frames the offset the first
    frame's shake would leave shrinks from the start: over frames 1-9, 0.35x |z_0| on average (with
    the former start, known to 1 % of R, 0.85x without a model and 0.66x with one)."""
    jitter_px = 3.0
    offsets, firsts = [], []
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        n = int(FPS)
        z = rng.normal(0, jitter_px, n)  # hovering, sticks idle: the intention is 0 throughout
        out = _run(_model() if with_model else None, np.zeros(n), z)
        firsts.append(abs(z[0]))
        offsets.append(abs(float(np.mean(out[1:10]))))
    assert np.mean(offsets) < 0.5 * np.mean(firsts), (np.mean(offsets), np.mean(firsts))


def test_commanded_motion_is_turned_into_the_first_frame_s_axes() -> None:
    """The path is measured in the axes of the first frame, which its roll jitter turns (here by 2
    degrees); the model moves the camera along the level axes. A commanded sideways motion then
    shows partly in y, and the commanded y filter must expect it (the level roll in frame 0's
    axes turns the model's motion) instead of following it late as model error: trusting the
    model, the intended y is 0.16 px RMS off the true y (1.40 px without the turn; the leak
    itself, y's own motion, is 5 px RMS and more)."""
    roll_0 = math.radians(2.0)
    dt, roll, truth_x, _ = _stick_flight(FPS, 4, jitter_px=0.0)
    rng = np.random.default_rng(4)
    n = len(roll)
    along = truth_x  # the commanded motion along the level x axis
    x0 = math.cos(roll_0) * along + rng.normal(0, 1.0, n)
    y0 = math.sin(roll_0) * along + rng.normal(0, 1.0, n)
    angle = roll_0 + rng.normal(0, math.radians(0.3), n)
    model = VehicleModel(channels={
        "x": ChannelModel("x", (InputModel("roll", saturation_mlp(0.8), Fopdt(0.25, 0.3, 0.1)),)),
        "y": ChannelModel("y", (InputModel("altitude", saturation_mlp(0.8), Fopdt(0.2, 0.3, 0.1)),)),
    })
    est = IntentionEstimator(FilterConfig(fallback=False), WIDTH, dt, model,
                             model_noise_factor={"x": 0.1, "y": 0.1})
    first = est.start(Similarity(0.0, 0.0, 0.0, 0.0), np.zeros(4))  # frame 0 is the origin
    ys = [first.ty_px]
    for k in range(1, n):
        est.predict(dt)
        ys.append(est.update(Similarity(angle[k], 0.0, x0[k], y0[k]), np.array([roll[k], 0, 0, 0]), dt).ty_px)
    true_y = math.sin(roll_0) * along
    err = np.asarray(ys) - true_y
    assert float(np.sqrt(np.mean((true_y - np.mean(true_y)) ** 2))) > 5.0  # the leak is there to miss
    assert float(np.sqrt(np.mean(err ** 2))) < 0.5, float(np.sqrt(np.mean(err ** 2)))


def test_no_turn_where_the_model_drives_the_angle() -> None:
    """An acro FPV model rolls the camera on purpose, far from level: the level roll is not the
    axes of its motion there, so its commanded motion is not turned (no shift recorded)."""
    model = VehicleModel(channels={
        "angle": ChannelModel("angle", (InputModel("roll", saturation_mlp(0.8), Fopdt(1.0, 0.1, 0.02)),)),
        "x": ChannelModel("x", (InputModel("yaw", saturation_mlp(0.8), Fopdt(0.25, 0.3, 0.1)),)),
        "y": ChannelModel("y", (InputModel("pitch", saturation_mlp(0.8), Fopdt(0.2, 0.3, 0.1)),)),
    })
    for fpv in (True, False):
        m = model if fpv else VehicleModel(channels={k: v for k, v in model.channels.items() if k != "angle"})
        est = IntentionEstimator(FilterConfig(fallback=False), WIDTH, DT, m, record=True)
        est.start(Similarity(0.0, 0.0, 0.0, 0.0), np.zeros(4))
        for k in range(1, 60):
            est.predict(DT)
            est.update(Similarity(math.radians(3.0), 0.0, 2.0 * k, 0.1 * k), np.array([0.5, 0.3, 0.6, 0.0]), DT)
        assert est.trace is not None
        shifts = [e for events in est.trace.values() for e in events if e[0] == "shift"]
        assert (not shifts) if fpv else shifts


def test_an_uncertain_frame_moves_the_intended_path_less() -> None:
    """Per-frame R: a measurement with a large variance of its own pulls the filter less."""
    from stabcli.intention.kalman import IntentionEstimator

    def after_jump(variance: float) -> float:
        est = IntentionEstimator(FilterConfig(), 640, DT, None)
        est.start(Similarity(), np.zeros(4))
        for _ in range(30):
            est.predict(DT)
            est.update(Similarity(), np.zeros(4), DT)
        est.predict(DT)
        return est.update(Similarity(0, 0, 10.0, 0), np.zeros(4), DT, (0.0, 0.0, variance, 0.0)).tx_px

    sure, unsure = after_jump(0.0), after_jump(100.0)
    assert 0 < unsure < 0.5 * sure
