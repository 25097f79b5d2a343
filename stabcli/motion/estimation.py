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
  picture about as well.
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

from stabcli.config import EstimationConfig
from stabcli.motion.features import make_matcher
from stabcli.motion.geometry import Similarity, similarity_from_homography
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
    Written with Python scalars: it runs for every RANSAC hypothesis.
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
    # Pixel-centre convention of cv2.resize: p_s = f (p + 0.5) - 0.5, i.e. D p;
    # the small-image homography is D H D^-1.
    o = 0.5 * f - 0.5
    d = np.array([[f, 0.0, o], [0.0, f, o], [0.0, 0.0, 1.0]])
    d_inv = np.array([[1 / f, 0.0, -o / f], [0.0, 1 / f, -o / f], [0.0, 0.0, 1.0]])
    return np.asarray(d @ h @ d_inv, dtype=np.float64)


def _inlier_mask(h: NDArray[np.float64], cur: NDArray[np.float32], ref: NDArray[np.float32], thr: float) -> NDArray[np.bool_]:
    proj = cv2.perspectiveTransform(cur.reshape(-1, 1, 2).astype(np.float64), h).reshape(-1, 2)
    return np.asarray(np.linalg.norm(proj - ref, axis=1) < thr)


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
) -> HomographyFit | None:
    """Algorithm 1: the 4-point homography of minimum photometric cost.

    Parameters
    ----------
    matches : Matches
        Correspondences reference (previous) <- current, analysis pixels.
    ref, cur : array, shape (H, W), uint8
        Reference and current analysis frames.
    hypotheses : int
        Number of random 4-point hypotheses ``N``.
    cost_width : int
        Width of the grey pair the cost ``J_j`` is evaluated on.
    threshold_px : float
        Reprojection threshold defining the winner's consensus set.
    rng : numpy.random.Generator
    small : (ref_small, cur_small, factor), optional
        The downscaled pair, when the caller already has it.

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
    best: tuple[float, NDArray[np.float64]] | None = None

    def cost_of(h: NDArray[np.float64]) -> float:
        warped = cv2.warpPerspective(cur_s, _to_small(h, f), size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return photometric_cost(np.asarray(warped, dtype=np.uint8), ref_s, margin)

    # All samples drawn at once: 4 distinct indices per hypothesis.
    samples = np.argsort(rng.random((hypotheses, n)), axis=1)[:, :4] if n <= 64 else _draw_quads(rng, n, hypotheses)
    for idx in samples:
        try:
            h = np.asarray(cv2.getPerspectiveTransform(src[idx], dst[idx]), dtype=np.float64)
        except cv2.error:
            continue
        if not plausible_homography(h, w_img, h_img):
            continue
        c = cost_of(h)
        if best is None or c < best[0]:
            best = (c, h)
    if best is None:
        return None
    cost, h = best
    # Re-estimate on the winner's consensus set (least squares, twice, as in
    # locally optimised RANSAC): the 4-point winner selects *which* motion,
    # the consensus set gives it sub-pixel precision. The re-estimate is kept
    # unless it explains the picture clearly worse (it slid to another motion).
    mask = _inlier_mask(h, src, dst, threshold_px)
    inliers = int(mask.sum())
    best_h = h
    # The threshold shrinks while refining (threshold, /2, /4): matches on
    # slowly moving objects pass the first test but not the tight ones, so
    # they do not bias the least-squares fit.
    for shrink in (1.0, 0.5, 0.25):
        if int(mask.sum()) < 8:
            break
        refined = fit_affine(src[mask], dst[mask])
        if refined is None or not plausible_homography(refined, w_img, h_img):
            break
        tight = _inlier_mask(refined, src, dst, max(0.3, threshold_px * shrink * 0.5))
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
        final = _inlier_mask(best_h, src, dst, threshold_px)
        if int(final.sum()) >= inliers or rc <= cost * 1.1 + 0.05:
            return HomographyFit(best_h, int(final.sum()), rc, final)
    return HomographyFit(h, inliers, cost, _inlier_mask(h, src, dst, threshold_px))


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
    design = np.hstack([src.astype(np.float64), np.ones((len(src), 1))])
    sol, _, rank, _ = np.linalg.lstsq(design, dst.astype(np.float64), rcond=None)
    if rank < 3:
        return None
    out = np.eye(3)
    out[:2, :] = sol.T
    return out


def _draw_quads(rng: np.random.Generator, n: int, count: int) -> NDArray[np.int64]:
    """``count`` rows of 4 distinct indices in ``range(n)`` (rejection sampling)."""
    out = rng.integers(0, n, size=(count, 4))
    for row in out:
        while len(set(row.tolist())) < 4:
            row[:] = rng.integers(0, n, size=4)
    return out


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
) -> HomographyFit | None:
    """OpenCV's inlier-count RANSAC (``cv2.findHomography(..., cv2.RANSAC)``).

    Same signature as :func:`ransac_photometric`; ``hypotheses`` caps the
    iterations. OpenCV seeds its own RNG, reset here from ``rng`` so the
    result is reproducible.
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
    small = grey[::4, ::4]
    return float(small.std()) < BLANK_STD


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
        self.reset()

    def reset(self) -> None:
        """Forget the previous frame and reseed the RANSAC sampler."""
        self._matcher.reset()
        self._rng = np.random.default_rng(self.config.seed)
        self._prev: GreyImage | None = None
        self._prev_small: GreyImage | None = None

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
        # The grey pair of the photometric cost, downscaled once per frame and
        # shared by the duplicate and cut tests and the RANSAC.
        small, factor = downscale(grey, cfg.cost_width)
        prev_small, self._prev_small = self._prev_small, small
        pair: SmallPair | None = None
        if prev is not None and prev_small is not None and prev_small.shape == small.shape:
            pair = (prev_small, small, factor)
            if float(cv2.absdiff(prev_small, small).mean()) < DUPLICATE_DIFFERENCE:
                # A repeated picture: keep the previous frame as the reference.
                return MotionEstimate(Status.DUPLICATE, similarity=Similarity(), reason="repeated frame")
        matches = self._matcher.step(grey)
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
                           threshold_px=cfg.inlier_threshold_px, rng=self._rng, small=pair)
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
        return MotionEstimate(Status.OK, similarity=full, homography=fit.homography, features=matches.n_features,
                              matches=len(matches), inliers=fit.inliers, cost=fit.cost)
