"""The crop window of a whole video: corrections bounded by the budget or by bounds fitted to them.

A two-pass run knows every frame's correction ``C_k = N_k^{-1} M_k`` before it
encodes: :func:`corrections_of` bounds them (by the crop budget, or with a
fitted crop by the bounds this video needs) and chooses the fixed zoom that
hides the borders. :func:`jitter_bounds` is the window the shake alone needs
(``--window project`` keeps the causal filter inside it).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from stabcli.compensation.warping import Bounds, bounded_corrections, crop_zoom, fitted_bounds, needed_zoom
from stabcli.config import StabilizerConfig
from stabcli.intention.noise import HIGH_PASS_S, gaussian_smooth
from stabcli.types import BoolArray, FloatArray


@dataclass(frozen=True)
class Corrections:
    """The corrections of a whole intended path, as ``stabilize`` applies them.

    Attributes
    ----------
    values : array, shape (n, 4)
        Bounded corrections ``C_k = N_k^{-1} M_k``.
    limited : array of bool, shape (n,)
        Where the bounds limited the correction.
    bounds : Bounds
        The bounds used: the crop budget, or with a fitted crop the bounds this
        video needs (:func:`~stabcli.compensation.warping.fitted_bounds`).
    zoom : float
        The fixed crop zoom: with a fitted crop the largest any frame's own correction needs
        (:func:`~stabcli.compensation.warping.needed_zoom`; the corrections are known), else
        the one that hides every correction within the bounds; 1 without ``border=crop``.
        With a dynamic zoom, the largest of ``zooms``.
    zooms : array, shape (n,), or None
        A dynamic zoom (:func:`dynamic_zooms`): each frame's own; None: ``zoom`` on every frame.
    """

    values: FloatArray
    limited: BoolArray
    bounds: Bounds
    zoom: float
    zooms: FloatArray | None = None

    def zoom_at(self, k: int) -> float:
        """The zoom of frame ``k``."""
        return self.zoom if self.zooms is None else float(self.zooms[k])


def corrections_of(poses: FloatArray, intended: FloatArray, valid: BoolArray, config: StabilizerConfig,
                   width: int, height: int, bounds: Bounds | None = None,
                   fit_zoom: bool | None = None) -> Corrections:
    """Bound the corrections of an intended path by the budget, or by bounds fitted to them.

    With a fitted crop (``config.compensation.fitted``) each bound is the
    ``fit_percentile`` of its correction's magnitude over the measured frames,
    never beyond the budget (``bounds``, if given, is that budget). The zoom
    (``fit_zoom``, default: with a fitted crop) is the largest that any frame's own
    bounded correction needs: no frame shows a border, and the extremes of the
    four bounds, which rarely meet in one frame, do not set it together.
    Otherwise it is the zoom that hides every correction within the bounds.
    """
    comp = config.compensation
    if bounds is None:
        bounds = Bounds.from_config(comp, width, height)
    if comp.fitted:
        raw, _ = bounded_corrections(poses, intended, None, width, height)
        bounds = fitted_bounds(raw[np.asarray(valid, dtype=bool)], bounds, comp.fit_percentile)
    values, limited = bounded_corrections(poses, intended, bounds, width, height)
    zoom = crop_zoom(bounds, width, height) if comp.border == "crop" else 1.0
    if comp.border == "crop" and (comp.fitted if fit_zoom is None else fit_zoom) and len(values):
        # Every correction lies within the bounds, so the box's zoom covers it; a frame
        # whose need is not finite (a degenerate correction) leaves the zoom to the box.
        need = needed_zoom(values, width, height)
        if np.all(np.isfinite(need)):
            zoom = min(float(np.max(need)), zoom)
    return Corrections(values, limited, bounds, zoom)


def dynamic_zooms(corrections: Corrections, time_s: FloatArray, window_s: float, width: int,
                  height: int) -> Corrections:
    """``corrections`` with a zoom per frame that follows the crop each stretch of the video needs.

    Frame ``k``'s zoom is a raised-cosine average, over the frames within
    ``window_s / 2`` of it, of the running maximum of :func:`needed_zoom` over
    the same half-width. Every frame that average takes in has seen frame
    ``k``'s own need in its maximum, so no frame shows a border; the zoom
    rises ahead of a large correction and falls after it over about the
    window, instead of one fast pan setting the crop of the whole clip (the
    fixed zoom, ``corrections.zoom``, stays the ceiling). A frame whose need is
    not finite (a degenerate correction) takes the fixed zoom.
    """
    n = len(corrections.values)
    t = np.asarray(time_s, dtype=np.float64)
    if n < 2 or window_s <= 0.0 or corrections.zoom <= 1.0:
        return corrections
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    radius = int(round(0.5 * window_s / dt)) if dt > 0 else 0
    if radius < 1:
        return corrections
    need = needed_zoom(corrections.values, width, height)
    need = np.where(np.isfinite(need), need, corrections.zoom)
    need = np.minimum(need, corrections.zoom)
    width_frames = 2 * radius + 1
    envelope = np.lib.stride_tricks.sliding_window_view(np.pad(need, radius, mode="edge"), width_frames).max(axis=1)
    kernel = 0.5 + 0.5 * np.cos(np.pi * np.arange(-radius, radius + 1) / (radius + 1))
    padded = np.pad(envelope, radius, mode="edge")
    eased = np.convolve(padded, kernel / kernel.sum(), mode="valid")
    # The average of values that are each >= need[k] is >= need[k]; the clip only removes rounding.
    zooms = np.clip(np.maximum(eased, need), 1.0, corrections.zoom)
    return replace(corrections, zoom=float(np.max(zooms)), zooms=zooms)


def jitter_bounds(poses: FloatArray, valid: BoolArray, time_s: FloatArray, budget: Bounds,
                  percentile: float) -> Bounds:
    """The crop window the jitter needs: per parameter the ``percentile`` of the measured path's
    high-pass residual over the valid frames, within ``budget``.

    The residual is the path minus its zero-phase Gaussian smoothing over
    :data:`~stabcli.intention.noise.HIGH_PASS_S` (the shake, as ``--noise auto``
    measures it): what a smoother without lag would correct. A causal filter
    also lags the pilot's motion; kept inside this window (``--window project``)
    it follows that motion there instead of spending crop on it.
    """
    ok = np.asarray(valid, dtype=bool)
    t = np.asarray(time_s, dtype=np.float64)
    if ok.sum() < 2 or len(t) < 2:
        return budget
    dt = float(np.median(np.diff(t)))
    sigma = HIGH_PASS_S / dt if dt > 0 else HIGH_PASS_S * 30.0
    p = np.asarray(poses, dtype=np.float64)
    residual = np.column_stack([p[:, i] - gaussian_smooth(p[:, i], sigma) for i in range(p.shape[1])])
    return fitted_bounds(residual[ok], budget, percentile)


def tighter(a: Bounds, b: Bounds) -> Bounds:
    """Per parameter the smaller of two windows (``a``'s knee)."""
    return Bounds(min(a.shift_x_px, b.shift_x_px), min(a.shift_y_px, b.shift_y_px), min(a.angle_rad, b.angle_rad),
                  min(a.log_scale, b.log_scale), a.knee)
