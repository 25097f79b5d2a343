"""Issue 27's test data: ``stabcli synth --fc-log`` writes a flight-controller log on its own clock."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.errors import ConfigError
from stabcli.io.logs.reader import read_controls
from stabcli.io.models import synthetic_vehicle
from stabcli.motion.gyro_fusion import uptilt_matrix
from stabcli.synth.config import SynthConfig
from stabcli.synth.fclog import FcLogConfig, simulate_fc_log
from stabcli.synth.fclog_files import BLACKBOX_FIELDS, write_blackbox_csv
from stabcli.synth.flight import write_synthetic_flight
from stabcli.synth.simulate import FlightTruth, simulate_flight

OFFSET = -7.25
IDLE = 4.0
HOVER = 1350.0
PER_UNIT = 350.0  # min(500, 1350 - 1000, 2000 - 1350)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("fcflight")
    fc = FcLogConfig(formats=("blackbox", "ulog"), offset_s=OFFSET, idle_s=IDLE, hover_throttle=HOVER)
    write_synthetic_flight(d, SynthConfig(seconds=5.0, fps=30.0, width=160, height=96, seed=25), fc_log=fc)
    return d


def _blackbox(path: Path) -> dict[str, np.ndarray]:
    with path.open() as fh:
        header = [c.strip() for c in fh.readline().split(",")]
    table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.int64)
    return {name: table[:, i] for i, name in enumerate(header)}


def _controls(flight: Path) -> tuple[np.ndarray, np.ndarray]:
    rows = list(csv.DictReader((flight / "controls.csv").open()))
    t = np.array([float(r["time"]) for r in rows])
    return t, np.array([[float(r[c]) for c in ("roll", "pitch", "yaw", "altitude")] for r in rows])


def test_files_and_truth_are_written_only_when_asked(flight: Path, tmp_path: Path) -> None:
    names = sorted(p.name for p in flight.iterdir())
    assert names == ["controls.csv", "fc_log.csv", "fc_log_manual_control_setpoint_0.csv",
                     "fc_log_sensor_combined_0.csv", "flight.mp4", "synth.json", "truth.csv"]
    meta = json.loads((flight / "synth.json").read_text())["fc_log"]
    for key in ("offset_s", "drift_ms_per_min", "idle_s", "hover_throttle", "gyro_rate_hz", "gyro_noise_deg_s",
                "gyro_bias_deg_s", "uptilt_deg", "focal_px", "sign_convention"):
        assert key in meta, key
    assert meta["offset_s"] == OFFSET and meta["idle_s"] == IDLE and len(meta["gyro_bias_deg_s"]) == 3
    assert meta["focal_px"] == pytest.approx(80.0)  # 90 deg across 160 px
    assert _blackbox(flight / "fc_log.csv").keys() == set(BLACKBOX_FIELDS)
    plain = tmp_path / "plain"
    write_synthetic_flight(plain, SynthConfig(seconds=5.0, fps=30.0, width=160, height=96, seed=25))
    assert sorted(p.name for p in plain.iterdir()) == ["controls.csv", "flight.mp4", "synth.json", "truth.csv"]
    assert "fc_log" not in json.loads((plain / "synth.json").read_text())
    # The flight itself does not change: its commands and true poses (which alone, with the config, give the
    # rendered frames; libx264's encoding of them is not bit-reproducible from run to run, log or not).
    for name in ("controls.csv", "truth.csv"):
        assert (plain / name).read_bytes() == (flight / name).read_bytes(), name


# ------------------------------------------------------------------ the clock


def _path_residuals(log_rows: dict[str, np.ndarray], truth: FlightTruth, focal: float, offset_s: float,
                    drift: float, window: tuple[float, float]) -> tuple[float, float]:
    """RMS (detrended over ``window``) of the gyro-integrated x path (px) and angle (rad) against the truth,
    the log put on the video's clock by ``offset_s`` and ``drift`` (the module docstring's conventions)."""
    tau = (log_rows["time (us)"] - log_rows["time (us)"][0]) / 1e6
    gyro = np.stack([log_rows[f"gyroADC[{i}]"] for i in range(3)], axis=1).astype(np.float64)
    ground = log_rows["rcCommand[3]"] < 1100
    rates = np.radians(gyro - gyro[ground].mean(axis=0))  # the bias, from the still vehicle
    v = (tau + offset_s) / (1.0 + drift)
    sel = (v >= 0.0) & (v <= truth.time_s[-1])
    v, rates = v[sel], rates[sel]
    angle = np.interp(v, truth.time_s, truth.true[:, 0])
    z = np.exp(np.interp(v, truth.time_s, truth.true[:, 1]) + 1j * angle)
    velocity = z * (-focal * rates[:, 2] + 1j * focal * rates[:, 1])  # dt/dt = z u, u = f (-yaw, pitch)

    def integral(y: np.ndarray) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(v))])

    x = np.interp(truth.time_s, v, integral(velocity).real)
    a = np.interp(truth.time_s, v, integral(rates[:, 0]))
    w = (truth.time_s >= window[0]) & (truth.time_s < window[1])
    out = []
    for got, want in ((x, truth.true[:, 2]), (a, truth.true[:, 0])):
        e = got[w] - want[w]
        e = e - np.polyval(np.polyfit(truth.time_s[w], e, 1), truth.time_s[w])
        out.append(float(np.sqrt(np.mean(e**2))))
    return out[0], out[1]


@pytest.mark.parametrize("vehicle", ["default", "fpv"])
def test_the_log_clock_is_offset_and_drifted_as_recorded(tmp_path: Path, vehicle: str) -> None:
    cfg = SynthConfig(seconds=40.0, fps=30.0, width=320, height=180, seed=5)
    model = synthetic_vehicle(vehicle)
    truth = simulate_flight(cfg, model)
    fc = FcLogConfig(offset_s=-12.0, idle_s=8.0, drift_ms_per_min=50.0)
    log = simulate_fc_log(cfg, truth, model, fc)
    write_blackbox_csv(tmp_path / "fc_log.csv", log)
    rows = _blackbox(tmp_path / "fc_log.csv")
    d = 50.0 / 60000.0
    late = (25.0, 40.0)  # the drift has moved the clocks 21-33 ms apart there
    right = _path_residuals(rows, truth, log.focal_px, -12.0, d, late)
    assert right[0] < 0.25 and right[1] < 0.002, right  # px, rad: the gyro follows the truth's path
    for wrong in ((-12.0, 0.0), (-12.005, d), (-11.995, d)):  # no drift, or 5 ms off
        bad = _path_residuals(rows, truth, log.focal_px, *wrong, late)
        assert bad[0] > 2.5 * right[0] and bad[1] > 2.5 * right[1], (wrong, bad, right)
    # The log starts 12 s before the video at its own rate: 40 s of video + 1 s of tail are 41.034 s of log time.
    tau = (rows["time (us)"] - rows["time (us)"][0]) / 1e6
    assert tau[-1] == pytest.approx(12.0 + 41.0 * (1 + d), abs=1e-3)
    assert np.all(np.diff(rows["time (us)"]) == 1000) and np.all(np.diff(rows["loopIteration"]) == 1)


# ------------------------------------------------------------------ ground, hover, sticks


def test_idle_on_the_ground_comes_first_at_idle_throttle(flight: Path) -> None:
    rows = _blackbox(flight / "fc_log.csv")
    meta = json.loads((flight / "synth.json").read_text())["fc_log"]
    tau = (rows["time (us)"] - rows["time (us)"][0]) / 1e6
    assert rows["time (us)"][0] == meta["boot_time_us"] > 0
    ground = tau < IDLE - 1e-9
    assert 1000 <= meta["idle_throttle"] <= 1050
    assert np.all(rows["rcCommand[3]"][ground] == meta["idle_throttle"])
    assert np.all(rows["rcCommand[3]"][~ground] > 1000)  # airborne from take-off on
    for i in range(3):
        assert not np.any(rows[f"rcCommand[{i}]"][ground]) and not np.any(rows[f"setpoint[{i}]"][ground])
        g = rows[f"gyroADC[{i}]"].astype(np.float64)
        # Still on the ground: bias and noise only; shaking in the air (before the video too).
        assert abs(g[ground].mean() - meta["gyro_bias_deg_s"][i]) < 0.1
        assert g[ground].std() < 1.0
        hover_before_video = ~ground & (tau < -OFFSET)
        assert g[hover_before_video].std() > 3.0 * g[ground].std()
    # Take-off at IDLE s of log time, sticks centred at the hover throttle until the video starts.
    pre = ~ground & (tau < -OFFSET)
    assert np.all(rows["rcCommand[3]"][pre] == HOVER)


def test_throttle_hovers_at_the_recorded_point(flight: Path) -> None:
    rows = _blackbox(flight / "fc_log.csv")
    meta = json.loads((flight / "synth.json").read_text())["fc_log"]
    assert meta["hover_throttle"] == HOVER and meta["throttle_per_unit"] == PER_UNIT
    tau = (rows["time (us)"] - rows["time (us)"][0]) / 1e6
    air = tau >= IDLE
    assert np.median(rows["rcCommand[3]"][air]) == HOVER
    assert 1000 <= rows["rcCommand[3]"][air].min() and rows["rcCommand[3]"][air].max() <= 2000
    assert np.all(rows["setpoint[3]"] == rows["rcCommand[3]"] - 1000)
    t, cmd = _controls(flight)
    idx = np.searchsorted(tau, t - OFFSET + 0.5 / 50.0)  # mid-way through each command sample
    assert np.all(np.abs(rows["rcCommand[3]"][idx] - (HOVER + PER_UNIT * cmd[:, 3])) <= 0.5)
    assert np.ptp(cmd[:, 3]) > 0.2  # the flight does move the throttle


def test_uptilt_mixes_yaw_into_the_cameras_roll_as_documented() -> None:
    cfg = SynthConfig(seconds=6.0, fps=30.0, width=320, height=180, seed=8)
    model = synthetic_vehicle("fpv")
    truth = simulate_flight(cfg, model)
    flat = simulate_fc_log(cfg, truth, model, FcLogConfig(offset_s=-3.0, idle_s=1.0))
    tilted = simulate_fc_log(cfg, truth, model, FcLogConfig(offset_s=-3.0, idle_s=1.0, uptilt_deg=35.0))
    np.testing.assert_array_equal(flat.camera_rates, tilted.camera_rates)
    np.testing.assert_array_equal(flat.fc_rates, flat.camera_rates)
    a = math.radians(35.0)
    roll, pitch, yaw = flat.camera_rates.T
    np.testing.assert_allclose(tilted.fc_rates[:, 0], math.cos(a) * roll - math.sin(a) * yaw, atol=1e-12)
    np.testing.assert_allclose(tilted.fc_rates[:, 1], pitch, atol=1e-12)
    np.testing.assert_allclose(tilted.fc_rates[:, 2], math.sin(a) * roll + math.cos(a) * yaw, atol=1e-12)
    # The same noise and bias draws: the gyro differs only by the mixing.
    np.testing.assert_allclose(tilted.gyro_rates - tilted.fc_rates, flat.gyro_rates - flat.fc_rates, atol=1e-12)
    assert np.std(yaw) > 0.05 and np.std(tilted.fc_rates[:, 0] - roll) > 0.2 * np.std(yaw)
    # A left turn of the vehicle rolls the uptilted camera right side down (FLU roll +).
    cam_of_left_turn = uptilt_matrix(35.0).T @ np.array([0.0, 0.0, 1.0])
    assert cam_of_left_turn[0] == pytest.approx(math.sin(a)) and cam_of_left_turn[2] == pytest.approx(math.cos(a))


def test_image_motion_gives_the_documented_camera_rates() -> None:
    """Camera turning right moves the image content left (x of the pose grows): yaw < 0 (FLU); nose down: pitch > 0."""
    cfg = SynthConfig(seconds=4.0, fps=30.0, width=320, height=180, seed=2, jitter=0.0)
    model = synthetic_vehicle("fpv")  # x <- yaw, y <- pitch, angle <- roll
    t = np.arange(0, 4.0, 0.02)
    step = np.where((t >= 0.5) & (t < 2.0), 1.0, 0.0)
    for column, stick in ((2, 2), (3, 1), (0, 0)):  # pose x <- yaw stick, y <- pitch, angle <- roll
        cmd = np.zeros((t.shape[0], 4))
        cmd[:, stick] = 0.5 * step
        truth = simulate_flight(cfg, model, commands=(t, cmd))
        log = simulate_fc_log(cfg, truth, model, FcLogConfig(offset_s=-1.0, idle_s=0.5, gyro_noise_deg_s=0.0,
                                                             gyro_bias_deg_s=0.0))
        moving = truth.true[-1, column] - truth.true[0, column]
        assert abs(moving) > 1e-3
        flying = (log.video_time_s > 0.5) & (log.video_time_s < 3.0)
        rate = log.camera_rates[flying]
        expected = {2: (2, -1.0), 3: (1, 1.0), 0: (0, 1.0)}[column]  # (rate axis, sign against the pose)
        assert np.sign(np.mean(rate[:, expected[0]])) == expected[1] * np.sign(moving), column


# ------------------------------------------------------------------ read back through stabcli


def test_stabclis_reader_gives_the_flights_commands_back(flight: Path) -> None:
    t, cmd = _controls(flight)
    at = t + 0.5 / 50.0  # mid-way through each held command sample (no drift: one offset holds)
    at_us = np.round(at * 1e6).astype(np.int64)
    boot = json.loads((flight / "synth.json").read_text())["fc_log"]["boot_time_us"]
    cases = {
        "blackbox rcCommand": (flight / "fc_log.csv", None, f"altitude=(rcCommand[3]-{HOVER:g})/{PER_UNIT:g}",
                               (1 / 500, 1 / 500, 1 / 500, 1 / PER_UNIT)),
        "blackbox setpoint": (flight / "fc_log.csv", "setpoint", f"altitude=(setpoint[3]-{HOVER - 1000:g})/{PER_UNIT:g}",
                              (1 / 670, 1 / 670, 1 / 670, 1 / PER_UNIT)),
        # ulog2csv's file through the generic CSV reader: the time made relative to the log's first sample.
        "ulog2csv setpoint": (flight / "fc_log_manual_control_setpoint_0.csv", None,
                              f"time=(timestamp-{boot})/1000000,altitude=(throttle+0.3)/0.7",
                              (1 / 500, 1 / 500, 1 / 500, 1 / PER_UNIT)),
    }
    for name, (path, topic, mapping, steps) in cases.items():
        kwargs = {} if topic is None else {"topic": topic}
        series, info = read_controls(path, mapping=mapping, offset_s=OFFSET, **kwargs)
        got, in_log = series.values_at(at_us)
        assert info["clipped"] == 0 and np.all(in_log), name
        for i, step in enumerate(steps):
            assert np.max(np.abs(got[:, i] - cmd[:, i])) <= 0.5 * step + 1e-9, (name, i)
    # Without --map the default centres the throttle on its hover point (stabcli.io.logs.sticks): the hover
    # reads "hold altitude", not a descent, scaled by the larger side of the stick's range around it.
    series, info = read_controls(flight / "fc_log.csv", offset_s=OFFSET)
    got, _ = series.values_at(at_us)
    assert info["clipped"] == 0 and info["hover_throttle"] == pytest.approx(HOVER, abs=15)
    np.testing.assert_allclose(got[:, 3], (cmd[:, 3] * PER_UNIT + HOVER - info["hover_throttle"]) / (2000 - info["hover_throttle"]),
                               atol=0.5 / 650 + 1e-9)


# ------------------------------------------------------------------ the command line


def test_cli_writes_the_log_and_refuses_bad_values(tmp_path: Path) -> None:
    runner = CliRunner()
    base = ["synth", "--seconds", "3", "--width", "64", "--height", "48"]
    ok = runner.invoke(cli, [*base, str(tmp_path / "a"), "--fc-log", "blackbox", "--fc-offset", "1", "--fc-idle", "0",
                             "--fc-drift", "-20", "--fc-gyro-rate", "2000", "--fc-uptilt", "25"])
    assert ok.exit_code == 0, ok.output
    assert "fc_log.csv" in ok.output and not (tmp_path / "a" / "fc_log_sensor_combined_0.csv").exists()
    meta = json.loads((tmp_path / "a" / "synth.json").read_text())["fc_log"]
    assert (meta["offset_s"], meta["drift_ms_per_min"], meta["gyro_rate_hz"], meta["uptilt_deg"]) == (1, -20, 2000, 25)
    rows = _blackbox(tmp_path / "a" / "fc_log.csv")
    assert np.all(np.diff(rows["time (us)"]) == 500) and rows["rcCommand[3]"].min() > 1000  # in flight throughout
    for args, needle in (
        (["--fc-log", "blackbox", "--fc-offset", "61"], "--fc-offset"),
        (["--fc-log", "ulog", "--fc-drift", "51"], "--fc-drift"),
        (["--fc-log", "blackbox", "--fc-hover-throttle", "1000"], "--fc-hover-throttle"),
        (["--fc-log", "blackbox", "--fc-offset", "-5", "--fc-idle", "8"], "idle"),
        (["--fc-log", "blackbox", "--fc-offset", "2.5", "--fc-idle", "0"], "before the video ends"),
        (["--fc-drift", "10"], "--fc-log"),
    ):
        res = runner.invoke(cli, [*base, str(tmp_path / "bad"), *args])
        assert res.exit_code != 0 and needle in res.output, (args, res.output)
        assert len(res.output.strip().splitlines()[-1]) > 10 and "Traceback" not in res.output
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())
    with pytest.raises(ConfigError, match="formats"):
        FcLogConfig(formats=())


def test_log_fields_are_consistent(flight: Path) -> None:
    """The ulog2csv pair and the blackbox CSV hold the same log: one boot clock, FRD = (x, -y, -z) of FLU."""
    rows = _blackbox(flight / "fc_log.csv")
    sensor = np.loadtxt(flight / "fc_log_sensor_combined_0.csv", delimiter=",", skiprows=1)
    assert sensor.shape[0] == rows["time (us)"].shape[0]
    np.testing.assert_array_equal(sensor[:, 0].astype(np.int64), rows["time (us)"])
    flu = np.stack([rows[f"gyroADC[{i}]"] for i in range(3)], axis=1)
    frd = np.degrees(sensor[:, 1:4]) * np.array([1.0, -1.0, -1.0])
    assert np.max(np.abs(frd - flu)) <= 0.5 + 1e-3  # gyroADC is the same rate rounded to deg/s
    setpoint = np.loadtxt(flight / "fc_log_manual_control_setpoint_0.csv", delimiter=",", skiprows=1)
    assert setpoint[0, 0] == rows["time (us)"][0] and np.all(np.diff(setpoint[:, 0]) == 20000)
    assert setpoint[0, 7] == pytest.approx((json.loads((flight / "synth.json").read_text())["fc_log"]["idle_throttle"]
                                           - 1500) / 500)


@pytest.mark.slow
def test_stabilize_with_the_log_at_its_true_offset_matches_the_on_clock_csv(flight: Path, tmp_path: Path) -> None:
    """``stabcli stabilize --controls fc_log.csv --controls-offset <true>`` gives the path error of the flight's
    own controls.csv; 0.5 s off, it does not (the ulog2csv file reads back the same commands: test above)."""
    from stabcli.evaluate.path_error import intended_path_error
    from stabcli.io.records import read_params_poses, read_truth_csv

    hover_map = f"altitude=(rcCommand[3]-{HOVER:g})/{PER_UNIT:g}"
    runs = {
        "csv": ["--controls", str(flight / "controls.csv")],
        "blackbox": ["--controls", str(flight / "fc_log.csv"), "--controls-offset", str(OFFSET), "--map", hover_map],
        "off": ["--controls", str(flight / "fc_log.csv"), "--controls-offset", str(OFFSET + 0.5), "--map", hover_map],
    }
    true, intended = read_truth_csv(flight / "truth.csv")
    error = {}
    for name, extra in runs.items():
        res = CliRunner().invoke(cli, ["stabilize", str(flight / "flight.mp4"), "-o", str(tmp_path / name), "-q",
                                       "--no-side-by-side", "--model", "default", *extra])
        assert res.exit_code == 0, res.output
        corr = read_params_poses(tmp_path / name / "flight.params.csv")
        error[name] = intended_path_error(true, intended, corr, 160, 96)
    assert error["blackbox"] == pytest.approx(error["csv"], rel=0.02), error
    assert error["off"] > 1.5 * error["csv"], error
