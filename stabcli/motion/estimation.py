"""Robust homography estimation and the inter-frame similarity (paper section 2).

Two RANSAC variants share one signature (registry :data:`RANSAC`):

* ``photometric`` -- Algorithm 1 of the paper: every hypothesis is a
  homography from 4 random matched pairs; it warps the current frame onto the
  reference frame and its cost is the mean absolute grey-level difference
  (eq. 3). The hypothesis of minimum cost wins. The cost is evaluated on a
  downscaled grey pair (``cost_width`` px wide) so it stays fast. The winner is
  then re-estimated by least squares on the matches it explains (its consensus
  set, with a shrinking threshold) for sub-pixel precision, and the
  re-estimate is kept when it explains at least as many matches or the
  picture about as well. The hypotheses are solved and checked all at once
  (batched 8x8 systems); their costs are evaluated in sample order and the
  loop stops early (``patience``) when the best cost has not improved for a
  few hypotheses or is down to the previous frame's, but never before the
  classic RANSAC bound for the best hypothesis's inlier ratio: with KLT
  matches about 8 of the 32 hypotheses are evaluated, with the same result
  on clean footage (``EstimationConfig.patience``; ORB and SIFT evaluate all).
* ``inliers`` -- OpenCV's classic RANSAC that maximises the inlier count.

:class:`MotionEstimator` chains matcher -> RANSAC -> similarity and turns every
expected failure into a falsy :class:`~stabcli.types.MotionEstimate`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from stabcli.config import MAX_HYPOTHESES, EstimationConfig
from stabcli.geometry import Similarity
from stabcli.motion.features import COARSE_MIN_SIDE, half_size, make_matcher
from stabcli.motion.homography import axis_shear, similarity_from_homography, similarity_variances
from stabcli.types import GreyImage, Matches, MotionEstimate, Status

#: A frame whose grey standard deviation is below this is blank (black, fade, flat).
BLANK_STD = 4.0
#: Mean absolute grey difference (downscaled pair) above which a frame whose
#: motion cannot be estimated is taken as a scene cut.
CUT_DIFFERENCE = 30.0
#: Mean absolute grey difference (downscaled pair) below which a frame repeats the previous one.
DUPLICATE_DIFFERENCE = 0.3


@dataclass(frozen=True)
class HomographyFit:
    """A selected homography (current -> reference, analysis pixels)."""

    homography: NDArray[np.float64]
    inliers: int
    cost: float
    mask: NDArray[np.bool_] | None = None


def plausible_homography(h: NDArray[np.float64], width: int, height: int) -> bool:
    """Reject homographies no real inter-frame motion produces.

    Checks: finite, orientation preserved, scale of the linear part in
    [0.5, 2] (determinant in (0.25, 4)), and the perspective denominators at
    the frame corners within [0.8, 1.25] (mild projective distortion only).
    Written with Python scalars, for one matrix; the RANSAC hypotheses are
    checked all at once by :func:`_plausible_batch` (the same tests).
    """
    (a, b, _c), (d, e, _f), (g, k, m) = h.tolist()
    if not all(math.isfinite(v) for v in (a, b, d, e, g, k, m, _c, _f)) or abs(m) < 1e-12:
        return False
    det = (a * e - b * d) / (m * m)
    if not 0.25 < det < 4.0:
        return False
    gx, gy = g / m, k / m
    for den in (1.0, 1.0 + gx * width, 1.0 + gy * height, 1.0 + gx * width + gy * height):
        if not 0.8 < den < 1.25:
            return False
    return True


def photometric_cost(
    warped: NDArray[np.uint8], reference: NDArray[np.uint8], margin: int
) -> float:
    """Mean absolute grey difference over the interior (``margin`` px inset).

    The inset is at most a quarter of each side, so at least the middle half
    of each axis is compared: a very wide frame (8:1 and wider) gives a cost
    image only a few rows high, which a full ``margin`` would crop to nothing.
    """
    h, w = reference.shape[:2]
    my, mx = min(margin, h // 4), min(margin, w // 4)
    if my > 0 or mx > 0:
        warped = warped[my:h - my, mx:w - mx]
        reference = reference[my:h - my, mx:w - mx]
    return float(cv2.norm(warped, reference, cv2.NORM_L1)) / max(1, reference.size)


def downscale(grey: GreyImage, cost_width: int) -> tuple[GreyImage, float]:
    """The grey image the photometric cost is evaluated on, and its scale factor."""
    h, w = grey.shape
    f = min(1.0, cost_width / w)
    if f >= 1.0:
        return grey, 1.0
    size = (max(8, round(w * f)), max(8, round(h * f)))
    return np.asarray(cv2.resize(grey, size, interpolation=cv2.INTER_AREA), dtype=np.uint8), size[0] / w


SmallPair = tuple[GreyImage, GreyImage, float]


def _small_pair(ref: GreyImage, cur: GreyImage, cost_width: int, small: SmallPair | None = None) -> SmallPair:
    if small is not None:
        return small
    ref_s, f = downscale(ref, cost_width)
    cur_s, _ = downscale(cur, cost_width)
    return ref_s, cur_s, f


def _to_small(h: NDArray[np.float64], f: float) -> NDArray[np.float64]:
    """The homography ``h`` (analysis pixels) on the cost image, for one (3, 3) or a stack (m, 3, 3)."""
    # Pixel-centre convention of cv2.resize: p_s = f (p + 0.5) - 0.5, i.e. D p;
    # the small-image homography is D H D^-1.
    o = 0.5 * f - 0.5
    d = np.array([[f, 0.0, o], [0.0, f, o], [0.0, 0.0, 1.0]])
    d_inv = np.array([[1 / f, 0.0, -o / f], [0.0, 1 / f, -o / f], [0.0, 0.0, 1.0]])
    return np.asarray(d @ h @ d_inv, dtype=np.float64)


def _homogeneous(pts: NDArray[np.float32]) -> NDArray[np.float64]:
    """Points (n, 2) as homogeneous float64 rows (n, 3)."""
    out = np.ones((len(pts), 3))
    out[:, :2] = pts
    return out


def _inlier_mask(h: NDArray[np.float64], cur_h: NDArray[np.float64], ref: NDArray[np.float32], thr: float) -> NDArray[np.bool_]:
    """Matches whose current point ``h`` maps within ``thr`` px of the reference point.

    ``cur_h`` holds the current points as homogeneous rows (:func:`_homogeneous`).
    """
    p = cur_h @ h.T
    with np.errstate(all="ignore"):
        d2 = (p[:, 0] / p[:, 2] - ref[:, 0]) ** 2 + (p[:, 1] / p[:, 2] - ref[:, 1]) ** 2
    return np.asarray(d2 < thr * thr)


def _plausible_batch(hs: NDArray[np.float64], width: int, height: int) -> NDArray[np.bool_]:
    """:func:`plausible_homography` of each of ``hs`` (m, 3, 3) at once."""
    with np.errstate(all="ignore"):
        a, b, d, e = hs[:, 0, 0], hs[:, 0, 1], hs[:, 1, 0], hs[:, 1, 1]
        g, k, m = hs[:, 2, 0], hs[:, 2, 1], hs[:, 2, 2]
        ok = np.isfinite(hs).all(axis=(1, 2)) & (np.abs(m) >= 1e-12)
        m = np.where(ok, m, 1.0)
        det = (a * e - b * d) / (m * m)
        gx, gy = g / m, k / m
        ok &= (det > 0.25) & (det < 4.0)
        for den in (1.0 + gx * width, 1.0 + gy * height, 1.0 + gx * width + gy * height):
            ok &= (den > 0.8) & (den < 1.25)
    return np.asarray(ok)


def four_point_homographies(
    src: NDArray[np.float32], dst: NDArray[np.float32], quads: NDArray[np.int64], width: int, height: int
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The homography ``dst ~ H src`` of each 4-point sample, solved all at once.

    Parameters
    ----------
    src, dst : array, shape (n, 2)
        Matched points (current, reference).
    quads : array, shape (m, 4), int
        Indices of each sample's 4 pairs.
    width, height : int
        Frame size: the points are solved for in coordinates centred on the
        frame and scaled to about [-1, 1], for conditioning.

    Returns
    -------
    hs : array, shape (m, 3, 3)
        The homographies (as ``cv2.getPerspectiveTransform``, but solved in
        normalised coordinates), ``hs[:, 2, 2] == 1``.
    solvable : array, shape (m,), bool
        False for degenerate samples (three collinear points, repeated points).
    """
    k = 2.0 / max(1, width, height)
    t = np.array([[k, 0.0, -0.5 * k * width], [0.0, k, -0.5 * k * height], [0.0, 0.0, 1.0]])
    xs = src.astype(np.float64)[quads] * k + t[:2, 2]  # (m, 4, 2)
    xd = dst.astype(np.float64)[quads] * k + t[:2, 2]
    m = len(quads)
    x, y, u, v = xs[..., 0], xs[..., 1], xd[..., 0], xd[..., 1]
    # Rows 2i: [x, y, 1, 0, 0, 0, -x u, -y u] = u; rows 2i + 1: [0, 0, 0, x, y, 1, -x v, -y v] = v.
    rows = np.zeros((m, 4, 2, 8))
    rows[:, :, 0, 0], rows[:, :, 0, 1], rows[:, :, 0, 2] = x, y, 1.0
    rows[:, :, 1, 3], rows[:, :, 1, 4], rows[:, :, 1, 5] = x, y, 1.0
    rows[:, :, 0, 6], rows[:, :, 0, 7] = -x * u, -y * u
    rows[:, :, 1, 6], rows[:, :, 1, 7] = -x * v, -y * v
    a = rows.reshape(m, 8, 8)
    rhs = xd.reshape(m, 8, 1)
    try:
        sol = np.linalg.solve(a, rhs)[..., 0]
        solvable = np.ones(m, dtype=bool)
    except np.linalg.LinAlgError:  # a degenerate sample (rare): solve the others
        with np.errstate(all="ignore"):
            solvable = np.abs(np.linalg.det(a)) > 1e-9
        a[~solvable] = np.eye(8)
        sol = np.linalg.solve(a, rhs)[..., 0]
    hn = np.ones((m, 9))
    hn[:, :8] = sol
    t_inv = np.array([[1.0 / k, 0.0, 0.5 * width], [0.0, 1.0 / k, 0.5 * height], [0.0, 0.0, 1.0]])
    hs = t_inv @ hn.reshape(m, 3, 3) @ t
    with np.errstate(all="ignore"):
        hs = hs / hs[:, 2:3, 2:3]
    return np.asarray(hs, dtype=np.float64), np.asarray(solvable)


#: Confidence of the classic RANSAC bound that guards the adaptive stop.
CONFIDENCE = 0.99


def samples_needed(inlier_ratio: float, confidence: float = CONFIDENCE) -> float:
    """4-point samples to draw so one is free of outliers with ``confidence``.

    The classic RANSAC bound ``log(1 - confidence) / log(1 - w^4)`` for an
    inlier ratio ``w`` (infinite when ``w`` is 0).
    """
    good = inlier_ratio**4
    if good >= 1.0:
        return 1.0
    if good <= 1e-12:
        return math.inf
    return math.log(1.0 - confidence) / math.log1p(-good)


#: With the adaptive stop, the photometric RANSAC draws up to this many times
#: ``hypotheses`` while the RANSAC bound asks for more (never beyond
#: :data:`~stabcli.config.MAX_HYPOTHESES`).
EXTENDED_FACTOR = 8

#: A hypothesis counts as an improvement when it lowers the best cost by more
#: than this fraction (hypotheses of the same motion differ by less: noise).
IMPROVEMENT = 0.01


def ransac_photometric(
    matches: Matches,
    ref: GreyImage,
    cur: GreyImage,
    *,
    hypotheses: int,
    cost_width: int,
    threshold_px: float,
    rng: np.random.Generator,
    small: SmallPair | None = None,
    patience: int = 0,
    noise_floor: float | None = None,
) -> HomographyFit | None:
    """Algorithm 1: the 4-point homography of minimum photometric cost.

    Parameters
    ----------
    matches : Matches
        Correspondences reference (previous) <- current, analysis pixels.
    ref, cur : array, shape (H, W), uint8
        Reference and current analysis frames.
    hypotheses : int
        Number of random 4-point hypotheses ``N`` per batch: all that are
        evaluated without the adaptive stop; with it, further batches while
        the RANSAC bound asks for more (at most :data:`EXTENDED_FACTOR` ``N``).
    cost_width : int
        Width of the grey pair the cost ``J_j`` is evaluated on.
    threshold_px : float
        Reprojection threshold defining the winner's consensus set.
    rng : numpy.random.Generator
        Each batch's ``N`` samples are drawn from it at once, however many of
        them are evaluated, so the stream of samples depends only on how many
        batches a frame needed.
    small : (ref_small, cur_small, factor), optional
        The downscaled pair, when the caller already has it.
    patience : int
        Adaptive stop: stop after ``patience`` evaluated hypotheses in a row
        that did not lower the best cost by more than :data:`IMPROVEMENT`
        (0: evaluate all ``N``).
    noise_floor : float, optional
        Adaptive stop: stop as soon as the best cost is at or below it.

    Returns
    -------
    HomographyFit or None
        None when no hypothesis is plausible.
    """
    n = len(matches)
    if n < 4:
        return None
    h_img, w_img = ref.shape
    ref_s, cur_s, f = _small_pair(ref, cur, cost_width, small)
    size = (ref_s.shape[1], ref_s.shape[0])
    margin = max(1, round(0.06 * size[0]))
    src, dst = matches.cur_pts, matches.ref_pts

    def cost_small(hs: NDArray[np.float64]) -> float:
        warped = cv2.warpPerspective(cur_s, hs, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return photometric_cost(np.asarray(warped, dtype=np.uint8), ref_s, margin)

    def cost_of(h: NDArray[np.float64]) -> float:
        return cost_small(_to_small(h, f))

    # Adaptive stop (patience / noise floor), never before the classic RANSAC
    # bound says a sample free of outliers was drawn with 99 % confidence,
    # the inlier ratio estimated by the best hypothesis's consensus set: with
    # many outliers (a large moving object, tracks lost in a fast turn) all N
    # hypotheses are evaluated, and then further batches of N are drawn while
    # the bound asks for more, up to EXTENDED_FACTOR x N in all: at an inlier
    # ratio of 0.43 the bound is 133 samples, and 32 miss every all-inlier
    # sample one frame in three (the consensus then found is a wrong motion).
    adaptive = patience > 0 or noise_floor is not None
    limit = min(MAX_HYPOTHESES, EXTENDED_FACTOR * hypotheses) if adaptive else hypotheses
    src_h = _homogeneous(src)
    best: NDArray[np.float64] | None = None
    cost, since, needed, offset = math.inf, 0, math.inf, 0
    while offset < limit:
        batch = min(hypotheses, limit - offset)
        # All samples of a batch drawn at once: 4 distinct indices per
        # hypothesis; all their homographies solved and checked at once.
        samples = np.argsort(rng.random((batch, n)), axis=1)[:, :4] if n <= 64 else _draw_quads(rng, n, batch)
        hs, ok = four_point_homographies(src, dst, samples, w_img, h_img)
        ok &= _plausible_batch(hs, w_img, h_img)
        candidates = hs[ok]
        on_small = _to_small(candidates, f)
        drawn = offset + np.flatnonzero(ok) + 1
        offset += batch
        stop = False
        for j in range(len(candidates)):
            c = cost_small(on_small[j])
            if c < cost:
                since = 0 if c < cost * (1.0 - IMPROVEMENT) else since + 1
                best, cost = candidates[j], c
                if adaptive:
                    needed = samples_needed(np.count_nonzero(_inlier_mask(candidates[j], src_h, dst, threshold_px)) / n)
            else:
                since += 1
            if adaptive and drawn[j] >= needed and (
                (patience and since >= patience) or (noise_floor is not None and cost <= noise_floor)
            ):
                stop = True
                break
        if stop or offset >= needed:
            break
    if best is None:
        return None
    h = np.asarray(best, dtype=np.float64)
    # Re-estimate on the winner's consensus set (least squares, twice, as in
    # locally optimised RANSAC): the 4-point winner selects *which* motion,
    # the consensus set gives it sub-pixel precision. The re-estimate is kept
    # unless it explains the picture clearly worse (it slid to another motion).
    mask = _inlier_mask(h, src_h, dst, threshold_px)
    inliers = int(mask.sum())
    best_h = h
    # The threshold shrinks while refining (threshold, /2, /4): matches on
    # slowly moving objects pass the first test but not the tight ones, so
    # they do not bias the least-squares fit.
    origin = (0.5 * (w_img - 1), 0.5 * (h_img - 1))
    moments = _affine_moments(src, dst, origin)
    for shrink in (1.0, 0.5, 0.25):
        if int(mask.sum()) < 8:
            break
        refined = _affine_from(moments, mask, origin)
        if refined is None or not plausible_homography(refined, w_img, h_img):
            break
        tight = _inlier_mask(refined, src_h, dst, max(0.3, threshold_px * shrink * 0.5))
        if int(tight.sum()) < 8:
            break
        best_h = refined
        mask = tight
    if best_h is not h:
        # At the cost's resolution a sub-pixel background error weighs less
        # than partly aligning a moving object, so the winner may be slightly
        # off; its refinement is kept when it explains at least as many
        # matches, or the picture about as well.
        rc = cost_of(best_h)
        final = _inlier_mask(best_h, src_h, dst, threshold_px)
        if int(final.sum()) >= inliers or rc <= cost * 1.1 + 0.05:
            return HomographyFit(best_h, int(final.sum()), rc, final)
    return HomographyFit(h, inliers, cost, mask if best_h is h else _inlier_mask(h, src_h, dst, threshold_px))


def fit_affine(src: NDArray[np.float32], dst: NDArray[np.float32]) -> NDArray[np.float64] | None:
    """Least-squares affine ``dst ~ A src`` as a 3x3 matrix (None if degenerate).

    Used to refine the RANSAC winner on its consensus set. Between consecutive
    frames the projective part of the motion is tiny, and when the features
    cover only part of the frame (sky, walls) a least-squares homography's
    perspective terms fit noise and tilt the far reference points of Fig. 2;
    the affine refinement keeps them well conditioned.
    """
    if len(src) < 3:
        return None
    origin = (float(src[:, 0].mean()), float(src[:, 1].mean()))
    return _affine_from(_affine_moments(src, dst, origin), np.ones(len(src), dtype=bool), origin)


def _affine_moments(
    src: NDArray[np.float32], dst: NDArray[np.float32], origin: tuple[float, float]
) -> NDArray[np.float64]:
    """Per-match products (n, 12) whose sums over any subset give that subset's least-squares affine.

    Coordinates relative to ``origin`` (the frame centre, or the points'
    mean) keep the sums well conditioned.
    """
    s, d = src.astype(np.float64), dst.astype(np.float64)
    x, y, u, v = s[:, 0] - origin[0], s[:, 1] - origin[1], d[:, 0] - origin[0], d[:, 1] - origin[1]
    return np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, u, v, x * u, y * u, x * v, y * v], axis=1)


def _affine_from(
    moments: NDArray[np.float64], mask: NDArray[np.bool_], origin: tuple[float, float]
) -> NDArray[np.float64] | None:
    """The least-squares affine of the matches flagged in ``mask`` (:func:`_affine_moments`), or None.

    The normal equations centred on the subset's mean: the linear part from
    the 2x2 scatter of the points, the translation from the means; None for
    fewer than 3 points or (nearly) collinear ones.
    """
    n, sx, sy, sxx, sxy, syy, su, sv, sxu, syu, sxv, syv = (mask.astype(np.float64) @ moments).tolist()
    if n < 3:
        return None
    mx, my, mu, mv = sx / n, sy / n, su / n, sv / n
    cxx, cxy, cyy = sxx - sx * mx, sxy - sx * my, syy - sy * my
    det = cxx * cyy - cxy * cxy
    if not det > 1e-12 * (cxx + cyy) ** 2:
        return None
    cxu, cyu, cxv, cyv = sxu - sx * mu, syu - sy * mu, sxv - sx * mv, syv - sy * mv
    a, b = (cxu * cyy - cyu * cxy) / det, (cyu * cxx - cxu * cxy) / det
    c, d = (cxv * cyy - cyv * cxy) / det, (cyv * cxx - cxv * cxy) / det
    ox, oy = origin
    tx = mu - a * mx - b * my + ox - a * ox - b * oy
    ty = mv - c * mx - d * my + oy - c * ox - d * oy
    return np.array([[a, b, tx], [c, d, ty], [0.0, 0.0, 1.0]])


def _draw_quads(rng: np.random.Generator, n: int, count: int) -> NDArray[np.int64]:
    """``count`` rows of 4 distinct indices in ``range(n)`` (rejection sampling, all rows at once)."""
    out = rng.integers(0, n, size=(count, 4))
    while True:
        ordered = np.sort(out, axis=1)
        bad = np.flatnonzero((ordered[:, 1:] == ordered[:, :-1]).any(axis=1))
        if len(bad) == 0:
            return out
        out[bad] = rng.integers(0, n, size=(len(bad), 4))


def ransac_inliers(
    matches: Matches,
    ref: GreyImage,
    cur: GreyImage,
    *,
    hypotheses: int,
    cost_width: int,
    threshold_px: float,
    rng: np.random.Generator,
    small: SmallPair | None = None,
    patience: int = 0,
    noise_floor: float | None = None,
) -> HomographyFit | None:
    """OpenCV's inlier-count RANSAC (``cv2.findHomography(..., cv2.RANSAC)``).

    Same signature as :func:`ransac_photometric`; ``hypotheses`` caps the
    iterations (OpenCV stops adaptively on its own: ``patience`` and
    ``noise_floor`` are not used). OpenCV seeds its own RNG, reset here from
    ``rng`` so the result is reproducible.
    """
    if len(matches) < 4:
        return None
    cv2.setRNGSeed(int(rng.integers(0, 2**31 - 1)))
    found, mask = cv2.findHomography(
        matches.cur_pts, matches.ref_pts, cv2.RANSAC, threshold_px, maxIters=max(hypotheses, 10), confidence=0.995
    )
    if found is None:
        return None
    h = np.asarray(found, dtype=np.float64)
    if not plausible_homography(h, ref.shape[1], ref.shape[0]):
        return None
    ref_s, cur_s, f = _small_pair(ref, cur, cost_width, small)
    size = (ref_s.shape[1], ref_s.shape[0])
    warped = cv2.warpPerspective(cur_s, _to_small(h, f), size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return HomographyFit(h, int(mask.sum()), photometric_cost(np.asarray(warped, dtype=np.uint8), ref_s,
                                                              max(1, round(0.06 * size[0]))),
                         mask.ravel().astype(bool))


RansacFunction = Callable[..., HomographyFit | None]
RANSAC: dict[str, RansacFunction] = {"photometric": ransac_photometric, "inliers": ransac_inliers}


def analysis_frame(grey: GreyImage, scale: float) -> GreyImage:
    """Downscale a full-resolution grey frame for analysis (INTER_AREA)."""
    if scale >= 1.0:
        return grey
    h, w = grey.shape
    size = (max(16, round(w * scale)), max(16, round(h * scale)))
    return np.asarray(cv2.resize(grey, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def is_blank(grey: GreyImage) -> bool:
    """A black, faded-out or uniform frame (grey std below :data:`BLANK_STD`)."""
    _, std = cv2.meanStdDev(np.ascontiguousarray(grey[::4, ::4]))
    return float(std[0, 0]) < BLANK_STD


def cost_image(grey: GreyImage, half: GreyImage | None, cost_width: int) -> tuple[GreyImage, float]:
    """:func:`downscale` of ``grey``, drawn from its half-size copy when that gives the same picture.

    When the half-size frame is a whole multiple of the cost image on both axes
    (1280x720 -> 640x360 -> 128x72), area means of its 2x2 area means are the
    area means of ``grey``: the same picture up to rounding to whole grey
    levels, from a quarter of the pixels. Otherwise (a box that would straddle
    the half-size pixels) it is drawn from ``grey``. The factor is relative to
    ``grey``.
    """
    h, w = grey.shape
    f = min(1.0, cost_width / w)
    size = (max(8, round(w * f)), max(8, round(h * f)))
    k = w // (2 * size[0])
    if half is None or f >= 1.0 or half.shape != (h // 2, w // 2) or (2 * k * size[0], 2 * k * size[1]) != (w, h):
        return downscale(grey, cost_width)
    small = np.asarray(cv2.resize(half, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)
    return small, size[0] / w


class MotionEstimator:
    """Matcher + RANSAC + similarity, one frame at a time.

    ``step(grey_full)`` takes the full-resolution grey (luma) frame and returns
    the :class:`MotionEstimate` of its motion to the previous frame. The first
    frame after construction or :meth:`reset` returns status ``reference``.
    A blank frame is not used as the next reference: the next frame is
    compared with the last good one.
    """

    def __init__(self, config: EstimationConfig, width: int, height: int) -> None:
        self.config = config
        self.width, self.height = width, height
        self.scale = config.effective_scale(width)
        self._matcher = make_matcher(config.features, config.max_features)
        self._ransac = RANSAC[config.ransac]
        self._patience = config.effective_patience()
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and reseed the RANSAC sampler."""
        self._matcher.reset()
        self._rng = np.random.default_rng(self.config.seed)
        # Another stream for the noise probe, so the estimates do not depend on whether it runs.
        self._probe_rng = np.random.default_rng([self.config.seed, 1])
        self._estimated = 0
        self._prev: GreyImage | None = None
        self._prev_small: GreyImage | None = None
        # The noise floor of the adaptive RANSAC stop: the last estimate's cost.
        self._floor: float | None = None

    @staticmethod
    def _is_cut(small: SmallPair) -> bool:
        ref_s, cur_s, _ = small
        return ref_s.shape == cur_s.shape and float(cv2.absdiff(ref_s, cur_s).mean()) > CUT_DIFFERENCE

    def step(self, grey_full: GreyImage) -> MotionEstimate:
        cfg = self.config
        grey = analysis_frame(grey_full, self.scale)
        if is_blank(grey):
            return MotionEstimate(Status.BLANK, reason="blank or textureless frame")
        prev = self._prev
        # One pyramid per frame: the half-size frame (the KLT's coarse level)
        # and, drawn from it, the grey pair of the photometric cost, shared by
        # the duplicate and cut tests and the RANSAC.
        half = half_size(grey) if min(grey.shape) >= COARSE_MIN_SIDE else None
        small, factor = cost_image(grey, half, cfg.cost_width)
        prev_small, self._prev_small = self._prev_small, small
        pair: SmallPair | None = None
        if prev is not None and prev_small is not None and prev_small.shape == small.shape:
            pair = (prev_small, small, factor)
            if float(cv2.absdiff(prev_small, small).mean()) < DUPLICATE_DIFFERENCE:
                # A repeated picture: keep the previous frame as the reference.
                return MotionEstimate(Status.DUPLICATE, similarity=Similarity(), reason="repeated frame")
        matches = self._matcher.step(grey, half)
        self._prev = grey
        if matches is None or prev is None:
            return MotionEstimate(Status.REFERENCE)
        if matches.n_features < cfg.min_matches:
            return MotionEstimate(Status.FEW_FEATURES, features=matches.n_features, matches=len(matches),
                                  reason=f"{matches.n_features} features")
        if len(matches) < cfg.min_matches:
            if pair is not None and self._is_cut(pair):
                return MotionEstimate(Status.CUT, features=matches.n_features, matches=len(matches),
                                      reason="scene cut")
            return MotionEstimate(Status.FEW_MATCHES, features=matches.n_features, matches=len(matches),
                                  reason=f"{len(matches)} matches")
        fit = self._ransac(matches, prev, grey, hypotheses=cfg.hypotheses, cost_width=cfg.cost_width,
                           threshold_px=cfg.inlier_threshold_px, rng=self._rng, small=pair,
                           patience=self._patience, noise_floor=self._floor if self._patience else None)
        if fit is not None and fit.mask is not None:
            # Points that do not follow the dominant motion (moving objects)
            # are not tracked on: they would crowd out the background.
            self._matcher.keep(fit.mask)
        if fit is None or fit.inliers < max(4, cfg.min_matches // 2):
            if pair is not None and self._is_cut(pair):
                return MotionEstimate(Status.CUT, features=matches.n_features, matches=len(matches),
                                      reason="scene cut")
            return MotionEstimate(Status.DEGENERATE, features=matches.n_features, matches=len(matches),
                                  inliers=0 if fit is None else fit.inliers, reason="no plausible homography")
        ah, aw = grey.shape
        try:
            sim = similarity_from_homography(fit.homography, aw, ah)
        except (ValueError, np.linalg.LinAlgError):
            return MotionEstimate(Status.DEGENERATE, features=matches.n_features, matches=len(matches),
                                  inliers=fit.inliers, reason="degenerate homography")
        # Back to full-resolution pixels (translations scale by the size ratio).
        fx, fy = aw / self.width, ah / self.height
        full = Similarity(sim.angle_rad, sim.log_scale, sim.tx_px / fx, sim.ty_px / fy)
        if not all(math.isfinite(v) for v in full.as_array()):
            return MotionEstimate(Status.DEGENERATE, reason="non-finite motion")
        floor = self._floor
        self._floor = fit.cost
        probe = self._probe(matches, prev, grey, pair, floor, full, fx, fy)
        variances = None
        if fit.mask is not None:
            v = similarity_variances(matches.ref_pts[fit.mask], matches.cur_pts[fit.mask], fit.homography, aw, ah)
            if v is not None:
                variances = (v[0], v[1], v[2] / (fx * fx), v[3] / (fy * fy))
        return MotionEstimate(Status.OK, similarity=full, homography=fit.homography, features=matches.n_features,
                              matches=len(matches), inliers=fit.inliers, cost=fit.cost, variances=variances,
                              probe=probe, shear=axis_shear(fit.homography, aw, ah))

    def _probe(self, matches: Matches, prev: GreyImage, grey: GreyImage, pair: SmallPair | None,
               floor: float | None, full: Similarity, fx: float, fy: float) -> tuple[float, float, float, float] | None:
        """Every ``noise_probe_every``-th estimate: the RANSAC once more on the same matches with the
        probe's own seed stream; the difference of its similarity from ``full`` (None otherwise)."""
        cfg = self.config
        self._estimated += 1
        if not cfg.noise_probe_every or self._estimated % cfg.noise_probe_every:
            return None
        fit = self._ransac(matches, prev, grey, hypotheses=cfg.hypotheses, cost_width=cfg.cost_width,
                           threshold_px=cfg.inlier_threshold_px, rng=self._probe_rng, small=pair,
                           patience=self._patience, noise_floor=floor if self._patience else None)
        if fit is None:
            return None
        ah, aw = grey.shape
        try:
            sim = similarity_from_homography(fit.homography, aw, ah)
        except (ValueError, np.linalg.LinAlgError):
            return None
        d = (sim.angle_rad - full.angle_rad, sim.log_scale - full.log_scale, sim.tx_px / fx - full.tx_px,
             sim.ty_px / fy - full.ty_px)
        return (float(d[0]), float(d[1]), float(d[2]), float(d[3])) if all(map(math.isfinite, d)) else None
