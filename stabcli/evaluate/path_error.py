"""Errors of the output's camera path against a true or intended one (Aguilar & Angulo, section 4.1).

The output path (:func:`output_poses`) and its view centres
(:func:`view_centres`) from the poses and the applied corrections; the RMSE of
eq. 10 exactly as printed (:func:`rmse_eq10`), a plain RMSE of the view
centre (:func:`rmse_centre`) and the error against the intended path
(:func:`intended_path_error`). Pixel coordinates follow :mod:`stabcli.geometry`.
"""

from __future__ import annotations

import math

import numpy as np

from stabcli.geometry import (
    Similarity,
    image_centre,
    invert_similarity,
    matrix_similarity,
    similarity_matrix,
)
from stabcli.types import FloatArray


def output_poses(
    true_poses: FloatArray,
    corrections: FloatArray | None,
    width: int,
    height: int,
) -> FloatArray:
    """Camera path of the output video: the pose ``M_k C_k^{-1}`` of every output frame.

    Parameters
    ----------
    true_poses : array, shape (n, 4)
        True (or estimated) poses ``M_k`` mapping frame ``k`` to frame 0.
    corrections : array, shape (n, 4) or None
        Corrections ``C_k`` applied to each frame (None: the input video).
    width, height : int
        Frame size, pixels.

    Returns
    -------
    array, shape (n, 4)
        ``[angle_rad, log_scale, tx_px, ty_px]`` of the map from output frame
        ``k`` to input frame 0 (equal to the intended pose ``N_k`` when the
        correction was computed from exact poses).
    """
    c = image_centre(width, height)
    poses = np.asarray(true_poses, dtype=np.float64)
    out = np.empty((len(poses), 4))
    for k, tp in enumerate(poses):
        m = similarity_matrix(Similarity.from_array(tp), c)
        if corrections is not None:
            m = m @ invert_similarity(similarity_matrix(Similarity.from_array(corrections[k]), c))
        out[k] = matrix_similarity(m, c).as_array()
    return out


def view_centres(
    true_poses: FloatArray,
    corrections: FloatArray | None,
    width: int,
    height: int,
) -> FloatArray:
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
    # A similarity about the centre moves the centre by exactly its (tx, ty).
    c = np.array(image_centre(width, height))
    return np.asarray(output_poses(true_poses, corrections, width, height)[:, 2:] + c, dtype=np.float64)


def intended_path_error(
    true_poses: FloatArray,
    intended_poses: FloatArray,
    corrections: FloatArray | None,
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
    view = view_centres(true_poses, corrections, width, height)
    intended = view_centres(intended_poses, None, width, height)
    return rmse_centre(view, intended, width, height, remove_mean=True)


def _normalised_diff(
    estimated_xy: FloatArray, true_xy: FloatArray, width: float, height: float
) -> FloatArray:
    e = np.asarray(estimated_xy, dtype=np.float64)
    t = np.asarray(true_xy, dtype=np.float64)
    if e.ndim != 2 or e.shape[1] != 2 or e.shape != t.shape:
        raise ValueError("paths must both have shape (n, 2)")
    if e.shape[0] == 0:
        raise ValueError("paths are empty")
    if not (width > 0 and height > 0):
        raise ValueError("width and height must be positive")
    return np.asarray((e - t) / np.array([float(width), float(height)]), dtype=np.float64)


def rmse_eq10(estimated_xy: FloatArray, true_xy: FloatArray, width: float, height: float) -> float:
    """Eq. 10 exactly as printed in Aguilar & Angulo (section 4.1).

    ``RMSE = 1 / (2F) * ( sqrt(sum_j (E_xj - T_xj)^2) + sqrt(sum_j (E_yj - T_yj)^2) )``

    with ``E``, ``T`` normalised by the frame size: ``x / width`` and
    ``y / height`` (so 1 = one frame width/height). ``F`` is the number of
    rows (frames); the sums run over all ``F`` rows (the printed bounds
    ``j = 0 .. F`` would be ``F + 1`` terms, an off-by-one of the print).
    No mean offset is removed.

    Note that, as printed, this is not a root *mean* square: a constant error
    ``e`` on both axes gives ``e / sqrt(F)``, so values shrink with the
    sequence length. Compare only sequences of equal length, or use
    :func:`rmse_centre`.

    Parameters
    ----------
    estimated_xy, true_xy : arrays, shape (F, 2)
        Estimated and true positions ``(x, y)`` per frame, pixels.
    width, height : float
        Frame size, pixels.

    Returns
    -------
    float
        Eq. 10, in frame-size units.
    """
    d = _normalised_diff(estimated_xy, true_xy, width, height)
    f = d.shape[0]
    return float((math.sqrt(float(np.sum(d[:, 0] ** 2))) + math.sqrt(float(np.sum(d[:, 1] ** 2)))) / (2 * f))


def rmse_centre(
    estimated_xy: FloatArray,
    true_xy: FloatArray,
    width: float,
    height: float,
    *,
    remove_mean: bool = False,
) -> float:
    """Plain RMS distance between two view-centre paths, in frame-size units.

    ``sqrt( 1/F * sum_j ((dx_j / width)^2 + (dy_j / height)^2) )`` with
    ``d = estimated - true``.

    Parameters
    ----------
    estimated_xy, true_xy : arrays, shape (F, 2)
        Positions ``(x, y)`` per frame, pixels.
    width, height : float
        Frame size, pixels (x is normalised by the width, y by the height).
    remove_mean : bool
        Subtract the mean of ``d`` over the sequence first (a constant offset
        is then not an error).

    Returns
    -------
    float
        RMS distance (0 for identical paths).
    """
    d = _normalised_diff(estimated_xy, true_xy, width, height)
    if remove_mean:
        d = d - d.mean(axis=0)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))
