"""The filters' bandwidth in Hz does not depend on the frame rate (noise stated as a
density: the per-frame jitter holds at 30 fps)."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np
import pytest

from stabcli.intention.kalman import StateModel, free_model, level_model, run_filter

JITTER = 0.004 * 640


def _gain(model_at: Callable[[float], StateModel], fps: float, freq_hz: float) -> float:
    n = int(20 * fps)
    t = np.arange(n) / fps
    z = np.sin(2 * math.pi * freq_hz * t)
    out, _ = run_filter(model_at, z, np.zeros((n, 0)), np.full(n, 1 / fps), np.ones(n, bool), JITTER)
    half = n // 2
    return float(np.std(out[half:]) / np.std(z[half:]))


def _bandwidth(model_at: Callable[[float], StateModel], fps: float) -> float:
    """-3 dB frequency (bisection on a log scale)."""
    lo, hi = 0.01, 0.45 * fps
    for _ in range(14):
        mid = math.sqrt(lo * hi)
        if _gain(model_at, fps, mid) > 1 / math.sqrt(2):
            lo = mid
        else:
            hi = mid
    return math.sqrt(lo * hi)


@pytest.mark.parametrize("name", ["free", "level"])
def test_the_same_bandwidth_at_10_30_and_60_fps(name: str) -> None:
    model_at = (partial(free_model, accel=0.015 * 640, jitter=JITTER) if name == "free"
                else partial(level_model, drift=math.radians(0.15) * 640, jitter=JITTER))
    bw = {fps: _bandwidth(model_at, fps) for fps in (10.0, 30.0, 60.0)}
    for fps in (10.0, 60.0):
        assert bw[fps] == pytest.approx(bw[30.0], rel=0.10), bw
