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
    src = np.array([[fx * (width - 1), fy * (height - 1)] for fx, fy in triangle])
    dst = apply_points(h, src)
    # Exact affine through three correspondences: solve [x y 1] A^T = [x' y'].
    design = np.hstack([src, np.ones((3, 1))])
    aff = np.linalg.solve(design, dst).T  # shape (2, 3)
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
