"""Motion estimation recovers known similarities, with outliers, for every variant; the adaptive RANSAC stop."""

from __future__ import annotations

import math
from importlib import resources

import cv2
import numpy as np
import pytest

from stabcli.config import EstimationConfig
from stabcli.errors import ConfigError
from stabcli.geometry import Similarity, image_centre, similarity_matrix
from stabcli.motion import estimation
from stabcli.motion.estimation import (
    MotionEstimator,
    _draw_quads,
    _plausible_batch,
    cost_image,
    downscale,
    four_point_homographies,
    plausible_homography,
    ransac_inliers,
    ransac_photometric,
    samples_needed,
)
from stabcli.motion.features import half_size
from stabcli.types import Matches, Status

W, H = 480, 270


def _scene() -> np.ndarray:
    data = resources.files("stabcli").joinpath("data/scene.jpg").read_bytes()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    return cv2.resize(img, (640, 362), interpolation=cv2.INTER_AREA)


def _render(scene: np.ndarray, sim: Similarity) -> np.ndarray:
    """Frame whose pose in frame-0 coordinates is ``sim``."""
    base = np.array([[1.0, 0, 80], [0, 1.0, 46], [0, 0, 1.0]])
    t = base @ similarity_matrix(sim, image_centre(W, H))
    return cv2.warpAffine(scene, t[:2], (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REFLECT_101)


TRUE = Similarity(math.radians(1.5), math.log(1.02), 7.0, -5.0)


@pytest.mark.parametrize("features", ["klt", "orb", "sift"])
@pytest.mark.parametrize("ransac", ["photometric", "inliers"])
def test_estimator_recovers_known_similarity(features: str, ransac: str) -> None:
    scene = _scene()
    est = MotionEstimator(EstimationConfig(features=features, ransac=ransac), W, H)  # type: ignore[arg-type]
    assert est.step(_render(scene, Similarity())).status is Status.REFERENCE
    e = est.step(_render(scene, TRUE))
    assert e, e.reason
    s = e.similarity
    assert s is not None
    tol_px = 0.3 if features != "orb" else 1.5
    assert abs(math.degrees(s.angle_rad - TRUE.angle_rad)) < (0.05 if features != "orb" else 0.3)
    assert abs(s.log_scale - TRUE.log_scale) < 0.003
    assert abs(s.tx_px - TRUE.tx_px) < tol_px and abs(s.ty_px - TRUE.ty_px) < tol_px


def _matches_with_outliers(rng: np.random.Generator, outlier_fraction: float) -> tuple[Matches, np.ndarray]:
    hmat = similarity_matrix(TRUE, image_centre(W, H))
    cur = rng.uniform([10, 10], [W - 10, H - 10], size=(200, 2)).astype(np.float32)
    ref = cv2.perspectiveTransform(cur.reshape(-1, 1, 2).astype(np.float64), hmat).reshape(-1, 2)
    ref += rng.normal(0, 0.2, ref.shape)
    n_out = int(outlier_fraction * len(cur))
    ref[:n_out] = rng.uniform([0, 0], [W, H], size=(n_out, 2))
    return Matches(ref.astype(np.float32), cur, len(cur)), hmat


@pytest.mark.parametrize("fn", [ransac_photometric, ransac_inliers])
def test_ransac_rejects_injected_outliers(fn: object) -> None:
    rng = np.random.default_rng(1)
    scene = _scene()
    ref_img, cur_img = _render(scene, Similarity()), _render(scene, TRUE)
    matches, hmat = _matches_with_outliers(rng, 0.4)
    fit = fn(matches, ref_img, cur_img, hypotheses=200, cost_width=160, threshold_px=2.0, rng=rng)  # type: ignore[operator]
    assert fit is not None
    pts = np.array([[0, 0], [W, 0], [0, H], [W, H]], np.float64).reshape(-1, 1, 2)
    err = np.abs(cv2.perspectiveTransform(pts, fit.homography) - cv2.perspectiveTransform(pts, hmat)).max()
    assert err < 1.0
    assert fit.inliers >= 110  # the 120 true matches, give or take noise


def test_photometric_cost_prefers_the_true_motion_over_the_outlier_consensus() -> None:
    # 60 % of the matches agree on a wrong motion (a moving object); the
    # photometric cost still picks the motion that explains the picture.
    rng = np.random.default_rng(2)
    scene = _scene()
    ref_img, cur_img = _render(scene, Similarity()), _render(scene, TRUE)
    matches, hmat = _matches_with_outliers(rng, 0.0)
    wrong = similarity_matrix(Similarity(0, 0, -20.0, 12.0), image_centre(W, H))
    cur = matches.cur_pts
    ref = matches.ref_pts.copy()
    k = 120
    ref[:k] = cv2.perspectiveTransform(cur[:k].reshape(-1, 1, 2).astype(np.float64), wrong).reshape(-1, 2)
    m2 = Matches(ref, cur, len(cur))
    photo = ransac_photometric(m2, ref_img, cur_img, hypotheses=200, cost_width=160, threshold_px=2.0, rng=rng)
    inl = ransac_inliers(m2, ref_img, cur_img, hypotheses=200, cost_width=160, threshold_px=2.0, rng=rng)
    assert photo is not None and inl is not None
    c = np.array([[[W / 2, H / 2]]])
    assert np.abs(cv2.perspectiveTransform(c, photo.homography) - cv2.perspectiveTransform(c, hmat)).max() < 1.0
    assert np.abs(cv2.perspectiveTransform(c, inl.homography) - cv2.perspectiveTransform(c, wrong)).max() < 1.0


def test_blank_and_textureless_frames_fail_with_status() -> None:
    est = MotionEstimator(EstimationConfig(), W, H)
    assert est.step(np.zeros((H, W), np.uint8)).status is Status.BLANK
    scene = _scene()
    assert est.step(_render(scene, Similarity())).status is Status.REFERENCE
    black = est.step(np.full((H, W), 3, np.uint8))
    assert not black and black.status is Status.BLANK and black.reason


def test_implausible_homographies_rejected() -> None:
    assert not plausible_homography(np.diag([5.0, 5.0, 1.0]), W, H)
    assert not plausible_homography(np.diag([-1.0, 1.0, 1.0]), W, H)
    assert not plausible_homography(np.full((3, 3), np.nan), W, H)
    assert plausible_homography(np.eye(3), W, H)


def test_estimation_is_deterministic() -> None:
    scene = _scene()
    frames = [_render(scene, Similarity(0.01 * i, 0.0, 2.0 * i, -i)) for i in range(3)]
    runs = []
    for _ in range(2):
        est = MotionEstimator(EstimationConfig(), W, H)
        runs.append([est.step(f).similarity for f in frames])
    assert runs[0] == runs[1]


# --- batched hypotheses and the adaptive stop -----------------------------------------------------------------


def _count_costs(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    calls = [0]
    original = estimation.photometric_cost

    def counting(*args: object, **kwargs: object) -> float:
        calls[0] += 1
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(estimation, "photometric_cost", counting)
    return calls


def test_adaptive_stop_gives_the_full_run_homography_on_clean_data(monkeypatch: pytest.MonkeyPatch) -> None:
    scene = _scene()
    ref_img, cur_img = _render(scene, Similarity()), _render(scene, TRUE)
    matches, _ = _matches_with_outliers(np.random.default_rng(5), 0.0)
    calls = _count_costs(monkeypatch)
    kw = {"hypotheses": 32, "cost_width": 128, "threshold_px": 2.0}
    full = ransac_photometric(matches, ref_img, cur_img, rng=np.random.default_rng(7), patience=0, **kw)  # type: ignore[arg-type]
    n_full, calls[0] = calls[0], 0
    fast = ransac_photometric(matches, ref_img, cur_img, rng=np.random.default_rng(7), patience=8, **kw)  # type: ignore[arg-type]
    n_fast, calls[0] = calls[0], 0
    floor = ransac_photometric(matches, ref_img, cur_img, rng=np.random.default_rng(7), patience=8,  # type: ignore[arg-type]
                               noise_floor=full.cost if full else None, **kw)
    n_floor = calls[0]
    assert full is not None and fast is not None and floor is not None
    np.testing.assert_allclose(fast.homography, full.homography, rtol=0, atol=1e-9)
    np.testing.assert_allclose(floor.homography, full.homography, rtol=0, atol=1e-9)
    assert fast.inliers == full.inliers == floor.inliers
    assert n_floor <= n_fast <= n_full - 8  # fewer hypotheses evaluated (each cost is one warp)


def test_adaptive_stop_waits_for_the_ransac_bound_with_many_outliers() -> None:
    # 60 % of the matches on a wrong motion (as in the test above): the best
    # hypothesis explains 40 %, so the RANSAC bound asks for ~180 samples and
    # neither patience nor a noise floor stops the search before the true motion.
    rng = np.random.default_rng(2)
    scene = _scene()
    ref_img, cur_img = _render(scene, Similarity()), _render(scene, TRUE)
    matches, hmat = _matches_with_outliers(rng, 0.0)
    wrong = similarity_matrix(Similarity(0, 0, -20.0, 12.0), image_centre(W, H))
    ref = matches.ref_pts.copy()
    ref[:120] = cv2.perspectiveTransform(matches.cur_pts[:120].reshape(-1, 1, 2).astype(np.float64), wrong).reshape(-1, 2)
    m2 = Matches(ref, matches.cur_pts, len(ref))
    photo = ransac_photometric(m2, ref_img, cur_img, hypotheses=200, cost_width=160, threshold_px=2.0, rng=rng,
                               patience=4, noise_floor=1e9)
    assert photo is not None
    c = np.array([[[W / 2, H / 2]]])
    assert np.abs(cv2.perspectiveTransform(c, photo.homography) - cv2.perspectiveTransform(c, hmat)).max() < 1.0


def test_adaptive_ransac_draws_beyond_n_while_the_bound_asks_for_it() -> None:
    # 40 % inliers (random outliers): the RANSAC bound is ~180 samples. With N = 32 and
    # no more, about one frame in three never draws an all-inlier sample and returns a
    # wrong motion; the adaptive search draws further batches of N until the bound is met.
    scene = _scene()
    ref_img, cur_img = _render(scene, Similarity()), _render(scene, TRUE)
    c = np.array([[[W / 2, H / 2]]])
    wrong = {"fixed": 0, "adaptive": 0}
    for seed in range(12):
        matches, hmat = _matches_with_outliers(np.random.default_rng(100 + seed), 0.6)
        for name, patience in (("fixed", 0), ("adaptive", 8)):
            fit = ransac_photometric(matches, ref_img, cur_img, hypotheses=32, cost_width=128, threshold_px=2.0,
                                     rng=np.random.default_rng(seed), patience=patience)
            off = fit is None or np.abs(cv2.perspectiveTransform(c, fit.homography)
                                        - cv2.perspectiveTransform(c, hmat)).max() > 1.0
            wrong[name] += int(off)
    assert wrong["adaptive"] == 0
    assert wrong["fixed"] >= 2  # what the extension is for (N = 32 exactly, as asked)


def test_samples_needed() -> None:
    assert samples_needed(1.0) == 1.0
    assert samples_needed(0.0) == math.inf
    assert samples_needed(0.5) == pytest.approx(math.log(0.01) / math.log(1 - 0.5**4))
    assert samples_needed(0.9) < 5 < samples_needed(0.8) < 12


def test_four_point_homographies_solve_each_sample() -> None:
    rng = np.random.default_rng(6)
    src = rng.uniform([0, 0], [W, H], (50, 2)).astype(np.float32)
    dst = (src + rng.normal(0, 3, src.shape)).astype(np.float32)
    quads = np.argsort(rng.random((40, 50)), axis=1)[:, :4]
    hs, solvable = four_point_homographies(src, dst, quads, W, H)
    assert hs.shape == (40, 3, 3) and solvable.all()
    for h, q in zip(hs, quads):
        mapped = cv2.perspectiveTransform(src[q].reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)
        np.testing.assert_allclose(mapped, dst[q], atol=1e-6)  # exact on its 4 pairs
        ocv = cv2.getPerspectiveTransform(src[q], dst[q])
        np.testing.assert_allclose(cv2.perspectiveTransform(src[q].reshape(-1, 1, 2).astype(np.float64), ocv)
                                   .reshape(-1, 2), dst[q], atol=0.1)
    # A degenerate sample (a point repeated) is flagged or implausible; the others are still solved.
    src[1] = src[0]
    src[2] = src[0]
    hs, solvable = four_point_homographies(src, dst, np.array([[0, 1, 2, 3], [4, 5, 6, 7]]), W, H)
    ok = solvable & _plausible_batch(hs, W, H)
    assert not ok[0] and solvable[1]


def test_plausible_batch_equals_the_scalar_test() -> None:
    rng = np.random.default_rng(8)
    hs = np.eye(3) + rng.normal(0, 0.3, (500, 3, 3)) * np.array([[1, 1, 100], [1, 1, 100], [1e-3, 1e-3, 0.3]])
    hs[:5] = np.nan
    hs[5:10, 2, 2] = 0.0
    batch = _plausible_batch(hs, W, H)
    assert 20 < batch.sum() < 480
    assert batch.tolist() == [plausible_homography(h, W, H) for h in hs]


def test_draw_quads_gives_distinct_indices() -> None:
    quads = _draw_quads(np.random.default_rng(9), 70, 1000)
    assert quads.shape == (1000, 4) and quads.min() >= 0 and quads.max() < 70
    assert all(len(set(q)) == 4 for q in quads.tolist())


def test_estimator_adaptive_stop_matches_the_full_run() -> None:
    scene = _scene()
    frames = [_render(scene, Similarity(0.004 * i, 0.002 * i, 3.0 * i, -1.5 * i)) for i in range(4)]
    runs = []
    for patience in (0, 8):
        est = MotionEstimator(EstimationConfig(patience=patience), W, H)
        runs.append([est.step(f) for f in frames])
    for a, b in zip(*runs):
        assert a.status is b.status
        if a.similarity is not None and b.similarity is not None:
            np.testing.assert_allclose(a.similarity.as_array(), b.similarity.as_array(), rtol=0, atol=1e-9)


@pytest.mark.parametrize(("w", "h", "from_half"), [(1280, 720, True), (640, 360, False), (480, 270, False)])
def test_cost_image_from_the_half_size_frame(w: int, h: int, from_half: bool) -> None:
    grey = cv2.resize(_scene(), (w, h), interpolation=cv2.INTER_LINEAR)
    direct, f = downscale(grey, 128)
    via, g = cost_image(grey, half_size(grey), 128)
    assert via.shape == direct.shape and g == f
    if from_half:  # 2x2 means, then 5x5 means of them: 10x10 means, up to rounding
        assert np.abs(via.astype(int) - direct.astype(int)).max() <= 1 and not np.array_equal(via, direct)
    else:  # the boxes would straddle the half-size pixels: drawn from the frame itself
        assert np.array_equal(via, direct)
    assert np.array_equal(cost_image(grey, None, 128)[0], direct)


@pytest.mark.parametrize("value", [-1, 1001, True, 2.5])
def test_patience_is_validated(value: object) -> None:
    with pytest.raises(ConfigError, match="patience must be an integer between 0 and 1000"):
        EstimationConfig(patience=value)  # type: ignore[arg-type]
    assert EstimationConfig(patience=0).patience == 0 and EstimationConfig(patience=1000).patience == 1000


def test_patience_defaults_per_feature_type() -> None:
    assert EstimationConfig().effective_patience() == 8  # KLT: adaptive stop
    assert EstimationConfig(features="orb").effective_patience() == 0  # descriptors: all hypotheses
    assert EstimationConfig(features="sift").effective_patience() == 0
    assert EstimationConfig(features="orb", patience=5).effective_patience() == 5
    assert EstimationConfig(patience=0).effective_patience() == 0


def test_the_estimates_variance_grows_when_its_inliers_fall() -> None:
    """Per-frame R: the same motion measured from fewer points, or from points huddled together, is less
    certain, and the estimate says so."""
    from stabcli.motion.homography import similarity_variances

    rng = np.random.default_rng(7)
    h = similarity_matrix(Similarity(0.01, 0.002, 3.0, -2.0), image_centre(W, H))

    def variances(n: int, spread: float = 1.0) -> tuple[float, float, float, float]:
        cur = (np.array([W / 2, H / 2]) + spread * (rng.random((n, 2)) - 0.5) * [W, H]).astype(np.float32)
        ref = cv2.perspectiveTransform(cur.reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)
        ref = (ref + rng.normal(0, 0.3, ref.shape)).astype(np.float32)
        v = similarity_variances(ref, cur, h, W, H)
        assert v is not None
        return v

    many, few, huddled = variances(400), variances(25), variances(400, spread=0.2)
    assert all(f > 5 * m for f, m in zip(few, many))
    assert huddled[0] > 10 * many[0] and huddled[1] > 10 * many[1]  # rotation and scale need spread
    assert similarity_variances(np.zeros((3, 2), np.float32), np.zeros((3, 2), np.float32), h, W, H) is None
