"""Issue 27's blackbox points: the gyro, logs listed by duration, ``--log N``, sticks as pilots fly them,
a log without sticks. The logs are written by the writers of :mod:`tests.test_flightlog`; the real logs
of ``../shared/logs`` are read in tests that skip when the folder is absent."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from stabcli.cli import cli
from stabcli.errors import ControlLogError
from stabcli.io.logs.blackbox import read_blackbox, read_blackbox_gyro
from stabcli.io.logs.reader import read_controls, read_fc_controls
from stabcli.io.logs.sticks import ground_and_hover
from tests.test_flightlog import BB_FIELDS, COMMANDS, LOGS, STEP_US, bb_log, bb_rows, write_bb_csv, write_bbl


def _flight(idle_n: int = 100, air_n: int = 200, hover: int = 1350) -> list[tuple[float, float, float, float]]:
    """Commands (stabcli's conventions, throttle as (rc-1500)/500): idle on the ground, then a hover."""
    ground = [(0.0, 0.0, 0.0, -1.0)] * idle_n
    air = [(0.1 * math.sin(i / 7), 0.0, 0.0, (hover + 30 * math.sin(i / 5) - 1500) / 500) for i in range(air_n)]
    return ground + air


def test_gyro_of_a_binary_log_in_rad_s_on_the_commands_clock(tmp_path: Path) -> None:
    fc = read_fc_controls(write_bbl(tmp_path / "a.bbl"))
    assert fc.gyro is not None and fc.gyro.frame == "FLU" and fc.gyro.source == "gyroADC (deg/s)"
    np.testing.assert_array_equal(fc.gyro.t_us, fc.series.times_us)  # same clock: first frame at 0
    deg = [7 * i - 3 for i in range(len(COMMANDS))]  # gyroADC[0] as the writer logs it
    np.testing.assert_allclose(fc.gyro.rates[:, 0], np.radians(deg))
    g = read_blackbox_gyro(tmp_path / "a.bbl")
    np.testing.assert_allclose(g.rates, fc.gyro.rates)


def test_gyro_of_a_blackbox_decode_csv(tmp_path: Path) -> None:
    fc = read_fc_controls(write_bb_csv(tmp_path / "a.csv"))
    assert "gyroADC[0]" in BB_FIELDS
    # the writer's CSV has gyroADC[0] only: no gyro (three axes needed)
    assert fc.gyro is None
    text = (tmp_path / "a.csv").read_text().splitlines()
    text[0] = text[0].replace("gyroADC[0]", "gyroADC[0], gyroADC[1], gyroADC[2]")
    text[1:] = [_three_axes(line, i) for i, line in enumerate(text[1:])]
    (tmp_path / "b.csv").write_text("\n".join(text) + "\n")
    fc = read_fc_controls(tmp_path / "b.csv")
    assert fc.gyro is not None and fc.gyro.frame == "FLU"
    np.testing.assert_array_equal(fc.gyro.t_us, fc.series.times_us)
    np.testing.assert_allclose(np.degrees(fc.gyro.rates[:, 1]), [10 * i for i in range(len(COMMANDS))], atol=1e-9)
    np.testing.assert_allclose(np.degrees(fc.gyro.rates[:, 2]), [-20 * i for i in range(len(COMMANDS))], atol=1e-9)


def _three_axes(line: str, i: int) -> str:
    cells = line.split(", ")
    k = 2 + 8  # loopIteration, time, rcCommand[0..3], setpoint[0..3] -> gyroADC[0]
    return ", ".join([*cells[:k + 1], str(10 * i), str(-20 * i), *cells[k + 1:]])


def test_several_logs_are_listed_by_duration_and_chosen_with_log(tmp_path: Path) -> None:
    second = COMMANDS * 3
    path = write_bbl(tmp_path / "two.bbl", bb_log(bb_rows(COMMANDS)),
                     bb_log(bb_rows(second, start_us=90_000_000), datetime="0000-01-01T00:00:00.000+00:00"))
    with pytest.raises(ControlLogError) as err:
        read_blackbox(path)
    text = str(err.value)
    assert text.startswith(str(path)) and "\n" not in text
    assert "1: 0.08 s long, from 5.0 s after boot, started 2024-05-01 10:00:00 UTC; 2: 0.28 s long, from 90.0 s" in text
    assert "choose one with --log N" in text
    assert len(read_blackbox(path, log_number=2).series) == len(second)
    assert len(read_controls(path, topic="2")[0]) == len(second)  # the older spelling still works
    with pytest.raises(ControlLogError, match="there is no log 3"):
        read_controls(path, log_number=3)


def test_log_option_on_the_command_line(tmp_path: Path) -> None:
    path = write_bbl(tmp_path / "two.bbl", bb_log(bb_rows(COMMANDS)), bb_log(bb_rows(COMMANDS, 90_000_000)))
    video = tmp_path / "none.mp4"
    video.write_bytes(b"")
    res = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(path), "--log", "0"])
    assert res.exit_code != 0 and "--log" in res.output
    help_text = CliRunner().invoke(cli, ["stabilize", "--help"]).output
    assert "--log N" in help_text


def test_throttle_centred_on_hover_and_take_off_found(tmp_path: Path) -> None:
    cmds = _flight(idle_n=100, air_n=200, hover=1350)  # 2 s idle at 50 Hz, then 4 s in the air
    rows = bb_rows(cmds)
    for r in rows[100:]:
        r[5] = round(r[5])
    rows[150][5] = 2007  # a real radio's overshoot past 2000
    fc = read_fc_controls(write_bbl(tmp_path / "f.bbl", bb_log(rows)))
    assert fc.clipped_by_command["altitude"] == 0
    assert fc.extra["airborne_from_s"] == pytest.approx(100 * STEP_US / 1e6)
    assert fc.extra["hover_throttle"] == pytest.approx(1350, abs=5)
    assert fc.extra["ground_idle_s"] == pytest.approx(100 * STEP_US / 1e6, abs=0.03)
    alt = fc.series.values[:, 3]
    assert abs(float(np.median(alt[100:]))) < 0.02  # hovering reads "hold altitude", not "descend"
    assert alt.min() >= -1 and alt.max() <= 1


def test_a_blip_on_the_ground_is_not_a_take_off() -> None:
    t = np.arange(300) * 20_000
    thr = np.full(300, 1000.0)
    thr[20:30] = 1600  # 0.2 s
    thr[200:] = 1400
    facts = ground_and_hover(t, thr, 1000, 2000)
    assert facts["airborne_from_s"] == pytest.approx(4.0) and facts["hover_throttle"] == 1400


def test_a_log_with_gyro_and_no_sticks_says_so(tmp_path: Path) -> None:
    text = bb_log(bb_rows(COMMANDS))
    for name in ("rcCommand", "setpoint"):
        text = text.replace(f"{name}[".encode(), f"motorx{name[:2]}[".encode())
    path = tmp_path / "gyro_only.bbl"
    path.write_bytes(text)
    with pytest.raises(ControlLogError) as err:
        read_controls(path)
    msg = str(err.value)
    assert msg.startswith(str(path)) and "\n" not in msg
    assert "gyro (gyroADC) but no sticks" in msg and "Gyroflow" in msg
    assert read_blackbox_gyro(path).rates.shape == (len(COMMANDS), 3)


REAL = sorted(LOGS.glob("btfl_00*.bbl")) if LOGS.is_dir() else []


@pytest.mark.skipif(not REAL, reason="../shared/logs is absent")
def test_real_betaflight_logs_all_six_listed_and_read() -> None:
    durations = {"btfl_001.bbl": ("65.9", "89.0", "130.0"), "btfl_002.bbl": ("4.5", "0.15", "46.6")}
    for path in REAL:
        with pytest.raises(ControlLogError) as err:
            read_blackbox(path)
        for i, d in enumerate(durations[path.name], 1):
            assert f"{i}: {d} s long" in str(err.value)
        for i in (1, 2, 3):
            fc = read_blackbox(path, log_number=i)
            assert fc.gyro is not None and len(fc.gyro.t_us) > 10
            assert fc.clipped == 0  # throttle to 2007 and pitch to 504 on these logs


def test_frames_past_35_8_min_of_power_on_are_said_not_read(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """telemetry-parser 0.3 reads the time as signed 32 bits: the reader says where it stopped."""
    rows = bb_rows(COMMANDS * 3, start_us=(1 << 31) - 2 * STEP_US)
    with caplog.at_level("WARNING"):
        series, info = read_controls(write_bbl(tmp_path / "late.bbl", bb_log(rows)))
    assert len(series) == 2 and "35.8 min after power-on" in caplog.text and str(tmp_path) in caplog.text
    late = bb_rows(COMMANDS, start_us=3_000_000_000)
    with pytest.raises(ControlLogError, match=r"late2.bbl: no frames .*35.8 min"):
        read_controls(write_bbl(tmp_path / "late2.bbl", bb_log(late)))


def test_a_stick_just_past_full_scale_is_full_stick_not_clipped(tmp_path: Path) -> None:
    rows = bb_rows(COMMANDS)
    rows[1][3] = 504  # pitch: a radio's endpoint overshoot
    rows[2][3] = -560  # 12 % past: out of range, clipped and counted
    fc = read_fc_controls(write_bbl(tmp_path / "o.bbl", bb_log(rows)))
    assert fc.series.values[1, 1] == 1.0 and fc.series.values[2, 1] == -1.0
    assert fc.clipped_by_command["pitch"] == 1 and fc.extra["stick_endpoint_values"] == 1


def test_gyro_of_a_ulog_from_vehicle_angular_velocity(tmp_path: Path) -> None:
    from tests.test_flightlog import BOOT_US, MANUAL_FIELDS, times_us, ulog_bytes

    ts = times_us(len(COMMANDS))
    fields = [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
              *[("float", f"xyz[{i}]") for i in range(3)]]
    topics = {
        "manual_control_setpoint": (MANUAL_FIELDS, [(t, r, p, y, a, 1) for t, (r, p, y, a) in zip(ts, COMMANDS)]),
        "vehicle_angular_velocity": (fields, [(t + 500, t - 1000, 0.1 * i, -0.2 * i, 0.3) for i, t in enumerate(ts)]),
    }
    path = tmp_path / "g.ulg"
    path.write_bytes(ulog_bytes(topics))
    fc = read_fc_controls(path)
    assert fc.gyro is not None and fc.gyro.frame == "FRD" and fc.gyro.source == "vehicle_angular_velocity.xyz"
    assert fc.gyro.t_us.tolist() == [t - 1000 - BOOT_US for t in ts]  # timestamp_sample, on the commands' clock
    np.testing.assert_allclose(fc.gyro.rates[:, 1], [-0.2 * i for i in range(len(ts))], rtol=1e-6)


def test_gyro_of_a_dataflash_log_from_imu(tmp_path: Path) -> None:
    pytest.importorskip("pymavlink")
    from tests.test_flightlog import BOOT_US, _df_fmt, _df_msg, dataflash_bytes, times_us

    ts = times_us(len(COMMANDS))
    data = bytearray(dataflash_bytes(gps=False, att=False))
    data += _df_fmt(70, "IMU", "QBfff", "TimeUS,I,GyrX,GyrY,GyrZ")
    for i, t in enumerate(ts):
        data += _df_msg(70, "QBfff", t + 300, 0, 0.5 * i, -0.25, 0.125 * i)
        data += _df_msg(70, "QBfff", t + 400, 1, 9.0, 9.0, 9.0)  # a second IMU: not read
    path = tmp_path / "g.bin"
    path.write_bytes(bytes(data))
    fc = read_fc_controls(path)
    assert fc.gyro is not None and fc.gyro.frame == "FRD" and fc.gyro.source == "IMU.GyrX/GyrY/GyrZ"
    assert fc.gyro.t_us.tolist() == [t + 300 - BOOT_US for t in ts]
    np.testing.assert_allclose(fc.gyro.rates[:, 0], [0.5 * i for i in range(len(ts))])
    np.testing.assert_allclose(fc.gyro.rates[:, 1], -0.25)


def test_take_off_and_hover_of_a_synthetic_fc_log(tmp_path: Path) -> None:
    """stabcli synth --fc-log's blackbox_decode CSV: the idle time and hover throttle it recorded are found."""
    import json

    from stabcli.synth.config import SynthConfig
    from stabcli.synth.fclog import FcLogConfig
    from stabcli.synth.flight import write_synthetic_flight

    fc_cfg = FcLogConfig(formats=("blackbox",), offset_s=-6.0, idle_s=4.0, hover_throttle=1300.0)
    write_synthetic_flight(tmp_path, SynthConfig(seconds=4.0, fps=30.0, width=96, height=64, seed=5), fc_log=fc_cfg)
    truth = json.loads((tmp_path / "synth.json").read_text())["fc_log"]
    fc = read_fc_controls(tmp_path / "fc_log.csv")
    assert fc.extra["airborne_from_s"] == pytest.approx(truth["idle_s"], abs=0.01)
    assert fc.extra["hover_throttle"] == pytest.approx(truth["hover_throttle"], abs=10)
    assert fc.clipped == 0 and fc.gyro is not None and fc.gyro.t_us[0] == 0
