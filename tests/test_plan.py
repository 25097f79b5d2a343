"""The crop window's projection: the filter is kept inside the window instead of clamped after it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stabcli.analysis.measure import Measurement
from stabcli.analysis.plan import causal_plan
from stabcli.compensation.warping import Bounds
from stabcli.config import CompensationConfig, FilterConfig, StabilizerConfig
from stabcli.geometry import Similarity
from stabcli.intention.kalman import IntentionEstimator
from stabcli.smoothers.registry import default_method
from stabcli.stabilizer import CausalStabilizer, ReplayEstimator
from stabcli.types import MotionEstimate, MotionTrack, Status

W, H, FPS = 640, 360, 30.0
BOUND_PX = 10.0


def _estimates(x: np.ndarray) -> list[MotionEstimate]:
    """Phase 1 results of a camera that moves along ``x`` (px) only."""
    out = [MotionEstimate(Status.REFERENCE)]
    out += [MotionEstimate(Status.OK, Similarity(0.0, 0.0, float(dx), 0.0)) for dx in np.diff(x)]
    return out


def _pan_then_hold() -> np.ndarray:
    """Still, then a fast pan of 300 px in 1 s (smooth start and stop), then still again."""
    t = np.arange(int(4 * FPS)) / FPS
    s = np.clip(t - 1.0, 0.0, 1.0)
    return 300.0 * (s - np.sin(2 * math.pi * s) / (2 * math.pi))


def _run(x: np.ndarray, project: bool, bound_px: float = BOUND_PX) -> tuple[np.ndarray, np.ndarray]:
    """(corrections, intended) in x of the causal stabilizer over ``x`` with a ``bound_px`` window."""
    comp = CompensationConfig(max_shift_px=bound_px, crop="fixed", project=project)
    cfg = StabilizerConfig(use_controls=False, compensation=comp)
    stab = CausalStabilizer(cfg, W, H, 1 / FPS, None, ReplayEstimator(_estimates(x), 1.0))
    grey = np.zeros((1, 1), dtype=np.uint8)
    corr, intended = [], []
    for k in range(len(x)):
        r = stab.step(grey, int(round(k / FPS * 1e6))).result
        corr.append(r.correction.tx_px)
        intended.append(r.intended.tx_px)
    return np.array(corr), np.array(intended)


def test_the_filter_stays_inside_the_window_and_settles_after_the_pan() -> None:
    x = _pan_then_hold()
    corr_p, intended_p = _run(x, project=True)
    corr_c, intended_c = _run(x, project=False)
    # Both show only corrections within the window.
    assert np.max(np.abs(corr_p)) <= BOUND_PX + 1e-9
    assert np.max(np.abs(corr_c)) <= BOUND_PX + 1e-9
    # Clamped after the filter, the filter lags the pan far outside the window; projected, it never leaves it.
    assert np.max(np.abs(x - intended_c)) > 3 * BOUND_PX
    assert np.max(np.abs(x - intended_p)) <= BOUND_PX + 1e-6
    # What is shown is smoother: the clamp lets the lagging filter's catch-up and overshoot
    # through as the correction snaps between its bounds; the projected filter has neither.
    def rms_acceleration(corr: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.diff(x - corr, 2) ** 2)))

    assert rms_acceleration(corr_p) < 0.85 * rms_acceleration(corr_c)


def test_inside_the_window_projection_changes_nothing() -> None:
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(0.0, 0.3, int(3 * FPS)))  # a small wander, far inside a 200 px window
    corr_p, intended_p = _run(x, project=True, bound_px=200.0)
    corr_c, intended_c = _run(x, project=False, bound_px=200.0)
    assert np.array_equal(corr_p, corr_c)
    assert np.array_equal(intended_p, intended_c)


def test_shift_moves_the_no_input_filter_only() -> None:
    from stabcli.io.models import default_model

    est = IntentionEstimator(FilterConfig(), W, 1 / FPS, default_model())
    est.start(Similarity(), np.zeros(4))
    est.predict(1 / FPS)
    before = {ch: (f.value(), est.filters_model[ch].value() if ch in est.filters_model else None)
              for ch, f in est.filters_free.items()}
    est.shift(Similarity(0.01, 0.002, 3.0, -2.0))
    moved = {"angle": 0.01, "scale": 0.002, "x": 3.0, "y": -2.0}
    for ch, f in est.filters_free.items():
        assert f.value() == pytest.approx(before[ch][0] + moved[ch])
        if ch in est.filters_model:
            assert est.filters_model[ch].value() == before[ch][1]


def test_the_fitted_crop_keeps_its_filter_inside_the_fitted_window() -> None:
    """With a fitted crop the filter runs again inside the bounds fitted to the video."""
    x = _pan_then_hold()
    estimates = _estimates(x)
    times_us = [int(round(k / FPS * 1e6)) for k in range(len(x))]
    # A Measurement of this path: the analysis pass the plan replays.
    cfg = StabilizerConfig(use_controls=False, compensation=CompensationConfig(margin=0.1))
    probe = CausalStabilizer(replace_fixed(cfg), W, H, 1 / FPS, None, ReplayEstimator(estimates, 1.0))
    grey = np.zeros((1, 1), dtype=np.uint8)
    results = tuple(probe.step(grey, t).result for t in times_us)
    track = MotionTrack(time_s=np.array(times_us) / 1e6, poses=np.array([r.accumulated.as_array() for r in results]),
                        valid=np.ones(len(x), dtype=bool), commands=None, width=W, height=H)
    m = Measurement(track, results, 1.0, 1.0, 0.0, tuple(estimates), 1 / FPS)
    decided, plan = causal_plan(cfg, default_method(False), m)
    assert decided.bounds is not None
    bounds: Bounds = decided.bounds.value
    shown = np.array([o.result.intended.tx_px for o in plan.outputs])
    assert bounds.shift_x_px < 0.1 * W  # fitted: below the budget
    assert np.max(np.abs(x - shown)) <= bounds.shift_x_px + 1e-6


def replace_fixed(cfg: StabilizerConfig) -> StabilizerConfig:
    from dataclasses import replace

    return replace(cfg, compensation=replace(cfg.compensation, crop="fixed"))


def test_the_jitter_window_is_the_shake_not_the_pan() -> None:
    from stabcli.compensation.crop import jitter_bounds

    rng = np.random.default_rng(5)
    n = int(20 * FPS)
    t = np.arange(n) / FPS
    shake = rng.normal(0.0, 2.0, n)
    pan = 40.0 * t  # a steady pan: no lag-free smoother corrects it
    poses = np.zeros((n, 4))
    poses[:, 2] = pan + shake
    poses[:, 3] = pan
    budget = Bounds.from_config(CompensationConfig(), W, H)
    b = jitter_bounds(poses, np.ones(n, dtype=bool), t, budget, 99.0)
    # x: about the 99th percentile of the shake's high-pass part (a little below the shake's own, 2.58 sigma)
    assert 3.0 < b.shift_x_px < 2.58 * 2.0
    assert b.shift_y_px < 0.05  # the pan alone needs no window
    assert b.angle_rad == 0.0 and b.log_scale == 0.0
    # never beyond the budget
    assert jitter_bounds(poses * 100, np.ones(n, dtype=bool), t, budget, 99.0).shift_x_px == budget.shift_x_px


def test_a_level_horizon_still_corrects_the_slow_roll() -> None:
    """The jitter window is for what the filter follows; a level horizon is meant to correct the slow
    roll as well, so its angle window stays the one its corrections need: it corrects as much of a
    slow roll as with ``--window clamp`` (a window sized to the shake alone would show all of it)."""
    n = int(10 * FPS)
    t = np.arange(n) / FPS
    roll = np.radians(0.8) * np.sin(2 * math.pi * 0.2 * t)  # slow roll, well within the 2 deg of `auto`
    estimates = [MotionEstimate(Status.REFERENCE)]
    estimates += [MotionEstimate(Status.OK, Similarity(float(d), 0.0, 0.0, 0.0)) for d in np.diff(roll)]
    times_us = [int(round(k / FPS * 1e6)) for k in range(n)]
    shown_rms = {}
    for project in (True, False):
        cfg = StabilizerConfig(use_controls=False, compensation=CompensationConfig(project=project))
        probe = CausalStabilizer(replace_fixed(cfg), W, H, 1 / FPS, None, ReplayEstimator(estimates, 1.0))
        grey = np.zeros((1, 1), dtype=np.uint8)
        results = tuple(probe.step(grey, tk).result for tk in times_us)
        track = MotionTrack(time_s=np.array(times_us) / 1e6,
                            poses=np.array([r.accumulated.as_array() for r in results]),
                            valid=np.ones(n, dtype=bool), commands=None, width=W, height=H)
        decided, plan = causal_plan(cfg, default_method(False),
                                    Measurement(track, results, 1.0, 1.0, 0.0, tuple(estimates), 1 / FPS))
        assert decided.horizon.value == "level"
        shown = roll - np.array([o.result.correction.angle_rad for o in plan.outputs])
        shown_rms[project] = float(np.sqrt(np.mean(shown[int(2 * FPS):] ** 2)))
    roll_rms = float(np.sqrt(np.mean(roll[int(2 * FPS):] ** 2)))
    assert shown_rms[True] < 0.85 * roll_rms
    assert shown_rms[True] < 1.15 * shown_rms[False]


def test_a_level_horizon_is_not_moved_by_the_window() -> None:
    """Moved, the level filter's random walk would stay where the roll took it: it keeps its state."""
    from dataclasses import replace

    est = IntentionEstimator(replace(FilterConfig(), horizon="level"), W, 1 / FPS, None)
    est.start(Similarity(), np.zeros(4))
    est.predict(1 / FPS)
    before = est.filters_free["angle"].value(), est.filters_free["x"].value()
    est.shift(Similarity(0.01, 0.0, 3.0, 0.0))
    assert est.filters_free["angle"].value() == before[0]
    assert est.filters_free["x"].value() == pytest.approx(before[1] + 3.0)
