"""stabcli.motion.features: each matcher recovers a known translation; registry; blank frames; coarse-to-fine KLT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from stabcli.config import FEATURES
from stabcli.errors import ConfigError
from stabcli.motion.features import (
    COARSE_MIN_SIDE,
    MATCHERS,
    KltMatcher,
    OrbMatcher,
    SiftMatcher,
    _away_from,
    half_size,
    make_matcher,
)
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


# --- coarse-to-fine KLT (frames of at least COARSE_MIN_SIDE px) -------------------------------------------------

BW, BH = 640, 480


@pytest.fixture(scope="module")
def big_scene() -> np.ndarray:
    noise = np.random.default_rng(3).normal(0.0, 1.0, (BH + 200, BW + 200)).astype(np.float32)
    blurred = cv2.GaussianBlur(noise, (0, 0), 2.5)
    return cv2.normalize(blurred, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)


def _big_view(scene: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.float32([[1, 0, -100 - dx], [0, 1, -100 - dy]])
    return cv2.warpAffine(scene, m, (BW, BH), flags=cv2.INTER_LINEAR)


def test_large_frames_are_tracked_coarse_to_fine() -> None:
    assert min(BW, BH) >= COARSE_MIN_SIDE > min(W, H)  # the frames above take the single full-size pyramid


@pytest.mark.parametrize(("dx", "dy"), [(0.37, -0.61), (2.25, 1.5), (-7.8, 4.3)])
def test_reduced_size_tracking_recovers_a_known_subpixel_shift(big_scene: np.ndarray, dx: float, dy: float) -> None:
    m = KltMatcher()
    assert m.step(_big_view(big_scene, 0, 0)) is None
    r = m.step(_big_view(big_scene, dx, dy))
    assert r is not None and len(r) >= 300
    d = r.cur_pts.astype(np.float64) - r.ref_pts
    # The full-size pass gives the precision: median within 0.02 px, nearly all within 0.1 px.
    np.testing.assert_allclose(np.median(d, axis=0), (-dx, -dy), atol=0.02)
    assert np.mean(np.linalg.norm(d - (-dx, -dy), axis=1) < 0.1) >= 0.95


def test_coarse_to_fine_agrees_with_the_full_size_pyramid(big_scene: np.ndarray) -> None:
    prev, cur = _big_view(big_scene, 0, 0), _big_view(big_scene, 3.3, -2.7)
    m = KltMatcher()
    m.step(prev)
    r = m.step(cur)
    assert r is not None
    full, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, r.ref_pts.reshape(-1, 1, 2), None, winSize=(15, 15), maxLevel=3,
                                           criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    ok = st.ravel() == 1
    diff = np.linalg.norm(full.reshape(-1, 2)[ok] - r.cur_pts[ok], axis=1)
    assert ok.mean() > 0.98 and np.median(diff) < 0.02


@pytest.mark.parametrize(("dx", "dy"), [(20.0, -12.0), (30.0, 10.0), (40.0, -25.0)])
def test_coarse_to_fine_keeps_the_search_range(big_scene: np.ndarray, dx: float, dy: float) -> None:
    # Four levels of the half-size frame reach at least as far as the full-size pyramid (maxLevel 3):
    # of the same corners, at least as many are tracked to within 0.5 px of the truth.
    prev, cur = _big_view(big_scene, 0, 0), _big_view(big_scene, dx, dy)
    m = KltMatcher()
    m.step(prev)
    r = m.step(cur)
    assert r is not None
    p0 = r.ref_pts.reshape(-1, 1, 2)
    right_new = np.linalg.norm(r.cur_pts - r.ref_pts - (-dx, -dy), axis=1) < 0.5
    assert right_new.mean() >= (0.95 if abs(dx) <= 30 else 0.8)
    full, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=(15, 15), maxLevel=3,
                                           criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))
    right_full = (st.ravel() == 1) & (np.linalg.norm((full - p0).reshape(-1, 2) - (-dx, -dy), axis=1) < 0.5)
    assert right_new.sum() >= right_full.sum()


def test_coarse_to_fine_uses_the_callers_half_size_frame(big_scene: np.ndarray) -> None:
    a, b = KltMatcher(), KltMatcher()
    frames = [_big_view(big_scene, 0, 0), _big_view(big_scene, 2.5, 1.0)]
    for f in frames:
        ra, rb = a.step(f), b.step(f, half_size(f))
    assert ra is not None and rb is not None
    np.testing.assert_array_equal(ra.cur_pts, rb.cur_pts)


def test_coarse_to_fine_forward_backward(big_scene: np.ndarray) -> None:
    m = KltMatcher(forward_backward=True)
    m.step(_big_view(big_scene, 0, 0))
    r = m.step(_big_view(big_scene, 4.5, 2.0))
    assert r is not None and len(r) >= 300
    d = r.cur_pts.astype(np.float64) - r.ref_pts
    np.testing.assert_allclose(np.median(d, axis=0), (-4.5, -2.0), atol=0.02)


def test_half_size_pixel_convention() -> None:
    # A bright square centred at (101.5, 60.5) is centred at (p + 0.5) / 2 - 0.5 in the half-size frame.
    img = np.zeros((240, 320), np.uint8)
    img[51:71, 92:112] = 255
    half = half_size(img)
    assert half.shape == (120, 160) and half.dtype == np.uint8
    ys, xs = np.nonzero(half)
    w = half[ys, xs].astype(np.float64)
    centre = (np.sum(xs * w) / w.sum(), np.sum(ys * w) / w.sum())
    np.testing.assert_allclose(centre, ((101.5 + 0.5) / 2 - 0.5, (60.5 + 0.5) / 2 - 0.5), atol=1e-9)


@pytest.mark.parametrize("use_half", [False, True])
def test_detection_mask_is_disks_around_the_points(use_half: bool) -> None:
    h, w, r = 360, 640, 12
    pts = np.random.default_rng(4).uniform([0, 0], [w - 1, h - 1], (60, 2)).astype(np.float32)
    mask = _away_from(pts, (h, w), r, np.zeros((h // 2, w // 2), np.uint8) if use_half else None)
    assert mask is not None and mask.shape == (h, w) and mask.dtype == np.uint8
    circles = np.full((h, w), 255, np.uint8)
    for x, y in pts:
        cv2.circle(circles, (round(float(x)), round(float(y))), r, 0, -1)
    assert np.mean(mask == circles) > 0.97  # the same disks, but for a pixel or two on their rims
    yy, xx = np.mgrid[:h, :w]
    dist = np.min(np.hypot(xx[..., None] - pts[:, 0], yy[..., None] - pts[:, 1]), axis=2)
    band = 3.5 if use_half else 1.5  # half size: centres rounded to 2 px, rims drawn with 2 px steps
    assert np.all(mask[dist <= r - band] == 0) and np.all(mask[dist >= r + band] == 255)
    assert _away_from(pts[:0], (h, w), r, None) is None


def test_spread_caps_each_grid_cell_and_keeps_tracked_points_first() -> None:
    from stabcli.motion.features import CELL_SHARE, GRID, spread

    w, h, total = 800, 500, 400
    cap = int(np.ceil(CELL_SHARE * total / (GRID[0] * GRID[1])))
    rng = np.random.default_rng(0)
    # A small, sharply textured object: 300 strong corners in one cell; the background's
    # weaker corners, 4 per cell, come after them in goodFeaturesToTrack's order.
    crowd = rng.uniform([10, 10], [90, 90], (300, 2))
    gx, gy = np.meshgrid((np.arange(GRID[0]) + 0.5) * w / GRID[0], (np.arange(GRID[1]) + 0.5) * h / GRID[1])
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    background = np.vstack([centres + d for d in ([5, 5], [-5, 5], [5, -5], [-5, -5])])
    kept = np.array([[50.0, 50.0], [700.0, 450.0]], np.float32)
    out = spread(kept, np.vstack([crowd, background]).astype(np.float32), w, h, total)
    cells = (np.minimum(out[:, 0] * GRID[0] // w, GRID[0] - 1) + GRID[0] * np.minimum(out[:, 1] * GRID[1] // h,
                                                                                          GRID[1] - 1)).astype(int)
    counts = np.bincount(cells, minlength=GRID[0] * GRID[1])
    assert counts.max() == cap and counts[0] == cap  # the crowded cell is capped...
    assert (counts >= 4).all()  # ...and every cell keeps its background corners
    np.testing.assert_array_equal(out[:2], kept)  # tracked points first, as given
    assert len(out) <= total and out.dtype == np.float32
    assert len(spread(kept, np.zeros((0, 2), np.float32), w, h, total)) == 2
