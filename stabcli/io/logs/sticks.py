"""Sticks as pilots fly them: the throttle centred on its hover point, and the time on the ground before take-off.

A flight-controller log's throttle runs from stick down to stick up
(``rcCommand[3]``: 1000..2000; ``setpoint[3]``: 0..1000), and a pilot hovers
well below mid-stick (1250-1400 on a 5" quad). Centred on mid-stick, the
altitude command would read "descend" through the whole flight, and values
past 2000 (rcCommand reaches 2007 with some radios) would be clipped. So,
when the altitude comes from the topic's default throttle (not from a
``--map`` item):

* **Idle**: throttle at or below :data:`IDLE_FRACTION` (10 %) of its range
  above stick down (below 1100 for ``rcCommand``): motors at idle, the quad on
  the ground (or falling).
* **Take-off** (``airborne_from_s`` in ``FcControls.extra``, the log time in
  seconds from its first sample): the first sample from which the throttle
  stays above idle for at least :data:`TAKEOFF_S` (1 s), the first sustained
  rise; a shorter blip on the ground is not one. ``None`` when there is none
  (a log of a quad that never flew).
* **On the ground** (:func:`on_the_ground_still`, applied by the reader): every command before
  take-off reads 0, so the idle is neither followed nor fitted.
* ``ground_idle_s``: the seconds before take-off with the throttle at idle and
  roll, pitch and yaw centred (each below :data:`CENTRED`, 5 %).
* **Hover** (``hover_throttle``): the median throttle after take-off over the
  samples above idle. The altitude command is ``(throttle - hover) / h`` with
  ``h`` the larger distance from the hover point to either end of the range
  (widened to the values logged), so every logged value maps inside
  ``[-1, 1]`` and none is clipped. Without a take-off the centre is mid-stick.
* **Endpoints**: a radio's sticks overshoot full scale a little (``rcCommand``
  pitch reaches 504 on a real log): roll, pitch and yaw values of the
  default mapping up to :data:`OVERSHOOT` (5 %) past full stick are full stick,
  counted in ``stick_endpoint_values`` and not warned about; beyond that they
  are clipped and counted as any other.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from stabcli.io.logs.flightlog import Preset
from stabcli.io.logs.mapping import Mapping, Source
from stabcli.io.logs.series import ControlSeries

__all__ = ["CENTRED", "IDLE_FRACTION", "OVERSHOOT", "TAKEOFF_S", "THROTTLE", "clamp_endpoints", "ground_and_hover",
           "hover_source", "on_the_ground_still", "sticks_mapping"]

THROTTLE = {"rcCommand": ("rcCommand[3]", 1000.0, 2000.0), "setpoint": ("setpoint[3]", 0.0, 1000.0)}
"""Each topic's throttle field and its nominal range (stick down, stick up)."""

IDLE_FRACTION = 0.1
"""Throttle below this fraction of its range above stick-down is motors at idle (on the ground, or falling)."""

TAKEOFF_S = 1.0
"""Seconds the throttle stays above idle for a take-off (a blip on the ground is shorter)."""

CENTRED = 0.05
"""|roll|, |pitch|, |yaw| commands below this are sticks centred."""


def ground_and_hover(times_us: np.ndarray, throttle: np.ndarray, low: float, high: float,
                     sticks: np.ndarray | None = None) -> dict[str, Any]:
    """Take-off and hover throttle from the throttle stick (the rule in the module docstring).

    Parameters
    ----------
    times_us : numpy.ndarray
        Shape ``(n,)``, the samples' times in microseconds, increasing.
    throttle : numpy.ndarray
        Shape ``(n,)``, the raw throttle (``1000..2000`` for ``rcCommand``).
    low, high : float
        The throttle's nominal range.
    sticks : numpy.ndarray or None, optional
        Shape ``(n, 3)``, roll, pitch and yaw in ``[-1, 1]``, for ``ground_idle_s``.

    Returns
    -------
    dict
        ``airborne_from_s`` (log time of take-off, seconds from the first
        sample; ``None`` when the throttle never leaves idle for
        :data:`TAKEOFF_S`), ``hover_throttle`` (the median throttle in the
        air, raw units; ``None`` likewise) and ``ground_idle_s`` (seconds
        before take-off with the throttle at idle and the sticks centred).
    """
    n = int(throttle.shape[0])
    idle = low + IDLE_FRACTION * (high - low)
    above = throttle > idle
    takeoff: int | None = None
    if n:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], above.astype(np.int8), [0]])))
        for first, stop in zip(edges[0::2], edges[1::2]):
            if times_us[stop - 1] - times_us[first] >= TAKEOFF_S * 1e6:
                takeoff = int(first)
                break
    if takeoff is None:
        return {"airborne_from_s": None, "hover_throttle": None, "ground_idle_s": None}
    air = throttle[takeoff:][above[takeoff:]]
    ground = ~above[:takeoff]
    if sticks is not None:
        ground &= np.all(np.abs(sticks[:takeoff]) < CENTRED, axis=1)
    steps = np.diff(times_us[:takeoff + 1]).astype(np.float64) if takeoff else np.zeros(0)
    return {
        "airborne_from_s": round(float(times_us[takeoff] - times_us[0]) / 1e6, 6),
        "hover_throttle": float(np.median(air)),
        "ground_idle_s": round(float(np.sum(steps[ground])) / 1e6, 6),
    }


def sticks_mapping(maps: Mapping, preset: Preset, columns: dict[str, np.ndarray],
                   times_us: np.ndarray) -> tuple[Mapping, dict[str, Any]]:
    """The topic's throttle centred on its hover point and scaled to stay within ``[-1, 1]``.

    Only when the altitude comes from the topic's default throttle (not a
    ``--map`` of its own). Returns the mapping to use and the facts of
    :func:`ground_and_hover` for ``FcControls.extra``.
    """
    default = preset.mappings[0].altitude
    if preset.topic not in THROTTLE or maps.altitude != default:
        return maps, {}
    field, low, high = THROTTLE[preset.topic]
    thr = np.asarray(columns[field], dtype=np.float64)
    sticks: np.ndarray | None = None
    others = maps.commands()[:3]
    if all(s.field is not None and s.field in columns for s in others):
        with np.errstate(all="ignore"):
            sticks = np.stack([s.scale * (np.asarray(columns[str(s.field)], dtype=np.float64) + s.offset)
                               for s in others], axis=1)
    return hover_source(preset, thr, times_us, sticks, maps)


def hover_source(preset: Preset, thr: np.ndarray, times_us: np.ndarray, sticks: np.ndarray | None,
                 maps: Mapping) -> tuple[Mapping, dict[str, Any]]:
    """``maps`` with the altitude centred on the hover throttle of ``thr`` (raw), and :func:`ground_and_hover`'s facts."""
    field, low, high = THROTTLE[preset.topic]
    finite = thr[np.isfinite(thr)]
    facts = ground_and_hover(times_us, thr, low, high, sticks)
    hover = facts["hover_throttle"]
    centre = (low + high) / 2 if hover is None else hover
    lo = min(low, float(finite.min())) if finite.size else low
    hi = max(high, float(finite.max())) if finite.size else high
    half = max(centre - lo, hi - centre, 1e-9)
    return dataclasses.replace(maps, altitude=Source(field, 1.0 / half, -centre)), facts


OVERSHOOT = 0.05
"""Fraction past full stick that is a radio's endpoint overshoot, not a value out of range."""


def clamp_endpoints(maps: Mapping, preset: Preset, columns: dict[str, np.ndarray]) -> int:
    """Set roll, pitch and yaw values just past full stick (at most :data:`OVERSHOOT`) to full stick, in place.

    Only for the sources of the topic's default mapping. Returns how many values were set.
    """
    n = 0
    for src, default in zip(maps.commands()[:3], preset.mappings[0].commands()[:3]):
        if src != default or src.field is None or src.field not in columns or not src.scale:
            continue
        raw = np.asarray(columns[src.field], dtype=np.float64)
        with np.errstate(all="ignore"):
            mapped = src.scale * (raw + src.offset)
        over = (np.abs(mapped) > 1.0) & (np.abs(mapped) <= 1.0 + OVERSHOOT)
        k = int(np.count_nonzero(over))
        if k:
            fixed = raw.copy()
            fixed[over] = np.sign(mapped[over]) / src.scale - src.offset
            columns[src.field] = fixed
            n += k
    return n


def on_the_ground_still(series: ControlSeries, airborne_from_s: float | None) -> ControlSeries:
    """The series with every command before take-off at 0: on the ground the sticks move nothing (the
    throttle at idle would read as a hard descent), so the idle before take-off is neither followed nor
    fitted. Unchanged without a take-off time."""
    if not airborne_from_s or not len(series.times_us):
        return series
    ground = series.times_us < series.times_us[0] + round(airborne_from_s * 1e6)
    if not ground.any():
        return series
    values = np.array(series.values, dtype=np.float64, copy=True)
    values[ground] = 0.0
    return ControlSeries(series.times_us, values, series.source)
