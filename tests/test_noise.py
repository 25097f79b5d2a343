"""--noise auto: the filter's jitter levels measured on each video (stabcli.intention.noise)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.analysis.measure import measure_motion
from stabcli.cli import cli
from stabcli.config import FilterConfig, StabilizerConfig
from stabcli.errors import ConfigError
from stabcli.intention.noise import (
    CEILING,
    FLOOR,
    JitterEstimate,
    adapted_filter,
    choose_noise,
    estimate_jitter,
    gaussian_smooth,
    robust_rms,
)
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import write_synthetic_flight
from stabcli.types import MotionTrack


def test_robust_rms_measures_vibration_lines_and_broadband_shake_alike() -> None:
    t = np.arange(3000) / 30.0
    line = 0.01 * np.sin(2 * np.pi * 4.3 * t)
    assert robust_rms(line) == pytest.approx(0.01 / np.sqrt(2), rel=0.02)
    noise = np.random.default_rng(0).normal(0, 0.01, 3000)
    assert robust_rms(noise) == pytest.approx(0.01, rel=0.05)
    # A few huge outliers (a cut, a failed frame) barely move it; a plain RMS would triple.
    spiky = noise.copy()
    spiky[::300] = 0.5
    assert robust_rms(spiky) < 1.1 * robust_rms(noise)
    assert robust_rms(np.zeros(0)) == 0.0


def test_a_constant_velocity_pan_leaves_no_residual() -> None:
    pan = np.linspace(-3.0, 5.0, 200)
    assert np.allclose(gaussian_smooth(pan, 4.5), pan, atol=1e-12)


def test_levels_are_bounded_around_the_configured_ones() -> None:
    cfg = FilterConfig()
    tiny = adapted_filter(cfg, JitterEstimate(0.0, 0.0, 0.0, 300))
    huge = adapted_filter(cfg, JitterEstimate(1.0, 90.0, 1.0, 300))
    assert tiny.jitter_xy == pytest.approx(FLOOR * cfg.jitter_xy)
    assert tiny.jitter_angle_deg == pytest.approx(FLOOR * cfg.jitter_angle_deg)
    assert huge.jitter_log_scale == pytest.approx(CEILING * cfg.jitter_log_scale)
    inside = adapted_filter(cfg, JitterEstimate(0.006, 1.1, 0.005, 300))
    assert (inside.jitter_xy, inside.jitter_angle_deg, inside.jitter_log_scale) == (0.006, 1.1, 0.005)
    # The other settings are kept.
    assert replace(inside, jitter_xy=cfg.jitter_xy, jitter_angle_deg=cfg.jitter_angle_deg,
                   jitter_log_scale=cfg.jitter_log_scale) == cfg
    with pytest.raises(ConfigError, match="unknown noise mode 'adaptive'"):
        FilterConfig(noise="adaptive")  # type: ignore[arg-type]


def _measured(tmp_path: Path, name: str, **kw: float) -> tuple[JitterEstimate, dict[str, float]]:
    out = tmp_path / name
    write_synthetic_flight(out, SynthConfig(seconds=5.0, width=320, height=180, seed=5, **kw))  # type: ignore[arg-type]
    track = measure_motion(out / "flight.mp4", StabilizerConfig()).track
    est = estimate_jitter(track)
    assert est is not None
    truth = json.loads((out / "synth.json").read_text())["jitter_rms"]
    return est, truth


@pytest.mark.slow
def test_the_estimate_tracks_the_jitter_level(tmp_path: Path) -> None:
    """Half and twice the shake of one realisation: the measured levels follow within 25 %."""
    base, truth = _measured(tmp_path, "x1", jitter=1.0)
    # On stabcli's own synth the level is right in absolute terms too (the defaults' scale).
    assert base.xy == pytest.approx(truth["x_px"] / 320, rel=0.25)
    assert base.angle_deg == pytest.approx(truth["angle_deg"], rel=0.25)
    assert base.log_scale == pytest.approx(truth["log_scale"], rel=0.25)
    for factor in (0.5, 2.0):
        est, _ = _measured(tmp_path, f"x{factor}", jitter=factor)
        for level, ref in ((est.xy, base.xy), (est.angle_deg, base.angle_deg), (est.log_scale, base.log_scale)):
            assert level / ref == pytest.approx(factor, rel=0.25), (factor, level, ref)


@pytest.mark.slow
def test_the_estimate_does_not_depend_on_the_frame_rate(tmp_path: Path) -> None:
    """The same shake sampled at 10 and 30 fps: the same levels (they are fps-free, like the settings)."""
    e30, _ = _measured(tmp_path, "f30", fps=30.0)
    e10, _ = _measured(tmp_path, "f10", fps=10.0)
    assert e10.xy == pytest.approx(e30.xy, rel=0.25)
    assert e10.angle_deg == pytest.approx(e30.angle_deg, rel=0.25)


def test_too_short_a_video_keeps_the_configured_levels(tmp_path: Path) -> None:
    out = tmp_path / "short"
    write_synthetic_flight(out, SynthConfig(seconds=1.0, width=192, height=108, seed=1))
    track = measure_motion(out / "flight.mp4", StabilizerConfig()).track
    assert estimate_jitter(track) is None
    cfg, report = choose_noise(FilterConfig(noise="auto"), track)
    assert cfg == FilterConfig(noise="auto") and report["measured"] is None and "fewer than" in report["how"]


@pytest.fixture(scope="module")
def shaky(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("noise") / "shaky"
    write_synthetic_flight(out, SynthConfig(seconds=3.0, width=192, height=108, seed=9, jitter=2.0))
    return out


def _summary(flight: Path, out: Path, *args: str) -> dict[str, object]:
    r = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "-o", str(out), "-q",
                                 "--no-side-by-side", *args])
    assert r.exit_code == 0, r.output
    summary: dict[str, object] = json.loads((out / "flight.summary.json").read_text())
    return summary


@pytest.mark.slow
def test_stabilize_reports_the_levels_it_measured_and_used(shaky: Path, tmp_path: Path) -> None:
    d = FilterConfig()
    auto = _summary(shaky, tmp_path / "auto", "--noise", "auto")["noise"]
    assert isinstance(auto, dict) and auto["mode"] == "auto" and auto["measured"]["frames"] > 60
    # Twice the synth's shake: measured above the built-in levels, and used.
    assert auto["used"]["jitter_xy"] == auto["measured"]["jitter_xy"] > 1.5 * d.jitter_xy
    fixed = _summary(shaky, tmp_path / "fixed", "--noise", "fixed")["noise"]
    assert fixed == {"mode": "fixed", "measured": None, "how": "the configured levels (--noise fixed)",
                     "used": {"jitter_xy": d.jitter_xy, "jitter_angle_deg": d.jitter_angle_deg,
                              "jitter_log_scale": d.jitter_log_scale}}
    assert _summary(shaky, tmp_path / "default")["noise"] == fixed  # fixed is the default
    one_pass = _summary(shaky, tmp_path / "one", "--crop", "fixed", "--noise", "auto")["noise"]
    assert isinstance(one_pass, dict) and one_pass["measured"] is None and "one pass" in one_pass["how"]


def test_measured_levels_smooth_more_where_the_shake_is_stronger(shaky: Path, tmp_path: Path) -> None:
    """On twice the shake the measured levels remove more of it than the built-in ones (params CSV:
    the intended path's frame-to-frame steps are smaller). ``--window clamp``: the filter's own path,
    not the one the crop window keeps it on."""
    import csv

    steps = {}
    for mode in ("auto", "fixed"):
        out = tmp_path / mode
        _summary(shaky, out, "--noise", mode, "--horizon", "follow", "--window", "clamp")
        with (out / "flight.params.csv").open() as fh:
            xs = np.array([float(r["intended_x_px"]) for r in csv.DictReader(fh)])
        steps[mode] = float(np.std(np.diff(xs, n=2)))
    assert steps["auto"] < 0.8 * steps["fixed"], steps


def _track_of(path: np.ndarray, fps: float = 30.0) -> MotionTrack:
    n = len(path)
    poses = np.zeros((n, 4))
    poses[:, 2] = path
    return MotionTrack(time_s=np.arange(n) / fps, poses=poses, valid=np.ones(n, dtype=bool), commands=None,
                       width=640, height=360)


def test_shake_below_the_estimators_noise_is_not_corrected() -> None:
    """Do no harm: where the measured shake is the estimator's own noise (a gimbal, a tripod), the gain
    on the correction goes to 0; where the shake is far above the noise, it stays near 1."""
    from stabcli.intention.noise import shake_gains

    rng = np.random.default_rng(0)
    n = 300
    noise_sd = 0.3  # px per frame, the estimator's
    probes = np.zeros((80, 4))
    probes[:, 2] = rng.normal(0, noise_sd * np.sqrt(2), 80)  # two estimates' difference: twice the variance
    smooth = np.linspace(0, 50, n)  # a steady pan
    still = smooth + np.cumsum(rng.normal(0, noise_sd, n))  # only estimator noise on the pan
    gains, report = shake_gains(_track_of(still), probes)
    assert gains["x"] < 0.3, report
    shaky = smooth + 6.0 * np.sin(np.arange(n) * 1.7) + np.cumsum(rng.normal(0, noise_sd, n))
    gains, report = shake_gains(_track_of(shaky), probes)
    assert gains["x"] > 0.95, report
    assert report["channels"]["x"]["noise_sd"] == pytest.approx(noise_sd, rel=0.25)


def test_too_few_probes_keep_the_whole_correction() -> None:
    from stabcli.intention.noise import shake_gains

    gains, report = shake_gains(_track_of(np.zeros(100)), np.zeros((3, 4)))
    assert set(gains.values()) == {1.0} and "fewer than" in report["how"]
