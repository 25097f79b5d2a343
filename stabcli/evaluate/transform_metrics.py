"""Liu et al.'s quantitative scores of per-frame transforms: cropping, distortion, stability.

Liu, Yuan, Tan & Sun, "Bundled camera paths for video stabilization",
SIGGRAPH 2013, section 7 (quantitative evaluation): cropping ratio
(:func:`cropping_ratio`), distortion score (:func:`distortion_score`) and
stability score (:func:`stability_score`), implemented from the paper's
definitions (see each docstring for the exact definition chosen); and the
visible areas that complement the cropping ratio (:func:`output_coverage`,
:func:`retained_area`).

Transforms
----------
These metrics accept per-frame transforms in any of these forms:

* ``(n, 4)`` similarity poses ``[angle_rad, log_scale, tx_px, ty_px]`` about
  the image centre (:mod:`stabcli.geometry`);
* ``(n, 2, 3)`` affine matrices (the ``cv2.warpAffine`` form);
* ``(n, 3, 3)`` affine or projective matrices (normalised so ``M[2, 2] = 1``).

Pixel coordinates follow :mod:`stabcli.geometry` (OpenCV, y down). A frame
covers the pixel-edge rectangle ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``, which
is symmetric about the image centre ``((W - 1) / 2, (H - 1) / 2)``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from stabcli.geometry import (
    Similarity,
    accumulate,
    apply_points,
    image_centre,
    similarity_matrix,
)
from stabcli.types import FloatArray


def as_matrices(transforms: FloatArray, width: int | None = None, height: int | None = None) -> FloatArray:
    """Per-frame transforms as 3x3 matrices.

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
        Similarity poses (about the image centre), affine or projective matrices.
    width, height : int, optional
        Frame size, pixels. Needed to place the centre of similarity poses;
        without it poses are taken about the origin, which gives the right
        linear part (all that scale, distortion and rotation use) but not the
        right translation column.

    Returns
    -------
    array, shape (n, 3, 3)
        Matrices with ``M[2, 2] = 1``.
    """
    t = np.asarray(transforms, dtype=np.float64)
    if t.ndim == 2 and t.shape[1] == 4:
        centre = image_centre(width, height) if width is not None and height is not None else (0.0, 0.0)
        if t.shape[0] == 0:
            return np.empty((0, 3, 3))
        return np.stack([similarity_matrix(Similarity.from_array(row), centre) for row in t])
    if t.ndim == 3 and t.shape[1:] == (2, 3):
        out = np.zeros((t.shape[0], 3, 3))
        out[:, :2, :] = t
        out[:, 2, 2] = 1.0
        return out
    if t.ndim == 3 and t.shape[1:] == (3, 3):
        w = t[:, 2, 2]
        if np.any(w == 0.0):
            raise ValueError("projective matrix with M[2, 2] = 0")
        return t / w[:, None, None]
    raise ValueError(f"transforms must have shape (n, 4), (n, 2, 3) or (n, 3, 3), not {t.shape}")


def _linear_parts(transforms: FloatArray, zoom: float = 1.0) -> FloatArray:
    t = np.asarray(transforms, dtype=np.float64)
    if t.ndim == 2 and t.shape[1] == 4:
        s = zoom * np.exp(t[:, 1])
        c, n = s * np.cos(t[:, 0]), s * np.sin(t[:, 0])
        return np.stack([np.stack([c, -n], axis=-1), np.stack([n, c], axis=-1)], axis=-2)
    return zoom * as_matrices(t)[:, :2, :2]


def scale_factors(transforms: FloatArray, *, zoom: float = 1.0) -> FloatArray:
    """Scale component ``s_k = sqrt(|det A_k|)`` of every frame's transform.

    ``A_k`` is the linear (upper-left 2x2, after ``M[2, 2] = 1``) part of
    ``Z M_k``, ``Z`` the fixed zoom ``zoom`` about the centre. For a
    similarity ``s_k = zoom * exp(log_scale_k)``.

    Returns
    -------
    array, shape (n,)
        Area scale factor square-rooted (linear magnification), unitless.
    """
    lin = _linear_parts(transforms, zoom)
    det = lin[:, 0, 0] * lin[:, 1, 1] - lin[:, 0, 1] * lin[:, 1, 0]
    return np.asarray(np.sqrt(np.abs(det)), dtype=np.float64)


def cropping_ratios(
    transforms: FloatArray, *, zoom: float = 1.0, output_to_input: bool = False
) -> FloatArray:
    """Per-frame cropping ratio ``min(1, 1 / s_k)`` (see :func:`cropping_ratio`).

    Returns
    -------
    array, shape (n,)
        In (0, 1]; 1 = nothing cropped.
    """
    t = np.asarray(transforms, dtype=np.float64)
    # s_k: input -> output linear magnification including the fixed zoom.
    s = zoom / scale_factors(t) if output_to_input else scale_factors(t, zoom=zoom)
    with np.errstate(divide="ignore"):
        return np.asarray(np.minimum(1.0, 1.0 / s), dtype=np.float64)


def cropping_ratio(transforms: FloatArray, *, zoom: float = 1.0, output_to_input: bool = False) -> float:
    """Liu et al. 2013 cropping ratio: mean over frames of the per-frame scale component.

    Definition (Liu et al., section 7: "fit a homography between the input
    and output of each frame; its scale component is the cropping ratio;
    average over all frames"), made precise as

    ``crop_k = min(1, 1 / s_k)``, ``s_k = sqrt(|det A_k|)``, ``cropping = mean_k crop_k``

    where ``A_k`` is the linear part of the transform mapping **input** pixels
    of frame ``k`` to **output** pixels (our correction ``C_k`` followed by
    the fixed crop zoom ``zoom``; this is the matrix passed to
    ``cv2.warpAffine``). ``1 / s_k`` is the linear fraction of the input
    frame that fits in the output (a zoom ``z`` keeps ``1 / z`` of the width
    and height). It is 1 with no stabilization and decreases with the zoom;
    a transform that shrinks the picture (``s_k < 1``) crops nothing and
    scores 1 (it leaves borders instead, see :func:`output_coverage`).
    Translations and rotations do not enter, as in the paper; the area
    actually kept is :func:`retained_area`.

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
        Per-frame input -> output transforms (similarity poses are corrections).
    zoom : float
        Fixed zoom about the centre applied after each transform (the crop
        zoom of ``border="crop"``; 1 = none).
    output_to_input : bool
        The transforms map output pixels to input pixels instead (e.g. a
        homography fitted from the output frame to the input frame); ``s_k``
        is inverted. ``zoom`` still multiplies the input -> output scale.

    Returns
    -------
    float
        Cropping ratio in (0, 1].
    """
    crops = cropping_ratios(transforms, zoom=zoom, output_to_input=output_to_input)
    if crops.size == 0:
        raise ValueError("no frames")
    return float(np.mean(crops))


def distortions(transforms: FloatArray) -> FloatArray:
    """Per-frame anisotropy ``sigma_min / sigma_max`` of the linear part (see :func:`distortion_score`).

    Returns
    -------
    array, shape (n,)
        In [0, 1]; 1 for a similarity.
    """
    lin = _linear_parts(transforms)
    if lin.shape[0] == 0:
        return np.empty(0)
    sv = np.linalg.svd(lin, compute_uv=False)  # (n, 2), descending
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(sv[:, 0] > 0, sv[:, 1] / sv[:, 0], 0.0)
    return np.asarray(r, dtype=np.float64)


def distortion_score(transforms: FloatArray) -> float:
    """Liu et al. 2013 distortion score: the worst (minimum) per-frame anisotropy.

    Definition (Liu et al., section 7: "the anisotropic scaling of the
    homography between input and output frame, computed by the ratio of the
    two largest eigenvalues of its affine part; the **minimum** over all
    frames"):

    ``dist_k = sigma_2(A_k) / sigma_1(A_k)``, ``distortion = min_k dist_k``

    with ``sigma_1 >= sigma_2`` the singular values of the 2x2 linear part
    ``A_k`` (for a rotation the eigenvalues are complex; the singular values
    are the principal stretches, which is what "anisotropic scaling" means).
    It is 1 for every similarity, whatever its zoom or rotation, and
    independent of the direction (input -> output or its inverse).

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
        Per-frame input <-> output transforms.

    Returns
    -------
    float
        In [0, 1]; 1 = no distortion.
    """
    d = distortions(transforms)
    if d.size == 0:
        raise ValueError("no frames")
    return float(np.min(d))


def rotation_angles(transforms: FloatArray, *, unwrap: bool = True) -> FloatArray:
    """Rotation of every transform, ``atan2(M[1, 0], M[0, 0])``, radians.

    For ``M = s R(a)`` (``R(a) = [[cos a, -sin a], [sin a, cos a]]``, the
    convention of :mod:`stabcli.geometry`; positive is clockwise on screen)
    this is exactly ``a``. (``atan2(M00, M11)``, seen in some public scripts,
    is wrong: it returns 45 degrees for every pure rotation with cos > 0.)
    For similarity poses the stored angle is returned.

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
    unwrap : bool
        Remove the 2 pi jumps along the sequence (``numpy.unwrap``).

    Returns
    -------
    array, shape (n,)
        Angles, radians.
    """
    t = np.asarray(transforms, dtype=np.float64)
    if t.ndim == 2 and t.shape[1] == 4:
        a = t[:, 0].copy()
    else:
        m = as_matrices(t)
        a = np.arctan2(m[:, 1, 0], m[:, 0, 0])
    return np.asarray(np.unwrap(a) if unwrap and a.size else a, dtype=np.float64)


def translations(transforms: FloatArray, width: int | None = None, height: int | None = None) -> FloatArray:
    """Translation of every transform, pixels.

    Similarity poses: ``(tx, ty)``, the displacement of the image centre.
    Matrices: the displacement ``M(c) - c`` of the image centre when the
    frame size is given (the same quantity as for poses), else the
    translation column ``M[:2, 2]`` (the displacement of the origin).

    Returns
    -------
    array, shape (n, 2)
        ``(x, y)`` per frame, pixels.
    """
    t = np.asarray(transforms, dtype=np.float64)
    if t.ndim == 2 and t.shape[1] == 4:
        return t[:, 2:4].copy()
    m = as_matrices(t)
    if width is None or height is None:
        return m[:, :2, 2].copy()
    cx, cy = image_centre(width, height)
    c = np.array([cx, cy, 1.0])
    p = m @ c
    return np.asarray(p[:, :2] / p[:, 2:3] - c[:2], dtype=np.float64)


def frequency_energy_ratio(signal: FloatArray, n_low: int = 5, *, still_tol: float = 1e-9) -> float:
    """Share of a path's non-DC spectral energy in its ``n_low`` lowest frequencies.

    With ``X_j`` the DFT of the path (``numpy.fft.rfft``) and
    ``P_j = sum_components |X_j|^2``,

    ``ratio = sum_{j=1}^{n_low} P_j / sum_{j=1}^{floor(n/2)} P_j``

    i.e. DFT bins 1..5 ("the 2nd to 6th frequencies" counting the DC as the
    1st) over all positive frequencies, DC excluded (a constant offset of
    the path does not matter). A ``(n, d)`` signal pools the energy of its
    ``d`` components (a 2-D translation is then scored independently of the
    axes). A path that does not move (RMS deviation from its mean below
    ``still_tol``) is perfectly stable: 1.

    Parameters
    ----------
    signal : array, shape (n,) or (n, d)
        Path samples per frame (pixels or radians), ``n >= 2 (n_low + 1)``.
    n_low : int
        Number of low frequencies counted (5 in Liu et al.).
    still_tol : float
        RMS motion below which the path counts as still, in the signal's units.

    Returns
    -------
    float
        In [0, 1]; 1 = all the motion is in the lowest frequencies.
    """
    x = np.asarray(signal, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    n = x.shape[0]
    if n_low < 1 or n // 2 < n_low + 1:
        raise ValueError(f"need at least {2 * (n_low + 1)} frames for {n_low} low frequencies")
    dev = x - x.mean(axis=0)
    if float(np.sqrt(np.mean(np.sum(dev * dev, axis=1)))) < still_tol:
        return 1.0
    spec = np.fft.rfft(x, axis=0)
    power = np.sum(np.abs(spec) ** 2, axis=1)[1: n // 2 + 1]
    total = float(np.sum(power))
    if total <= 0.0:
        return 1.0
    return float(np.sum(power[:n_low]) / total)


class StabilityScore(NamedTuple):
    """Liu et al. 2013 stability score and its two parts (all in [0, 1])."""

    translation: float
    rotation: float
    score: float


def stability_score(
    transforms: FloatArray,
    width: int | None = None,
    height: int | None = None,
    *,
    inter_frame: bool = False,
    n_low: int = 5,
    still_tol: float = 1e-9,
) -> StabilityScore:
    """Liu et al. 2013 stability score of an output camera path.

    Definition (Liu et al., section 7: "frequency analysis of the camera path
    of the output video: the translation and rotation components are taken
    as 1-D temporal signals, and the ratio of the energy in the lowest (2nd
    to 6th) frequencies over the full frequency is computed; the stability
    score is the minimum of the two"):

    * rotation signal: ``a_k = atan2(M_k[1, 0], M_k[0, 0])`` (unwrapped);
    * translation signal: ``(x_k, y_k)`` from :func:`translations` (the image
      centre's displacement for poses, or for matrices with the frame size);
    * each part is :func:`frequency_energy_ratio` (bins 1..``n_low`` over
      bins 1..n/2, DC excluded; x and y pooled into one translation energy);
    * ``score = min(translation, rotation)``.

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
        The output video's accumulated path ``P_k`` (output frame ``k`` ->
        output frame 0 or any fixed reference, e.g.
        :func:`stabcli.evaluate.path_error.output_poses`), or
        with ``inter_frame=True`` its inter-frame motions (``transforms[k]``
        maps frame ``k`` to ``k - 1``, ``transforms[0]`` the identity), which
        are accumulated first (:func:`stabcli.geometry.accumulate`).
    width, height : int, optional
        Frame size, pixels (centre of poses and of the translation signal;
        required to accumulate inter-frame similarity poses).
    inter_frame : bool
        The transforms are inter-frame motions, not the path.
    n_low : int
        Number of low frequencies (5: the 2nd to 6th DFT components).
    still_tol : float
        A component moving less than this (RMS, px or rad) scores 1.

    Returns
    -------
    StabilityScore
        ``(translation, rotation, score)``.
    """
    t = np.asarray(transforms, dtype=np.float64)
    if inter_frame:
        if t.ndim == 2 and t.shape[1] == 4 and (width is None or height is None):
            raise ValueError("width and height are needed to accumulate similarity poses")
        path: FloatArray = accumulate(as_matrices(t, width, height))
    else:
        path = t
    tr = frequency_energy_ratio(translations(path, width, height), n_low, still_tol=still_tol)
    rot = frequency_energy_ratio(rotation_angles(path), n_low, still_tol=still_tol)
    return StabilityScore(tr, rot, min(tr, rot))


# ---------------------------------------------------------------------------
# Visible areas (complements to the cropping ratio)
# ---------------------------------------------------------------------------


def _frame_rect(width: int, height: int) -> FloatArray:
    return np.array([[-0.5, -0.5], [width - 0.5, -0.5], [width - 0.5, height - 0.5], [-0.5, height - 0.5]])


def _overlap(poly: FloatArray, rect: FloatArray) -> float:
    """Area of the intersection of two convex polygons (m, 2) (``cv2.intersectConvexConvex``)."""
    area, _ = cv2.intersectConvexConvex(poly.astype(np.float32), rect.astype(np.float32))
    return float(area)


def _warp_corners(m: FloatArray, pts: FloatArray) -> FloatArray:
    """``pts`` through ``m``; a corner sent behind the camera is an error, not a wrong area."""
    hom = np.hstack([pts, np.ones((len(pts), 1))]) @ np.asarray(m, dtype=np.float64).T
    if np.any(hom[:, 2] <= 0):
        raise ValueError("transform sends a frame corner behind the camera")
    return apply_points(m, pts)


def _zoomed(transforms: FloatArray, width: int, height: int, zoom: float) -> FloatArray:
    m = as_matrices(transforms, width, height)
    if zoom != 1.0:
        z = similarity_matrix(Similarity(0.0, math.log(zoom), 0.0, 0.0), image_centre(width, height))
        m = z @ m
    return m


def output_coverage(transforms: FloatArray, width: int, height: int, *, zoom: float = 1.0) -> FloatArray:
    """Fraction of each output frame filled by picture (1 - black-border fraction).

    ``area(O_k(R) & R) / area(R)``, ``R`` the frame rectangle (pixel edges),
    ``O_k`` the input -> output transform (``transforms[k]`` then the fixed
    ``zoom`` about the centre). Exact for affine transforms and for
    homographies that keep the frame in front of the camera.

    Parameters
    ----------
    transforms : array, shape (n, 4), (n, 2, 3) or (n, 3, 3)
        Per-frame input -> output transforms (similarity poses are corrections).
    width, height : int
        Frame size, pixels (input and output alike).
    zoom : float
        Fixed zoom applied after each transform.

    Returns
    -------
    array, shape (n,)
        In [0, 1]; 1 = no border visible.
    """
    rect = _frame_rect(width, height)
    m = _zoomed(transforms, width, height, zoom)
    full = float(width * height)
    return np.array([_overlap(_warp_corners(mk, rect), rect) / full for mk in m])


def retained_area(transforms: FloatArray, width: int, height: int, *, zoom: float = 1.0) -> FloatArray:
    """Fraction of each input frame's area that is visible in the output.

    ``area(O_k^{-1}(R) & R) / area(R)`` with the notation of
    :func:`output_coverage`. A zoom ``z`` about the centre keeps ``1 / z^2``
    (the square of :func:`cropping_ratio`'s ``1 / z``); unlike the cropping
    ratio it also accounts for translation and rotation.

    Returns
    -------
    array, shape (n,)
        In [0, 1]; 1 = the whole input frame is shown.
    """
    rect = _frame_rect(width, height)
    m = _zoomed(transforms, width, height, zoom)
    full = float(width * height)
    return np.array([_overlap(_warp_corners(np.linalg.inv(mk), rect), rect) / full for mk in m])
