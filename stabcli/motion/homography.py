"""The paper's similarity of a homography (sections 2.3 and 2.4, Fig. 1-2).

The conventions of the similarity are those of :mod:`stabcli.geometry`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from stabcli.geometry import Similarity, apply_points, image_centre

#: Default reference triangle of Fig. 2, as fractions of (width, height): one
#: vertex at the top centre and two at the lower corners, so that the enclosed
#: area favours the lower front region the MAV camera looks at.
REFERENCE_TRIANGLE: tuple[tuple[float, float], ...] = ((0.5, 0.1), (0.1, 0.9), (0.9, 0.9))


def similarity_from_homography(
    homography: NDArray[np.float64],
    width: int,
    height: int,
    triangle: tuple[tuple[float, float], ...] = REFERENCE_TRIANGLE,
) -> Similarity:
    """The paper's similarity from a homography (sections 2.3 and 2.4, Fig. 1-2).

    Construction:

    1. Three reference points ``p1, p2, p3`` are placed as the triangle of
       Fig. 2 (:data:`REFERENCE_TRIANGLE`: top centre and the two lower
       corners, inset by 10 %), as far apart as the frame allows while
       favouring the lower front region.
    2. They are mapped by the homography, ``q_i = H p_i``, and the affine
       transform ``A`` with ``A p_i = q_i`` is solved exactly.
    3. Angle (eq. 5 and the text below it): the mean of the two affine angle
       estimates ``atan2(A21, A11)`` and ``atan2(-A12, A22)``, averaged on the
       circle. Scale: the mean of the two column norms of ``A``'s linear part.
    4. A fourth point, the image centre ``c``, is mapped by the homography;
       ``(tx, ty) = H c - c`` is the translation, so the similarity (about
       ``c``) moves the centre exactly where the homography does.

    Parameters
    ----------
    homography : array, shape (3, 3)
        Maps current-frame pixels to reference-frame pixels.
    width, height : int
        Size of the frames the homography was estimated on, pixels.

    Returns
    -------
    Similarity
        ``angle_rad``, ``log_scale`` and ``tx_px``/``ty_px`` in the pixels of
        that frame size.
    """
    h = np.asarray(homography, dtype=np.float64)
    aff = _affine(h, width, height, triangle)
    a11, a12, a21, a22 = aff[0, 0], aff[0, 1], aff[1, 0], aff[1, 1]
    theta1 = math.atan2(a21, a11)
    theta2 = math.atan2(-a12, a22)
    angle = math.atan2(math.sin(theta1) + math.sin(theta2), math.cos(theta1) + math.cos(theta2))
    scale = 0.5 * (math.hypot(a11, a21) + math.hypot(a12, a22))
    if not (scale > 0.0 and math.isfinite(scale)):
        raise ValueError("degenerate homography")
    centre = image_centre(width, height)
    moved = apply_points(h, np.array([centre]))[0]
    return Similarity(angle, math.log(scale), float(moved[0] - centre[0]), float(moved[1] - centre[1]))


def axis_shear(homography: NDArray[np.float64], width: int, height: int,
               triangle: tuple[tuple[float, float], ...] = REFERENCE_TRIANGLE) -> float:
    """The angle between the images of the two axes (radians): ``atan2(-A12, A22) - atan2(A21, A11)`` of
    the affine :func:`similarity_from_homography` builds, wrapped to (-pi, pi]."""
    aff = _affine(np.asarray(homography, dtype=np.float64), width, height, triangle)
    d = math.atan2(-aff[0, 1], aff[1, 1]) - math.atan2(aff[1, 0], aff[0, 0])
    return math.atan2(math.sin(d), math.cos(d))


def _affine(h: NDArray[np.float64], width: int, height: int,
            triangle: tuple[tuple[float, float], ...]) -> NDArray[np.float64]:
    """The affine through the reference triangle's three points and their images under ``h``, shape (2, 3)."""
    src = np.array([[fx * (width - 1), fy * (height - 1)] for fx, fy in triangle])
    dst = apply_points(h, src)
    # Exact affine through three correspondences: solve [x y 1] A^T = [x' y'].
    design = np.hstack([src, np.ones((3, 1))])
    return np.asarray(np.linalg.solve(design, dst).T, dtype=np.float64)


def similarity_variances(ref_pts: NDArray[np.float32], cur_pts: NDArray[np.float32],
                         homography: NDArray[np.float64], width: int,
                         height: int) -> tuple[float, float, float, float] | None:
    """The variances of a frame's similarity ``(angle_rad, log_scale, tx_px, ty_px)``, from its inliers.

    The inliers' residuals under ``homography`` (``ref - H cur``, current ->
    reference, analysis pixels) give the point noise ``sigma^2`` (8 degrees
    of freedom used); a least-squares similarity about the image centre on
    those points has the covariance ``sigma^2 (J'J)^-1``, with ``J`` the
    Jacobian of ``q -> (-q_y, q_x) theta + q log_s + t`` at the centred
    points ``q``: few inliers, or inliers close together, give a large
    variance, as do large residuals. Translations in the pixels of the
    frames the points are in. None with fewer than 5 points or a degenerate spread.
    """
    ref = np.asarray(ref_pts, dtype=np.float64).reshape(-1, 2)
    cur = np.asarray(cur_pts, dtype=np.float64).reshape(-1, 2)
    n = len(cur)
    if n < 5:
        return None
    mapped = apply_points(homography, cur)
    residual = ref - mapped
    sigma2 = float(np.sum(residual**2) / max(2 * n - 8, 1))
    cx, cy = image_centre(width, height)
    qx, qy = cur[:, 0] - cx, cur[:, 1] - cy
    jac = np.zeros((2 * n, 4))
    jac[0::2, 0], jac[0::2, 1], jac[0::2, 2] = -qy, qx, 1.0
    jac[1::2, 0], jac[1::2, 1], jac[1::2, 3] = qx, qy, 1.0
    try:
        cov = sigma2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return None
    var = np.diag(cov)
    if not np.all(np.isfinite(var)) or np.any(var < 0):
        return None
    return float(var[0]), float(var[1]), float(var[2]), float(var[3])
