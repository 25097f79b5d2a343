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

    def step(self, grey: GreyImage) -> Matches | None: ...

    def keep(self, mask: NDArray[np.bool_]) -> None:
        """Keep only the current points flagged True (the last matches' inliers)."""


def _min_distance(width: int, height: int) -> int:
    return max(4, int(round(min(width, height) / 60)))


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
    """

    name = "klt"

    def __init__(self, max_features: int = 400, forward_backward: bool = False) -> None:
        self.max_features = max_features
        self.forward_backward = forward_backward
        self._prev: GreyImage | None = None
        self._tracked: NDArray[np.float32] = _EMPTY
        self._lk = dict(winSize=(15, 15), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03))

    def reset(self) -> None:
        self._prev = None
        self._tracked = _EMPTY

    def _top_up(self, grey: GreyImage, pts: NDArray[np.float32]) -> NDArray[np.float32]:
        if len(pts) >= 0.7 * self.max_features:
            return pts
        h, w = grey.shape
        md = _min_distance(w, h)
        mask = np.full((h, w), 255, np.uint8)
        for x, y in pts:
            cv2.circle(mask, (int(round(x)), int(round(y))), md, 0, -1)
        new = cv2.goodFeaturesToTrack(
            grey, maxCorners=self.max_features - len(pts), qualityLevel=0.01, minDistance=md, blockSize=7, mask=mask
        )
        if new is None or len(new) == 0:
            return pts
        return np.vstack([pts, new.reshape(-1, 2).astype(np.float32)])

    def step(self, grey: GreyImage) -> Matches | None:
        prev, self._prev = self._prev, grey
        if prev is None:
            self._tracked = _EMPTY
            return None
        # Corners live on the previous frame: the survivors, topped up.
        p0 = self._top_up(prev, self._tracked).reshape(-1, 1, 2)
        if len(p0) == 0:
            self._tracked = _EMPTY
            return Matches(_EMPTY, _EMPTY, 0)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, grey, p0, None, **self._lk)  # type: ignore[call-overload]
        h, w = grey.shape
        q = p1.reshape(-1, 2)
        inside = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1)
        good = (st1.ravel() == 1) & inside
        if self.forward_backward:
            p0r, st2, _ = cv2.calcOpticalFlowPyrLK(grey, prev, p1, None, **self._lk)  # type: ignore[call-overload]
            fb = np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1)
            good &= (st2.ravel() == 1) & (fb < 1.0)
        ref, cur = p0.reshape(-1, 2)[good], q[good]
        self._tracked = np.ascontiguousarray(cur, dtype=np.float32)
        return Matches(ref, cur, int(len(p0)))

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

    def step(self, grey: GreyImage) -> Matches | None:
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


MATCHERS: dict[str, type[KltMatcher] | type[OrbMatcher] | type[SiftMatcher]] = {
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
