"""The look-ahead smoother: the Rauch-Tung-Striebel equations of the causal filter's model, fixed lag and fixed interval."""

from __future__ import annotations

import numpy as np
import pytest

from stabcli.intention.kalman import ChannelFilter
from stabcli.intention.lookahead import ALL, History, blended_path, smoothed_positions
from stabcli.intention.state_space import free_model

DT = 1 / 30


def _run(z: np.ndarray, valid: np.ndarray | None = None, cut: int | None = None,
         moves: np.ndarray | None = None) -> History:
    """The no-input constant-velocity filter over ``z``, keeping its history (a restart at ``cut``;
    ``moves[k]``: a known shift of frame k's prediction, before its update)."""
    history = History()
    f = ChannelFilter(lambda dt: free_model(dt, accel=3.0, jitter=0.5), 0.5, DT, history=history)
    f.start(float(z[0]))
    for k in range(1, len(z)):
        if k == cut:
            f = ChannelFilter(lambda dt: free_model(dt, accel=3.0, jitter=0.5), 0.5, DT, history=history)
            f.start(float(z[k]))
            continue
        f.predict(DT, np.zeros(0))
        if moves is not None:
            f.shift(float(moves[k]))
        if valid is None or valid[k]:
            f.update(float(z[k]))
    return history


def _reference_rts(z: np.ndarray, valid: np.ndarray | None = None, moves: np.ndarray | None = None) -> np.ndarray:
    """A textbook Kalman filter and RTS smoother of the same model, whole arrays, written out here
    (``moves``: a known input of each step, on the position)."""
    m = free_model(DT, accel=3.0, jitter=0.5)
    F, Q, H, R = m.F, m.Q, m.H, m.R
    n = len(z)
    x = np.array([z[0], 0.0])
    P = np.eye(2) * 0.5**2 * 1e-2
    P[0, 0] = R[0, 0]
    xf, Pf, xp, Pp = [x], [P], [None], [None]
    for k in range(1, n):
        x_p, P_p = F @ x + np.array([0.0 if moves is None else moves[k], 0.0]), F @ P @ F.T + Q
        x, P = x_p, P_p
        if valid is None or valid[k]:
            S = float((H @ P @ H.T + R)[0, 0])
            K = (P @ H.T / S).reshape(-1)
            x = x + K * (z[k] - float((H @ x)[0]))
            IKH = np.eye(2) - np.outer(K, H)
            P = IKH @ P @ IKH.T + np.outer(K, K) * R[0, 0]
        xf.append(x), Pf.append(P), xp.append(x_p), Pp.append(P_p)
    xs = [None] * n
    xs[-1] = xf[-1]
    for k in range(n - 2, -1, -1):
        G = Pf[k] @ F.T @ np.linalg.inv(Pp[k + 1])
        xs[k] = xf[k] + G @ (xs[k + 1] - xp[k + 1])
    return np.array([float((H @ v)[0]) for v in xs])


def _walk(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(0, 0.3, n)) + rng.normal(0, 0.5, n)


@pytest.mark.parametrize("with_gaps", [False, True])
def test_fixed_interval_equals_a_textbook_rts_smoother(with_gaps: bool) -> None:
    z = _walk(120)
    valid = np.ones(120, dtype=bool)
    if with_gaps:
        valid[[10, 11, 50, 90]] = False
    h = _run(z, valid if with_gaps else None)
    got = smoothed_positions(h, h.H, ALL)
    np.testing.assert_allclose(got, _reference_rts(z, valid if with_gaps else None), rtol=0, atol=1e-9)


def test_a_known_move_of_the_prediction_is_an_input_not_a_measurement() -> None:
    """The commanded motion turned into frame 0's axes is a shift between predict and update: a
    known input of the step. The smoother must equal the textbook one with that input (taken for
    an innovation, it was carried back to the frames before it: look-ahead with commands was worse
    than the causal filter on the bench flights)."""
    z = _walk(120, seed=6)
    moves = np.zeros(120)
    moves[40:80] = 0.4  # a steady sideways motion leaking into this axis
    z = z + np.cumsum(moves)
    h = _run(z, moves=moves)
    np.testing.assert_allclose(smoothed_positions(h, h.H, ALL), _reference_rts(z, moves=moves), rtol=0, atol=1e-9)
    # The causal filter is not changed by it.
    np.testing.assert_allclose(smoothed_positions(h, h.H, 0), [float((h.H @ x)[0]) for x in h.x_f], atol=0)


def test_a_lag_as_long_as_the_video_is_the_fixed_interval_smoother() -> None:
    z = _walk(80, seed=1)
    h = _run(z)
    np.testing.assert_allclose(smoothed_positions(h, h.H, 79), smoothed_positions(h, h.H, ALL), atol=1e-9)
    np.testing.assert_allclose(smoothed_positions(h, h.H, 0), [float((h.H @ x)[0]) for x in h.x_f], atol=0)


def test_frame_k_depends_only_on_frames_up_to_k_plus_the_lag() -> None:
    """Causality of the look-ahead: changing frames after k + L changes nothing up to k."""
    z = _walk(100, seed=2)
    lag = 12
    base = smoothed_positions(_run(z), _run(z).H, lag)
    for k in (10, 40, 80):
        later = z.copy()
        later[k + lag + 1:] += np.linspace(5.0, 20.0, len(later) - k - lag - 1)
        h = _run(later)
        moved = smoothed_positions(h, h.H, lag)
        np.testing.assert_array_equal(moved[: k + 1], base[: k + 1])
        assert not np.allclose(moved[k + 1:], base[k + 1:])


def test_the_look_ahead_lowers_the_error_against_the_true_path() -> None:
    rng = np.random.default_rng(3)
    true = np.cumsum(np.cumsum(rng.normal(0, 0.02, 600)))  # a smooth path
    z = true + rng.normal(0, 0.5, 600)
    h = _run(z)
    err = {lag: float(np.sqrt(np.mean((smoothed_positions(h, h.H, lag) - true)[50:-50] ** 2)))
           for lag in (0, 5, 15, ALL)}
    assert err[5] < err[0] and err[15] < err[5] and err[ALL] <= err[15] + 1e-9


def test_nothing_is_smoothed_across_a_cut() -> None:
    z = _walk(60, seed=4)
    z[30:] += 100.0  # a new shot
    h = _run(z, cut=30)
    assert h.starts == [0, 30] and len(h) == 60
    whole = smoothed_positions(h, h.H, ALL)
    before = _run(z[:30])
    np.testing.assert_allclose(whole[:30], smoothed_positions(before, before.H, ALL), atol=1e-9)


def test_the_blend_uses_the_weight_the_look_ahead_sees() -> None:
    z = _walk(40, seed=5)
    free, model = _run(z), _run(z + 1.0)
    weights = [{"x": 1.0}] * 20 + [{"x": 0.0}] * 20  # the model is dropped at frame 20
    histories = {("free", "x"): free, ("model", "x"): model}
    out = blended_path(histories, weights, ("x",), 5)[:, 0]
    f, m = smoothed_positions(free, free.H, 5), smoothed_positions(model, model.H, 5)
    np.testing.assert_allclose(out[:15], m[:15])
    np.testing.assert_allclose(out[15:], f[15:])
