"""The level horizon (intention/horizon.py): a slow random walk holds the roll level under pure roll jitter,
and auto picks 'follow' when the measured roll wanders on purpose."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stabcli.config import FilterConfig
from stabcli.errors import ConfigError
from stabcli.geometry import Similarity
from stabcli.intention.horizon import horizon_mode, level_horizon
from stabcli.intention.kalman import IntentionEstimator

FPS = 30.0


def _roll(n: int, jitter_deg: float, drift_deg_per_s: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    return t, np.radians(drift_deg_per_s * t + rng.normal(0, jitter_deg, n))


def test_the_level_filter_holds_the_horizon_under_pure_roll_jitter() -> None:
    t, a = _roll(600, 0.6)
    out = level_horizon(a, np.ones(600, bool), t, np.zeros(600, bool), FilterConfig())
    # The intended roll stays near level: its spread is a small part of the jitter's.
    assert np.degrees(np.std(out[60:])) < 0.15 * 0.6
    # The correction (measured - intended) removes most of the jitter.
    assert np.degrees(np.std(a[60:] - out[60:])) > 0.9 * 0.6


def test_the_streaming_level_filter_equals_the_whole_array_one() -> None:
    t, a = _roll(200, 0.5, seed=3)
    cfg = FilterConfig(horizon="level")
    est = IntentionEstimator(cfg, 640, 1 / FPS, None)
    out = [est.start(Similarity(float(a[0]), 0.0, 0.0, 0.0), np.zeros(4)).angle_rad]
    for k in range(1, len(a)):
        est.predict(1 / FPS)
        out.append(est.update(Similarity(float(a[k]), 0.0, 0.0, 0.0), np.zeros(4), 1 / FPS).angle_rad)
    ref = level_horizon(a, np.ones(len(a), bool), t, np.zeros(len(a), bool), cfg)
    np.testing.assert_allclose(out, ref, atol=1e-12)


def test_auto_levels_a_jittery_horizon_and_follows_a_banking_one() -> None:
    t, jittery = _roll(600, 0.6)
    assert horizon_mode(jittery, np.ones(600, bool), t, FilterConfig())[0] == "level"
    t, banking = _roll(600, 0.6, drift_deg_per_s=1.5)  # 30 deg over 20 s
    mode, why = horizon_mode(banking, np.ones(600, bool), t, FilterConfig())
    assert mode == "follow" and "wanders" in why
    assert horizon_mode(banking, np.ones(600, bool), t, FilterConfig(horizon="level"))[0] == "level"


def test_level_restarts_at_a_cut() -> None:
    t, a = _roll(300, 0.2, seed=5)
    a[150:] += math.radians(10.0)  # a new shot, rolled
    restart = np.zeros(300, bool)
    restart[150] = True
    out = level_horizon(a, np.ones(300, bool), t, restart, FilterConfig())
    assert abs(math.degrees(out[151]) - 10.0) < 1.0  # starts where the new shot is, not dragged


def test_horizon_setting_is_validated() -> None:
    with pytest.raises(ConfigError, match="unknown horizon mode"):
        FilterConfig(horizon="tilted")  # type: ignore[arg-type]


def test_a_level_flight_whose_roll_drifts_only_by_estimator_noise_stays_level() -> None:
    """A gimbal holds the horizon; its estimated roll is a random walk of the estimator's per-frame noise,
    which over a minute wanders beyond 2 degrees. The horizon stays level when that wander is what the
    noise explains, and follows a real banked turn of the same size."""
    from stabcli.config import FilterConfig
    from stabcli.intention.horizon import horizon_mode

    rng = np.random.default_rng(11)
    n = 1800  # 60 s at 30 fps
    t = np.arange(n) / FPS
    noise_sd = math.radians(0.12)
    drift = np.cumsum(rng.normal(0, noise_sd, n))
    walk_wander = np.degrees(np.max(np.abs(np.convolve(drift, np.ones(60) / 60, mode="valid") - drift[0])))
    assert walk_wander > 2.0  # the old rule alone would have followed it
    valid = np.ones(n, dtype=bool)
    mode, reason = horizon_mode(drift, valid, t, FilterConfig(), noise_sd_rad=noise_sd)
    assert mode == "level" and "estimator's own noise" in reason
    banked = np.radians(25.0) * np.clip((t - 20) / 5, 0, 1) * np.clip((40 - t) / 5, 0, 1)  # a 25 degree turn
    mode, _ = horizon_mode(banked + drift * 0.1, valid, t, FilterConfig(), noise_sd_rad=noise_sd)
    assert mode == "follow"
