"""Image fidelity of a frame sequence: PSNR and ITF (Aguilar & Angulo, section 4.1, eq. 8-9).

:func:`itf` is the paper's Inter-frame Transformation Fidelity over every
pixel; :func:`itf_masked` drops the black borders a warp leaves, which a
plain ITF counts as perfectly matching picture.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from stabcli.types import BoolArray

#: PSNR given to a pair of identical frames (instead of infinity), dB.
PSNR_CAP_DB = 100.0


def psnr(
    a: NDArray[np.uint8],
    b: NDArray[np.uint8],
    peak: float = 255.0,
    mask: BoolArray | None = None,
) -> float:
    """Eq. 9: PSNR between two grey frames (``inf`` for identical frames).

    Parameters
    ----------
    a, b : arrays, shape (H, W), uint8
        The two frames.
    peak : float
        ``I_MAX``, grey levels (255 for 8-bit video).
    mask : array, shape (H, W), bool, optional
        Pixels over which the MSE is averaged (True = counted). ``None`` counts
        every pixel. An empty mask gives ``inf`` (nothing differs).

    Returns
    -------
    float
        ``10 log10(peak^2 / MSE)``, dB.
    """
    diff = a.astype(np.float64) - b.astype(np.float64)
    if mask is not None:
        diff = diff[np.asarray(mask, dtype=bool)]
        if diff.size == 0:
            return math.inf
    mse = float(np.mean(diff * diff))
    return math.inf if mse == 0.0 else 10.0 * math.log10(peak * peak / mse)


def _crop(frame: NDArray[np.generic], crop: float) -> NDArray[np.generic]:
    if crop <= 0:
        return frame
    h, w = frame.shape[:2]
    dy, dx = round(h * crop), round(w * crop)
    return frame[dy: h - dy, dx: w - dx]


def itf(greys: Iterable[NDArray[np.uint8]], crop: float = 0.0, *, cap: float = PSNR_CAP_DB) -> float:
    """Eq. 8: Inter-frame Transformation Fidelity, mean PSNR of consecutive frames.

    ``ITF = 1 / (N_f - 1) * sum_{k=1}^{N_f - 1} PSNR(k)`` with ``PSNR(k)``
    (eq. 9, peak 255) between frames ``k - 1`` and ``k`` over **every** pixel.

    Border handling: none. Black borders left by the warp count as picture,
    exactly as in the paper; a static black border in both frames matches
    perfectly and therefore *raises* the ITF. Use ``crop`` to drop a fixed
    margin, or :func:`itf_masked` to drop the border pixels themselves.

    Parameters
    ----------
    greys : iterable of arrays, shape (H, W), uint8
        Luma frames in order (streamed; only the previous frame is kept).
    crop : float
        Fraction of the width/height ignored on every side (0 = whole frame,
        as in the paper).
    cap : float
        PSNR given to identical consecutive frames instead of infinity, dB
        (100 dB by default), so a static video has ITF = ``cap``.

    Returns
    -------
    float
        ITF, dB.
    """
    prev: NDArray[np.uint8] | None = None
    total, n = 0.0, 0
    for g in greys:
        g = _crop(g, crop)  # type: ignore[assignment]
        if prev is not None:
            total += min(cap, psnr(prev, g))
            n += 1
        prev = g
    if n == 0:
        raise ValueError("ITF needs at least two frames")
    return total / n


def itf_masked(
    greys: Iterable[NDArray[np.uint8]],
    black_level: int | None = 16,
    *,
    masks: Iterable[BoolArray] | None = None,
    exclude: Literal["both", "either"] = "both",
    crop: float = 0.0,
    cap: float = PSNR_CAP_DB,
) -> float:
    """ITF (eq. 8-9) with the PSNR of each pair computed over picture pixels only.

    Border handling
    ---------------
    Each frame ``k`` gets a per-pixel validity ``V_k`` (True = picture):

    * ``V_k = G_k > black_level`` from the grey levels (the warp fills the
      border with 0; the threshold absorbs coding noise around black);
    * ``V_k = masks[k]`` when explicit masks are given (e.g. the warped
      all-ones image of the pipeline);
    * ``V_k = masks[k] & (G_k > black_level)`` when both are given. Pass
      ``black_level=None`` to use the explicit masks alone.

    The pixels counted in ``PSNR(k)`` (frames ``k - 1``, ``k``) are

    * ``exclude="both"`` (default): ``V_{k-1} | V_k``, i.e. a pixel is dropped
      only if it is border in **both** frames. This removes exactly the
      inflation by a border that stays black in both frames, while a border
      that moves (picture in one frame, black in the other) still counts as a
      visible change. Dark scene content (``<= black_level`` in both frames)
      is dropped too; it contributes almost nothing to the MSE anyway.
    * ``exclude="either"``: ``V_{k-1} & V_k``, only pixels that are picture in
      both frames (the fidelity of the overlapping picture alone; a moving
      border is ignored, and dark scene pixels are dropped more readily).

    A pair with no counted pixel, or with identical counted pixels, scores
    ``cap``. With no black pixel and no mask this equals :func:`itf`.

    Parameters
    ----------
    greys : iterable of arrays, shape (H, W), uint8
        Luma frames in order (streamed; only the previous frame is kept).
    black_level : int or None
        Grey levels ``<= black_level`` are border (16 = nominal black of
        limited-range video). ``None`` disables the grey-level test.
    masks : iterable of arrays, shape (H, W), bool, optional
        Explicit per-frame validity, same length and order as ``greys``
        (streamed alongside; a length mismatch raises ``ValueError``).
    exclude : {"both", "either"}
        How the two frames' validities combine (see above).
    crop : float
        Fraction of width/height dropped on every side first, as in :func:`itf`.
    cap : float
        PSNR of an identical (or empty) pair, dB.

    Returns
    -------
    float
        Masked ITF, dB.
    """
    if exclude not in ("both", "either"):
        raise ValueError("exclude must be 'both' or 'either'")
    frames: Iterator[tuple[NDArray[np.uint8], BoolArray | None]]
    if masks is None:
        frames = ((g, None) for g in greys)
    else:
        frames = zip(greys, masks, strict=True)
    prev_g: NDArray[np.uint8] | None = None
    prev_v: BoolArray | None = None
    total, n = 0.0, 0
    for g, m in frames:
        g = _crop(g, crop)  # type: ignore[assignment]
        valid = np.ones(g.shape, dtype=bool)
        if m is not None:
            m = np.asarray(_crop(np.asarray(m, dtype=bool), crop), dtype=bool)
            if m.shape != g.shape:
                raise ValueError("mask and frame shapes differ")
            valid &= m
        if black_level is not None:
            valid &= g > black_level
        if prev_g is not None and prev_v is not None:
            counted = (prev_v | valid) if exclude == "both" else (prev_v & valid)
            total += min(cap, psnr(prev_g, g, mask=counted))
            n += 1
        prev_g, prev_v = g, valid
    if n == 0:
        raise ValueError("ITF needs at least two frames")
    return total / n
