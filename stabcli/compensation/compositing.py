"""The side-by-side comparison frame: ``original | stabilized``, each half labelled, as yuv420p planes."""

from __future__ import annotations

import cv2
import numpy as np

from stabcli.types import Planes


def side_by_side_size(width: int, height: int, scale: float) -> tuple[int, int]:
    """Size (width, height) of the side-by-side frame for an input of ``width x height``.

    Each half is the input scaled by ``scale``, rounded to even sizes (yuv420p).
    """
    half_w = max(2, int(round(width * scale / 2)) * 2)
    half_h = max(2, int(round(height * scale / 2)) * 2)
    return 2 * half_w, half_h


def planes_8bit(planes: Planes) -> Planes:
    """8-bit planes of 10-bit ones (the top 8 bits); 8-bit planes as they are."""
    if planes[0].dtype == np.uint8:
        return planes
    y, u, v = ((p >> 2).astype(np.uint8) for p in planes)
    return (y, u, v)


def side_by_side_planes(original: Planes, stabilized: Planes, scale: float) -> Planes:
    """``original | stabilized`` at ``scale`` each, labelled, as 8-bit yuv420p planes."""
    original, stabilized = planes_8bit(original), planes_8bit(stabilized)
    h, w = original[0].shape
    sw, hh = side_by_side_size(w, h, scale)
    hw = sw // 2
    halves = []
    for planes, label in ((original, "original"), (stabilized, "stabilized")):
        y = cv2.resize(planes[0], (hw, hh), interpolation=cv2.INTER_AREA)
        u = cv2.resize(planes[1], (hw // 2, hh // 2), interpolation=cv2.INTER_AREA)
        v = cv2.resize(planes[2], (hw // 2, hh // 2), interpolation=cv2.INTER_AREA)
        font_scale = max(0.35, hh / 600)
        thick = max(1, int(round(font_scale * 2)))
        (tw, th), base = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, font_scale, thick)
        pad = max(2, th // 3)
        x1, y1 = min(hw, tw + 2 * pad), min(hh, th + base + 2 * pad)
        y[:y1, :x1] = 16
        u[: (y1 + 1) // 2, : (x1 + 1) // 2] = 128
        v[: (y1 + 1) // 2, : (x1 + 1) // 2] = 128
        cv2.putText(y, label, (pad, pad + th), cv2.FONT_HERSHEY_SIMPLEX, font_scale, 235, thick, cv2.LINE_AA)
        halves.append((y, u, v))
    return (
        np.hstack([halves[0][0], halves[1][0]]),
        np.hstack([halves[0][1], halves[1][1]]),
        np.hstack([halves[0][2], halves[1][2]]),
    )
