"""Tests of stabcli.synth: synthetic flights with ground truth (tiny flights only)."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import pytest
from av.video.reformatter import Interpolation
from numpy.typing import NDArray

from stabcli.errors import ConfigError, OutputError
from stabcli.geometry import Similarity, image_centre, invert_similarity, matrix_similarity, similarity_matrix
from stabcli.intention.vehicle import Fopdt
from stabcli.io.models import model_from_json, synthetic_vehicle
from stabcli.synth import flight, simulate
from stabcli.synth.commands import generate_commands
from stabcli.synth.config import SynthConfig
from stabcli.synth.flight import TRUTH_HEADER, write_synthetic_flight
from stabcli.synth.render import render_frames
from stabcli.synth.simulate import (
    ROLL_RMS_DEG,
    SCALE_RMS_LOG,
    SHAKE_RMS_WIDTHS,
    FlightTruth,
    compose_poses,
    frame_times,
    invert_poses,
    jitter_pose,
    simulate_flight,
)
from stabcli.types import COMMAND_NAMES

TINY = {"width": 160, "height": 96}


def _cfg(**kw: Any) -> SynthConfig:
    base: dict[str, Any] = {"seconds": 1.0, "fps": 30.0, **TINY}
    base.update(kw)
    return SynthConfig(**base)


def _step_commands(
    seconds: float, rate: float, **steps: tuple[float, float]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Commands at ``rate`` Hz: for each named command, ``(start_s, value)``."""
    times = np.arange(round(seconds * rate) + 1) / rate
    values = np.zeros((times.shape[0], 4))
    for name, (start, value) in steps.items():
        values[times >= start - 1e-9, COMMAND_NAMES.index(name)] = value
    return times, values


def _jitter_of(truth: FlightTruth) -> NDArray[np.float64]:
    """``J_k = intended_k^{-1} true_k``, shape (n, 4)."""
    return compose_poses(invert_poses(truth.intended), truth.true)


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kw",
    [
        {"seconds": 0.0},
        {"seconds": -1.0},
        {"seconds": math.nan},
        {"seconds": 0.03},  # a single frame
        {"fps": 0.0},
        {"fps": math.inf},
        {"width": 31},
        {"width": 161},
        {"height": 97},
        {"height": 30},
        {"width": 160.0},
        {"seed": -1},
        {"moving_objects": -1},
        {"moving_objects": 21},
        {"jitter": -0.5},
        {"commands": "wild"},
        {"control_rate_hz": 0.0},
        {"crf": 52},
        {"crf": True},
        {"noise": -1.0},
    ],
)
def test_invalid_config_raises_config_error(kw: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match="synthetic flight"):
        _cfg(**kw)


def test_odd_size_message_says_even() -> None:
    with pytest.raises(ConfigError, match="even"):
        _cfg(width=161)


def test_frame_count_and_rate() -> None:
    cfg = _cfg(seconds=1.0, fps=29.97)
    assert cfg.frame_rate == Fraction(30000, 1001)
    assert cfg.n_frames == 29
    times = frame_times(cfg)
    assert times[1] == pytest.approx(1001 / 30000, abs=1e-12)


# --------------------------------------------------------------------------- commands


def test_commands_none_is_zero() -> None:
    cfg = _cfg(seconds=2.0, commands="none")
    times, values = generate_commands(cfg, np.random.default_rng(0))
    assert times[0] == 0.0
    assert times.shape == (101,) and values.shape == (101, 4)
    np.testing.assert_allclose(np.diff(times), 1 / 50.0)
    assert not values.any()


def test_pilot_commands_look_like_teleoperation() -> None:
    cfg = _cfg(seconds=60.0, commands="pilot")
    for seed in range(3):
        times, values = generate_commands(cfg, np.random.default_rng(seed))
        assert times[-1] == pytest.approx(60.0)
        assert np.all(np.abs(values) <= 0.9 + 1e-12)
        active = values != 0.0
        assert active.any(axis=0).sum() >= 3  # most commands get used
        assert (active.sum(axis=1) <= 2).all()  # never all at once
        assert (active.mean(axis=0) < 0.6).all()  # mostly zero
        assert (~active.any(axis=1)).mean() > 0.2  # idle stretches
        np.testing.assert_array_equal(values, np.round(values, 4))


def test_rich_commands_excite_everything() -> None:
    cfg = _cfg(seconds=60.0, commands="rich")
    _, values = generate_commands(cfg, np.random.default_rng(1))
    assert np.all(np.abs(values) <= 1.0)
    assert ((values != 0).mean(axis=0) > 0.5).all()
    assert (np.abs(values) == 1.0).any(axis=0).all()  # saturation on every channel
    assert (values != 0).all(axis=1).mean() > 0.2  # all four at once, often
    assert all(len(np.unique(values[:, c])) > 20 for c in range(4))


# --------------------------------------------------------------------------- poses


def test_pose_algebra_matches_geometry_matrices() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 4)) * [0.3, 0.2, 20.0, 20.0]
    b = rng.normal(size=(5, 4)) * [0.3, 0.2, 20.0, 20.0]
    c = image_centre(160, 96)
    ab = compose_poses(a, b)
    inv = invert_poses(a)
    for k in range(5):
        ma = similarity_matrix(Similarity.from_array(a[k]), c)
        mb = similarity_matrix(Similarity.from_array(b[k]), c)
        np.testing.assert_allclose(matrix_similarity(ma @ mb, c).as_array(), ab[k], atol=1e-9)
        np.testing.assert_allclose(matrix_similarity(invert_similarity(ma), c).as_array(), inv[k], atol=1e-9)


def test_chunked_fopdt_matches_the_recursion() -> None:
    """Fopdt.simulate is the recursion of Fopdt.discretise, and simulating in
    pieces with the state carried over (as intended_pose does) changes nothing."""
    rng = np.random.default_rng(0)
    for tp in (0.3, 0.004, 5.0):
        dyn = Fopdt(0.8, tp, 0.05)
        u = rng.standard_normal(3000)
        a, g0, g1, d = dyn.discretise(1e-3)
        ref = np.zeros_like(u)
        for k in range(1, u.size):
            i0, i1 = k - 1 - d, k - 2 - d
            ref[k] = a * ref[k - 1] + (g0 * u[i0] if i0 >= 0 else 0.0) + (g1 * u[i1] if i1 >= 0 else 0.0)
        np.testing.assert_allclose(dyn.simulate(u, 1e-3), ref, atol=1e-12)
        first, state = dyn.simulate_continued(u[:1000], 1e-3, None)
        rest, _ = dyn.simulate_continued(u[1000:], 1e-3, state)
        np.testing.assert_allclose(np.concatenate([first, rest]), ref, atol=1e-12)


def test_truth_frame0_is_zero_and_intended0_inverts_jitter() -> None:
    cfg = _cfg(seconds=1.0, seed=4)
    truth = simulate_flight(cfg)
    assert truth.true.shape == (30, 4) and truth.intended.shape == (30, 4)
    assert np.all(truth.true[0] == 0.0)
    rng_jitter = np.random.default_rng(cfg.seed).spawn(4)[1]
    jitter = jitter_pose(cfg, rng_jitter, truth.time_s)
    np.testing.assert_allclose(truth.intended[0], invert_poses(jitter[:1])[0], atol=1e-12)
    np.testing.assert_allclose(_jitter_of(truth), jitter, atol=1e-9)
    assert np.abs(truth.intended[0]).max() > 0


def test_no_jitter_true_equals_intended() -> None:
    cfg = _cfg(seconds=2.0, jitter=0.0, commands="rich", seed=2)
    truth = simulate_flight(cfg)
    np.testing.assert_allclose(truth.true, truth.intended, atol=1e-9)
    assert np.all(truth.intended[0] == 0.0)
    assert np.all(truth.intended[:, 0] == 0.0)  # no intentional roll
    assert np.abs(truth.intended[-1, 2:]).max() > 1.0  # it did move
    still = simulate_flight(_cfg(seconds=2.0, jitter=0.0, commands="none"))
    assert not still.true.any() and not still.intended.any()


@pytest.mark.parametrize(
    ("command", "column", "sign"),
    [("roll", 2, 1.0), ("yaw", 2, 1.0), ("pitch", 1, -1.0), ("altitude", 3, -1.0)],
)
def test_command_signs(command: str, column: int, sign: float) -> None:
    cfg = _cfg(seconds=1.0, jitter=0.0)
    truth = simulate_flight(cfg, commands=_step_commands(1.0, 50.0, **{command: (0.1, 0.5)}))
    assert sign * truth.intended[-1, column] > 0
    others = [c for c in range(4) if c != column]
    assert not truth.intended[:, others].any()


def test_bad_command_override_is_config_error() -> None:
    times, values = _step_commands(1.0, 50.0, roll=(0.1, 0.5))
    with pytest.raises(ConfigError):
        simulate_flight(_cfg(), commands=(times, values[:, :3]))
    with pytest.raises(ConfigError):
        simulate_flight(_cfg(), commands=(times[::-1].copy(), values))


def test_roll_step_follows_vehicle_model() -> None:
    """x(t) = v_ss (tau - Tp (1 - exp(-tau / Tp))), tau = t - t0 - Td."""
    cfg = _cfg(seconds=3.0, jitter=0.0)
    t0, q = 0.5, 0.6
    truth = simulate_flight(cfg, commands=_step_commands(3.0, 50.0, roll=(t0, q)))
    model = synthetic_vehicle()
    (inp,) = [i for i in model.channels["x"].inputs if i.command == "roll"]
    kp, tp, td = inp.dynamics.kp, inp.dynamics.tp_s, inp.dynamics.td_s
    v_ss = kp * float(inp.static(np.array([q]))[0]) * cfg.width
    tau = np.clip(truth.time_s - t0 - td, 0.0, None)
    expected = v_ss * (tau - tp * (1.0 - np.exp(-tau / tp)))
    np.testing.assert_allclose(truth.intended[:, 2], expected, atol=1e-3)
    # Dead time: nothing before t0 + Td, motion right after.
    assert not truth.intended[truth.time_s <= t0 + td + 1e-9, 2].any()
    assert truth.intended[truth.time_s > t0 + td + 0.02, 2].min() > 0
    # Settles at Kp f(q) width px/s.
    speed = np.diff(truth.intended[:, 2]) * cfg.fps
    assert speed[-1] == pytest.approx(v_ss, rel=2e-3)
    assert v_ss == pytest.approx(0.25 * 0.8 * math.tanh(1.25 * q) * 160)


def test_intended_matches_vehicle_channel_rate_on_fine_grid() -> None:
    """Independent check with VehicleModel.channel_rate on a 1 ms grid."""
    cfg = _cfg(seconds=2.0, jitter=0.0, commands="rich", seed=5)
    truth = simulate_flight(cfg)
    model = synthetic_vehicle()
    dt = 1e-3
    grid = np.arange(round(2.0 / dt) + 1) * dt
    idx = np.searchsorted(truth.control_times_s, grid + 1e-9, side="right") - 1
    fine = truth.controls[idx]
    for column, channel, unit in ((1, "scale", 1.0), (2, "x", cfg.width), (3, "y", cfg.width)):
        v = model.channel_rate(channel, fine, dt) * unit
        pos = np.concatenate([[0.0], np.cumsum(0.5 * dt * (v[1:] + v[:-1]))])
        np.testing.assert_allclose(
            truth.intended[:, column], np.interp(truth.time_s, grid, pos), atol=1e-6 * max(unit, 1.0)
        )


def test_intended_pose_chunking_is_seamless(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = _cfg(seconds=2.0, jitter=0.0, commands="rich", seed=6)
    whole = simulate_flight(cfg)
    monkeypatch.setattr(simulate, "_CHUNK", 97)
    pieces = simulate_flight(cfg)
    np.testing.assert_allclose(pieces.intended, whole.intended, atol=1e-9)


# --------------------------------------------------------------------------- jitter


def test_jitter_rms_near_nominal() -> None:
    rms = []
    for seed in range(4):
        cfg = _cfg(seconds=10.0, commands="none", seed=seed)
        j = _jitter_of(simulate_flight(cfg))
        rms.append(np.sqrt(np.mean(j**2, axis=0)) / [math.radians(1.0), 1.0, cfg.width, cfg.width])
    r = np.array(rms)  # deg, log-scale, widths, widths
    nominal = np.array([ROLL_RMS_DEG, SCALE_RMS_LOG, SHAKE_RMS_WIDTHS, SHAKE_RMS_WIDTHS])
    assert np.all(r > 0.75 * nominal) and np.all(r < 1.25 * nominal)
    np.testing.assert_allclose(r.mean(axis=0), nominal, rtol=0.12)


def test_random_shake_is_drawn_per_flight_and_keeps_everything_else() -> None:
    """--shake random: levels, bands and vibration lines differ from flight to flight (so no filter
    default can match one constant), within the documented ranges; the commands stay the seed's."""
    specs = [simulate.shake_spec(_cfg(seed=seed, shake="random")) for seed in range(6)]
    assert simulate.shake_spec(_cfg(seed=3, shake="random")) == specs[3]  # reproducible
    assert simulate.shake_spec(_cfg(seed=3)) == simulate.shake_spec(_cfg(seed=4))  # nominal is one spectrum
    nominal = simulate.shake_spec(_cfg())
    x_levels = [s.x_widths.rms / nominal.x_widths.rms for s in specs]
    assert len({round(v, 6) for v in x_levels}) == len(specs)
    assert all(simulate.RANDOM_LEVEL[0] <= v <= simulate.RANDOM_LEVEL[1] for v in x_levels)
    assert len({s.roll_deg.band_hz for s in specs}) == len(specs)
    assert {s.x_widths.lines for s in specs} != {0}
    for s in specs:
        for c in (s.roll_deg, s.scale_log, s.x_widths, s.y_widths):
            assert simulate.RANDOM_LOW_HZ[0] <= c.band_hz[0] <= simulate.RANDOM_LOW_HZ[1]
            assert 0 <= c.lines <= simulate.RANDOM_MAX_LINES
    a = simulate_flight(_cfg(seconds=2.0, seed=5))
    b = simulate_flight(_cfg(seconds=2.0, seed=5, shake="random"))
    np.testing.assert_array_equal(a.controls, b.controls)
    assert not np.allclose(a.true, b.true)
    with pytest.raises(ConfigError, match="unknown shake 'loud'"):
        _cfg(shake="loud")


def test_random_shake_has_the_rms_it_records(tmp_path: Path) -> None:
    for seed in (1, 2):
        cfg = _cfg(seconds=20.0, commands="none", seed=seed, shake="random")
        j = _jitter_of(simulate_flight(cfg))
        rms = np.sqrt(np.mean(j**2, axis=0)) / [math.radians(1.0), 1.0, cfg.width, cfg.width]
        spec = simulate.shake_spec(cfg)
        want = [spec.roll_deg.rms, spec.scale_log.rms, spec.x_widths.rms, spec.y_widths.rms]
        np.testing.assert_allclose(rms, want, rtol=0.3)
    out = tmp_path / "f"
    write_synthetic_flight(out, _cfg(seconds=0.5, seed=1, shake="random"))
    meta = json.loads((out / "synth.json").read_text())
    spec = simulate.shake_spec(_cfg(seed=1, shake="random"))
    assert meta["config"]["shake"] == "random" and meta["shake"] == spec.to_json()
    assert meta["jitter_rms"]["angle_deg"] == pytest.approx(spec.roll_deg.rms)


def test_jitter_multiplier_scales_one_realisation() -> None:
    base = _jitter_of(simulate_flight(_cfg(seconds=1.0, commands="none", jitter=1.0)))
    double = _jitter_of(simulate_flight(_cfg(seconds=1.0, commands="none", jitter=2.0)))
    np.testing.assert_allclose(double, 2.0 * base, atol=1e-9)
    none = simulate_flight(_cfg(seconds=1.0, jitter=0.0, commands="none"))
    assert not none.true.any()


def test_jitter_is_band_limited_and_frame_rate_free() -> None:
    fast = simulate_flight(_cfg(seconds=2.0, fps=240.0, commands="none"))
    j = _jitter_of(fast)
    j = j - j.mean(axis=0)
    ratio = np.sqrt(np.mean(np.diff(j, axis=0) ** 2, axis=0)) / np.sqrt(np.mean(j**2, axis=0))
    assert np.all(ratio < 0.25)  # white noise per frame would give sqrt(2)
    # The same continuous shake, sampled at 30 fps.
    slow = _jitter_of(simulate_flight(_cfg(seconds=2.0, fps=30.0, commands="none")))
    np.testing.assert_allclose(slow, _jitter_of(fast)[::8], atol=1e-9)


# --------------------------------------------------------------------------- rendering


def _gray(frame: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.asarray(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), dtype=np.uint8)


def test_rendering_matches_truth_by_tracking() -> None:
    """Track corners through the rendered frames (no truth used) and fit a
    similarity between frame 0 and frame k: it must be the true pose."""
    cfg = SynthConfig(seconds=1.5, fps=30.0, width=320, height=192, jitter=3.0, noise=0.0, seed=7)
    commands = _step_commands(1.5, 50.0, roll=(0.1, 0.5), pitch=(0.2, 0.6), altitude=(0.3, 0.5))
    truth = simulate_flight(cfg, commands=commands)
    frames = [_gray(f) for f in render_frames(cfg, truth)]
    p0 = cv2.goodFeaturesToTrack(frames[0], maxCorners=300, qualityLevel=0.01, minDistance=6)
    assert p0 is not None and len(p0) > 80
    win, levels = (21, 21), 3
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
    pts, alive = p0.copy(), np.ones(len(p0), bool)
    centre = image_centre(cfg.width, cfg.height)
    checked = 0
    for k in range(1, len(frames)):
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(
            frames[k - 1], frames[k], pts, None, winSize=win, maxLevel=levels, criteria=crit
        )
        alive &= st.reshape(-1) == 1
        pts = nxt
        if k % 11:
            continue
        # Refine directly from frame 0 (removes chaining drift).
        direct, st2, _ = cv2.calcOpticalFlowPyrLK(
            frames[0],
            frames[k],
            p0,
            pts.copy(),
            winSize=win,
            maxLevel=levels,
            criteria=crit,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
        )
        ok = alive & (st2.reshape(-1) == 1)
        inside = (
            (direct[:, 0, 0] > 2)
            & (direct[:, 0, 0] < cfg.width - 3)
            & (direct[:, 0, 1] > 2)
            & (direct[:, 0, 1] < cfg.height - 3)
        )
        ok &= inside
        assert ok.sum() > 40
        m, inl = cv2.estimateAffinePartial2D(direct[ok], p0[ok], method=cv2.RANSAC, ransacReprojThreshold=1.0)
        assert m is not None and inl.mean() > 0.8
        est = matrix_similarity(np.vstack([m, [0.0, 0.0, 1.0]]), centre).as_array()
        true = truth.true[k]
        assert abs(est[2] - true[2]) < 1.0 and abs(est[3] - true[3]) < 1.0, (k, est, true)
        assert abs(math.degrees(est[0] - true[0])) < 0.2, (k, est, true)
        assert abs(est[1] - true[1]) < 0.005, (k, est, true)
        checked += 1
    assert checked >= 3
    # The flight really moved, rolled and zoomed.
    assert np.abs(truth.true[-1, 2:]).max() > 15 and abs(truth.true[-1, 1]) > 0.05
    assert np.degrees(np.abs(truth.true[:, 0])).max() > 1.0


def test_warping_back_by_truth_reproduces_frame0() -> None:
    cfg = SynthConfig(seconds=1.0, fps=30.0, width=192, height=128, noise=0.0, jitter=2.0, seed=3, commands="rich")
    truth = simulate_flight(cfg)
    frames = list(render_frames(cfg, truth))
    centre = image_centre(cfg.width, cfg.height)
    inner = (slice(24, -24), slice(32, -32))
    for k in (10, 29):
        m_k = similarity_matrix(Similarity.from_array(truth.true[k]), centre)
        # Frame-0 pixel p shows what frame k shows at M_k^{-1} p.
        back = cv2.warpAffine(
            frames[k],
            invert_similarity(m_k)[:2],
            (cfg.width, cfg.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        )
        err = np.abs(back[inner].astype(float) - frames[0][inner].astype(float)).mean()
        wrong = similarity_matrix(Similarity.from_array(truth.true[k] + [0.0, 0.0, 1.5, 0.0]), centre)
        back_wrong = cv2.warpAffine(
            frames[k],
            invert_similarity(wrong)[:2],
            (cfg.width, cfg.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        )
        err_wrong = np.abs(back_wrong[inner].astype(float) - frames[0][inner].astype(float)).mean()
        assert err < 0.6 * err_wrong, (k, err, err_wrong)


def test_frames_shape_noise_and_streaming() -> None:
    cfg = _cfg(seconds=0.5, noise=2.0)
    truth = simulate_flight(cfg)
    it = render_frames(cfg, truth)
    first = next(it)
    assert first.shape == (96, 160, 3) and first.dtype == np.uint8
    clean = next(render_frames(SynthConfig(**{**_asdict(cfg), "noise": 0.0}), truth))
    diff = first.astype(float) - clean.astype(float)
    assert 1.6 < diff.std() < 2.4
    assert abs(diff.mean()) < 0.2
    assert sum(1 for _ in it) == cfg.n_frames - 1


def _asdict(cfg: SynthConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def test_render_rejects_mismatched_truth() -> None:
    truth = simulate_flight(_cfg(seconds=1.0))
    with pytest.raises(ConfigError):
        next(render_frames(_cfg(seconds=2.0), truth))


def test_moving_objects_cover_little_and_move() -> None:
    cfg = _cfg(seconds=1.0, noise=0.0, moving_objects=3, seed=1)
    truth = simulate_flight(cfg)
    plain = SynthConfig(**{**_asdict(cfg), "moving_objects": 0})
    covered = []
    masks = []
    for with_obj, without in zip(render_frames(cfg, truth), render_frames(plain, truth)):
        mask = np.any(with_obj != without, axis=2)
        covered.append(mask.mean())
        masks.append(mask)
    assert max(covered) < 0.2
    assert max(covered) > 0.05  # they are in view
    assert (masks[0] != masks[-1]).mean() > 0.01  # and they move


# --------------------------------------------------------------------------- files


@pytest.mark.parametrize("fps", [30.0, 29.97])
def test_write_synthetic_flight_files(tmp_path: Path, fps: float) -> None:
    cfg = _cfg(seconds=0.7, fps=fps, moving_objects=1)
    out = write_synthetic_flight(tmp_path / "flight", cfg)
    folder = tmp_path / "flight"
    assert sorted(os.listdir(folder)) == ["controls.csv", "flight.mp4", "synth.json", "truth.csv"]
    assert out.video == folder / "flight.mp4" and out.metadata == folder / "synth.json"
    n = cfg.n_frames
    controls = out.controls.read_text().splitlines()
    assert controls[0] == "time,roll,pitch,yaw,altitude"
    assert len(controls) == 1 + math.floor(0.7 * 50 + 1e-9) + 1
    assert controls[1].startswith("0.000000,")
    truth_lines = out.truth.read_text().splitlines()
    assert truth_lines[0] == TRUTH_HEADER
    assert len(truth_lines) == 1 + n
    row0 = truth_lines[1].split(",")
    assert row0[:6] == ["0", "0.000000", "0.000000", "1.00000000", "0.0000", "0.0000"]
    meta = json.loads(out.metadata.read_text())
    assert meta["config"]["fps"] == fps and meta["frames"] == n
    model_from_json(meta["model"])  # the model round-trips
    with av.open(str(out.video)) as container:
        stream = container.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert (stream.codec_context.width, stream.codec_context.height) == (160, 96)
        frames = list(container.decode(stream))
    assert len(frames) == n
    assert frames[0].format.name == "yuv420p"
    times = np.array([f.time for f in frames])
    np.testing.assert_allclose(
        times, np.arange(n) * float(cfg.frame_rate.denominator / cfg.frame_rate.numerator), atol=1e-6
    )
    # The decoded video is the rendered one (up to compression).
    rendered = next(render_frames(cfg, simulate_flight(cfg))).astype(float)
    exact = Interpolation.BILINEAR | Interpolation.ACCURATE_RND | Interpolation.FULL_CHR_H_INT
    decoded = frames[0].reformat(format="bgr24", interpolation=exact).to_ndarray().astype(float)
    assert np.all(np.abs((decoded - rendered).mean(axis=(0, 1))) < 0.5)  # no colour shift
    assert np.abs(_gray(decoded.astype(np.uint8)).astype(float) - _gray(rendered.astype(np.uint8))).mean() < 3.0


def test_write_is_deterministic(tmp_path: Path) -> None:
    cfg = _cfg(seconds=0.5, moving_objects=2, commands="rich", seed=11)
    a = write_synthetic_flight(tmp_path / "a", cfg)
    b = write_synthetic_flight(tmp_path / "b", cfg)
    for name in ("controls", "truth", "metadata"):
        assert getattr(a, name).read_bytes() == getattr(b, name).read_bytes()
    truth = simulate_flight(cfg)
    for fa, fb in zip(render_frames(cfg, truth), render_frames(cfg, truth)):
        np.testing.assert_array_equal(fa, fb)
    other = write_synthetic_flight(tmp_path / "c", _cfg(seconds=0.5, moving_objects=2, commands="rich", seed=12))
    assert other.truth.read_bytes() != a.truth.read_bytes()


def test_failed_write_leaves_no_temporaries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(path: Path, truth: FlightTruth) -> None:
        path.write_text("partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(flight, "_write_truth", broken)
    with pytest.raises(OutputError, match="No space left"):
        write_synthetic_flight(tmp_path, _cfg(seconds=0.2))
    assert os.listdir(tmp_path) == []


def test_unexpected_error_also_cleans_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(path: Path, cfg: SynthConfig, model: object) -> None:
        path.write_text("{")
        raise RuntimeError("boom")

    monkeypatch.setattr(flight, "_write_metadata", broken)
    with pytest.raises(RuntimeError):
        write_synthetic_flight(tmp_path, _cfg(seconds=0.2))
    assert os.listdir(tmp_path) == []


def test_unwritable_outdir_is_output_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError):
        write_synthetic_flight(blocker / "sub", _cfg(seconds=0.2))
