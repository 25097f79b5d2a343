"""The smoother registry: one interface, honest causality, each method's promise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stabcli.config import CompensationConfig, FilterConfig
from stabcli.errors import ConfigError
from stabcli.geometry import (
    Similarity,
    apply_points,
    image_centre,
    invert_similarity,
    matrix_similarity,
    similarity_matrix,
)
from stabcli.io.models import synthetic_vehicle
from stabcli.smoothers.base import WHOLE_SEQUENCE, Smoother
from stabcli.smoothers.filters import centred_moving_average, control_gate
from stabcli.smoothers.registry import SMOOTHERS, make_smoother
from stabcli.smoothers.subspace import fit_similarity, intended_from_corrections, subspace_from_tracks, track_features
from stabcli.synth.simulate import intended_pose
from stabcli.types import MotionTrack

FPS = 30.0
W, H = 640, 360
NAMES = ["none", "kalman-control", "kalman", "butterworth", "moving-average", "gaussian", "l1-optimal", "subspace"]


def _track(poses: np.ndarray, commands: np.ndarray | None = None, tracks: np.ndarray | None = None,
           valid: np.ndarray | None = None) -> MotionTrack:
    n = poses.shape[0]
    return MotionTrack(
        time_s=np.arange(n) / FPS, poses=poses, valid=np.ones(n, bool) if valid is None else valid,
        commands=commands, width=W, height=H, tracks=tracks,
    )


def _options(name: str) -> dict[str, object]:
    # The synthetic vehicle predicts no motion for zero commands (f(0) = 0).
    return {"model": synthetic_vehicle()} if name == "kalman-control" else {}


def _scene_points(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.column_stack([rng.uniform(20, W - 20, n), rng.uniform(20, H - 20, n)])


def _sinusoid_track(freq_hz: float, n: int = 300) -> MotionTrack:
    t = np.arange(n) / FPS
    poses = np.zeros((n, 4))
    poses[:, 2] = 10.0 * np.sin(2 * np.pi * freq_hz * t)
    return _track(poses)


# --------------------------------------------------------------------------- registry and interface


def test_registry_lists_exactly_the_methods() -> None:
    assert list(SMOOTHERS) == NAMES


@pytest.mark.parametrize("name", NAMES)
def test_every_smoother_keeps_a_constant_path_constant(name: str) -> None:
    n = 90
    const = np.array([0.02, -0.01, 37.5, -12.25])
    poses = np.tile(const, (n, 1))
    static = np.tile(_scene_points(40, np.random.default_rng(1))[None], (n, 1, 1))
    sm = make_smoother(name, **_options(name))
    assert isinstance(sm, Smoother)
    assert sm.name == name
    out = sm.smooth(_track(poses, commands=np.zeros((n, 4)), tracks=static))
    assert out.shape == (n, 4)
    np.testing.assert_allclose(out, poses, rtol=0, atol=1e-9)


def test_attributes_are_stated_honestly() -> None:
    causal = {name: make_smoother(name).causal for name in NAMES}
    assert causal == {
        "none": True, "kalman-control": True, "kalman": True, "butterworth": True,
        "moving-average": False, "gaussian": False, "l1-optimal": False, "subspace": False,
    }
    for name in ("none", "kalman-control", "kalman", "butterworth"):
        assert make_smoother(name).latency_frames == 0
    assert make_smoother("moving-average", window_s=1.0).latency_frames == 15
    assert make_smoother("moving-average", window_s=1.0).latency_at(10.0) == 5
    assert make_smoother("gaussian", sigma_s=0.5).latency_frames == 60
    assert make_smoother("l1-optimal").latency_frames == WHOLE_SEQUENCE
    assert make_smoother("subspace", window=50).latency_frames == 25
    assert make_smoother("kalman-control").needs_commands and not make_smoother("kalman").needs_commands
    assert make_smoother("butterworth", gate=True).needs_commands
    assert make_smoother("subspace").needs_tracks and not make_smoother("gaussian").needs_tracks


def test_make_smoother_rejects_unknown_names_and_options() -> None:
    with pytest.raises(ConfigError, match="unknown smoother"):
        make_smoother("wavelet")
    with pytest.raises(ConfigError, match="butterworth"):
        make_smoother("butterworth", window_s=3.0)
    with pytest.raises(ConfigError):
        make_smoother("gaussian", sigma_s=-1.0)


def test_missing_inputs_are_config_errors() -> None:
    track = _track(np.zeros((20, 4)))
    with pytest.raises(ConfigError, match="commands"):
        make_smoother("kalman-control").smooth(track)
    with pytest.raises(ConfigError, match="tracks"):
        make_smoother("subspace").smooth(track)
    with pytest.raises(ValueError):
        MotionTrack(np.arange(5.0), np.zeros((4, 4)), np.ones(5, bool), None, W, H)


def test_none_keeps_a_step_a_step() -> None:
    poses = np.zeros((60, 4))
    poses[30:, 2] = 25.0
    out = make_smoother("none").smooth(_track(poses))
    np.testing.assert_array_equal(out, poses)


# --------------------------------------------------------------------------- causality


def _sees_future(sm: Smoother, k: int = 100) -> bool:
    rng = np.random.default_rng(2)
    a = rng.normal(0, 3, (200, 4))
    b = a.copy()
    b[k + 1:] += rng.normal(0, 10, (200 - k - 1, 4))
    return not np.array_equal(sm.smooth(_track(a))[: k + 1], sm.smooth(_track(b))[: k + 1])


def test_butterworth_is_causal_and_a_low_pass() -> None:
    sm = make_smoother("butterworth", cutoff_hz=1.0)
    assert not _sees_future(sm)
    fast = _sinusoid_track(6.0)
    out = sm.smooth(fast)
    assert np.ptp(out[90:, 2]) < np.ptp(fast.poses[90:, 2]) / 10.0
    slow = _sinusoid_track(0.1, n=900)
    out = sm.smooth(slow)
    assert np.ptp(out[300:, 2]) > 0.95 * np.ptp(slow.poses[300:, 2])


def test_kalman_filters_are_causal() -> None:
    # Given its noise levels: with --noise auto they are measured on the whole track (like the
    # fitted crop), and the filter that uses them is causal.
    assert not _sees_future(make_smoother("kalman"))
    assert not _sees_future(make_smoother("kalman", config=FilterConfig(noise="fixed")))
    # --noise auto: the measured levels do see the whole track.
    assert _sees_future(make_smoother("kalman", config=FilterConfig(noise="auto")))


@pytest.mark.parametrize("name", ["moving-average", "gaussian"])
def test_offline_filters_see_the_future_and_smooth_noise(name: str) -> None:
    sm = make_smoother(name)
    assert _sees_future(sm)
    rng = np.random.default_rng(3)
    noise = rng.normal(0, 2.0, (300, 4))
    out = sm.smooth(_track(noise))
    assert np.std(out[30:-30]) < 0.4 * np.std(noise)


def test_moving_average_keeps_a_ramp_and_shrinks_at_the_ends() -> None:
    ramp = np.column_stack([np.linspace(0, 5, 50), np.linspace(-3, 3, 50)])
    np.testing.assert_allclose(centred_moving_average(ramp, 7), ramp, atol=1e-12)
    x = np.array([0.0, 3.0, 0.0, 0.0, 0.0])
    y = centred_moving_average(x, 2)
    assert y[0] == 0.0 and y[1] == pytest.approx(1.0) and y[2] == pytest.approx(0.6)


# --------------------------------------------------------------------------- control gate


def test_control_gate_has_hysteresis_and_hold() -> None:
    n = 120
    t = np.arange(n) / FPS
    cmd = np.zeros((n, 4))
    cmd[10:40, 0] = 0.5   # roll on
    cmd[40:45, 0] = 0.07  # between the thresholds: stays on
    cmd[60:70, 0] = 0.08  # never above "on": stays off
    g = control_gate(cmd, t, ("roll", "yaw"), 0.1, 0.05, hold_s=0.21)
    assert not g[:10].any() and g[10:45].all()
    # Off only once below "off" for longer than the hold time.
    assert g[45:51].all() and not g[51:].any()
    assert not control_gate(cmd, t, ()).any()


def test_gated_butterworth_follows_commanded_motion() -> None:
    n = 180
    t = np.arange(n) / FPS
    cmd = np.zeros((n, 4))
    cmd[60:120, 0] = 0.6
    poses = np.zeros((n, 4))
    poses[:, 2] = np.where(t > 2.0, 200.0 * (t - 2.0), 0.0) + np.random.default_rng(4).normal(0, 1, n)
    track = _track(poses, commands=cmd)
    gated = make_smoother("butterworth", gate=True).smooth(track)
    plain = make_smoother("butterworth").smooth(track)
    np.testing.assert_array_equal(gated[60:120, 2], poses[60:120, 2])
    # The angle has no command: always filtered.
    np.testing.assert_array_equal(gated[:, 0], plain[:, 0])
    # Where the gate is closed, the output is continuous with the measured value.
    assert abs(gated[60 + 60 + 20, 2] - poses[140, 2]) < 50


# --------------------------------------------------------------------------- L1-optimal


def test_l1_optimal_respects_the_crop_budget_and_is_piecewise_linear() -> None:
    n = 300
    rng = np.random.default_rng(5)
    t = np.arange(n) / FPS
    poses = np.column_stack([
        0.005 * rng.normal(size=n),
        0.004 * rng.normal(size=n),
        40.0 * t + rng.normal(0, 4.0, n),
        np.cumsum(rng.normal(0, 1.0, n)) + rng.normal(0, 3.0, n),
    ])
    sm = make_smoother("l1-optimal", compensation=CompensationConfig(margin=0.03))
    out = sm.smooth(_track(poses))
    bound = sm.bounds(W, H)  # type: ignore[attr-defined]
    assert np.all(np.max(np.abs(poses - out), axis=0) <= bound + 1e-6)
    # Straight in the middle; the L1 optimum bends (parabolic segments, third
    # difference 0) near the free ends, where it uses the budget to cut the
    # total variation.
    d2 = np.abs(np.diff(out[:, 2], 2))
    d3 = np.abs(np.diff(out[:, 2], 3))
    assert np.mean(d2 < 1e-6 * bound[2]) > 0.6
    assert np.all(d2[100:200] < 1e-6 * bound[2])
    assert np.mean(d3 < 1e-6 * bound[2]) > 0.95
    # Much smoother than the measured path.
    def roughness(p: np.ndarray) -> np.ndarray:
        return np.asarray(np.sum(np.abs(np.diff(p, 2, axis=0)), axis=0))

    assert np.all(roughness(out) < 0.05 * roughness(poses))


def test_l1_optimal_budget_shrinks_the_bounds() -> None:
    sm = make_smoother("l1-optimal", budget=0.6)
    full = make_smoother("l1-optimal")
    np.testing.assert_allclose(sm.bounds(W, H), 0.6 * full.bounds(W, H))  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- Kalman with commands


def test_kalman_control_beats_the_filters_without_commands_on_a_commanded_step() -> None:
    n = int(6 * FPS)
    t = np.arange(n) / FPS
    cmd = np.zeros((n, 4))
    cmd[(t >= 1.0) & (t < 3.0), 0] = 0.6   # roll: x
    cmd[(t >= 2.5) & (t < 4.0), 1] = 0.5   # pitch: scale
    model = synthetic_vehicle()
    truth = intended_pose(t, cmd, t, W, model)
    rng = np.random.default_rng(6)
    noise = np.column_stack([rng.normal(0, 0.005, n), rng.normal(0, 0.003, n),
                             rng.normal(0, 2.0, n), rng.normal(0, 2.0, n)])
    track = _track(truth + noise, commands=cmd)

    def rmse(name: str, **opts: object) -> float:
        out = make_smoother(name, **opts).smooth(track)
        return float(np.sqrt(np.mean((out[:, 2:] - truth[:, 2:]) ** 2)))

    with_cmds = rmse("kalman-control", model=model)
    assert with_cmds < rmse("kalman")
    assert with_cmds < rmse("butterworth")
    assert with_cmds < 2.0


def test_kalman_skips_invalid_frames() -> None:
    n = 60
    poses = np.zeros((n, 4))
    valid = np.ones(n, bool)
    poses[30, 2] = 500.0  # a wild substitute pose
    valid[30] = False
    out = make_smoother("kalman").smooth(_track(poses, valid=valid))
    assert np.max(np.abs(out)) < 1e-9


# --------------------------------------------------------------------------- subspace


def _pose_matrix(pose: np.ndarray) -> np.ndarray:
    return similarity_matrix(Similarity.from_array(pose), image_centre(W, H))


def _synthetic_tracks(
    n: int = 150, n_pts: int = 60, seed: int = 7
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points on a plane seen by a camera on a smooth path N times jitter J.

    Returns tracks (n, n_pts, 2), N and J (n, 4 each; the camera N_k J_k maps
    frame k to the world) and the world points (n_pts, 2).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    smooth = np.column_stack([0.05 * np.sin(0.6 * t), 0.02 * np.sin(0.4 * t), 30.0 * np.sin(0.5 * t), 15.0 * t])
    jitter = np.column_stack([rng.normal(0, 0.004, n), rng.normal(0, 0.003, n),
                              rng.normal(0, 3.0, n), rng.normal(0, 3.0, n)])
    world = _scene_points(n_pts, rng)
    tracks = np.empty((n, n_pts, 2))
    for k in range(n):
        m = _pose_matrix(smooth[k]) @ _pose_matrix(jitter[k])
        tracks[k] = apply_points(invert_similarity(m), world) + rng.normal(0, 0.1, (n_pts, 2))
    # Tracks appear and disappear (contiguous spans), a third of them partial.
    for j in range(0, n_pts, 3):
        a, b = sorted(rng.integers(0, n, 2))
        tracks[:a, j] = np.nan
        tracks[b + 1:, j] = np.nan
    return tracks, smooth, jitter, world


def _residual(
    corrections: np.ndarray, tracks: np.ndarray, smooth: np.ndarray, world: np.ndarray, sl: slice
) -> tuple[float, float]:
    """RMS distance of original and stabilized points from the jitter-free view."""
    centre = image_centre(W, H)
    before, after = [], []
    for k in range(tracks.shape[0])[sl]:
        ideal = apply_points(invert_similarity(similarity_matrix(Similarity.from_array(smooth[k]), centre)), world)
        ok = np.all(np.isfinite(tracks[k]), axis=1)
        before.append(tracks[k, ok] - ideal[ok])
        after.append(apply_points(corrections[k], tracks[k, ok]) - ideal[ok])
    b, a = np.concatenate(before), np.concatenate(after)
    # Remove the mean offset (a constant view shift is not jitter).
    return float(np.sqrt(np.mean((b - b.mean(0)) ** 2))), float(np.sqrt(np.mean((a - a.mean(0)) ** 2)))


def test_subspace_removes_most_of_the_jitter() -> None:
    tracks, smooth, _, world = _synthetic_tracks()
    corr = subspace_from_tracks(tracks, window=50, rank=9)
    assert corr.shape == (tracks.shape[0], 3, 3)
    before, after = _residual(corr, tracks, smooth, world, slice(25, -25))
    assert after < 0.35 * before


def test_subspace_smoother_corrections_round_trip() -> None:
    tracks, smooth, jitter, _ = _synthetic_tracks(n=100)
    centre = image_centre(W, H)
    mats = [_pose_matrix(s) @ _pose_matrix(j) for s, j in zip(smooth, jitter)]
    m0_inv = invert_similarity(mats[0])
    poses = np.array([matrix_similarity(m0_inv @ m, centre).as_array() for m in mats])
    sm = make_smoother("subspace")
    intended = sm.smooth(_track(poses, tracks=tracks.astype(np.float32)))
    corr = subspace_from_tracks(tracks.astype(np.float32))
    for k in (10, 50, 90):
        n_k = similarity_matrix(Similarity.from_array(intended[k]), centre)
        m_k = similarity_matrix(Similarity.from_array(poses[k]), centre)
        np.testing.assert_allclose(invert_similarity(n_k) @ m_k, corr[k], atol=1e-9)
    # The intended path is smoother than the measured one.
    assert np.std(np.diff(intended[25:-25, 2], 2)) < 0.5 * np.std(np.diff(poses[25:-25, 2], 2))


def test_fit_similarity_and_intended_from_identity() -> None:
    rng = np.random.default_rng(8)
    p = _scene_points(20, rng)
    np.testing.assert_array_equal(fit_similarity(p, p), np.eye(3))
    m = similarity_matrix(Similarity(0.1, 0.05, 3.0, -2.0), (0.0, 0.0))
    np.testing.assert_allclose(fit_similarity(p, apply_points(m, p)), m, atol=1e-9)
    poses = rng.normal(size=(5, 4))
    np.testing.assert_array_equal(intended_from_corrections(poses, np.tile(np.eye(3), (5, 1, 1)), W, H), poses)


def test_track_features_follow_a_translating_texture() -> None:
    rng = np.random.default_rng(9)
    base = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    shifts = [(1.5 * k, -0.75 * k) for k in range(8)]
    frames = [
        np.asarray(cv2.warpAffine(base, np.array([[1, 0, dx], [0, 1, dy]], dtype=np.float32), (320, 240),
                                  borderMode=cv2.BORDER_REFLECT), dtype=np.uint8)
        for dx, dy in shifts
    ]
    tracks = track_features(frames, max_corners=100)
    assert tracks.shape[0] == 8 and tracks.shape[2] == 2
    full = np.all(np.isfinite(tracks[:, :, 0]), axis=0)
    assert full.sum() >= 30
    moved = tracks[-1, full] - tracks[0, full]
    np.testing.assert_allclose(np.median(moved, axis=0), shifts[-1], atol=0.2)
