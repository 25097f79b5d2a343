"""stabcli.motion.features: each matcher recovers a known translation; registry; blank frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stabcli.config import FEATURES
from stabcli.errors import ConfigError
from stabcli.motion.features import MATCHERS, KltMatcher, OrbMatcher, SiftMatcher, make_matcher
from stabcli.types import Matches

W, H = 256, 192
#: Median displacement tolerance (px) and the share of matches within 1 px of the truth.
ACCURACY = {"klt": (0.05, 0.98), "orb": (0.25, 0.6), "sift": (0.1, 0.95)}


@pytest.fixture(scope="module")
def scene() -> np.ndarray:
    """Smooth random texture, larger than a frame (frames are windows of it)."""
    noise = np.random.default_rng(0).normal(0.0, 1.0, (H + 160, W + 160)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 2.0)
    return cv2.normalize(blurred, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _view(scene: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """The window at (80 + dx, 80 + dy): the camera moved by (dx, dy), so the picture moves by (-dx, -dy)."""
    m = np.float32([[1, 0, -80 - dx], [0, 1, -80 - dy]])
    return cv2.warpAffine(scene, m, (W, H), flags=cv2.INTER_LINEAR)


def _check_translation(matches: Matches | None, shift: tuple[float, float], name: str) -> None:
    assert matches is not None
    assert matches.ref_pts.shape == matches.cur_pts.shape == (len(matches), 2)
    assert len(matches) >= 100
    d = matches.cur_pts.astype(np.float64) - matches.ref_pts
    tol, share = ACCURACY[name]
    np.testing.assert_allclose(np.median(d, axis=0), shift, atol=tol)
    assert np.mean(np.linalg.norm(d - shift, axis=1) < 1.0) >= share


@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
@pytest.mark.parametrize(("dx", "dy"), [(5.0, -3.0), (-12.0, 7.0), (2.5, -1.25)])
def test_matcher_recovers_a_known_translation(scene: np.ndarray, name: str, dx: float, dy: float) -> None:
    m = make_matcher(name)
    assert m.step(_view(scene, 0, 0)) is None  # the first frame has nothing to match
    # A scene point at p in the previous frame is at p - (dx, dy) in the current one.
    _check_translation(m.step(_view(scene, dx, dy)), (-dx, -dy), name)
    # And on again from that frame (KLT tracks its points on, descriptors re-detect).
    _check_translation(m.step(_view(scene, dx + 3, dy)), (-3.0, 0.0), name)


def test_klt_forward_backward_recovers_the_translation_too(scene: np.ndarray) -> None:
    m = KltMatcher(forward_backward=True)
    m.step(_view(scene, 0, 0))
    _check_translation(m.step(_view(scene, 4.5, 2.0)), (-4.5, -2.0), "klt")


@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
def test_matches_are_deterministic(scene: np.ndarray, name: str) -> None:
    runs = []
    for _ in range(2):
        m = make_matcher(name)
        m.step(_view(scene, 0, 0))
        r = m.step(_view(scene, 5, -3))
        assert r is not None
        runs.append(r)
    np.testing.assert_array_equal(runs[0].ref_pts, runs[1].ref_pts)
    np.testing.assert_array_equal(runs[0].cur_pts, runs[1].cur_pts)
    assert runs[0].n_features == runs[1].n_features


def test_klt_respects_max_features_and_keeps_points_inside(scene: np.ndarray) -> None:
    m = KltMatcher(max_features=50)
    m.step(_view(scene, 0, 0))
    r = m.step(_view(scene, 30, 20))  # a large move: some corners leave the frame
    assert r is not None and r.n_features <= 50 and 0 < len(r) <= r.n_features
    assert np.all((r.cur_pts >= 0) & (r.cur_pts <= [W - 1, H - 1]))


def test_klt_keep_drops_points_and_tracks_the_survivors_on(scene: np.ndarray) -> None:
    m = KltMatcher(max_features=100)
    m.step(_view(scene, 0, 0))
    first = m.step(_view(scene, 2, 0))
    assert first is not None and len(first) > 80
    mask = np.arange(len(first)) % 5 == 0
    m.keep(mask)
    second = m.step(_view(scene, 4, 0))
    assert second is not None
    # The survivors are the first reference points of the next step, then the top-up
    # (fewer than 70 % of max_features survived) up to max_features in all.
    kept = int(mask.sum())
    np.testing.assert_array_equal(second.ref_pts[:kept], first.cur_pts[mask])
    assert kept < second.n_features <= 100
    dropped = first.cur_pts[~mask]
    assert not any(np.any(np.all(second.ref_pts == p, axis=1)) for p in dropped)
    m.keep(np.ones(3, dtype=bool))  # a mask of another length is ignored
    third = m.step(_view(scene, 6, 0))
    assert third is not None
    np.testing.assert_array_equal(third.ref_pts[: len(second)], second.cur_pts)


@pytest.mark.parametrize(
    ("name", "detector"), [("orb", lambda: cv2.ORB.create(nfeatures=800)), ("sift", lambda: cv2.SIFT.create(nfeatures=800))]
)
def test_descriptor_n_features_counts_the_current_keypoints(scene: np.ndarray, name: str, detector: object) -> None:
    m = make_matcher(name, 400)  # detects 2 * max_features keypoints (at least 500)
    m.step(_view(scene, 0, 0))
    cur = _view(scene, 5, -3)
    r = m.step(cur)
    assert r is not None
    assert r.n_features == len(detector().detect(cur, None)) > len(r)  # type: ignore[operator]


@pytest.mark.parametrize("cls", [OrbMatcher, SiftMatcher])
def test_descriptor_keep_changes_nothing(scene: np.ndarray, cls: type[OrbMatcher | SiftMatcher]) -> None:
    a, b = cls(), cls()
    for m in (a, b):
        m.step(_view(scene, 0, 0))
    a.keep(np.zeros(5, dtype=bool))
    ra, rb = a.step(_view(scene, 5, -3)), b.step(_view(scene, 5, -3))
    assert ra is not None and rb is not None
    np.testing.assert_array_equal(ra.cur_pts, rb.cur_pts)


@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
def test_reset_forgets_the_previous_frame(scene: np.ndarray, name: str) -> None:
    m = make_matcher(name)
    m.step(_view(scene, 0, 0))
    m.reset()
    assert m.step(_view(scene, 5, 0)) is None
    _check_translation(m.step(_view(scene, 8, 0)), (-3.0, 0.0), name)


@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
@pytest.mark.parametrize("level", [0, 128, 255])
def test_blank_frames_give_no_features_and_no_matches(name: str, level: int) -> None:
    m = make_matcher(name)
    blank = np.full((H, W), level, np.uint8)
    assert m.step(blank) is None
    r = m.step(blank.copy())
    assert r is not None and len(r) == 0 and r.n_features == 0
    assert r.ref_pts.shape == r.cur_pts.shape == (0, 2)


@pytest.mark.parametrize("name", ["klt", "orb", "sift"])
def test_after_a_blank_frame_the_matcher_recovers(scene: np.ndarray, name: str) -> None:
    m = make_matcher(name)
    m.step(np.zeros((H, W), np.uint8))
    r = m.step(_view(scene, 0, 0))  # nothing to match on the blank reference
    assert r is not None and len(r) == 0
    if name != "klt":
        assert r.n_features > 100  # descriptors: the current frame's keypoints are counted
    _check_translation(m.step(_view(scene, 5, -3)), (-5.0, 3.0), name)


@pytest.mark.parametrize("name", ["orb", "sift"])
def test_descriptors_on_a_textured_then_blank_frame_match_nothing(scene: np.ndarray, name: str) -> None:
    m = make_matcher(name)
    m.step(_view(scene, 0, 0))
    r = m.step(np.zeros((H, W), np.uint8))
    assert r is not None and len(r) == 0 and r.n_features == 0


def test_tiny_frames_do_not_crash() -> None:
    tiny = np.random.default_rng(1).integers(0, 255, (8, 8), dtype=np.uint8)
    for name in MATCHERS:
        m = make_matcher(name)
        assert m.step(tiny) is None
        r = m.step(tiny)
        assert r is not None and len(r) <= r.n_features


def test_registry() -> None:
    assert tuple(MATCHERS) == FEATURES  # every --features name, and only those
    assert (MATCHERS["klt"], MATCHERS["orb"], MATCHERS["sift"]) == (KltMatcher, OrbMatcher, SiftMatcher)
    for name in FEATURES:
        m = make_matcher(name, 123)
        assert type(m) is MATCHERS[name] and m.name == name
    klt = make_matcher("klt", 77)
    assert isinstance(klt, KltMatcher) and klt.max_features == 77 and klt.forward_backward is False
    with pytest.raises(ConfigError, match="unknown feature type 'surf'"):
        make_matcher("surf")
