"""The pilot's commands of a synthetic flight.

:func:`generate_commands` draws roll, pitch, yaw and altitude in ``[-1, 1]``
sampled at ``control_rate_hz`` from ``t = 0`` (the first frame), in the column
order of :data:`stabcli.types.COMMAND_NAMES`: sparse teleoperation
(``"pilot"``), dense identification excitation (``"rich"``) or nothing
(``"none"``).
"""

from __future__ import annotations

import math

import numpy as np

from stabcli.synth.config import SynthConfig
from stabcli.types import FloatArray


def generate_commands(cfg: SynthConfig, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """Command history of a flight.

    Profiles (``cfg.commands``):

    * ``"pilot"``: teleoperation. Manoeuvres separated by idle gaps of
      0.3-2 s (the first starts after 0.3-1 s); each holds one command (70 %)
      or two overlapping ones (30 %), never more, at an amplitude of 0.2-0.9
      for 0.5-3 s, with raised-cosine edges of 0.05-0.15 s. Signs are drawn
      with a bias back towards the start, so the camera does not drift off.
    * ``"rich"``: identification excitation on all four commands at once:
      piecewise-constant levels held 0.15-3 s (log-uniform), 20 % zero, 15 %
      saturated at +-1, the rest uniform in magnitude 0.1-1, with sharp steps
      or (25 %) ramps of 0.05-0.5 s; signs biased back towards the start.
    * ``"none"``: all zero.

    Parameters
    ----------
    cfg : SynthConfig
    rng : numpy.random.Generator
        Source of the random choices.

    Returns
    -------
    times_s : array, shape (m,)
        ``j / control_rate_hz`` for ``j = 0 .. floor(seconds * rate)``.
    values : array, shape (m, 4)
        Roll, pitch, yaw, altitude in ``[-1, 1]``, rounded to 4 decimals
        (exactly what ``controls.csv`` holds).
    """
    m = math.floor(cfg.seconds * cfg.control_rate_hz + 1e-9) + 1
    times = np.arange(m, dtype=np.float64) / cfg.control_rate_hz
    values = np.zeros((m, 4))
    if cfg.commands == "pilot":
        _pilot_commands(times, cfg.seconds, rng, values)
    elif cfg.commands == "rich":
        _rich_commands(times, cfg.seconds, rng, values)
    rounded = np.asarray(np.round(np.clip(values, -1.0, 1.0), 4) + 0.0, dtype=np.float64)  # -0.0 -> 0.0
    return times, rounded


def _biased_sign(rng: np.random.Generator, proxy: float, spread: float) -> float:
    """Random sign, more likely opposite to ``proxy`` (mean reversion)."""
    p_negative = 0.5 + 0.4 * math.tanh(proxy / spread)
    return -1.0 if rng.random() < p_negative else 1.0


def _pilot_commands(times: FloatArray, end_s: float, rng: np.random.Generator, out: FloatArray) -> None:
    weights = np.array([0.35, 0.3, 0.2, 0.15])
    proxy = np.zeros(4)
    t = float(rng.uniform(0.3, 1.0))
    while t < end_s:
        n_channels = 1 if rng.random() < 0.7 else 2
        channels = rng.choice(4, size=n_channels, replace=False, p=weights)
        last_end = t
        for i, ch in enumerate(int(c) for c in channels):
            start = t if i == 0 else t + float(rng.uniform(0.0, 1.0))
            duration = float(rng.uniform(0.5, 3.0))
            amplitude = float(rng.uniform(0.2, 0.9)) * _biased_sign(rng, float(proxy[ch]), 1.5)
            ramp = min(float(rng.uniform(0.05, 0.15)), 0.5 * duration)
            proxy[ch] += amplitude * duration
            out[:, ch] += amplitude * _hold_envelope(times, start, start + duration, ramp)
            last_end = max(last_end, start + duration)
        t = last_end + float(rng.uniform(0.3, 2.0))


def _hold_envelope(times: FloatArray, start: float, end: float, ramp: float) -> FloatArray:
    """1 on ``[start + ramp, end - ramp]``, raised-cosine edges, 0 outside."""
    rise = np.clip((times - start) / ramp, 0.0, 1.0)
    fall = np.clip((end - times) / ramp, 0.0, 1.0)
    env = np.minimum(rise, fall)
    return np.asarray(0.5 - 0.5 * np.cos(np.pi * env), dtype=np.float64)


def _rich_commands(times: FloatArray, end_s: float, rng: np.random.Generator, out: FloatArray) -> None:
    for ch in range(4):
        proxy = 0.0
        level = 0.0
        t = float(rng.uniform(0.0, 0.5))
        while t < end_s:
            duration = math.exp(float(rng.uniform(math.log(0.15), math.log(3.0))))
            kind = rng.random()
            sign = _biased_sign(rng, proxy, 1.0)
            if kind < 0.2:
                new = 0.0
            elif kind < 0.35:
                new = sign
            else:
                new = sign * float(rng.uniform(0.1, 1.0))
            ramp = float(rng.uniform(0.05, 0.5)) if rng.random() < 0.25 else 0.0
            ramp = min(ramp, duration)
            sel = (times >= t) & (times < t + duration)
            if ramp > 0.0:
                frac = np.clip((times[sel] - t) / ramp, 0.0, 1.0)
                out[sel, ch] = level + (new - level) * frac
            else:
                out[sel, ch] = new
            proxy += new * duration
            level = new
            t += duration

