"""``subspace``: Liu et al. 2011, simplified: KLT tracks, a moving rank-r factorisation,
smoothed eigen-trajectories, one similarity per frame."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from stabcli.errors import ConfigError
from stabcli.geometry import Similarity, image_centre, invert_similarity, matrix_similarity, similarity_matrix
from stabcli.smoothers.base import SmootherBase
from stabcli.types import FloatArray, MotionTrack


def track_features(
    greys: Iterable[NDArray[np.uint8]],
    max_corners: int = 300,
    quality: float = 0.01,
    min_distance_px: float = 8.0,
    redetect_fraction: float = 0.7,
    fb_threshold_px: float = 1.0,
    win_size: int = 21,
    max_level: int = 3,
    min_length: int = 2,
) -> NDArray[np.float32]:
    """KLT feature tracks through a sequence of grey frames.

    Corners (``cv2.goodFeaturesToTrack``) are followed frame to frame by
    pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``) with a
    forward-backward check; a track ends when it is lost, fails the check or
    leaves the frame, and is never resumed. Whenever fewer than
    ``redetect_fraction * max_corners`` tracks are alive, new corners are
    detected away from the living ones (``min_distance_px``) and start new
    tracks.

    Parameters
    ----------
    greys : iterable of array, shape (H, W), uint8
        The frames (BGR frames are converted).
    max_corners : int
        Tracks alive at most at once.
    min_length : int
        Tracks observed in fewer frames are dropped.

    Returns
    -------
    array, shape (n_frames, n_tracks, 2), float32
        ``(x, y)`` in the frames' pixels, NaN where a track is not observed
        (each track covers one contiguous range of frames). Memory is
        ``8 * n_frames * n_tracks`` bytes: for long clips track downscaled
        frames or split the clip, and scale the result back to full
        resolution before :func:`subspace_from_tracks` / :class:`MotionTrack`.
    """
    histories: list[tuple[int, list[tuple[float, float]]]] = []  # (first frame, positions)
    pts = np.zeros((0, 1, 2), dtype=np.float32)
    ids: list[int] = []
    prev: NDArray[Any] | None = None
    lk: dict[str, Any] = {
        "winSize": (win_size, win_size), "maxLevel": max_level,
        "criteria": (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01),
    }
    n_frames = 0
    for f, frame in enumerate(greys):
        cur = np.ascontiguousarray(frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
        h, w = cur.shape[:2]
        n_frames = f + 1
        if prev is not None and len(ids):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, cur, pts, None, **lk)
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(cur, prev, nxt, None, **lk)
            fb = np.linalg.norm((back - pts).reshape(-1, 2), axis=1)
            p = nxt.reshape(-1, 2)
            keep = ((st.ravel() == 1) & (st_b.ravel() == 1) & (fb < fb_threshold_px)
                    & (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1))
            pts = nxt[keep]
            ids = [i for i, k in zip(ids, keep) if k]
            for i, q in zip(ids, pts.reshape(-1, 2)):
                histories[i][1].append((float(q[0]), float(q[1])))
        if len(ids) < redetect_fraction * max_corners:
            mask = np.full((h, w), 255, dtype=np.uint8)
            for q in pts.reshape(-1, 2):
                cv2.circle(mask, (round(float(q[0])), round(float(q[1]))), math.ceil(min_distance_px), 0, -1)
            want = max_corners - len(ids)
            new = cv2.goodFeaturesToTrack(cur, want, quality, min_distance_px, mask=mask)
            if new is not None and len(new):
                new = new.astype(np.float32).reshape(-1, 1, 2)
                for q in new.reshape(-1, 2):
                    ids.append(len(histories))
                    histories.append((f, [(float(q[0]), float(q[1]))]))
                pts = np.concatenate([pts, new], axis=0)
        prev = cur
    kept = [hist for hist in histories if len(hist[1]) >= min_length]
    out = np.full((n_frames, len(kept), 2), np.nan, dtype=np.float32)
    for j, (start, pos) in enumerate(kept):
        out[start:start + len(pos), j] = np.asarray(pos, dtype=np.float32)
    return out


def fit_similarity(src: FloatArray, dst: FloatArray) -> FloatArray:
    """Least-squares similarity ``dst ~ s R src + t`` (closed form), 3x3 matrix.

    Exact identity for ``src == dst``. Needs at least 2 distinct points
    (otherwise the translation of the centroids only).
    """
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    a_, b_ = src - cs, dst - cd
    den = float(np.sum(a_ * a_))
    if den > 0:
        a = float(np.sum(a_[:, 0] * b_[:, 0] + a_[:, 1] * b_[:, 1])) / den
        b = float(np.sum(a_[:, 0] * b_[:, 1] - a_[:, 1] * b_[:, 0])) / den
    else:
        a, b = 1.0, 0.0
    lin = np.array([[a, -b], [b, a]])
    out = np.eye(3)
    out[:2, :2] = lin
    out[:2, 2] = cd - lin @ cs
    return out


def subspace_from_tracks(
    tracks: NDArray[np.floating[Any]],
    window: int = 50,
    rank: int = 9,
    smooth_sigma: float | None = None,
    min_tracks: int = 8,
    ransac_threshold_px: float = 3.0,
    ridge: float = 1e-6,
) -> FloatArray:
    """Per-frame corrections by subspace video stabilization (Liu et al. 2011), simplified.

    For every frame ``f``:

    1. Take the window of frames ``f - h .. f + h`` with ``h = window // 2``,
       shrunk symmetrically near the ends of the clip, and further (halved)
       while fewer than ``min_tracks`` tracks cover the whole window.
    2. Trajectory matrix of the complete tracks, as displacements from their
       position at ``f``: ``M`` (``2 n_c`` x ``k``, x and y rows). Its
       rank-``r`` factorisation ``M ~ C E`` (``r = min(rank, k, 2 n_c)``)
       gives the eigen-trajectories ``E`` (``r`` x ``k``, top right singular
       vectors) and the coefficients ``C = M E^T``.
    3. Partial tracks observed at ``f`` and in at least ``r + 1`` frames of
       the window get their coefficients by (ridge-regularised) least squares
       on the frames where they are observed, against the same ``E``.
    4. The eigen-trajectories are smoothed over time by a Gaussian of
       ``smooth_sigma`` frames centred at ``f`` (weights over the window,
       normalised): ``E_s = E g``; the smoothed displacements ``C E_s`` give
       the smoothed track positions at ``f``.
    5. The correction is the similarity from the original to the smoothed
       positions: RANSAC inliers of ``cv2.estimateAffinePartial2D``, then a
       closed-form least-squares fit on them (:func:`fit_similarity`).

    Simplifications against the paper: the factorisation is recomputed in a
    window centred on every frame instead of the incremental moving
    factorisation with one global ``E``, the smoothing kernel is confined to
    that window, and the output is one similarity per frame, not the
    content-preserving warp. The output at ``f`` uses frames up to ``f + h``
    (latency ``window // 2`` frames).

    Parameters
    ----------
    tracks : array, shape (n_frames, n_tracks, 2)
        Track positions, pixels, NaN where missing (:func:`track_features`).
    window : int
        Window length, frames (paper: 50).
    rank : int
        Subspace rank (paper: 9).
    smooth_sigma : float, optional
        Gaussian std of the eigen-trajectory smoothing, frames (default
        ``window / 5``).
    min_tracks : int
        Fewest complete tracks a window must contain (else identity at frames
        where even a one-frame window has too few).
    ransac_threshold_px : float
        RANSAC threshold of the similarity fit, pixels.
    ridge : float
        Regularisation of the partial-track least squares.

    Returns
    -------
    array, shape (n_frames, 3, 3)
        Correction ``C_f`` (frame ``f`` pixels -> stabilized pixels).
    """
    tr = np.asarray(tracks, dtype=np.float64)
    if tr.ndim != 3 or tr.shape[2] != 2:
        raise ValueError("tracks must have shape (n_frames, n_tracks, 2)")
    if window < 1 or rank < 1:
        raise ValueError("window and rank must be positive")
    n_f = tr.shape[0]
    sigma = float(smooth_sigma) if smooth_sigma is not None else window / 5.0
    half = window // 2
    observed = np.all(np.isfinite(tr), axis=2)  # (F, N)
    out = np.tile(np.eye(3), (n_f, 1, 1))
    for f in range(n_f):
        here = observed[f]
        if int(here.sum()) < 2:
            continue
        h = min(half, f, n_f - 1 - f)
        while True:
            obs = observed[f - h:f + h + 1]
            complete = np.all(obs, axis=0)
            if int(complete.sum()) >= min_tracks or h == 0:
                break
            h //= 2
        if h == 0:
            continue  # no smoothing possible: identity
        k = 2 * h + 1
        win = tr[f - h:f + h + 1]  # (k, N, 2)
        disp = win - tr[f][None]  # displacement from the position at f (NaN where missing)
        comp = np.flatnonzero(complete)
        m_c = disp[:, comp, :].transpose(1, 2, 0).reshape(2 * comp.size, k)  # rows: x0, y0, x1, y1, ...
        r = min(rank, k, m_c.shape[0])
        # Top-r right singular vectors of m_c from its k x k Gram matrix.
        _, vecs = scipy.linalg.eigh(m_c.T @ m_c, subset_by_index=[k - r, k - 1])
        e = vecs[:, ::-1].T  # (r, k) orthonormal eigen-trajectories
        j = np.arange(-h, h + 1, dtype=np.float64)
        g = np.exp(-0.5 * (j / sigma) ** 2) if sigma > 0 else (j == 0).astype(np.float64)
        g /= g.sum()
        e_s = e @ g  # (r,)
        smooth_c = ((m_c @ e.T) @ e_s).reshape(comp.size, 2)
        src = [tr[f, comp]]
        dst = [tr[f, comp] + smooth_c]
        part = np.flatnonzero(here & ~complete & (obs.sum(axis=0) >= r + 1))
        if part.size:
            w = obs[:, part].astype(np.float64)  # (k, P)
            d = np.nan_to_num(disp[:, part, :])  # (k, P, 2)
            a_mat = np.einsum("rt,tp,st->prs", e, w, e) + ridge * np.eye(r)[None]
            rhs = np.einsum("rt,tp,tpc->prc", e, w, d)
            coef = np.linalg.solve(a_mat, rhs)  # (P, r, 2)
            smooth_p = np.einsum("prc,r->pc", coef, e_s)
            src.append(tr[f, part])
            dst.append(tr[f, part] + smooth_p)
        s_pts = np.concatenate(src, axis=0)
        d_pts = np.concatenate(dst, axis=0)
        inliers = np.ones(s_pts.shape[0], dtype=bool)
        if s_pts.shape[0] >= 3 and np.any(d_pts != s_pts):
            _, mask = cv2.estimateAffinePartial2D(
                s_pts.astype(np.float32), d_pts.astype(np.float32),
                method=cv2.RANSAC, ransacReprojThreshold=ransac_threshold_px)
            if mask is not None and int(mask.sum()) >= 2:
                inliers = mask.ravel().astype(bool)
        out[f] = fit_similarity(s_pts[inliers], d_pts[inliers])
    return out


def intended_from_corrections(poses: FloatArray, corrections: FloatArray, width: int, height: int) -> FloatArray:
    """Intended path ``N_k = M_k C_k^{-1}`` from measured poses and corrections.

    Parameters
    ----------
    poses : array, shape (n, 4)
        Measured ``M_k`` as ``[angle_rad, log_scale, tx_px, ty_px]``.
    corrections : array, shape (n, 3, 3)
        ``C_k`` (frame pixels -> stabilized pixels).

    Returns
    -------
    array, shape (n, 4)
        Angles kept continuous with the measured ones.
    """
    centre = image_centre(width, height)
    out = np.empty_like(np.asarray(poses, dtype=np.float64))
    for k in range(out.shape[0]):
        corr = corrections[k]
        if np.array_equal(corr, np.eye(3)):
            out[k] = poses[k]
            continue
        m = similarity_matrix(Similarity.from_array(poses[k]), centre)
        s = matrix_similarity(m @ invert_similarity(corr), centre)
        angle = float(poses[k, 0]) + math.remainder(s.angle_rad - float(poses[k, 0]), 2.0 * math.pi)
        out[k] = (angle, s.log_scale, s.tx_px, s.ty_px)
    return out


class SubspaceSmoother(SmootherBase):
    """``subspace``: :func:`subspace_from_tracks` on ``track.tracks`` (offline).

    The corrections ``C_k`` become the intended path ``N_k = M_k C_k^{-1}``
    (:func:`intended_from_corrections`), so that the usual ``N_k^{-1} M_k``
    gives them back. Needs feature tracks in the track's full-resolution
    pixels (:func:`track_features`). Latency ``window // 2`` frames.
    """

    causal = False
    needs_tracks = True

    def __init__(self, window: int = 50, rank: int = 9, smooth_sigma: float | None = None,
                 min_tracks: int = 8, ransac_threshold_px: float = 3.0) -> None:
        if int(window) < 1 or int(rank) < 1:
            raise ConfigError("subspace window and rank must be positive integers")
        self.window, self.rank = int(window), int(rank)
        self.smooth_sigma = smooth_sigma
        self.min_tracks = int(min_tracks)
        self.ransac_threshold_px = float(ransac_threshold_px)
        self.latency_frames = self.window // 2
        self.description = (
            f"subspace stabilization (Liu et al. 2011, simplified): rank {self.rank}, "
            f"window {self.window} frames (offline)"
        )

    def latency_at(self, fps: float) -> int:
        return self.window // 2

    def smooth(self, track: MotionTrack) -> FloatArray:
        if track.tracks is None:
            raise ConfigError("subspace needs feature tracks (MotionTrack.tracks, see track_features)")
        corr = subspace_from_tracks(track.tracks, self.window, self.rank, self.smooth_sigma,
                                    self.min_tracks, self.ransac_threshold_px)
        return intended_from_corrections(track.poses, corr, track.width, track.height)
