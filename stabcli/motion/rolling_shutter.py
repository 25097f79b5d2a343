"""A rolling shutter's shear, told apart from roll (phase 1, after the analysis pass).

A rolling-shutter sensor reads its rows one after another, so while the camera
pans at ``v`` pixels per frame each row is shifted by ``rho * v * y / H``
(``rho``: the readout time as a share of the frame interval): the picture is
sheared. Two frames panned at the same speed are sheared alike; the homography
between them carries the change of speed, ``rho * (v_k - v_{k-1}) / H``, as the
angle between the images of its two axes (:func:`~stabcli.motion.homography.axis_shear`).
The paper's angle (eq. 5) averages the two axes' angles, so half of that shear
reads as roll, and the stabilizer would "correct" a roll that follows the pan
speed. A row is read at one instant: the horizontal axis keeps the true roll.

:func:`readout_fit` fits ``rho`` from the whole analysis pass (a camera
constant, as the noise levels are). Where the shear is clearly explained by the
changes of horizontal speed, the vertical axis is a rolling shutter's, and
:func:`corrected` takes each frame's angle from the horizontal axis alone (eq. 5's
mean less half the frame's shear). Global-shutter footage (stabcli's synthetic
flights, the bench's) shows no such relation and keeps eq. 5's angle, the mean of
two axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from stabcli.geometry import Similarity
from stabcli.types import MotionEstimate

#: The fit is used when its slope is this many standard errors from zero ...
MIN_T = 5.0
#: ... and the changes of horizontal speed explain at least this share of the shear's variance.
MIN_R2 = 0.2
#: A readout longer than this many frame intervals is not a rolling shutter.
MAX_READOUT = 1.5
#: Fewer frame pairs than this say too little.
MIN_PAIRS = 20
#: The largest |t| reported: a noise-free fit's (zero standard error) is this, not infinite.
MAX_T = 1e6


@dataclass(frozen=True)
class ReadoutFit:
    """The rolling shutter's readout as the analysis pass measured it.

    ``readout``: the slope of the shear against the change of horizontal speed
    (frame heights per frame), in frame intervals; its sign says the direction
    the rows are read. ``applied``: whether the angles were corrected by it.
    """

    readout: float
    t: float
    r2: float
    pairs: int
    applied: bool
    how: str

    def report(self) -> dict[str, Any]:
        return {"readout": round(self.readout, 4), "t": round(self.t, 1), "r2": round(self.r2, 3),
                "pairs": self.pairs, "applied": self.applied}


def _speed_changes(estimates: Sequence[MotionEstimate], height: int) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """Per frame pair with both estimates measured: the later one's shear and the change of
    horizontal speed in frame heights per frame, with the later frame's index."""
    shear, change, index = [], [], []
    for k in range(1, len(estimates)):
        a, b = estimates[k - 1], estimates[k]
        if a.similarity is None or b.similarity is None or b.shear is None or not a or not b:
            continue
        shear.append(b.shear)
        change.append((b.similarity.tx_px - a.similarity.tx_px) / height)
        index.append(k)
    return np.array(shear, dtype=np.float64), np.array(change, dtype=np.float64), index


def readout_fit(estimates: Sequence[MotionEstimate], height: int) -> ReadoutFit:
    """Least-squares slope (through zero) of the shear on the change of horizontal speed."""
    s, d, _ = _speed_changes(estimates, height)
    if len(s) < MIN_PAIRS or not np.any(d):
        return ReadoutFit(0.0, 0.0, 0.0, len(s), False, f"not measured: fewer than {MIN_PAIRS} measured frame pairs")
    ok = np.isfinite(s) & np.isfinite(d)
    s, d = s[ok], d[ok]
    dd = float(np.sum(d * d))
    rho = float(np.sum(s * d) / dd) if dd > 0 else 0.0
    residual = s - rho * d
    var_s = float(np.var(s))
    r2 = 1.0 - float(np.var(residual)) / var_s if var_s > 0 else 0.0
    se = math.sqrt(float(np.var(residual)) / dd) if dd > 0 else math.inf
    # A noise-free fit has no standard error: its t is capped (finite for the summary's JSON), not 0.
    t = max(-MAX_T, min(MAX_T, rho / se)) if se > 0 else math.copysign(MAX_T, rho) if rho else 0.0
    applied = abs(t) >= MIN_T and r2 >= MIN_R2 and abs(rho) <= MAX_READOUT
    how = (f"the shear of the inter-frame motion follows the change of horizontal speed (slope {rho:+.3f} frame "
           f"intervals, t {t:+.1f}, R2 {r2:.2f}): a rolling shutter; each frame's angle is its horizontal axis's"
           if applied else
           f"no rolling shutter told apart (slope {rho:+.3f}, t {t:+.1f}, R2 {r2:.2f}; needs |t| >= {MIN_T:g}, "
           f"R2 >= {MIN_R2:g}, |slope| <= {MAX_READOUT:g}): the angles are eq. 5's")
    return ReadoutFit(rho, t, r2, len(s), applied, how)


def corrected(estimates: Sequence[MotionEstimate], fit: ReadoutFit) -> tuple[MotionEstimate, ...]:
    """The estimates with each angle taken from the horizontal axis alone, where the fit found a
    rolling shutter (unchanged otherwise): eq. 5's mean of the two axes holds half the frame's shear."""
    if not fit.applied:
        return tuple(estimates)
    out = []
    for e in estimates:
        sim = e.similarity
        if sim is not None and e.shear is not None and e:
            e = replace(e, similarity=Similarity(sim.angle_rad - 0.5 * e.shear, sim.log_scale, sim.tx_px, sim.ty_px))
        out.append(e)
    return tuple(out)
