"""Similarity transforms about the image centre, and the path they accumulate to (the base layer).

Conventions (stated once, used everywhere in stabcli)
-----------------------------------------------------
* Pixel coordinates are OpenCV's: origin at the centre of the top-left pixel,
  x to the right, y **down**. The image centre is ``c = ((W - 1) / 2, (H - 1) / 2)``.
* A :class:`Similarity` ``(angle_rad, log_scale, tx_px, ty_px)`` is the map

  ``p -> exp(log_scale) * R(angle_rad) @ (p - c) + c + (tx_px, ty_px)``

  with ``R(a) = [[cos a, -sin a], [sin a, cos a]]``. Because y points down, a
  positive angle turns the picture **clockwise** on screen. Parametrising about
  the centre keeps ``(tx, ty)`` equal to the displacement of the image centre,
  free of the lever arm of the rotation and scale.
* The inter-frame motion ``S_k`` maps pixel coordinates of frame ``k`` to those
  of the reference frame ``k - 1`` (paper eq. 1: ``I_sp = H_t I_t``).
* The accumulated path ``M_k = S_1 S_2 ... S_k`` maps frame ``k`` to frame 0:
  it is the camera's pose in the first frame's coordinates (``M_k(c)`` is where
  frame ``k``'s centre lies in frame 0, so ``(tx, ty)`` of ``M_k`` is the camera
  travel in frame-0 pixels, ``angle`` its roll, ``log_scale`` < 0 when the
  camera moved closer).
* Given an intended pose ``N_k``, the correction that makes frame ``k`` look as
  seen from ``N_k`` is ``C_k = N_k^{-1} M_k`` (a pixel ``p`` of frame ``k`` shows
  the scene point ``M_k p``, which the intended camera sees at ``N_k^{-1} M_k p``).
  It is applied with ``cv2.warpAffine(frame, C_k[:2])``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Matrix3 = NDArray[np.float64]  # shape (3, 3), last row [0, 0, 1] for similarities


@dataclass(frozen=True)
class Similarity:
    """A non-reflective similarity about the image centre (see module docstring).

    Attributes
    ----------
    angle_rad : float
        Rotation, radians; positive is clockwise on screen (y down).
    log_scale : float
        Natural logarithm of the scale factor (0 = no zoom).
    tx_px, ty_px : float
        Displacement of the image centre, pixels.
    """

    angle_rad: float = 0.0
    log_scale: float = 0.0
    tx_px: float = 0.0
    ty_px: float = 0.0

    @property
    def scale(self) -> float:
        """The scale factor ``exp(log_scale)``."""
        return math.exp(self.log_scale)

    def as_array(self) -> NDArray[np.float64]:
        """``[angle_rad, log_scale, tx_px, ty_px]``, shape (4,)."""
        return np.array([self.angle_rad, self.log_scale, self.tx_px, self.ty_px])

    @classmethod
    def from_array(cls, values: NDArray[np.float64]) -> Similarity:
        """Inverse of :meth:`as_array`."""
        a, s, x, y = (float(v) for v in values)
        return cls(a, s, x, y)


IDENTITY = Similarity()


def image_centre(width: int, height: int) -> tuple[float, float]:
    """Centre of a ``width`` x ``height`` image in OpenCV pixel coordinates."""
    return ((width - 1) / 2.0, (height - 1) / 2.0)


def similarity_matrix(sim: Similarity, centre: tuple[float, float]) -> Matrix3:
    """3x3 matrix of ``sim`` about ``centre``.

    >>> m = similarity_matrix(Similarity(0.0, 0.0, 3.0, -2.0), (10.0, 5.0))
    >>> m @ [10.0, 5.0, 1.0]
    array([13.,  3.,  1.])
    """
    cx, cy = centre
    s = math.exp(sim.log_scale)
    c, n = s * math.cos(sim.angle_rad), s * math.sin(sim.angle_rad)
    # p' = s R (p - c) + c + t  =>  offset = c + t - s R c
    ox = cx + sim.tx_px - (c * cx - n * cy)
    oy = cy + sim.ty_px - (n * cx + c * cy)
    return np.array([[c, -n, ox], [n, c, oy], [0.0, 0.0, 1.0]])


def matrix_similarity(matrix: Matrix3, centre: tuple[float, float]) -> Similarity:
    """Parameters of the similarity closest to the linear part of ``matrix``.

    For an exact similarity this inverts :func:`similarity_matrix`. For a
    general affine matrix the angle and scale are those of the least-squares
    nearest similarity, and ``(tx, ty)`` is the exact displacement of ``centre``.
    """
    m = np.asarray(matrix, dtype=np.float64)
    a = 0.5 * (m[0, 0] + m[1, 1])
    b = 0.5 * (m[1, 0] - m[0, 1])
    angle = math.atan2(b, a)
    scale = math.hypot(a, b)
    if not scale > 0.0:
        raise ValueError("matrix has no similarity part (zero linear part)")
    cx, cy = centre
    px = m[0, 0] * cx + m[0, 1] * cy + m[0, 2]
    py = m[1, 0] * cx + m[1, 1] * cy + m[1, 2]
    return Similarity(angle, math.log(scale), px - cx, py - cy)


def invert_similarity(matrix: Matrix3) -> Matrix3:
    """Exact inverse of a 3x3 affine matrix (no general ``inv`` needed)."""
    m = np.asarray(matrix, dtype=np.float64)
    lin = m[:2, :2]
    det = lin[0, 0] * lin[1, 1] - lin[0, 1] * lin[1, 0]
    if det == 0.0:
        raise ValueError("singular transform")
    inv_lin = np.array([[lin[1, 1], -lin[0, 1]], [-lin[1, 0], lin[0, 0]]]) / det
    out = np.eye(3)
    out[:2, :2] = inv_lin
    out[:2, 2] = -inv_lin @ m[:2, 2]
    return out


def accumulate(steps: list[Matrix3] | NDArray[np.float64]) -> NDArray[np.float64]:
    """Accumulated path ``M_k = S_1 ... S_k`` for a sequence of inter-frame steps.

    Parameters
    ----------
    steps : array, shape (n, 3, 3)
        ``steps[0]`` is the identity (frame 0 has no predecessor); ``steps[k]``
        maps frame ``k`` to frame ``k - 1``.

    Returns
    -------
    array, shape (n, 3, 3)
        ``out[k]`` maps frame ``k`` to frame 0.
    """
    arr = np.asarray(steps, dtype=np.float64)
    out = np.empty_like(arr)
    acc = np.eye(3)
    for k in range(arr.shape[0]):
        acc = acc @ arr[k]
        out[k] = acc
    return out


def apply_points(matrix: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """Apply a 3x3 (projective or affine) matrix to points of shape (n, 2)."""
    pts = np.asarray(points, dtype=np.float64)
    hom = np.hstack([pts, np.ones((pts.shape[0], 1))]) @ np.asarray(matrix, dtype=np.float64).T
    return np.asarray(hom[:, :2] / hom[:, 2:3], dtype=np.float64)
