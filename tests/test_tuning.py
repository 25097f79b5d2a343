"""--model-noise auto: the command model's noise chosen per channel by the likelihood of its innovations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.config import FilterConfig
from stabcli.geometry import Similarity
from stabcli.intention.fallback import innovation_log_likelihood
from stabcli.intention.kalman import IntentionEstimator
from stabcli.intention.noise import MODEL_JITTER_FACTORS, MODEL_NOISE_FACTORS, choose_model_noise
from stabcli.intention.replay import likelihood, likelihoods
from stabcli.intention.vehicle import VehicleModel
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight
from tests.test_kalman import WIDTH, _model, _stick_flight


def _run(model: VehicleModel, dt: float, roll: np.ndarray, z: np.ndarray, factor: dict[str, float] | None = None,
         record: bool = False, jitter_factor: dict[str, float] | None = None,
         ) -> tuple[IntentionEstimator, np.ndarray, list[tuple[float, float]]]:
    est = IntentionEstimator(FilterConfig(fallback=False), WIDTH, dt, model, model_noise_factor=factor, record=record,
                             model_jitter_factor=jitter_factor)
    out = [est.start(Similarity(0, 0, z[0], 0), np.array([roll[0], 0, 0, 0])).tx_px]
    innovations = []
    for k in range(1, len(z)):
        est.predict(dt)
        fm = est.filters_model["x"]
        out.append(est.update(Similarity(0, 0, z[k], 0), np.array([roll[k], 0, 0, 0]), dt).tx_px)
        innovations.append((float(fm.kf.y), fm.S))
    return est, np.array(out), innovations


def test_the_replayed_likelihood_is_the_recorded_filter_s() -> None:
    """Replaying the record with the configured noise is the filter that ran: the same innovations."""
    dt, roll, _, z = _stick_flight(30.0, 3)
    est, _, innovations = _run(_model(), dt, roll, z, record=True)
    ll, updates = likelihood(est, "x", est.configured_model_noise["x"])
    assert updates == len(z) - 1
    assert ll == pytest.approx(sum(innovation_log_likelihood(e, s) for e, s in innovations), rel=1e-9)


@pytest.mark.parametrize(("fps", "jitter_px"), [(30.0, 3.0), (10.0, 1.5), (10.0, 3.0)])
def test_a_model_that_fits_is_trusted_more_and_the_path_gets_closer(fps: float, jitter_px: float) -> None:
    """With the model the flight was flown with, the likeliest model noise is below the configured
    one or the likeliest jitter above it, and the intended path they give is closer to the truth
    than the configured levels'. At 10 fps with 3 px per frame the shake is about twice what the
    filter expects there (its jitter is a density: a third of the 30 fps variance per frame):
    the jitter factor finds it."""
    for seed in range(3):
        dt, roll, truth, z = _stick_flight(fps, seed, jitter_px)
        est, configured, _ = _run(_model(), dt, roll, z, record=True)
        factors, jitter_factors, report = choose_model_noise(est, "auto")
        assert factors["x"] < 1.0 or jitter_factors["x"] > 1.0, report
        if fps == 10.0 and jitter_px == 3.0:
            assert jitter_factors["x"] > 1.0, report
        _, chosen, _ = _run(_model(), dt, roll, z, factor=factors, jitter_factor=jitter_factors)
        err = [float(np.sqrt(np.mean((p - truth - np.mean(p - truth)) ** 2))) for p in (configured, chosen)]
        assert err[1] < 0.9 * err[0], err


def test_a_model_that_does_not_fit_keeps_the_configured_noise() -> None:
    """A model 60 % too strong predicts worse with less noise: the configured level stays (never more)."""
    for seed in range(3):
        dt, roll, _, z = _stick_flight(30.0, seed)
        est, _, _ = _run(_model(kp=0.4), dt, roll, z, record=True)
        factors, jitter_factors, report = choose_model_noise(est, "auto")
        assert factors["x"] == 1.0 and jitter_factors["x"] == 1.0, report
        assert max(MODEL_NOISE_FACTORS) == 1.0 and min(MODEL_JITTER_FACTORS) == 1.0


def test_fixed_or_unrecorded_keeps_the_configured_noise() -> None:
    dt, roll, _, z = _stick_flight(30.0, 0)
    est, _, _ = _run(_model(), dt, roll, z, record=False)
    assert choose_model_noise(est, "auto")[:2] == ({}, {})
    est, _, _ = _run(_model(), dt, roll, z, record=True)
    factors, jitter_factors, report = choose_model_noise(est, "fixed")
    assert factors == jitter_factors == {} and "--model-noise fixed" in report["how"]


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("model_noise") / "flight"
    write_synthetic_flight(out, SynthConfig(seconds=4.0, width=192, height=108, seed=5))
    return out


def _summary(flight: Path, out: Path, *args: str) -> dict[str, object]:
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "--controls", str(flight / "controls.csv"),
                                 "--model", "default", "-o", str(out), "-q", "--no-side-by-side", *args])
    assert r.exit_code == 0, r.output
    summary: dict[str, object] = json.loads((out / "flight.summary.json").read_text())
    return summary


@pytest.mark.slow
def test_stabilize_reports_the_model_noise_it_chose(flight: Path, tmp_path: Path) -> None:
    auto = _summary(flight, tmp_path / "auto")["noise"]
    assert isinstance(auto, dict)
    chosen = auto["model_noise"]
    assert chosen["mode"] == "auto" and set(chosen["channels"]) == {"scale", "x", "y"}
    for ch in chosen["channels"].values():
        assert ch["factor"] in MODEL_NOISE_FACTORS and ch["jitter_factor"] in MODEL_JITTER_FACTORS
        assert set(ch["log_likelihood_vs_configured"]) == {f"{q:g}x{r:g}" for q in MODEL_NOISE_FACTORS
                                                           for r in MODEL_JITTER_FACTORS}
    fixed = _summary(flight, tmp_path / "fixed", "--model-noise", "fixed")["noise"]
    assert isinstance(fixed, dict) and fixed["model_noise"]["mode"] == "fixed"
    assert "channels" not in fixed["model_noise"]


def test_the_stacked_replay_is_one_filter_per_pair() -> None:
    """likelihoods() runs every (model noise, jitter) pair in one pass; each equals its own filter's replay."""
    dt, roll, _, z = _stick_flight(30.0, 2)
    z[[50, 51, 200]] = np.nan  # not measured: a failed frame (no update)
    est = IntentionEstimator(FilterConfig(fallback=False), WIDTH, dt, _model(), record=True)
    est.start(Similarity(0, 0, z[0], 0), np.array([roll[0], 0, 0, 0]))
    for k in range(1, len(z)):
        est.predict(dt * (1.1 if 300 <= k < 320 else 1.0))  # a variable frame rate for a while
        pose = None if np.isnan(z[k]) else Similarity(0, 0, z[k], 0)
        est.update(pose, np.array([roll[k], 0, 0, 0]), dt)
    q0, r0 = est.configured_model_noise["x"], est.configured_jitter["x"]
    pairs = [(q0 * q, r0 * r) for q in MODEL_NOISE_FACTORS for r in MODEL_JITTER_FACTORS]
    stacked, updates = likelihoods(est, "x", pairs)
    one_by_one = [likelihood(est, "x", q, r) for q, r in pairs]
    assert updates == len(z) - 1 - 3 and all(n == updates for _, n in one_by_one)
    np.testing.assert_allclose(stacked, [ll for ll, _ in one_by_one], rtol=1e-9)


def test_too_few_updates_keep_the_configured_levels() -> None:
    dt, roll, _, z = _stick_flight(30.0, 0)
    est, _, _ = _run(_model(), dt, roll[:20], z[:20], record=True)
    factors, jitter_factors, report = choose_model_noise(est, "auto")
    assert factors == jitter_factors == {}
    assert report["channels"]["x"]["factor"] == 1.0 and "fewer than" in report["channels"]["x"]["how"]
