"""The filters' bandwidth in Hz does not depend on the frame rate (noise stated as a
density: the per-frame jitter holds at 30 fps)."""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial

import numpy as np
import pytest

from stabcli.intention.state_space import StateModel, free_model, level_model, run_filter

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


def _estimator_gain(smoothness_s: float | None, freq_hz: float, fps: float = 30.0) -> float:
    """Amplitude of the intended x against a measured sinusoid at ``freq_hz`` (the no-input filter)."""
    from stabcli.config import FilterConfig
    from stabcli.geometry import Similarity
    from stabcli.intention.kalman import IntentionEstimator

    est = IntentionEstimator(FilterConfig(smoothness_s=smoothness_s), 640, 1 / fps, None)
    n = int(20 * fps)
    x = 10.0 * np.sin(2 * math.pi * freq_hz * np.arange(n) / fps)
    out = [est.start(Similarity(0, 0, x[0], 0), np.zeros(4)).tx_px]
    for k in range(1, n):
        est.predict(1 / fps)
        out.append(est.update(Similarity(0, 0, float(x[k]), 0), np.zeros(4), 1 / fps).tx_px)
    half = n // 2
    return float(np.std(out[half:]) / np.std(x[half:]))


def test_smoothness_lowers_the_bandwidth_monotonically() -> None:
    """--smoothness is the intended path's time constant: the longer it is, the less of a 1 Hz sway passes;
    the built-in levels sit near 0.2 s."""
    gains = [_estimator_gain(tau, 1.0) for tau in (0.1, 0.2, 0.5, 1.0, 2.0)]
    assert all(a > b for a, b in zip(gains, gains[1:])), gains
    assert gains[-1] < 0.15 and gains[0] > 0.8
    default = _estimator_gain(None, 1.0)
    assert gains[2] < default < gains[0]
