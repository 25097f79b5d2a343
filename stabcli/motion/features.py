"""Feature detection and matching between consecutive frames (paper section 2.1).

Each matcher is a small stateful class: it keeps what it computed on the
previous frame (keypoints and descriptors, or corners) so every frame is
analysed once. ``step(grey)`` returns the correspondences between the previous
frame and ``grey`` (``None`` for the first frame after a reset).

Registry: :data:`MATCHERS` maps the names accepted by ``--features`` to classes.
SURF is not offered: the opencv-python(-headless) wheels do not include the
non-free contrib module that has it.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from stabcli.errors import ConfigError
from stabcli.types import GreyImage, Matches

_EMPTY = np.zeros((0, 2), np.float32)


class FeatureMatcher(Protocol):
    """Protocol of the matchers in :data:`MATCHERS`."""

    name: str

    def reset(self) -> None: ...

    def step(self, grey: GreyImage, half: GreyImage | None = None) -> Matches | None: ...

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Keep only the current points flagged True (the last matches' inliers)."""


def _min_distance(width: int, height: int) -> int:
    return max(4, round(min(width, height) / 60))


#: Frames whose shorter side is at least this many pixels are tracked coarse to
#: fine: first at half size, then refined by one pass at full size (below).
COARSE_MIN_SIDE = 240

_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)


def half_size(grey: GreyImage) -> GreyImage:
    """``grey`` at half size (INTER_AREA: 2x2 means), the coarse level of the KLT tracker.

    Pixel-centre convention of ``cv2.resize``: a point ``p`` of ``grey`` is at
    ``(p + 0.5) * f - 0.5`` in the half-size image, ``f`` = the size ratio per axis.
    """
    h, w = grey.shape
    size = (max(1, w // 2), max(1, h // 2))
    return np.asarray(cv2.resize(grey, size, interpolation=cv2.INTER_AREA), dtype=np.uint8)


def _away_from(
    pts: NDArray[np.float32], shape: tuple[int, ...], radius: int, half: GreyImage | None
) -> NDArray[np.uint8] | None:
    """A detection mask: 0 within ``radius`` px of ``pts``, 255 elsewhere (None without points).

    The disks are drawn at once, without a loop over the points: their centre
    pixels set to 0, then the mask eroded by a disk. With the half-size frame
    this is done at half size and the mask enlarged (the full-size erosion by
    a 25 px disk costs a few ms at 720p, the half-size one a tenth of it).
    """
    if len(pts) == 0:
        return None
    h, w = int(shape[0]), int(shape[1])
    mh, mw, r = h, w, radius
    if half is not None:
        mh, mw = half.shape
        r = max(1, round(radius * mw / w))
    f = np.array([mw / w, mh / h])
    ij = np.clip(np.rint((pts + 0.5) * f - 0.5).astype(np.int64), 0, [mw - 1, mh - 1])
    centres = np.full((mh, mw), 255, np.uint8)
    centres[ij[:, 1], ij[:, 0]] = 0
    mask = cv2.erode(centres, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
    if (mh, mw) != (h, w):
        mask = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
    return np.asarray(mask, np.uint8)


#: Cells of the grid :func:`spread` shares the corners over (columns, rows).
GRID = (8, 5)
#: A cell keeps at most this many times its even share of ``max_features``.
CELL_SHARE = 2.0


def spread(kept: NDArray[np.float32], candidates: NDArray[np.float32], width: int, height: int,
           total: int) -> NDArray[np.float32]:
    """At most ``total`` points, no grid cell holding more than :data:`CELL_SHARE` times its share.

    ``kept`` (tracked points) come first, then ``candidates`` in their order
    (``goodFeaturesToTrack``'s: strongest first), each while its cell of a
    :data:`GRID` over the frame has room. Corners crowd where the texture is
    strongest: a small, sharply textured object moving across a blurred or
    plain background can hold most of them, and then the dominant motion the
    estimator finds is that object's. With a cap per cell the background keeps
    its say however weak its texture; a frame textured in only a few cells has
    fewer points rather than all of them in one place.
    """
    points = np.vstack([kept, candidates]) if len(candidates) else kept
    if len(points) == 0:
        return points
    gx, gy = GRID
    cap = max(1, math.ceil(CELL_SHARE * total / (gx * gy)))
    cx = np.clip((points[:, 0] * gx / max(width, 1)).astype(np.int64), 0, gx - 1)
    cy = np.clip((points[:, 1] * gy / max(height, 1)).astype(np.int64), 0, gy - 1)
    cell = cy * gx + cx
    # Rank of each point within its cell, in the order given (a stable sort keeps that order).
    order = np.argsort(cell, kind="stable")
    sorted_cells = cell[order]
    starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
    rank = np.empty(len(points), dtype=np.int64)
    rank[order] = np.arange(len(points)) - starts
    keep = np.flatnonzero(rank < cap)[:total]
    return np.ascontiguousarray(points[keep], dtype=np.float32)


class KltMatcher:
    """GFTT corners tracked by pyramidal Lucas-Kanade from frame to frame.

    Corners found on a frame are tracked into the next frame, and the tracked
    positions are tracked on again (the classic KLT tracker); new corners are
    detected, away from the surviving ones, only when fewer than 70 % of
    ``max_features`` survive. Corners that the estimator finds outside the
    dominant motion (:meth:`keep`) are dropped, so moving objects do not
    crowd out the background. An optional forward-backward check (track back,
    require the round trip within 1 px) is off by default: with inlier-only
    tracking it did not change the accumulated drift on synthetic flights with
    moving objects (benchmarks/bench_features.py) and it doubles the cost.

    Frames whose shorter side is at least :data:`COARSE_MIN_SIDE` px are
    tracked coarse to fine, for about 60 % of the CPU of the full-size
    pyramid: four pyramid levels of the half-size frame with a 9 px window
    (18 px of the full frame, where the full-size pyramid uses 15 px at every
    level) find each point to within a fraction of a pixel, and that seeds
    one Lucas-Kanade pass on the full-size frame with the 15 px window: the
    last level of the full-size pyramid, which gives the precision (the
    points end within a few thousandths of a pixel of the full-size
    pyramid's). The search range is at least that of the full-size pyramid.
    The half-size frame is made once per frame (:func:`half_size`; the
    estimator passes it in, and also draws the photometric cost image from
    it) and kept as the next frame's reference. All points are refined: the
    ones off the dominant motion are dropped after every frame
    (:meth:`keep`), so nearly all the points tracked are the last frame's
    inliers anyway.
    """

    name = "klt"

    def __init__(self, max_features: int = 400, forward_backward: bool = False) -> None:
        self.max_features = max_features
        self.forward_backward = forward_backward
        self._prev: GreyImage | None = None
        self._prev_half: GreyImage | None = None
        self._tracked: NDArray[np.float32] = _EMPTY
        self._lk: dict[str, Any] = {"winSize": (15, 15), "maxLevel": 3, "criteria": _CRITERIA}
        # Coarse to fine: four pyramid levels of the half-size frame (9 px
        # window), then the full-size frame only (the full-size pyramid's last
        # level), started from the coarse result.
        self._lk_coarse: dict[str, Any] = {"winSize": (9, 9), "maxLevel": 3, "criteria": _CRITERIA}
        self._lk_fine: dict[str, Any] = {"winSize": (15, 15), "maxLevel": 0, "criteria": _CRITERIA,
                                         "flags": cv2.OPTFLOW_USE_INITIAL_FLOW}

    def reset(self) -> None:
        self._prev = None
        self._prev_half = None
        self._tracked = _EMPTY

    def _top_up(self, grey: GreyImage, half: GreyImage | None, pts: NDArray[np.float32]) -> NDArray[np.float32]:
        """``pts`` and, when fewer than 70 % of ``max_features`` survive, new corners away from them,
        spread over the frame (:func:`spread`)."""
        if len(pts) >= 0.7 * self.max_features:
            return pts
        h, w = grey.shape
        md = _min_distance(w, h)
        # More candidates than needed, so that the ones of sparse cells can be kept.
        new = cv2.goodFeaturesToTrack(
            grey, maxCorners=2 * self.max_features, qualityLevel=0.01, minDistance=md, blockSize=7,
            mask=_away_from(pts, grey.shape, md, half),
        )
        fresh = _EMPTY if new is None else np.asarray(new, np.float32).reshape(-1, 2)
        return spread(pts, fresh, w, h, self.max_features)

    def _track(
        self,
        prev: GreyImage,
        cur: GreyImage,
        p0: NDArray[np.float32],
        prev_half: GreyImage | None,
        cur_half: GreyImage | None,
    ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Positions in ``cur`` of the points ``p0`` (n, 2) of ``prev``, and which were tracked."""
        if prev_half is None or cur_half is None:
            found, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0.reshape(-1, 1, 2), None, **self._lk)
            tracked: NDArray[np.float32] = np.asarray(found, np.float32).reshape(-1, 2)
            return tracked, np.asarray(st).ravel() == 1
        h, w = prev.shape
        f = np.array([prev_half.shape[1] / w, prev_half.shape[0] / h], np.float32)
        q0 = (p0 + 0.5) * f - 0.5
        q1, st_c, _ = cv2.calcOpticalFlowPyrLK(prev_half, cur_half, q0.reshape(-1, 1, 2), None, **self._lk_coarse)
        ok: NDArray[np.bool_] = np.asarray(st_c).ravel() == 1
        p1: NDArray[np.float32] = np.asarray((np.asarray(q1, np.float32).reshape(-1, 2) + 0.5) / f - 0.5, np.float32)
        if ok.any():
            idx = np.flatnonzero(ok)
            seed = np.ascontiguousarray(p1[idx].reshape(-1, 1, 2))
            start = np.ascontiguousarray(p0[idx].reshape(-1, 1, 2))
            fine, st_f, _ = cv2.calcOpticalFlowPyrLK(prev, cur, start, seed, **self._lk_fine)
            p1[idx] = np.asarray(fine, np.float32).reshape(-1, 2)
            ok[idx] = np.asarray(st_f).ravel() == 1
        return p1, ok

    def step(self, grey: GreyImage, half: GreyImage | None = None) -> Matches | None:
        """Matches with the previous frame (None on the first frame after a reset).

        ``half`` is ``half_size(grey)`` when the caller has it (frames of at
        least :data:`COARSE_MIN_SIDE` px); it is made here otherwise.
        """
        if min(grey.shape) >= COARSE_MIN_SIDE:
            half = half_size(grey) if half is None else half
        else:
            half = None
        prev, self._prev = self._prev, grey
        prev_half, self._prev_half = self._prev_half, half
        if prev is None:
            self._tracked = _EMPTY
            return None
        # Corners live on the previous frame: the survivors, topped up.
        p0 = np.ascontiguousarray(self._top_up(prev, prev_half, self._tracked), dtype=np.float32).reshape(-1, 2)
        if len(p0) == 0:
            self._tracked = _EMPTY
            return Matches(_EMPTY, _EMPTY, 0)
        if (prev_half is None) != (half is None):
            prev_half = half = None
        q, good = self._track(prev, grey, p0, prev_half, half)
        h, w = grey.shape
        good &= (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        if self.forward_backward:
            back, ok_back = self._track(grey, prev, q, half, prev_half)
            good &= ok_back & (np.linalg.norm(p0 - back, axis=1) < 1.0)
        ref, cur = p0[good], q[good]
        self._tracked = np.ascontiguousarray(cur, dtype=np.float32)
        return Matches(ref, cur, len(p0))

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Stop tracking the current points outside ``mask`` (e.g. on moving objects)."""
        if len(mask) == len(self._tracked):
            self._tracked = self._tracked[mask]


class _DescriptorMatcher:
    """Shared logic of descriptor-based matchers (detect once per frame)."""

    name = "descriptor"

    def __init__(self) -> None:
        self._prev_kp: NDArray[np.float32] | None = None
        self._prev_desc: NDArray[Any] | None = None

    def reset(self) -> None:
        self._prev_kp = None
        self._prev_desc = None

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Descriptors are re-detected on every frame: nothing to drop."""

    def _detect(self, grey: GreyImage) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
        raise NotImplementedError

    def _match(self, d_prev: NDArray[Any], d_cur: NDArray[Any]) -> list[tuple[int, int]]:
        raise NotImplementedError

    def step(self, grey: GreyImage, half: GreyImage | None = None) -> Matches | None:
        """Matches with the previous frame's keypoints (``half`` is not used)."""
        kp, desc = self._detect(grey)
        prev_kp, prev_desc = self._prev_kp, self._prev_desc
        first = prev_kp is None
        self._prev_kp, self._prev_desc = kp, desc
        if first:
            return None
        n = int(kp.shape[0])
        if desc is None or prev_desc is None or n < 2 or prev_kp is None or prev_kp.shape[0] < 2:
            return Matches(_EMPTY, _EMPTY, n)
        pairs = self._match(prev_desc, desc)
        if not pairs:
            return Matches(_EMPTY, _EMPTY, n)
        idx = np.array(pairs, dtype=np.int64)
        return Matches(prev_kp[idx[:, 0]], kp[idx[:, 1]], n)


class OrbMatcher(_DescriptorMatcher):
    """ORB keypoints, Hamming nearest neighbour with a cross-check."""

    name = "orb"

    def __init__(self, max_features: int = 400) -> None:
        super().__init__()
        self._orb = cv2.ORB.create(nfeatures=max(2 * max_features, 500))
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)

    def _detect(self, grey: GreyImage) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
        kps, desc = self._orb.detectAndCompute(grey, None)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        return pts, desc

    def _match(self, d_prev: NDArray[Any], d_cur: NDArray[Any]) -> list[tuple[int, int]]:
        return [(m.queryIdx, m.trainIdx) for m in self._bf.match(d_prev, d_cur)]


class SiftMatcher(_DescriptorMatcher):
    """SIFT keypoints, L2 nearest neighbour with Lowe's ratio test (0.75)."""

    name = "sift"

    def __init__(self, max_features: int = 400) -> None:
        super().__init__()
        self._sift = cv2.SIFT.create(nfeatures=max(2 * max_features, 500))
        self._bf = cv2.BFMatcher(cv2.NORM_L2)

    def _detect(self, grey: GreyImage) -> tuple[NDArray[np.float32], NDArray[Any] | None]:
        kps, desc = self._sift.detectAndCompute(grey, None)
        pts = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
        return pts, desc

    def _match(self, d_prev: NDArray[Any], d_cur: NDArray[Any]) -> list[tuple[int, int]]:
        out = []
        for pair in self._bf.knnMatch(d_prev, d_cur, k=2):
            if len(pair) == 2 and pair[0].distance < 0.75 * pair[1].distance:
                out.append((pair[0].queryIdx, pair[0].trainIdx))
        return out


MATCHERS: dict[str, type[KltMatcher | OrbMatcher | SiftMatcher]] = {
    "klt": KltMatcher,
    "orb": OrbMatcher,
    "sift": SiftMatcher,
}


def make_matcher(name: str, max_features: int = 400) -> FeatureMatcher:
    """Instantiate the matcher registered under ``name``.

    Raises
    ------
    ConfigError
        ``name`` is not registered (SURF, BRISK and AKAZE are not in the OpenCV wheels).
    """
    try:
        factory = MATCHERS[name]
    except KeyError:
        raise ConfigError(f"unknown feature type {name!r} (choose from {', '.join(MATCHERS)})") from None
    return factory(max_features)
