"""Pure metrics on arrays (no I/O): ITF and the error against the intended path."""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from .geometry import Similarity, image_centre, invert_similarity, similarity_matrix


def psnr(a: NDArray[np.uint8], b: NDArray[np.uint8], peak: float = 255.0) -> float:
    """Eq. 9: PSNR between two grey frames (``inf`` for identical frames)."""
    diff = a.astype(np.float64) - b.astype(np.float64)
    mse = float(np.mean(diff * diff))
    return math.inf if mse == 0.0 else 10.0 * math.log10(peak * peak / mse)


def itf(greys: Iterable[NDArray[np.uint8]], crop: float = 0.0) -> float:
    """Eq. 8: Inter-frame Transformation Fidelity, mean PSNR of consecutive frames.

    Parameters
    ----------
    greys : iterable of arrays, shape (H, W), uint8
        Luma frames in order (streamed; not kept in memory).
    crop : float
        Fraction of the width/height ignored on every side (0 = whole frame,
        as in the paper; black borders then count as picture). Identical
        consecutive frames contribute 100 dB (capped) instead of infinity.
    """
    prev: NDArray[np.uint8] | None = None
    total, n = 0.0, 0
    for g in greys:
        if crop > 0:
            h, w = g.shape
            dy, dx = int(round(h * crop)), int(round(w * crop))
            g = g[dy: h - dy, dx: w - dx]
        if prev is not None:
            total += min(100.0, psnr(prev, g))
            n += 1
        prev = g
    if n == 0:
        raise ValueError("ITF needs at least two frames")
    return total / n


def view_centres(
    true_poses: NDArray[np.float64],
    corrections: NDArray[np.float64] | None,
    width: int,
    height: int,
) -> NDArray[np.float64]:
    """Where the centre of each output frame lies in frame-0 pixels.

    Parameters
    ----------
    true_poses : array, shape (n, 4)
        True camera poses ``[angle_rad, log_scale, tx_px, ty_px]`` (synth truth).
    corrections : array, shape (n, 4) or None
        Corrections applied to each frame (None: the unstabilized input).

    Returns
    -------
    array, shape (n, 2)
        ``T_k C_k^{-1} (c)`` for every frame (a zoom about the centre does not move it).
    """
    c = image_centre(width, height)
    out = np.empty((len(true_poses), 2))
    for k, tp in enumerate(true_poses):
        m = similarity_matrix(Similarity.from_array(tp), c)
        if corrections is not None:
            m = m @ invert_similarity(similarity_matrix(Similarity.from_array(corrections[k]), c))
        out[k] = (m @ np.array([c[0], c[1], 1.0]))[:2]
    return out


def intended_path_error(
    true_poses: NDArray[np.float64],
    intended_poses: NDArray[np.float64],
    corrections: NDArray[np.float64] | None,
    width: int,
    height: int,
) -> float:
    """RMS distance of the output's view centre from the intended path.

    The centre displacement is normalised by the frame size (x by the width,
    y by the height). The mean offset over the sequence is removed first: a
    stabilizer can only know the path relative to its first frame, whose own
    jitter is an unknowable constant offset.

    Returns
    -------
    float
        RMS of the normalised displacement (0 = the view follows the intended path).
    """
    c = image_centre(width, height)
    view = view_centres(true_poses, corrections, width, height)
    intended = view_centres(intended_poses, None, width, height)
    d = view - intended
    d -= d.mean(axis=0)
    d[:, 0] /= width
    d[:, 1] /= height
    del c
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
