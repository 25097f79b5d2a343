"""Motion estimation recovers known similarities, with outliers, for every variant."""

from __future__ import annotations

import math
from importlib import resources

import cv2
import numpy as np
import pytest

from stabcli.config import EstimationConfig
from stabcli.motion.estimation import MotionEstimator, plausible_homography, ransac_inliers, ransac_photometric
from stabcli.motion.geometry import Similarity, image_centre, similarity_matrix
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
