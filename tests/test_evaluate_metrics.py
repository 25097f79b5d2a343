"""Known-answer and property tests of the metrics: stabcli.evaluate.fidelity, path_error, transform_metrics, latency."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from stabcli.evaluate.fidelity import PSNR_CAP_DB, itf, itf_masked, psnr
from stabcli.evaluate.latency import latency_frames
from stabcli.evaluate.path_error import intended_path_error, output_poses, rmse_centre, rmse_eq10, view_centres
from stabcli.evaluate.transform_metrics import (
    as_matrices,
    cropping_ratio,
    cropping_ratios,
    distortion_score,
    distortions,
    frequency_energy_ratio,
    output_coverage,
    retained_area,
    rotation_angles,
    stability_score,
    translations,
)
from stabcli.geometry import Similarity, image_centre, similarity_matrix

W, H = 64, 48


def _checker(amplitude: int, base: int = 128) -> tuple[np.ndarray, np.ndarray]:
    a = np.full((H, W), base, dtype=np.uint8)
    sign = np.where((np.indices((H, W)).sum(axis=0) % 2) == 0, 1, -1)
    b = (base + amplitude * sign).astype(np.uint8)
    return a, b


def _scene(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.integers(40, 220, size=(H, W)).astype(np.uint8)


# ----------------------------------------------------------------- ITF / PSNR


def test_static_video_itf_is_the_cap() -> None:
    frame = _scene()
    assert itf([frame] * 5) == PSNR_CAP_DB == 100.0
    assert itf_masked([frame] * 5) == 100.0
    assert itf([frame, frame], cap=80.0) == 80.0


def test_known_noise_level_psnr() -> None:
    a, b = _checker(5)  # every pixel off by exactly 5 grey levels: MSE = 25
    expected = 10 * math.log10(255**2 / 25)
    assert psnr(a, b) == pytest.approx(expected)
    assert itf([a, b, a]) == pytest.approx(expected)
    # Gaussian noise of sigma 4 around mid-grey: PSNR ~ 20 log10(255 / 4).
    rng = np.random.default_rng(1)
    g = np.full((200, 200), 128.0)
    n1 = np.clip(np.round(g + rng.normal(0, 4 / math.sqrt(2), g.shape)), 0, 255).astype(np.uint8)
    n2 = np.clip(np.round(g + rng.normal(0, 4 / math.sqrt(2), g.shape)), 0, 255).astype(np.uint8)
    assert psnr(n1, n2) == pytest.approx(20 * math.log10(255 / 4), abs=0.2)


def test_psnr_mask_and_empty_mask() -> None:
    a, b = _checker(5)
    m = np.zeros((H, W), dtype=bool)
    assert psnr(a, b, mask=m) == math.inf
    m[0, 0] = True  # one pixel, off by 5
    assert psnr(a, b, mask=m) == pytest.approx(10 * math.log10(255**2 / 25))


def _bordered(scene: np.ndarray, left: int, level: int) -> np.ndarray:
    out = scene.copy()
    out[:, :left] = level
    return out


def test_masked_itf_ignores_a_black_border() -> None:
    scene = _scene(2)
    a = _bordered(scene, 10, 0)
    b = _bordered(scene, 10, 12)  # coding noise in the border only (<= black level)
    assert itf([a, b]) < 60.0  # the plain ITF sees the border noise
    assert itf_masked([a, b]) == 100.0
    assert itf_masked([a, b], exclude="either") == 100.0
    # A black level below the noise makes the border count again.
    assert itf_masked([a, b], black_level=8) == pytest.approx(itf([a, b]), rel=0.2)


def test_plain_itf_is_inflated_by_a_static_border_and_masked_is_not() -> None:
    a, b = _checker(5)
    a, b = _bordered(a, 32, 0), _bordered(b, 32, 0)  # half of the frame is a static black border
    picture_only = 10 * math.log10(255**2 / 25)
    assert itf([a, b]) == pytest.approx(picture_only + 10 * math.log10(2))
    assert itf_masked([a, b]) == pytest.approx(picture_only)


def test_moving_border_counts_with_both_and_not_with_either() -> None:
    scene = _scene(3)
    a, b = _bordered(scene, 10, 0), _bordered(scene, 20, 0)
    both = itf_masked([a, b], exclude="both")
    assert both < 100.0
    # Only columns 10..19 differ and they are black in b only.
    diff = scene[:, 10:20].astype(float) ** 2
    expected = 10 * math.log10(255**2 / (diff.sum() / (H * (W - 10))))
    assert both == pytest.approx(expected)
    assert itf_masked([a, b], exclude="either") == 100.0


def test_masked_itf_equals_itf_without_black_pixels() -> None:
    frames = [_scene(s) for s in range(4)]  # all pixels >= 40
    assert itf_masked(frames) == pytest.approx(itf(frames))
    assert itf_masked(frames, crop=0.1) == pytest.approx(itf(frames, crop=0.1))


def test_explicit_masks() -> None:
    scene = _scene(4)
    a, b = scene.copy(), scene.copy()
    b[:5, :] = 255 - b[:5, :]  # a bright difference, but in a region the masks call border
    valid = np.ones((H, W), dtype=bool)
    valid[:5, :] = False
    assert itf([a, b]) < 40.0
    assert itf_masked([a, b], masks=[valid, valid], black_level=None) == 100.0
    # Valid in one frame only: counted with "both", not with "either".
    full = np.ones((H, W), dtype=bool)
    assert itf_masked([a, b], masks=[full, valid], black_level=None) == pytest.approx(itf([a, b]))
    assert itf_masked([a, b], masks=[full, valid], black_level=None, exclude="either") == 100.0
    with pytest.raises(ValueError):
        itf_masked([a, b], masks=[valid])


def test_all_border_pair_is_the_cap_and_too_few_frames_raise() -> None:
    black = np.zeros((H, W), dtype=np.uint8)
    assert itf_masked([black, black + 3]) == 100.0
    with pytest.raises(ValueError):
        itf_masked([black])
    with pytest.raises(ValueError):
        itf([black])


# ----------------------------------------------------------------- eq. 10 / RMSE


def test_eq10_hand_computed() -> None:
    est = np.array([[10.0, 0.0], [0.0, 5.0], [0.0, 0.0], [20.0, 10.0]])
    true = np.zeros((4, 2))
    # Normalised by width 100, height 50: dx = .1, 0, 0, .2 ; dy = 0, .1, 0, .2
    ex = math.sqrt(0.1**2 + 0.2**2)
    ey = math.sqrt(0.1**2 + 0.2**2)
    assert rmse_eq10(est, true, 100, 50) == pytest.approx((ex + ey) / (2 * 4))
    # Constant error e on both axes gives e / sqrt(F) (as printed, not a mean).
    f = 9
    est = np.tile([5.0, 2.5], (f, 1))
    assert rmse_eq10(est, np.zeros((f, 2)), 100, 50) == pytest.approx(0.05 / 3)
    assert rmse_centre(est, np.zeros((f, 2)), 100, 50) == pytest.approx(math.sqrt(2) * 0.05)
    assert rmse_centre(est, np.zeros((f, 2)), 100, 50, remove_mean=True) == pytest.approx(0.0)


def test_rmse_shape_checks() -> None:
    with pytest.raises(ValueError):
        rmse_eq10(np.zeros((3, 2)), np.zeros((4, 2)), 10, 10)
    with pytest.raises(ValueError):
        rmse_centre(np.zeros((3, 3)), np.zeros((3, 3)), 10, 10)


paths_xy = arrays(np.float64, st.tuples(st.integers(1, 40), st.just(2)), elements=st.floats(-1e4, 1e4))


@given(paths_xy)
def test_identical_paths_have_zero_error(p: np.ndarray) -> None:
    assert rmse_eq10(p, p, 640, 360) == 0.0
    assert rmse_centre(p, p, 640, 360) == 0.0


@given(arrays(np.float64, st.tuples(st.integers(1, 40), st.just(4)), elements=st.floats(-1e4, 1e4)))
def test_eq10_bounded_by_plain_rmse(pq: np.ndarray) -> None:
    p, q = pq[:, :2], pq[:, 2:]
    f = p.shape[0]
    # (a + b) / 2 <= sqrt((a^2 + b^2) / 2)
    assert rmse_eq10(p, q, 640, 360) <= rmse_centre(p, q, 640, 360) / math.sqrt(2 * f) + 1e-12


def test_intended_path_error_and_output_poses() -> None:
    rng = np.random.default_rng(5)
    n = 20
    intended = np.column_stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), rng.normal(0, 20, n),
                                rng.normal(0, 20, n)])
    true = intended.copy()
    true[:, 2:] += rng.normal(0, 5, (n, 2))
    c = image_centre(W, H)
    corr = np.array([
        (np.linalg.inv(similarity_matrix(Similarity.from_array(nk), c))
         @ similarity_matrix(Similarity.from_array(mk), c))
        for nk, mk in zip(intended, true, strict=True)
    ])
    from stabcli.geometry import matrix_similarity

    corr_poses = np.array([matrix_similarity(m, c).as_array() for m in corr])
    assert intended_path_error(true, intended, corr_poses, W, H) == pytest.approx(0.0, abs=1e-9)
    assert intended_path_error(true, intended, None, W, H) > 0.01
    np.testing.assert_allclose(output_poses(true, corr_poses, W, H), intended, atol=1e-9)
    np.testing.assert_allclose(output_poses(true, None, W, H)[:, 2:], view_centres(true, None, W, H) - c,
                               atol=1e-9)


# ----------------------------------------------------------------- transforms


def test_rotation_angle_uses_atan2_m10_m00() -> None:
    m = similarity_matrix(Similarity(math.radians(30), math.log(1.3), 7.0, -3.0), (31.5, 23.5))
    assert rotation_angles(m[None])[0] == pytest.approx(math.radians(30))
    # The wrong formula of some public scripts would give 45 degrees here.
    assert math.degrees(math.atan2(m[0, 0], m[1, 1])) == pytest.approx(45.0)
    assert rotation_angles(m[None, :2])[0] == pytest.approx(math.radians(30))
    assert rotation_angles(np.array([[math.radians(30), 0.0, 0.0, 0.0]]))[0] == pytest.approx(math.radians(30))
    # Unwrapped through +-180 degrees.
    a = np.radians([170.0, 179.0, -178.0, -170.0])
    mats = np.stack([similarity_matrix(Similarity(x, 0, 0, 0), (0, 0)) for x in a])
    np.testing.assert_allclose(np.degrees(rotation_angles(mats)), [170, 179, 182, 190])


def test_as_matrices_and_translations() -> None:
    poses = np.array([[0.2, 0.1, 5.0, -3.0]])
    m = as_matrices(poses, W, H)
    np.testing.assert_allclose(m[0], similarity_matrix(Similarity(0.2, 0.1, 5.0, -3.0), image_centre(W, H)))
    np.testing.assert_allclose(translations(m, W, H), [[5.0, -3.0]], atol=1e-12)
    np.testing.assert_allclose(translations(poses), [[5.0, -3.0]])
    np.testing.assert_allclose(as_matrices(2 * m), m)  # projective normalisation
    with pytest.raises(ValueError):
        as_matrices(np.zeros((3, 5)))


@pytest.mark.parametrize("zoom", [1.0, 1.05, 1.25, 2.0])
def test_cropping_ratio_of_a_known_zoom(zoom: float) -> None:
    n = 10
    corr = np.zeros((n, 4))
    corr[:, 0] = np.linspace(-0.1, 0.1, n)  # rotation and translation do not enter
    corr[:, 2] = np.linspace(-9, 9, n)
    assert cropping_ratio(corr, zoom=zoom) == pytest.approx(1 / zoom)
    z_pose = np.tile([0.0, math.log(zoom), 0.0, 0.0], (n, 1))
    assert cropping_ratio(z_pose) == pytest.approx(1 / zoom)
    mats = as_matrices(z_pose, W, H)
    assert cropping_ratio(mats) == pytest.approx(1 / zoom)
    assert cropping_ratio(np.asarray(np.linalg.inv(mats), dtype=np.float64), output_to_input=True) == pytest.approx(1 / zoom)
    np.testing.assert_allclose(retained_area(np.zeros((1, 4)), W, H, zoom=zoom), [1 / zoom**2])


def test_cropping_ratio_is_one_without_stabilization_and_averages_frames() -> None:
    assert cropping_ratio(np.zeros((5, 4))) == 1.0
    poses = np.array([[0, 0, 0, 0], [0, math.log(2.0), 0, 0], [0, math.log(0.5), 0, 0]], dtype=float)
    np.testing.assert_allclose(cropping_ratios(poses), [1.0, 0.5, 1.0])  # shrinking crops nothing
    assert cropping_ratio(poses) == pytest.approx(2.5 / 3)


def test_coverage_and_retained_area() -> None:
    shift = np.array([[0.0, 0.0, W / 4, 0.0], [0.0, 0.0, 0.0, -H / 2]])
    np.testing.assert_allclose(output_coverage(shift, W, H), [0.75, 0.5])
    np.testing.assert_allclose(retained_area(shift, W, H), [0.75, 0.5])
    shrink = np.array([[0.0, math.log(0.5), 0.0, 0.0]])
    np.testing.assert_allclose(output_coverage(shrink, W, H), [0.25])
    np.testing.assert_allclose(retained_area(shrink, W, H), [1.0])
    np.testing.assert_allclose(output_coverage(np.zeros((1, 4)), W, H, zoom=1.3), [1.0])


def test_distortion_of_similarities_and_stretches() -> None:
    sims = np.column_stack([np.linspace(-1, 1, 7), np.linspace(-0.5, 0.5, 7), np.zeros(7), np.zeros(7)])
    assert distortion_score(sims) == pytest.approx(1.0)
    assert distortion_score(as_matrices(sims, W, H)) == pytest.approx(1.0)
    stretch = np.array([[[1.2, 0.0, 3.0], [0.0, 0.8, 1.0]]])
    assert distortion_score(stretch) == pytest.approx(0.8 / 1.2)
    # A rotated stretch has the same principal stretches.
    r = similarity_matrix(Similarity(0.7, 0, 0, 0), (0, 0))[:2, :2]
    rot_stretch = np.eye(3)[None].repeat(1, axis=0)
    rot_stretch[0, :2, :2] = r @ np.diag([2.0, 1.0]) @ r.T
    assert distortion_score(rot_stretch) == pytest.approx(0.5)


def test_distortion_takes_the_worst_frame_not_the_mean() -> None:
    frames = np.stack([np.eye(3), np.diag([2.0, 1.0, 1.0]), np.eye(3)])
    np.testing.assert_allclose(distortions(frames), [1.0, 0.5, 1.0])
    assert distortion_score(frames) == pytest.approx(0.5)


@given(st.floats(-3, 3), st.floats(-1, 1), st.floats(-500, 500), st.floats(-500, 500))
def test_similarity_properties(angle: float, log_scale: float, tx: float, ty: float) -> None:
    pose = np.array([[angle, log_scale, tx, ty]])
    assert distortion_score(pose) == pytest.approx(1.0)
    assert distortion_score(as_matrices(pose, W, H)) == pytest.approx(1.0)
    assert cropping_ratio(pose) == pytest.approx(min(1.0, math.exp(-log_scale)))
    assert cropping_ratio(as_matrices(pose, W, H)) == pytest.approx(min(1.0, math.exp(-log_scale)))


# ----------------------------------------------------------------- stability


def _path(tx: np.ndarray, angle: np.ndarray | None = None) -> np.ndarray:
    n = len(tx)
    return np.column_stack([np.zeros(n) if angle is None else angle, np.zeros(n), tx, 0.5 * tx])


def test_low_frequency_sinusoid_is_stable_and_noise_is_not() -> None:
    n = 120
    t = np.arange(n)
    smooth = 40 * np.sin(2 * np.pi * 3 * t / n) + 7.0  # 3 cycles: DFT bin 3, offset ignored
    s = stability_score(_path(smooth), W, H)
    assert s.translation == pytest.approx(1.0)
    assert s.rotation == 1.0  # no rotation at all
    assert s.score == pytest.approx(1.0)
    noise = np.random.default_rng(7).normal(0, 5, n)
    sn = stability_score(_path(noise), W, H)
    assert sn.score < 0.25  # white noise: ~ 5 / 60 of the energy in 5 of 60 bins


def test_stability_is_the_minimum_of_translation_and_rotation() -> None:
    n = 128
    t = np.arange(n)
    smooth = 30 * np.sin(2 * np.pi * 2 * t / n)
    jitter = np.random.default_rng(8).normal(0, 0.01, n)
    s = stability_score(_path(smooth, jitter), W, H)
    assert s.translation == pytest.approx(1.0)
    assert s.rotation < 0.25
    assert s.score == s.rotation


def test_stability_from_inter_frame_motion_and_matrices() -> None:
    n = 96
    t = np.arange(n)
    tx = 25 * np.sin(2 * np.pi * 4 * t / n)
    path = _path(tx, 0.05 * np.sin(2 * np.pi * t / n))
    direct = stability_score(path, W, H)
    mats = as_matrices(path, W, H)
    assert stability_score(mats, W, H) == pytest.approx(direct)
    steps = np.empty_like(mats)
    steps[0] = np.eye(3)
    steps[1:] = np.linalg.inv(mats[:-1]) @ mats[1:]
    assert stability_score(steps, W, H, inter_frame=True) == pytest.approx(direct)
    assert direct.score > 0.99


def test_frequency_energy_ratio_needs_enough_frames() -> None:
    with pytest.raises(ValueError):
        frequency_energy_ratio(np.arange(11.0))
    assert frequency_energy_ratio(np.full(12, 3.0)) == 1.0


@settings(max_examples=50)
@given(arrays(np.float64, st.integers(12, 80), elements=st.floats(-100, 100)), st.floats(-1e3, 1e3))
def test_stability_bounds_and_offset_invariance(x: np.ndarray, offset: float) -> None:
    r = frequency_energy_ratio(x)
    assert 0.0 <= r <= 1.0 + 1e-12
    assume(np.std(x) > 1e-3)
    assert frequency_energy_ratio(x + offset) == pytest.approx(r, abs=1e-6)


# ----------------------------------------------------------------- latency


def _random_walk(n: int, seed: int) -> np.ndarray:
    return np.cumsum(np.random.default_rng(seed).normal(0, 1, n))


def test_latency_of_a_delay_and_an_advance() -> None:
    base = _random_walk(230, 11)
    ref = base[10:210]
    delayed = base[7:207]  # test[t] = ref[t - 3]
    advanced = base[12:212]  # test[t] = ref[t + 2]
    assert latency_frames(ref, delayed, 10) == 3.0
    assert latency_frames(ref, advanced, 10) == -2.0
    assert latency_frames(ref, delayed + 100.0, 10, subframe=True) == pytest.approx(3.0, abs=0.3)


def test_latency_subframe_refinement_of_a_half_frame_delay() -> None:
    t = np.arange(300)
    ref = 20 * np.sin(2 * np.pi * t / 60)
    test = 20 * np.sin(2 * np.pi * (t - 2.5) / 60)
    lag = latency_frames(ref, test, 8, subframe=True)
    assert lag == pytest.approx(2.5, abs=0.05)
    assert latency_frames(ref, test, 8) in (2.0, 3.0)


def test_latency_errors() -> None:
    with pytest.raises(ValueError):
        latency_frames(np.zeros(20), np.zeros(20), 3)
    with pytest.raises(ValueError):
        latency_frames(np.arange(5.0), np.arange(5.0), 3)
    with pytest.raises(ValueError):
        latency_frames(np.arange(5.0), np.arange(6.0), 1)


@settings(max_examples=50)
@given(arrays(np.float64, st.integers(8, 60), elements=st.floats(-100, 100)), st.data())
def test_identical_paths_have_zero_latency(x: np.ndarray, data: st.DataObject) -> None:
    assume(np.std(np.diff(x)) > 1e-3)
    max_lag = data.draw(st.integers(0, len(x) - 3))
    assert latency_frames(x, x, max_lag) == 0.0
    assert latency_frames(x, x + 5.0, max_lag, subframe=True) == pytest.approx(0.0, abs=0.5)
