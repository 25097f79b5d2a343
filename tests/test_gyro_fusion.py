"""Issue 28: the gyro calibrated on the flight and fused with the image (:mod:`stabcli.motion.gyro_fusion`)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.geometry import Similarity
from stabcli.motion.gyro_fusion import (
    ORIENTATIONS,
    calibrate,
    fuse,
    orientation_matrix,
    rigid_mixing,
    step_references,
)
from stabcli.types import MotionEstimate, Status

FPS = 30.0


def _flight(n: int = 600, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Frame-interval centres and the camera's FLU rates (rad/s): slow turns and shake."""
    rng = np.random.default_rng(seed)
    t = (np.arange(n) + 0.5) / FPS
    slow = np.column_stack([np.sin(2 * np.pi * f * t + p) for f, p in zip((0.13, 0.21, 0.17), rng.uniform(0, 6, 3))])
    shake = rng.standard_normal((n, 3)) * 0.05
    return t, 0.3 * slow + shake


def _measured(cam: np.ndarray, orientation: str, uptilt: float, focal: float, bias: np.ndarray,
              vision_sd: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """What the image and the gyro give for camera rates ``cam``: image rates and gyro columns."""
    rng = np.random.default_rng(seed)
    m = rigid_mixing(orientation, uptilt, focal)
    # The image rates are M g, with g the gyro's columns.
    g = np.linalg.solve(m, _image_rates(cam, focal).T).T
    v = g @ m.T + rng.standard_normal(cam.shape) * np.array([vision_sd, vision_sd * focal, vision_sd * focal])
    return v, g + bias


def _image_rates(cam: np.ndarray, focal: float) -> np.ndarray:
    return np.column_stack([cam[:, 0], -focal * cam[:, 2], focal * cam[:, 1]])


@pytest.mark.parametrize("orientation, uptilt", [("XYZ", 0.0), ("yZX", 25.0), ("zxY", 40.0), ("Xyz", 12.0)])
def test_the_orientation_uptilt_and_focal_of_a_known_mounting_are_found(orientation: str, uptilt: float) -> None:
    t, cam = _flight()
    v, g = _measured(cam, orientation, uptilt, 500.0, np.zeros(3), vision_sd=0.002)
    cal = calibrate(t, v, g)
    assert cal.accepted and cal.rigid
    assert cal.orientation == orientation
    assert cal.uptilt_deg == pytest.approx(uptilt, abs=0.5)
    assert cal.focal_px == pytest.approx(500.0, rel=0.01)
    assert cal.orientation_share > 0.9
    assert min(cal.validated_r2) > 0.9


def test_orientations_are_the_48_signed_permutations() -> None:
    assert len(set(ORIENTATIONS)) == 48
    for o in ORIENTATIONS:
        p = orientation_matrix(o)
        assert np.allclose(np.abs(p).sum(axis=0), 1.0) and np.allclose(p @ p.T, np.eye(3))


def test_the_gyro_bias_is_recovered_within_its_error() -> None:
    t, cam = _flight(900)
    bias = np.radians([0.8, -0.5, 0.3])
    v, g = _measured(cam, "xZY", 20.0, 400.0, bias, vision_sd=0.003)
    cal = calibrate(t, v, g)
    assert cal.accepted
    err = np.abs(cal.bias_rad_s - bias)
    assert np.all(err < np.radians(0.05))
    assert np.all(err < 4 * cal.bias_se_rad_s + 1e-6)


def test_a_gyro_that_does_not_explain_the_image_is_refused() -> None:
    t, cam = _flight(600)
    _, other = _flight(600, seed=9)  # another flight's gyro (or in-camera stabilisation)
    v, _ = _measured(cam, "XYZ", 0.0, 400.0, np.zeros(3), vision_sd=0.002)
    _, g = _measured(other, "XYZ", 0.0, 400.0, np.zeros(3), vision_sd=0.002)
    cal = calibrate(t, v, g)
    assert not cal.accepted
    assert "does not explain" in cal.reason and "\n" not in cal.reason


# --------------------------------------------------------------------------- fusion


def _estimates(n: int, steps: np.ndarray, var: float, statuses: dict[int, Status] | None = None) -> list[MotionEstimate]:
    out = [MotionEstimate(Status.REFERENCE)]
    for k in range(1, n):
        st = (statuses or {}).get(k, Status.OK)
        if st is Status.OK:
            out.append(MotionEstimate(Status.OK, similarity=Similarity(steps[k, 0], 0.001, steps[k, 1], steps[k, 2]),
                                      inliers=100, variances=(var * 1e-6, 1e-8, var, var)))
        else:
            out.append(MotionEstimate(st, reason=st.value))
    return out


def _fusion_case(n: int = 400, vision_sd: float = 0.3, gyro_sd: float = 0.02, seed: int = 2):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / FPS
    true = np.cumsum(rng.standard_normal((n, 3)), axis=0) * np.array([1e-3, 0.2, 0.2])
    true = np.diff(true, axis=0, prepend=true[:1]) + rng.standard_normal((n, 3)) * np.array([1e-3, 1.0, 1.0])
    true[0] = 0.0
    scale = np.array([1e-3, 1.0, 1.0])
    vision = true + rng.standard_normal((n, 3)) * vision_sd * scale
    gyro = true + rng.standard_normal((n, 3)) * gyro_sd * scale + np.array([2e-5, 0.01, -0.01])  # a bias left
    gyro_var = np.tile((gyro_sd * scale) ** 2, (n, 1))
    return t, true, vision, gyro, gyro_var


def _steps(estimates: list[MotionEstimate] | tuple[MotionEstimate, ...]) -> np.ndarray:
    return np.array([[e.similarity.angle_rad, e.similarity.tx_px, e.similarity.ty_px] if e.similarity is not None
                     else [np.nan] * 3 for e in estimates])


def test_fusion_with_an_infinite_gyro_noise_is_the_image_alone() -> None:
    t, _, vision, gyro, gyro_var = _fusion_case()
    est = _estimates(len(t), vision, 0.09)
    out = fuse(est, t, gyro, gyro_var, np.ones(len(t), dtype=bool), gyro_noise_scale=math.inf)
    assert out.estimates == tuple(est) and out.filled == 0
    # And it tends to it: a huge finite noise leaves every step within a hair of the image's.
    near = fuse(est, t, gyro, gyro_var, np.ones(len(t), dtype=bool), gyro_noise_scale=1e6)
    assert np.allclose(_steps(near.estimates)[1:], vision[1:], rtol=0, atol=1e-6)


def test_fusion_takes_the_gyro_where_the_image_is_noisy() -> None:
    t, true, vision, gyro, gyro_var = _fusion_case()
    est = _estimates(len(t), vision, 0.09)
    out = fuse(est, t, gyro, gyro_var, np.ones(len(t), dtype=bool))
    fused = _steps(out.estimates)
    for j in range(3):
        e_vision = np.std(vision[20:, j] - true[20:, j])
        e_fused = np.std(fused[20:, j] - true[20:, j])
        assert e_fused < 0.3 * e_vision
    # The fused variances are below the image's, and so are the noise probes'.
    assert all(f.variances[2] < e.variances[2] for f, e in zip(out.estimates[1:], est[1:]))


def test_frames_the_image_could_not_measure_get_the_gyro_step() -> None:
    t, true, vision, gyro, gyro_var = _fusion_case()
    blank = {k: Status.BLANK for k in range(100, 160)}  # a 2 s textureless stretch
    blank[200] = Status.FEW_MATCHES
    est = _estimates(len(t), vision, 0.09, blank)
    out = fuse(est, t, gyro, gyro_var, np.ones(len(t), dtype=bool))
    statuses = [e.status for e in out.estimates]
    # The stretch, the frame after it (its image step spans the stretch) and the lone failure.
    assert [k for k, s in enumerate(statuses) if s is Status.GYRO] == [*range(100, 161), 200]
    assert out.filled == 62 and not any(s.failed for s in statuses)
    fused = _steps(out.estimates)
    assert np.std(fused[100:161, 1] - true[100:161, 1]) < 0.1


def test_the_fused_step_of_frame_k_depends_on_frames_up_to_k_only() -> None:
    t, _, vision, gyro, gyro_var = _fusion_case()
    n, k = len(t), 250
    est = _estimates(n, vision, 0.09)
    first = fuse(est, t, gyro, gyro_var, np.ones(n, dtype=bool))
    later = vision.copy()
    later[k + 1:] += 5.0
    gyro2 = gyro.copy()
    gyro2[k + 1:] -= 3.0
    again = fuse(_estimates(n, later, 0.09), t, gyro2, gyro_var, np.ones(n, dtype=bool), fitted=first.channels)
    assert again.estimates[:k + 1] == first.estimates[:k + 1]
    assert again.estimates[k + 1] != first.estimates[k + 1]


def test_step_references_count_from_the_last_picture() -> None:
    st = [Status.REFERENCE, Status.OK, Status.DUPLICATE, Status.OK, Status.BLANK, Status.BLANK, Status.OK]
    ref, one = step_references(st)
    assert ref.tolist() == [-1, 0, -1, 1, 3, 4, 5]
    assert one.tolist() == [False, True, False, True, True, False, False]


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def gyro_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("gyro_flight")
    res = CliRunner().invoke(cli, ["synth", str(out / "f"), "--seconds", "5", "--width", "320", "--height", "180",
                                   "--fc-log", "blackbox", "--fc-offset", "-2", "--fc-idle", "1", "--fc-uptilt", "25",
                                   "--fc-gyro-orientation", "Yxz", "--seed", "4", "-q"])
    assert res.exit_code == 0, res.output
    return out / "f"


def test_stabilize_with_a_gyro_file_finds_its_mounting(gyro_flight: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "--gyro",
                                   str(gyro_flight / "fc_log.csv"), "-o", str(tmp_path), "--no-side-by-side"])
    assert res.exit_code == 0, res.output
    assert "gyro fused (Yxz" in res.output
    summary = json.loads((tmp_path / "flight.summary.json").read_text())
    cal = summary["gyro"]["calibration"]
    truth = json.loads((gyro_flight / "synth.json").read_text())["fc_log"]
    assert summary["gyro"]["used"] and cal["orientation"] == "Yxz"
    assert cal["uptilt_deg"] == pytest.approx(25.0, abs=1.0)
    assert cal["focal_px"] == pytest.approx(truth["focal_px"], rel=0.03)
    assert summary["gyro"]["sync"]["offset_s"] == pytest.approx(-2.0, abs=1e-3)


@pytest.mark.slow
def test_a_gyro_that_is_refused_leaves_the_output_as_without_it(gyro_flight: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    res = CliRunner().invoke(cli, ["synth", str(other), "--seconds", "5", "--width", "320", "--height", "180",
                                   "--fc-log", "blackbox", "--fc-offset", "-2", "--fc-idle", "1", "--seed", "11", "-q"])
    assert res.exit_code == 0, res.output
    with_gyro, without = tmp_path / "a", tmp_path / "b"
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "--gyro", str(other / "fc_log.csv"),
                                   "-o", str(with_gyro), "--no-side-by-side"])
    assert res.exit_code == 0, res.output
    lines = [ln for ln in res.output.splitlines() if "--gyro" in ln]
    assert len(lines) == 1 and "not used" in lines[0]
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "-o", str(without),
                                   "--no-side-by-side"])
    assert res.exit_code == 0, res.output
    assert (with_gyro / "flight.params.csv").read_bytes() == (without / "flight.params.csv").read_bytes()


@pytest.mark.slow
def test_gyro_auto_uses_the_control_logs_gyro_on_its_synced_clock(gyro_flight: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "--controls",
                                   str(gyro_flight / "fc_log.csv"), "--controls-offset", "auto", "--model", "default",
                                   "--gyro", "auto", "-o", str(tmp_path), "--no-side-by-side"])
    assert res.exit_code == 0, res.output
    gyro = json.loads((tmp_path / "flight.summary.json").read_text())["gyro"]
    assert gyro["used"] and gyro["source"]["kind"] == "log"
    # Searched near the offset the command log's sync found, not over the whole log.
    assert gyro["sync"]["window_s"][1] - gyro["sync"]["window_s"][0] == pytest.approx(1.0)
    assert gyro["sync"]["offset_s"] == pytest.approx(-2.0, abs=1e-3)
    assert gyro["calibration"]["orientation"] == "Yxz"


@pytest.mark.slow
def test_gyro_auto_without_any_gyro_warns_and_runs_without(gyro_flight: Path, tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "--gyro", "auto", "-o",
                                   str(tmp_path), "--no-side-by-side", "--crop", "fixed"])
    assert res.exit_code == 0, res.output
    assert f"--gyro auto: no gyro in {gyro_flight / 'flight.mp4'}; ran without" in res.output
    assert json.loads((tmp_path / "flight.summary.json").read_text())["gyro"] is None


def test_a_gyro_file_without_a_gyro_is_a_clear_error(tmp_path: Path, gyro_flight: Path) -> None:
    res = CliRunner().invoke(cli, ["stabilize", str(gyro_flight / "flight.mp4"), "--gyro",
                                   str(gyro_flight / "controls.csv"), "-o", str(tmp_path / "o")])
    assert res.exit_code != 0
    assert "controls.csv" in res.output and "gyro" in res.output
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_the_gyro_noise_is_its_white_floor_not_its_vibration_or_motion() -> None:
    from stabcli.analysis.fusion import white_noise_variance

    rng = np.random.default_rng(0)
    t = np.arange(20000) / 1000.0
    motion = 5.0 * np.sin(2 * np.pi * 1.0 * t) + 2.0 * np.sin(2 * np.pi * 150.0 * t)  # a turn and a motor line
    lsb = 1.0 / 57.3
    x = np.column_stack([motion + rng.standard_normal(t.size) * 0.3, rng.standard_normal(t.size) * 0.1,
                         np.round(rng.standard_normal(t.size) * 0.1 / lsb) * lsb])
    sd = np.sqrt(white_noise_variance(x, 1000.0))
    assert sd == pytest.approx([0.3, 0.1, math.sqrt(0.01 + lsb**2 / 12)], rel=0.05)
    # Successive differences would count the line as noise.
    assert math.sqrt(0.5 * np.var(np.diff(x[:, 0]))) > 2 * sd[0]
