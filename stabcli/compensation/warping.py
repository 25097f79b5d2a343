"""Motion compensation: bound the correction, choose the crop zoom, warp.

The correction is one similarity about the image centre (see
:mod:`stabcli.geometry`). Each of its parameters passes unchanged up to
``knee`` times its bound and then eases smoothly into the bound
(:func:`soft_limit`), so at the edge of the crop budget the view slows down
and stops instead of jumping or flying off the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from stabcli.config import CompensationConfig
from stabcli.geometry import (
    Similarity,
    image_centre,
    invert_similarity,
    matrix_similarity,
    similarity_matrix,
)
from stabcli.types import BoolArray, FloatArray, Planes

_BORDER_MODES = {
    "black": cv2.BORDER_CONSTANT,
    "crop": cv2.BORDER_CONSTANT,
    "replicate": cv2.BORDER_REPLICATE,
    "reflect": cv2.BORDER_REFLECT_101,
}


def soft_limit(value: float, bound: float, knee: float) -> float:
    """Identity up to ``knee * bound``, then a tanh ease into ``+-bound``.

    Continuous with a continuous first derivative; never exceeds ``bound``.

    >>> soft_limit(0.5, 1.0, 0.6), round(soft_limit(100.0, 1.0, 0.6), 6)
    (0.5, 1.0)
    """
    if bound <= 0.0:
        return 0.0
    a = abs(value)
    k = knee * bound
    if a <= k:
        return value
    room = bound - k
    return math.copysign(k + room * math.tanh((a - k) / room), value)


@dataclass(frozen=True)
class Bounds:
    """Correction bounds in pixels / radians / log units for one frame size."""

    shift_x_px: float
    shift_y_px: float
    angle_rad: float
    log_scale: float
    knee: float

    @classmethod
    def from_config(cls, cfg: CompensationConfig, width: int, height: int, level: bool = False) -> Bounds:
        """The budget of ``cfg`` (``level``: for a level horizon, :meth:`~CompensationConfig.rotation_budget_deg`)."""
        sx, sy = cfg.shift_bounds_px(width, height)
        return cls(sx, sy, math.radians(cfg.rotation_budget_deg(level)), math.log1p(cfg.max_zoom), cfg.knee)


def bound_correction(corr: Similarity, bounds: Bounds) -> tuple[Similarity, bool]:
    """Limit a correction to the crop budget; returns (bounded, was_limited)."""
    k = bounds.knee
    out = Similarity(
        soft_limit(corr.angle_rad, bounds.angle_rad, k),
        soft_limit(corr.log_scale, bounds.log_scale, k),
        soft_limit(corr.tx_px, bounds.shift_x_px, k),
        soft_limit(corr.ty_px, bounds.shift_y_px, k),
    )
    limited = (
        abs(corr.angle_rad) > k * bounds.angle_rad
        or abs(corr.log_scale) > k * bounds.log_scale
        or abs(corr.tx_px) > k * bounds.shift_x_px
        or abs(corr.ty_px) > k * bounds.shift_y_px
    )
    return out, bool(limited)


def bounded_correction(
    intended: Similarity, measured: NDArray[np.float64], bounds: Bounds, centre: tuple[float, float]
) -> tuple[Similarity, bool]:
    """The correction ``C = N^{-1} M`` of one frame, limited to the crop budget.

    Parameters
    ----------
    intended : Similarity
        Intended pose ``N`` (frame -> frame 0).
    measured : array, shape (3, 3)
        Measured pose ``M`` as a matrix about ``centre``.

    Returns
    -------
    (Similarity, bool)
        The bounded correction and whether the budget limited it.
    """
    corr = invert_similarity(similarity_matrix(intended, centre)) @ measured
    return bound_correction(matrix_similarity(corr, centre), bounds)


def bounded_corrections(
    poses: FloatArray, intended: FloatArray, bounds: Bounds | None, width: int, height: int
) -> tuple[FloatArray, BoolArray]:
    """:func:`bounded_correction` of every frame.

    Parameters
    ----------
    poses, intended : array, shape (n, 4)
        Measured and intended poses ``[angle_rad, log_scale, tx_px, ty_px]``.
    bounds : Bounds or None
        None: the corrections ``N^{-1} M`` as they are, unbounded.

    Returns
    -------
    corrections : array, shape (n, 4)
    bounded : array of bool, shape (n,)
        Where the crop budget limited the correction.
    """
    centre = image_centre(width, height)
    out = np.empty_like(np.asarray(intended, dtype=np.float64))
    limited = np.zeros(out.shape[0], dtype=bool)
    for k in range(out.shape[0]):
        m = similarity_matrix(Similarity.from_array(poses[k]), centre)
        n = similarity_matrix(Similarity.from_array(intended[k]), centre)
        if bounds is None:
            out[k] = matrix_similarity(invert_similarity(n) @ m, centre).as_array()
            continue
        corr, limited[k] = bounded_correction(Similarity.from_array(intended[k]), m, bounds, centre)
        out[k] = corr.as_array()
    return out, limited


def fitted_bounds(corrections: FloatArray, budget: Bounds, percentile: float) -> Bounds:
    """Bounds sized to the corrections a video needs: per parameter the ``percentile`` of its
    magnitude over the frames, never beyond ``budget`` (the same knee).

    The correction at that percentile is then shown at about 0.9 of itself (the soft
    limit's ease), larger ones ease into the bound; the crop zoom of these bounds
    (:func:`crop_zoom`) hides every border.

    Parameters
    ----------
    corrections : array, shape (n, 4)
        Unbounded corrections ``[angle_rad, log_scale, tx_px, ty_px]`` of the frames
        (frames whose motion was not measured left out by the caller).
    """
    if corrections.shape[0] == 0:
        return budget
    q = np.percentile(np.abs(np.asarray(corrections, dtype=np.float64)), percentile, axis=0)
    return Bounds(
        shift_x_px=min(budget.shift_x_px, float(q[2])),
        shift_y_px=min(budget.shift_y_px, float(q[3])),
        angle_rad=min(budget.angle_rad, float(q[0])),
        log_scale=min(budget.log_scale, float(q[1])),
        knee=budget.knee,
    )


def needed_zoom(corrections: FloatArray, width: int, height: int) -> FloatArray:
    """Per frame, the smallest zoom that hides the borders of that frame's own correction.

    Every corner of the view (the output frame shrunk by ``1/zoom`` about the
    centre) must map inside the input, half a pixel beyond its edge pixels at most.
    Solved in closed form: a view corner ``v`` comes from the input point
    ``p0 + d / zoom``, with ``p0 = c - R^-1 t / s`` (where the centre comes
    from) and ``d = R^-1 (v - c) / s``, so each side of the frame bounds
    ``1 / zoom`` linearly. A correction that moves the centre outside the frame
    needs an infinite zoom.

    Parameters
    ----------
    corrections : array, shape (n, 4)
        ``[angle_rad, log_scale, tx_px, ty_px]`` per frame.

    Returns
    -------
    array, shape (n,)
        At least 1.
    """
    c = np.asarray(corrections, dtype=np.float64).reshape(-1, 4)
    cx, cy = image_centre(width, height)
    s = np.exp(c[:, 1])
    cos, sin = np.cos(c[:, 0]), np.sin(c[:, 0])

    def unrotate(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``R^-1 (x, y) / s`` per frame."""
        return (cos * x + sin * y) / s, (-sin * x + cos * y) / s

    tx, ty = unrotate(c[:, 2], c[:, 3])
    p0 = (cx - tx, cy - ty)
    limits = ((-0.5, width - 0.5), (-0.5, height - 0.5))
    u = np.ones(len(c))
    inside = np.ones(len(c), dtype=bool)
    for axis in (0, 1):
        lo, hi = limits[axis]
        inside &= (p0[axis] >= lo) & (p0[axis] <= hi)
    for vx, vy in ((0.0, 0.0), (width - 1.0, 0.0), (0.0, height - 1.0), (width - 1.0, height - 1.0)):
        d = unrotate(np.full(len(c), vx - cx), np.full(len(c), vy - cy))
        for axis in (0, 1):
            lo, hi = limits[axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                room = np.where(d[axis] > 0, (hi - p0[axis]) / d[axis],
                                np.where(d[axis] < 0, (lo - p0[axis]) / d[axis], np.inf))
            u = np.minimum(u, room)
    with np.errstate(divide="ignore"):
        zoom = np.where(inside & (u > 0), 1.0 / np.maximum(u, 1e-300), np.inf)
    return np.asarray(np.maximum(zoom, 1.0), dtype=np.float64)


#: The largest crop zoom :func:`crop_zoom` returns (bounds that would need more are clipped to it).
MAX_CROP_ZOOM = 4.0


def crop_zoom(bounds: Bounds, width: int, height: int) -> float:
    """Smallest fixed zoom that hides the borders for every correction in bounds.

    The view (the output frame shrunk by ``1/zoom`` about the centre) must lie
    inside the warped input for all corrections with ``|tx| <= shift_x``,
    ``|ty| <= shift_y``, ``|angle| <= angle``, ``|log_scale| <= log_scale``:
    the largest :func:`needed_zoom` of the extreme corrections (a grid over the
    angle), at most :data:`MAX_CROP_ZOOM`.
    """
    extremes = np.array([(angle, ls, sx, sy)
                         for angle in np.linspace(-bounds.angle_rad, bounds.angle_rad, 9)
                         for ls in (-bounds.log_scale, bounds.log_scale)
                         for sx in (-bounds.shift_x_px, bounds.shift_x_px)
                         for sy in (-bounds.shift_y_px, bounds.shift_y_px)], dtype=np.float64)
    return min(MAX_CROP_ZOOM, float(np.max(needed_zoom(extremes, width, height))))


def output_matrix(correction: Similarity, width: int, height: int, zoom: float) -> NDArray[np.float64]:
    """3x3 matrix applied to the frame: the zoom about the centre after the correction."""
    centre = image_centre(width, height)
    m = similarity_matrix(correction, centre)
    if zoom != 1.0:
        m = similarity_matrix(Similarity(0.0, math.log(zoom), 0.0, 0.0), centre) @ m
    return m


#: OpenCV's flag of each ``--interpolation``.
INTERPOLATION_FLAGS = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}


def warp_plane(
    plane: NDArray[Any], matrix: NDArray[np.float64], border: str, fill: int = 0,
    interpolation: str = "linear",
) -> NDArray[Any]:
    """Warp one image plane (uint8, or uint16 for 10 bits) with a 3x3 affine matrix (source -> destination)."""
    h, w = plane.shape[:2]
    out = cv2.warpAffine(
        plane, matrix[:2], (w, h), flags=INTERPOLATION_FLAGS[interpolation], borderMode=_BORDER_MODES[border],
        borderValue=fill,
    )
    return np.asarray(out, dtype=plane.dtype)


def chroma_matrix(matrix: NDArray[np.float64]) -> NDArray[np.float64]:
    """The same motion expressed on a 2x2-subsampled chroma plane.

    With chroma sample ``q`` at luma position ``2 q + 0.5`` (MPEG-2/H.264
    default siting ignored; centre siting), ``q' = D M D^{-1} q``.
    """
    d = np.array([[0.5, 0.0, -0.25], [0.0, 0.5, -0.25], [0.0, 0.0, 1.0]])
    return np.asarray(d @ matrix @ np.linalg.inv(d), dtype=np.float64)


def warp_yuv420(
    planes: Planes,
    matrix: NDArray[np.float64],
    border: str,
    interpolation: str = "linear",
) -> Planes:
    """Warp the Y, U, V planes of a yuv420p frame (black = Y 16, U = V = 128; times 4 in 10-bit planes)."""
    y, u, v = planes
    cm = chroma_matrix(matrix)
    k = 1 if y.dtype == np.uint8 else 4
    return (warp_plane(y, matrix, border, 16 * k, interpolation), warp_plane(u, cm, border, 128 * k, interpolation),
            warp_plane(v, cm, border, 128 * k, interpolation))
