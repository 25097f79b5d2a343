"""Tests for the flight-controller log readers: Betaflight/INAV blackbox (binary and
``blackbox_decode`` CSV), PX4 ULog and ArduPilot dataflash.

The logs are written here, byte for byte, following each format's
specification: telemetry-parser and pyulog have no writer for a new log (pyulog
only writes one it has parsed), and a dataflash log is a few ``struct``
records. The real logs in ``../shared/logs/`` are read in tests that skip
when the folder is absent.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import logging
import math
import os
import re
import struct
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stabcli.cli import cli
from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.mapping import CSV_MAPPING, Source, parse_mapping
from stabcli.io.logs.reader import detect_format, read_controls, read_fc_controls

HAS_PYMAVLINK = importlib.util.find_spec("pymavlink") is not None
needs_pymavlink = pytest.mark.skipif(not HAS_PYMAVLINK, reason="pymavlink is not installed (stabcli[ardupilot])")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
LOGS = SHARED / "logs"

BOOT_US = 5_000_000  # the logs start 5 s after the flight controller booted
STEP_US = 20_000  # 50 Hz
UTC_2024 = 1_714_557_600  # 2024-05-01T10:00:00Z

# (roll, pitch, yaw, altitude) in stabcli's conventions
COMMANDS: list[tuple[float, float, float, float]] = [
    (0.0, 0.0, 0.0, 0.0),
    (0.5, 0.25, -0.1, 0.3),
    (-0.2, -0.5, 0.4, -0.6),
    (1.0, 1.0, 1.0, 1.0),
    (0.1, 0.0, -1.0, -1.0),
]


def times_us(n: int, start: int = BOOT_US) -> list[int]:
    return [start + i * STEP_US for i in range(n)]


# ---------------------------------------------------------------- blackbox writers


def _uvb(v: int) -> bytes:
    """Unsigned variable-byte: 7 bits a byte, least significant first, high bit = more."""
    assert 0 <= v < 1 << 32
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _svb(v: int) -> bytes:
    """Signed variable-byte: zig-zag, then unsigned."""
    return _uvb(((v << 1) ^ (v >> 31)) & 0xFFFFFFFF)


BB_FIELDS = ("loopIteration", "time", "rcCommand[0]", "rcCommand[1]", "rcCommand[2]", "rcCommand[3]",
             "setpoint[0]", "setpoint[1]", "setpoint[2]", "setpoint[3]", "gyroADC[0]")
BB_SIGNED = (0, 0, 1, 1, 1, 0, 1, 1, 1, 0, 1)


def bb_rows(cmds: Sequence[tuple[float, float, float, float]], start_us: int = BOOT_US) -> list[list[int]]:
    """Main-frame rows: the commands as Betaflight writes them (yaw negated, throttle 1000-2000)."""
    rows = []
    for i, (t, (r, p, y, a)) in enumerate(zip(times_us(len(cmds), start_us), cmds)):
        rc = [round(500 * r), round(500 * p), -round(500 * y), round(1500 + 500 * a)]
        sp = [round(670 * r), round(670 * p), -round(670 * y), round(500 + 500 * a)]
        rows.append([i, t, *rc, *sp, 7 * i - 3])
    return rows


def bb_log(rows: Sequence[Sequence[int]], *, datetime: str = "2024-05-01T10:00:00.000+00:00",
           end: bool = True, fields: Sequence[str] = BB_FIELDS, signed: Sequence[int] = BB_SIGNED) -> bytes:
    """One binary blackbox log: the headers, one intra (I) frame per row, the end marker.

    Only I frames (predictor 0, variable-byte encodings 0 signed / 1 unsigned)
    are written: a valid subset of the format that telemetry-parser decodes like any
    Betaflight log.
    """
    n = len(fields)
    head = [
        "Product:Blackbox flight data recorder by Nicholas Sherlock",
        "Data version:2",
        "I interval:1",
        "P interval:1/1",
        f"Field I name:{','.join(fields)}",
        f"Field I signed:{','.join(map(str, signed))}",
        f"Field I predictor:{','.join(['0'] * n)}",
        f"Field I encoding:{','.join('0' if s else '1' for s in signed)}",
        f"Field P predictor:{','.join(['0'] * n)}",
        f"Field P encoding:{','.join('0' if s else '1' for s in signed)}",
        "Firmware type:Cleanflight",
        "Firmware revision:Betaflight 4.4.0 (stabcli-tests) STM32F7X2",
        f"Log start datetime:{datetime}",
        "gyro_scale:0x3f800000",
        "looptime:125",
    ]
    out = bytearray("".join(f"H {h}\n" for h in head).encode())
    for row in rows:
        out += b"I" + b"".join(_svb(v) if s else _uvb(v) for v, s in zip(row, signed))
    if end:
        out += b"E\xffEnd of log\x00"
    return bytes(out)


def write_bbl(path: Path, *logs: bytes) -> Path:
    path.write_bytes(b"".join(logs) if logs else bb_log(bb_rows(COMMANDS)))
    return path


def write_bb_csv(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS,
                 start_us: int = BOOT_US) -> Path:
    """The CSV ``blackbox_decode`` writes: ``name (unit)`` headers, ``", "`` separators."""
    names = ["loopIteration", "time (us)", *BB_FIELDS[2:], "vbatLatest (V)", "flightModeFlags (flags)"]
    lines = [", ".join(names)]
    for row in bb_rows(cmds, start_us):
        lines.append(", ".join(str(v) for v in row) + ", 16.4, ANGLE_MODE")
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------- ULog writer

_ULOG_TYPES = {"uint64_t": "Q", "float": "f", "uint8_t": "B", "bool": "?", "int32_t": "i", "uint32_t": "I"}


def _ulog_msg(kind: bytes, payload: bytes) -> bytes:
    return struct.pack("<HB", len(payload), kind[0]) + payload


def ulog_bytes(topics: dict[str, tuple[list[tuple[str, str]], list[tuple[Any, ...]]]],
               *, start_us: int = BOOT_US) -> bytes:
    """A ULog (version 1) following the PX4 file format: header, flag bits, one format (F)
    per topic, then per topic an add-logged (A) record and its data (D) records.

    ``topics``: name -> (fields as (type, name), the first being ``uint64_t timestamp``;
    rows as tuples in that order).
    """
    out = bytearray(b"ULog\x01\x12\x35" + bytes([1]) + struct.pack("<Q", start_us))
    out += _ulog_msg(b"B", bytes(16) + bytes(24))  # no compat/incompat flags, no appended data
    info_key = b"char[4] sys_name"
    out += _ulog_msg(b"I", bytes([len(info_key)]) + info_key + b"PX4\x00")
    for name, (fields, _) in topics.items():
        spec = f"{name}:" + "".join(f"{t} {f};" for t, f in fields)
        out += _ulog_msg(b"F", spec.encode())
    for msg_id, (name, (fields, rows)) in enumerate(topics.items()):
        out += _ulog_msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
        fmt = "<" + "".join(_ULOG_TYPES[t] for t, _ in fields)
        for row in rows:
            out += _ulog_msg(b"D", struct.pack("<H", msg_id) + struct.pack(fmt, *row))
    return bytes(out)


MANUAL_FIELDS = [("uint64_t", "timestamp"), ("float", "roll"), ("float", "pitch"), ("float", "yaw"),
                 ("float", "throttle"), ("uint8_t", "data_source")]
MANUAL_OLD_FIELDS = [("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"), ("float", "r")]
RATES_FIELDS = [("uint64_t", "timestamp"), ("float", "roll"), ("float", "pitch"), ("float", "yaw"),
                ("float", "thrust_body[3]")]
GPS_FIELDS = [("uint64_t", "timestamp"), ("uint64_t", "time_utc_usec"), ("uint8_t", "fix_type")]


def write_ulog(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS, *,
               start_us: int = BOOT_US, gps: bool = True, old: bool = False) -> Path:
    ts = times_us(len(cmds), start_us)
    topics: dict[str, tuple[list[tuple[str, str]], list[tuple[Any, ...]]]] = {}
    if old:
        topics["manual_control_setpoint"] = (MANUAL_OLD_FIELDS, [
            (t, p, r, (a + 1) / 2, y) for t, (r, p, y, a) in zip(ts, cmds)])
    else:
        topics["manual_control_setpoint"] = (MANUAL_FIELDS, [
            (t, r, p, y, a, 1) for t, (r, p, y, a) in zip(ts, cmds)])
    rate = math.radians(720.0)
    topics["vehicle_rates_setpoint"] = (
        [f for f in RATES_FIELDS if f[1] != "thrust_body[3]"] + [("float", f"thrust_body[{i}]") for i in range(3)],
        [(t + 1, r * rate, -p * rate, y * math.radians(540.0), 0.0, 0.0, -(a + 1) / 2)
         for t, (r, p, y, a) in zip(ts, cmds)])
    if gps:
        # the GPS says boot-clock 0 was 2024-05-01T10:00:00Z (a message 0.1 s after its fix)
        topics["vehicle_gps_position"] = (GPS_FIELDS, [
            (t, UTC_2024 * 1_000_000 + t, 3) for t in (start_us + 1_000, start_us + 201_000)])
    path.write_bytes(ulog_bytes(topics, start_us=start_us))
    return path


# ---------------------------------------------------------------- dataflash writer


def _df_fmt(type_id: int, name: str, fmt: str, columns: str) -> bytes:
    sizes = {"Q": 8, "H": 2, "f": 4, "B": 1, "I": 4, "h": 2, "i": 4, "n": 4, "N": 16, "Z": 64}
    length = 3 + sum(sizes[c] for c in fmt)
    return b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", type_id, length, name.encode(), fmt.encode(), columns.encode())


def _df_msg(type_id: int, fmt: str, *values: Any) -> bytes:
    return bytes([0xA3, 0x95, type_id]) + struct.pack("<" + fmt, *values)


def dataflash_bytes(cmds: Sequence[tuple[float, float, float, float]] = COMMANDS, *, start_us: int = BOOT_US,
                    gps: bool = True, att: bool = True) -> bytes:
    """A binary dataflash log: FMT records, then RCIN (and ATT, GPS) messages."""
    out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    out += _df_fmt(65, "RCIN", "QHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6")
    out += _df_fmt(66, "ATT", "Qffffff", "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw")
    out += _df_fmt(67, "GPS", "QBIHB", "TimeUS,Status,GMS,GWk,NSats")
    if gps:
        # 2024-05-01T10:00:18Z GPS time = 10:00:00Z UTC (18 leap seconds), 0.1 s after boot
        gps_s = UTC_2024 + 18 - 315_964_800
        week, tow_ms = divmod(gps_s, 604_800)
        out += _df_msg(67, "QBIHB", 100_000, 3, tow_ms * 1000 + 100, week, 12)
    heading = 358.0  # turns through north and back: the yaw rate must unwrap it
    for t, (r, p, y, a) in zip(times_us(len(cmds), start_us), cmds):
        out += _df_msg(65, "QHHHHHH", t, round(1500 + 500 * r), round(1500 - 500 * p), round(1500 + 500 * a),
                       round(1500 + 500 * y), 1000, 2000)
        if att:
            if t > start_us:
                heading = (heading + 202.5 * y * STEP_US / 1e6) % 360.0
            out += _df_msg(66, "Qffffff", t + 1, 30.0 * r, 0.0, -30.0 * p, 0.0, heading, 0.0)
    return bytes(out)


def write_dataflash(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS, **kw: Any) -> Path:
    path.write_bytes(dataflash_bytes(cmds, **kw))
    return path


def write_edgetx(path: Path, cmds: Sequence[tuple[float, float, float, float]] = COMMANDS) -> Path:
    """An EdgeTX radio log: Date, Time (the radio's clock), sticks, channels in us (AETR)."""
    lines = ["Date,Time,1RSS(dB),Rud,Ele,Thr,Ail,CH1(us),CH2(us),CH3(us),CH4(us),TxBat(V)"]
    for i, (r, p, y, a) in enumerate(cmds):
        ms = 59_900 + i * 100  # 10 Hz, across a minute
        clock = f"22:{19 + ms // 60_000:02d}:{ms % 60_000 // 1000:02d}.{ms % 1000:03d}"
        ch = [round(1500 + 512 * v) for v in (r, p, a, y)]
        lines.append(f"2025-02-26,{clock},-48,0,0,0,0,{ch[0]},{ch[1]},{ch[2]},{ch[3]},8.2")
    path.write_text("\n".join(lines) + "\n")
    return path


def expected(cmds: Sequence[tuple[float, float, float, float]], step: float) -> np.ndarray:
    """The commands as a format of resolution ``step`` holds them."""
    return np.round(np.asarray(cmds, dtype=np.float64) / step) * step


def one_line_error(path: Path, **kw: Any) -> str:
    """The ControlLogError text of reading ``path``; checks it is one line naming the file."""
    with pytest.raises(ControlLogError) as err:
        read_controls(path, **kw)
    text = str(err.value)
    assert text.startswith(str(path)) and "\n" not in text, text
    return text


# ---------------------------------------------------------------- mapping syntax


@pytest.mark.parametrize(
    ("spec", "source"),
    [
        ("roll=rcCommand[0]/500", Source("rcCommand[0]", 0.002)),
        ("roll=-rcCommand[2]/500", Source("rcCommand[2]", -0.002)),
        ("roll=(C1-1500)/500", Source("C1", 0.002, -1500.0)),
        ("roll=-(C2-1500)/500", Source("C2", -0.002, -1500.0)),
        ("roll=-2*(thrust_body[2]+0.5)", Source("thrust_body[2]", -2.0, 0.5)),
        ("roll=0.5*x/2", Source("x", 0.25)),
        ("roll=speed_m/s", Source("speed_m/s")),  # not a number after '/': part of the name
        ("roll=1/2", Source(None, 0.5)),
    ],
)
def test_mapping_offsets_and_divisors(spec: str, source: Source) -> None:
    m = parse_mapping(spec, base=CSV_MAPPING)
    assert m.roll == source
    assert parse_mapping(m.spec(), base=CSV_MAPPING) == m  # round trip
    if source.field is not None:
        assert m.roll.value(1600.0) == pytest.approx(source.scale * (1600.0 + source.offset))


@pytest.mark.parametrize(
    ("spec", "problem"),
    [
        ("roll=x/0", "divisor '0' must be a finite, non-zero number"),
        ("roll=(x)", "expected (FIELD+NUMBER) or (FIELD-NUMBER)"),
        ("roll=(x-)", "expected (FIELD+NUMBER) or (FIELD-NUMBER)"),
        ("roll=x/1e-320", "the factor is not a finite number"),
    ],
)
def test_mapping_bad_offsets_and_divisors(spec: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(problem)):
        parse_mapping(spec)


def test_csv_columns_with_an_offset(tmp_path: Path) -> None:
    path = tmp_path / "radio.csv"
    path.write_text("t,ail\n0,1500\n0.1,2000\n0.2,1250\n")
    series, info = read_controls(path, mapping="time=t,roll=(ail-1500)/500,pitch=0,yaw=0,altitude=0")
    np.testing.assert_allclose(series.values[:, 0], [0.0, 1.0, -0.5])
    assert info["mapping"].startswith("roll=0.002*(ail-1500),")


def test_detect_format_by_content_then_suffix(tmp_path: Path) -> None:
    ulog = write_ulog(tmp_path / "a.ulg")
    named_wrong = tmp_path / "flight.txt"
    named_wrong.write_bytes(ulog.read_bytes())
    assert detect_format(named_wrong) == "ulog"  # by content
    df = tmp_path / "log.dat"
    df.write_bytes(dataflash_bytes())
    assert detect_format(df) == "dataflash"
    bb = tmp_path / "LOG00001.TXT"
    bb.write_bytes(bb_log(bb_rows(COMMANDS)))
    assert detect_format(bb) == "blackbox"
    for suffix, fmt in ((".ulg", "ulog"), (".bbl", "blackbox"), (".bfl", "blackbox"), (".bin", "dataflash")):
        empty = tmp_path / f"empty{suffix}"
        empty.write_bytes(b"")
        assert detect_format(empty) == fmt
    plain = tmp_path / "c.csv"
    plain.write_text("time,roll,pitch,yaw,altitude\n0,0,0,0,0\n")
    assert detect_format(plain) == "csv"
    with pytest.raises(ConfigError, match="not a flight-controller log"):
        read_fc_controls(plain)


# ---------------------------------------------------------------- Betaflight / INAV blackbox

def test_blackbox_values_times_signs_and_clock(tmp_path: Path) -> None:
    path = write_bbl(tmp_path / "btfl_001.bbl")
    assert detect_format(path) == "blackbox"
    series, info = read_controls(path, offset_s=1.5)
    assert series.times_us.tolist() == [1_500_000 + i * STEP_US for i in range(len(COMMANDS))]
    np.testing.assert_allclose(series.values, expected(COMMANDS, 0.002))
    assert info["format"] == "blackbox" and info["topic"] == "rcCommand"
    assert info["count"] == len(COMMANDS) and info["log_index"] == 1 and info["log_count"] == 1
    assert info["start_ns"] == UTC_2024 * 10**9  # the Log start datetime header
    assert "boot clock" in info["time_source"] and "Log start datetime" in info["time_source"]
    assert info["mapping"] == ("roll=0.002*rcCommand[0],pitch=0.002*rcCommand[1],yaw=-0.002*rcCommand[2],"
                               "altitude=0.002*(rcCommand[3]-1500)")
    assert info["clipped"] == 0 and info["complete"] is True


def test_blackbox_sign_convention_one_axis_at_a_time(tmp_path: Path) -> None:
    """Stick right, forward, yaw right, throttle up: each gives + on its command only.
    Betaflight writes yaw right as a negative rcCommand[2]."""
    axes = [(0.5, 0, 0, 0), (0, 0.5, 0, 0), (0, 0, 0.5, 0), (0, 0, 0, 0.5)]
    rows = bb_rows(axes)
    assert rows[2][4] == -250  # rcCommand[2] of yaw right
    series, _ = read_controls(write_bbl(tmp_path / "axes.bbl", bb_log(rows)))
    np.testing.assert_allclose(series.values, np.eye(4) * 0.5)


def test_blackbox_setpoint_topic_and_map_override(tmp_path: Path) -> None:
    path = write_bbl(tmp_path / "a.bbl")
    series, info = read_controls(path, topic="setpoint")
    np.testing.assert_allclose(series.values, expected(COMMANDS, 1 / 670), atol=1e-9)
    assert info["topic"] == "setpoint"
    series, info = read_controls(path, mapping="yaw=rcCommand[2]/500,altitude=0")
    np.testing.assert_allclose(series.values[:, 2], -expected(COMMANDS, 0.002)[:, 2])
    assert (series.values[:, 3] == 0).all()
    text = one_line_error(path, mapping="roll=rcCommand[7]/500")
    assert "no field 'rcCommand[7]' (for roll=0.002*rcCommand[7]; fields: " in text
    assert "loopIteration, rcCommand[0]" in text and "time" in text
    assert "no topic 'sticks' (topics: rcCommand, setpoint)" in one_line_error(path, topic="sticks")
    with pytest.raises(ConfigError, match="timed by its own clock"):
        read_controls(path, mapping="time=time")


def test_blackbox_several_logs_in_one_file(tmp_path: Path) -> None:
    second = [(-c[0], -c[1], -c[2], -c[3]) for c in COMMANDS]
    path = write_bbl(tmp_path / "two.bbl", bb_log(bb_rows(COMMANDS)),
                     bb_log(bb_rows(second, start_us=90_000_000), datetime="2024-05-01T10:01:25.000+00:00"))
    text = one_line_error(path)
    assert ("holds 2 logs (1: 0.08 s long, from 5.0 s after boot, started 2024-05-01 10:00:00 UTC; "
            "2: 0.08 s long, from 90.0 s after boot, started 2024-05-01 10:01:25 UTC)") in text
    assert "choose one with --log N (N from 1 to 2)" in text
    s2, i2 = read_controls(path, topic="2")
    np.testing.assert_allclose(s2.values, expected(second, 0.002))
    assert i2["log_index"] == 2 and i2["start_ns"] == (UTC_2024 + 85) * 10**9 and s2.start_us == 0
    s1, _ = read_controls(path, topic="setpoint:1")
    np.testing.assert_allclose(s1.values, expected(COMMANDS, 1 / 670), atol=1e-9)
    assert "there is no log 3" in one_line_error(path, topic="3")
    assert "log numbers start at 1" in one_line_error(path, topic="rcCommand:0")


def test_blackbox_without_a_real_time_clock_has_no_absolute_time(tmp_path: Path) -> None:
    path = write_bbl(tmp_path / "a.bbl", bb_log(bb_rows(COMMANDS), datetime="0000-01-01T00:00:00.000+00:00"))
    _, info = read_controls(path)
    assert info["start_ns"] is None and info["time_source"] == "boot clock (time, us)"


def test_blackbox_cut_short_keeps_its_frames(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    full = bb_log(bb_rows(COMMANDS * 4), end=False)
    path = write_bbl(tmp_path / "cut.bbl", full[:-3])  # no end marker, the last frame half written
    with caplog.at_level(logging.WARNING):
        series, info = read_controls(path)
    assert 15 <= len(series) < 20 and info["complete"] is False
    assert "ends without its end marker" in caplog.text and str(path) in caplog.text


_WRAP_NOT_READ = pytest.mark.xfail(strict=True, raises=ControlLogError,
                                   reason="telemetry-parser 0.3 reads the 32-bit time as signed: no frame after "
                                          "2**31 us (35.8 min after power-on) is read")


@_WRAP_NOT_READ
def test_blackbox_32_bit_clock_wrap_is_unwrapped(tmp_path: Path) -> None:
    rows = bb_rows(COMMANDS, start_us=(1 << 32) - 2 * STEP_US)
    for r in rows:
        r[1] %= 1 << 32
    series, _ = read_controls(write_bbl(tmp_path / "wrap.bbl", bb_log(rows)))
    assert series.times_us.tolist() == [i * STEP_US for i in range(len(COMMANDS))]


@_WRAP_NOT_READ
def test_blackbox_clock_wrapping_just_after_the_start_keeps_every_frame(tmp_path: Path) -> None:
    """Two frames before the 32-bit wrap, 298 after: the first two are not times far outside the log
    (they are, before the clock is unwrapped: the wrap is undone first)."""
    rows = bb_rows(COMMANDS * 60, start_us=(1 << 32) - 2 * STEP_US)
    for r in rows:
        r[1] %= 1 << 32
    series, info = read_controls(write_bbl(tmp_path / "wrap.bbl", bb_log(rows)))
    assert info["dropped_bad_times"] == 0
    assert series.times_us.tolist() == [i * STEP_US for i in range(len(rows))]


def test_blackbox_reader_is_in_the_default_install() -> None:
    """telemetry-parser is a default dependency (no extra), orangebox (GPL-3.0) is gone."""
    text = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    deps = text.split("dependencies = [", 1)[1].split("]", 1)[0]
    assert "telemetry-parser" in deps and "orangebox" not in text


def test_blackbox_decode_csv(tmp_path: Path) -> None:
    path = write_bb_csv(tmp_path / "btfl_001.01.csv")
    assert detect_format(path) == "blackbox-csv"
    series, info = read_controls(path, offset_s=-0.5)
    assert series.times_us.tolist() == [-500_000 + i * STEP_US for i in range(len(COMMANDS))]
    np.testing.assert_allclose(series.values, expected(COMMANDS, 0.002))
    assert info["format"] == "blackbox-csv" and info["start_ns"] is None
    assert info["time_source"] == "boot clock (column 'time (us)')"
    series, _ = read_controls(path, topic="setpoint")
    np.testing.assert_allclose(series.values, expected(COMMANDS, 1 / 670), atol=1e-9)
    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text().replace("\n2, 5040000, ", "\n2, 5040000x, "))
    assert one_line_error(bad).startswith(f"{bad} line 4: column 'time (us)' is not a number")


def test_blackbox_decode_csv_from_a_pipe(tmp_path: Path) -> None:
    path = write_bb_csv(tmp_path / "a.csv")
    fifo = tmp_path / "a.fifo"
    os.mkfifo(fifo)
    with _fed(fifo, path.read_bytes()):
        series, info = read_controls(fifo)
    assert info["format"] == "blackbox-csv" and len(series) == len(COMMANDS)
    bbl = write_bbl(tmp_path / "a.bbl")
    fifo2 = tmp_path / "b.fifo"
    os.mkfifo(fifo2)
    with _fed(fifo2, bbl.read_bytes()):
        assert "needs a regular file" in one_line_error(fifo2)


class _fed:
    """A thread writing ``data`` into a FIFO while the test reads it."""

    def __init__(self, fifo: Path, data: bytes) -> None:
        import threading

        self.fifo, self.data = fifo, data
        self.thread = threading.Thread(target=self._write, daemon=True)

    def _write(self) -> None:
        try:
            with open(self.fifo, "wb") as fh:
                fh.write(self.data)
        except BrokenPipeError:
            pass

    def __enter__(self) -> None:
        self.thread.start()

    def __exit__(self, *exc: object) -> None:
        self.thread.join(2)
        if self.thread.is_alive():  # the reader never opened the FIFO: open it so the writer goes on
            fd = os.open(self.fifo, os.O_RDONLY | os.O_NONBLOCK)
            try:
                self.thread.join(5)
            finally:
                os.close(fd)
        self.thread.join(5)


# ---------------------------------------------------------------- PX4 ULog


def test_ulog_sticks_times_and_gps_clock(tmp_path: Path) -> None:
    path = write_ulog(tmp_path / "log_1.ulg")
    assert detect_format(path) == "ulog"
    series, info = read_controls(path)
    assert series.times_us.tolist() == [i * STEP_US for i in range(len(COMMANDS))]
    np.testing.assert_allclose(series.values, COMMANDS, atol=1e-7)  # float32
    assert info["format"] == "ulog" and info["topic"] == "manual_control_setpoint"
    assert info["mapping"] == "roll=roll,pitch=pitch,yaw=yaw,altitude=throttle"
    assert info["start_ns"] == (UTC_2024 * 10**6 + BOOT_US) * 1000  # GPS: boot 0 was UTC_2024
    assert "time_utc_usec" in info["time_source"]


def test_ulog_before_px4_1_14_names_the_sticks_x_y_z_r(tmp_path: Path) -> None:
    series, info = read_controls(write_ulog(tmp_path / "old.ulg", old=True, gps=False))
    np.testing.assert_allclose(series.values, COMMANDS, atol=1e-6)
    assert info["mapping"] == "roll=y,pitch=x,yaw=r,altitude=2.0*(z-0.5)" and info["start_ns"] is None


def test_ulog_rates_topic(tmp_path: Path) -> None:
    series, info = read_controls(write_ulog(tmp_path / "a.ulg"), topic="vehicle_rates_setpoint")
    np.testing.assert_allclose(series.values, COMMANDS, atol=1e-4)  # full scale rounded to 5 digits
    assert info["topic"] == "vehicle_rates_setpoint" and "thrust_body[2]" in info["mapping"]


def test_ulog_attitude_setpoint_from_the_quaternion(tmp_path: Path) -> None:
    tilt = math.radians(35.0)
    fields = [("uint64_t", "timestamp"), ("float", "yaw_sp_move_rate")] + [
        ("float", f"q_d[{i}]") for i in range(4)] + [("float", f"thrust_body[{i}]") for i in range(3)]
    rows = []
    for t, (r, p, y, a) in zip(times_us(len(COMMANDS)), COMMANDS):
        roll, pitch = r * tilt * 0.9, -p * tilt * 0.9  # forward is nose down
        cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
        rows.append((t, y * math.radians(150.0), cr * cp, sr * cp, cr * sp, -sr * sp, 0.0, 0.0, -(a + 1) / 2))
    path = tmp_path / "att.ulg"
    path.write_bytes(ulog_bytes({"vehicle_attitude_setpoint": (fields, rows)}))
    series, _ = read_controls(path, topic="vehicle_attitude_setpoint")
    want = np.array(COMMANDS) * [0.9, 0.9, 1.0, 1.0]
    np.testing.assert_allclose(series.values, want, atol=1e-4)


def test_ulog_missing_topic_lists_the_topics(tmp_path: Path) -> None:
    path = write_ulog(tmp_path / "a.ulg")
    text = one_line_error(path, topic="vehicle_thrust_setpoint")
    assert text == (f"{path}: no topic 'vehicle_thrust_setpoint' (topics: manual_control_setpoint, "
                    "vehicle_gps_position, vehicle_rates_setpoint)")
    assert "no topic 'manual_control_setpoint:1'" in one_line_error(path, topic="manual_control_setpoint:1")


def test_ulog_wrong_message_type_and_empty_topic(tmp_path: Path) -> None:
    path = write_ulog(tmp_path / "a.ulg")
    text = one_line_error(path, topic="vehicle_gps_position")
    assert "has no default mapping in stabcli; say which fields give the commands with --map" in text
    assert "fields: time_utc_usec, fix_type" in text
    series, _ = read_controls(path, topic="vehicle_gps_position", mapping="altitude=fix_type/3")
    assert series.values[:, 3].tolist() == [1.0, 1.0]
    empty = tmp_path / "empty_topic.ulg"
    empty.write_bytes(ulog_bytes({"manual_control_setpoint": (MANUAL_FIELDS, [])}))
    assert one_line_error(empty).endswith("no topic 'manual_control_setpoint' (topics: none)")


def test_ulog_missing_pyulog_says_so(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_ulog(tmp_path / "a.ulg")
    monkeypatch.setitem(sys.modules, "pyulog", None)
    with pytest.raises(ConfigError, match="needs the package pyulog"):
        read_controls(path)


# ---------------------------------------------------------------- ArduPilot dataflash

@needs_pymavlink
def test_dataflash_rcin_values_times_and_gps_clock(tmp_path: Path) -> None:
    path = write_dataflash(tmp_path / "00000042.BIN")
    assert detect_format(path) == "dataflash"
    series, info = read_controls(path)
    assert series.times_us.tolist() == [i * STEP_US for i in range(len(COMMANDS))]
    np.testing.assert_allclose(series.values, expected(COMMANDS, 0.002))
    assert info["format"] == "dataflash" and info["topic"] == "RCIN"
    assert info["mapping"] == "roll=0.002*(C1-1500),pitch=-0.002*(C2-1500),yaw=0.002*(C4-1500),altitude=0.002*(C3-1500)"
    # the GPS fix 0.1 s after boot says 10:00:00.1 UTC: boot was at UTC_2024, the first RCIN 5 s later
    assert info["start_ns"] == (UTC_2024 * 10**6 + BOOT_US) * 1000


@needs_pymavlink
def test_dataflash_att_yaw_rate_from_the_heading(tmp_path: Path) -> None:
    series, info = read_controls(write_dataflash(tmp_path / "a.bin"), topic="ATT")
    want = np.array(COMMANDS)
    want[:, 3] = 0.0  # ATT has no throttle
    want[0, 2] = 0.0  # the first heading has no rate yet
    np.testing.assert_allclose(series.values, want, atol=1e-4)
    assert info["topic"] == "ATT" and "DesYawRate" in info["mapping"]


@needs_pymavlink
def test_dataflash_missing_message_and_wrong_type(tmp_path: Path) -> None:
    path = write_dataflash(tmp_path / "a.bin")
    assert one_line_error(path, topic="RATE") == f"{path}: no topic 'RATE' (topics: ATT, FMT, GPS, RCIN)"
    text = one_line_error(path, topic="GPS")
    assert "message 'GPS' has no default mapping" in text and "fields: Status, GMS, GWk, NSats" in text
    no_gps = write_dataflash(tmp_path / "b.bin", gps=False)
    assert read_controls(no_gps)[1]["start_ns"] is None


@needs_pymavlink
def test_dataflash_text_log(tmp_path: Path) -> None:
    lines = ["FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns",
             "FMT, 65, 17, RCIN, QHHHH, TimeUS,C1,C2,C3,C4"]
    for t, (r, p, y, a) in zip(times_us(len(COMMANDS)), COMMANDS):
        lines.append(f"RCIN, {t}, {round(1500 + 500 * r)}, {round(1500 - 500 * p)}, {round(1500 + 500 * a)}, "
                     f"{round(1500 + 500 * y)}")
    path = tmp_path / "flight.log"
    path.write_text("\n".join(lines) + "\n")
    assert detect_format(path) == "dataflash"
    series, info = read_controls(path)
    np.testing.assert_allclose(series.values, expected(COMMANDS, 0.002))
    assert info["message_type"] == "dataflash RCIN (text log)"


@needs_pymavlink
def test_dataflash_missing_package_names_the_extra(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write_dataflash(tmp_path / "a.bin")
    monkeypatch.setitem(sys.modules, "pymavlink", None)
    with pytest.raises(ConfigError, match=r"needs the package pymavlink: pip install 'stabcli\[ardupilot\]'"):
        read_controls(path)


# ---------------------------------------------------------------- EdgeTX / OpenTX radio logs


def test_edgetx_radio_log(tmp_path: Path) -> None:
    path = write_edgetx(tmp_path / "FPV-2025-02-26.csv")
    assert detect_format(path) == "edgetx"
    series, info = read_controls(path)
    assert series.times_us.tolist() == [i * 100_000 for i in range(len(COMMANDS))]  # across 22:19:59.9
    np.testing.assert_allclose(series.values, expected(COMMANDS, 1 / 512))
    assert info["format"] == "edgetx" and info["start_ns"] is None and info["clipped"] == 0
    series, _ = read_controls(path, mapping="roll=Ail/1024")
    assert (series.values[:, 0] == 0).all()
    bad = tmp_path / "bad.csv"
    bad.write_text(path.read_text().replace("2025-02-26,22:20:00.000", "2025-02-26,22:20:xx"))
    assert one_line_error(bad).startswith(f"{bad} line 3: date/time '2025-02-26' '22:20:xx' is not")
    assert "one table" in one_line_error(path, topic="RCIN")


@pytest.mark.skipif(not (LOGS / "FPV_DRONE-2025-02-26-221920.csv").is_file(), reason="../shared/logs is absent")
def test_real_edgetx_log_parses() -> None:
    series, info = read_controls(LOGS / "FPV_DRONE-2025-02-26-221920.csv")
    assert info["format"] == "edgetx" and info["count"] == 142 and info["clipped"] == 0
    assert (series.end_us - series.start_us) / 1e6 == pytest.approx(14.2, abs=0.05)
    assert series.values[:, 3].min() == pytest.approx((988 - 1500) / 512)  # throttle low at the start
    assert np.abs(series.values[:, 1]).max() > 0.5  # the pitch stick moved


# ---------------------------------------------------------------- every reader: hostile files

WRITERS = {
    "bbl": lambda p: write_bbl(p, bb_log(bb_rows(COMMANDS * 3))),
    "ulg": lambda p: write_ulog(p, COMMANDS * 3),
    "bin": lambda p: write_dataflash(p, COMMANDS * 3),
    "csv": lambda p: write_edgetx(p, COMMANDS * 3),
}
MAGIC = {"bbl": b"H Product:Blackbox", "ulg": b"ULog\x01\x12\x35\x01", "bin": b"\xa3\x95\x80",
         "csv": b"Date,Time,CH1(us),CH2(us)\n"}


def _need(ext: str) -> None:
    if ext == "bin" and not HAS_PYMAVLINK:
        pytest.skip(f"the .{ext} reader's package is not installed")


def _read_or_refuse(path: Path) -> None:
    """Reading a damaged log gives commands or one ControlLogError line naming the file; nothing else."""
    try:
        series, _ = read_controls(path)
    except ControlLogError as exc:
        assert str(exc).startswith(str(path)) and "\n" not in str(exc), str(exc)
    else:
        assert np.all(np.abs(series.values) <= 1.0)


@pytest.mark.parametrize("ext", list(WRITERS))
def test_truncated_at_every_point(tmp_path: Path, ext: str) -> None:
    _need(ext)
    data = WRITERS[ext](tmp_path / f"full.{ext}").read_bytes()
    for k, end in enumerate(sorted({*range(0, len(data), max(1, len(data) // 40)), len(data) - 1})):
        path = tmp_path / f"cut{k}.{ext}"
        path.write_bytes(data[:end])
        _read_or_refuse(path)
    empty = tmp_path / f"empty.{ext}"
    empty.write_bytes(b"")
    assert "empty file" in one_line_error(empty)


@pytest.mark.parametrize("ext", list(WRITERS))
def test_random_bytes_are_not_a_log(tmp_path: Path, ext: str) -> None:
    _need(ext)
    junk = tmp_path / f"junk.{ext}"
    junk.write_bytes(np.random.default_rng(1).bytes(4096))
    text = one_line_error(junk)
    assert "not a" in text or "not valid UTF-8" in text


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(body=st.binary(max_size=1024), ext=st.sampled_from(list(WRITERS)))
def test_random_bytes_after_the_magic_raise_only_control_log_error(tmp_path: Path, body: bytes, ext: str) -> None:
    _need(ext)
    path = tmp_path / f"random.{ext}"
    path.write_bytes(MAGIC[ext] + body)
    _read_or_refuse(path)


_VALID: dict[str, bytes] = {}


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), ext=st.sampled_from(list(WRITERS)))
def test_damaged_logs_raise_only_control_log_error(tmp_path: Path, data: st.DataObject, ext: str) -> None:
    _need(ext)
    if ext not in _VALID:
        _VALID[ext] = WRITERS[ext](tmp_path / f"valid.{ext}").read_bytes()
    valid = bytearray(_VALID[ext])
    edits = data.draw(st.lists(st.tuples(st.integers(0, len(valid) - 1), st.integers(0, 255)), max_size=8))
    for pos, byte in edits:
        valid[pos] = byte
    end = data.draw(st.integers(0, len(valid)))
    path = tmp_path / f"damaged.{ext}"
    path.write_bytes(bytes(valid[:end]))
    _read_or_refuse(path)


def test_a_log_without_the_mapped_fields(tmp_path: Path) -> None:
    """A wrong kind of log for the default topic: one line naming the missing field."""
    other = bb_log(bb_rows(COMMANDS)).replace(b"rcCommand[", b"rcData[")
    text = one_line_error(write_bbl(tmp_path / "rcdata.bbl", other))
    assert "no field 'rcCommand[0]'" in text and "rcData[0]" in text
    gps_only = tmp_path / "gps.ulg"
    gps_only.write_bytes(ulog_bytes({"vehicle_gps_position": (GPS_FIELDS, [(1, 2, 3)])}))
    assert "no topic 'manual_control_setpoint' (topics: vehicle_gps_position)" in one_line_error(gps_only)


# ---------------------------------------------------------------- a bad time in one record

BAD_TIMES_N = 40  # samples of the logs below (a log needs 20 before far times are dropped)


def _bad_time_log(tmp_path: Path, ext: str, k: int, bad: int) -> Path:
    """A log of BAD_TIMES_N samples 20 ms apart from boot + 5 s, sample ``k`` timed ``bad`` us instead."""
    cmds = COMMANDS * (BAD_TIMES_N // len(COMMANDS))
    ts = times_us(len(cmds))
    ts[k] = bad
    if ext == "bbl":
        rows = bb_rows(cmds)
        for row, t in zip(rows, ts):
            row[1] = t
        return write_bbl(tmp_path / "bad.bbl", bb_log(rows))
    if ext == "ulg":
        path = tmp_path / "bad.ulg"
        path.write_bytes(ulog_bytes({"manual_control_setpoint": (
            MANUAL_FIELDS, [(t, r, p, y, a, 1) for t, (r, p, y, a) in zip(ts, cmds)])}))
        return path
    out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
    out += _df_fmt(65, "RCIN", "QHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6")
    for t, (r, p, y, a) in zip(ts, cmds):
        out += _df_msg(65, "QHHHHHH", t, round(1500 + 500 * r), round(1500 - 500 * p), round(1500 + 500 * a),
                       round(1500 + 500 * y), 1000, 2000)
    path = tmp_path / "bad.bin"
    path.write_bytes(bytes(out))
    return path


BAD_TIMES = [("bbl", 0), ("bbl", (1 << 32) - 1), ("ulg", 0), ("ulg", (1 << 64) - 1), ("bin", 0), ("bin", (1 << 64) - 1)]


@pytest.mark.parametrize("k", [0, 17, BAD_TIMES_N - 1], ids=["first", "middle", "last"])
@pytest.mark.parametrize(("ext", "bad"), BAD_TIMES, ids=[f"{e}-{b}" for e, b in BAD_TIMES])
def test_one_bad_time_is_dropped_not_sorted_first(tmp_path: Path, ext: str, bad: int, k: int,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    """A sample at time 0 or 2**64-1 (-1 as int64) among samples 5 s after boot: dropped, and said so;
    the other samples keep their times and commands (it used to be sorted first, the whole log
    then shifted by the boot time)."""
    _need(ext)
    if ext == "bbl" and (bad != 0 or k != 0):
        pytest.xfail("telemetry-parser ends a blackbox log where its time goes back (or reads 2**32-1 as -1)")
    (tmp_path / "good").mkdir()
    ref, _ = read_controls(_bad_time_log(tmp_path / "good", ext, k, times_us(BAD_TIMES_N)[k]))
    with caplog.at_level(logging.WARNING):
        series, info = read_controls(_bad_time_log(tmp_path, ext, k, bad))
    keep = np.arange(BAD_TIMES_N) != k
    assert info["dropped_bad_times"] == 1 and info["count"] == BAD_TIMES_N - 1
    expected_times = ref.times_us[keep] - ref.times_us[keep][0]
    np.testing.assert_array_equal(series.times_us, expected_times)
    np.testing.assert_array_equal(series.values, ref.values[keep])
    shown = repr(float(bad)).removesuffix(".0") if ext == "bin" else bad  # dataflash fields are read as floats
    text = " ".join(r.getMessage() for r in caplog.records)
    assert f"1 sample dropped: a time far outside the log (the first: {shown} us, sample {k};" in text, text
    assert "out of time order" not in text and "time goes backwards" not in text


def test_times_in_order_far_from_the_rest_are_kept(tmp_path: Path) -> None:
    """Two stick samples at boot, then 300 at 600 s: in order, so kept, though far from the middle."""
    ts = [BOOT_US, BOOT_US + 20_000] + [600_000_000 + i * STEP_US for i in range(300)]
    path = tmp_path / "early.ulg"
    path.write_bytes(ulog_bytes({"manual_control_setpoint": (MANUAL_FIELDS, [(t, 0.1, 0.0, 0.0, 0.0, 1) for t in ts])}))
    series, info = read_controls(path)
    assert info["dropped_bad_times"] == 0 and len(series) == len(ts)
    assert series.times_us[-1] == ts[-1] - ts[0]


def test_one_sample_out_of_order_is_sorted_and_said_in_good_grammar(tmp_path: Path,
                                                                   caplog: pytest.LogCaptureFixture) -> None:
    ts = times_us(BAD_TIMES_N)
    ts[10], ts[11] = ts[11], ts[10]  # two samples swapped: out of order, not far
    path = tmp_path / "swap.ulg"
    path.write_bytes(ulog_bytes({"manual_control_setpoint": (
        MANUAL_FIELDS, [(t, 0.0, 0.0, 0.0, 0.0, 1) for t in ts])}))
    with caplog.at_level(logging.WARNING):
        series, info = read_controls(path)
    assert info["dropped_bad_times"] == 0 and len(series) == BAD_TIMES_N
    assert f"{path}: topic 'manual_control_setpoint': 1 sample out of time order; sorted by time" in caplog.text


@pytest.mark.parametrize("ext", ["ulg", "bin"])
def test_a_bad_time_in_a_short_log_is_one_clear_line(tmp_path: Path, ext: str) -> None:
    """Too few samples to tell the log's span: 2**64-1 is refused as a span too long, in plain seconds
    (it used to read as 'time goes backwards (-9223372036849.775391 s after 0.00 s)')."""
    _need(ext)
    ts = times_us(len(COMMANDS))
    ts[2] = (1 << 64) - 1
    if ext == "ulg":
        path = tmp_path / "short.ulg"
        path.write_bytes(ulog_bytes({"manual_control_setpoint": (
            MANUAL_FIELDS, [(t, 0.0, 0.0, 0.0, 0.0, 1) for t in ts])}))
    else:
        out = bytearray(_df_fmt(128, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns"))
        out += _df_fmt(65, "RCIN", "QHHHHHH", "TimeUS,C1,C2,C3,C4,C5,C6")
        for t in ts:
            out += _df_msg(65, "QHHHHHH", t, 1500, 1500, 1500, 1500, 1000, 2000)
        path = tmp_path / "short.bin"
        path.write_bytes(bytes(out))
    text = one_line_error(path)
    assert re.search(r"samples span 230584300920\d s, more than 1e\+07 s \(a corrupt clock\?\)$", text), text
    assert "-9223372036" not in text


def test_a_mapped_value_that_overflows_says_so_in_plain_numbers(tmp_path: Path) -> None:
    """--map 'yaw=1e308*rcCommand[2]': rcCommand[2] is finite, the product is not."""
    path = write_bbl(tmp_path / "a.bbl")
    text = one_line_error(path, mapping="yaw=1e308*rcCommand[2]")
    assert text == (f"{path}: topic 'rcCommand' sample 1: yaw=1e+308*rcCommand[2] overflows: rcCommand[2] = 50 "
                    "is finite, 1e+308 * 50 is not"), text


def test_a_csv_value_that_overflows_says_so_in_plain_numbers(tmp_path: Path) -> None:
    path = write_bb_csv(tmp_path / "a.csv")
    text = one_line_error(path, mapping="roll=1e308*(rcCommand[0]+1e308)")
    assert text == (f"{path} line 2: roll=1e+308*(rcCommand[0]+1e+308) overflows: rcCommand[0] = 0 is finite, "
                    "1e+308 * (0 + 1e+308) is not"), text


def test_a_leading_comment_line_is_not_the_header(tmp_path: Path) -> None:
    """blackbox_decode CSV and EdgeTX logs with '#' comment (and blank) lines before the header read
    as without them (the format was told past them; the readers took the comment for the header)."""
    for write, name in ((write_bb_csv, "bb.csv"), (write_edgetx, "radio.csv")):
        plain = write(tmp_path / name)
        ref, ref_info = read_controls(plain)
        commented = tmp_path / f"commented-{name}"
        commented.write_text("# exported 2025-02-26 by someone\n\n# another note\n" + plain.read_text())
        series, info = read_controls(commented)
        assert info["format"] == ref_info["format"]
        np.testing.assert_array_equal(series.values, ref.values)
        np.testing.assert_array_equal(series.times_us, ref.times_us)


# ---------------------------------------------------------------- end to end through the CLI


def _csv_commands(flight: Path) -> tuple[list[float], list[tuple[float, float, float, float]]]:
    rows = list(csv.DictReader((flight / "controls.csv").open()))
    return [float(r["time"]) for r in rows], [
        (float(r["roll"]), float(r["pitch"]), float(r["yaw"]), float(r["altitude"])) for r in rows]


def write_flight_log(flight: Path, out: Path, kind: str) -> Path:
    """The flight's controls.csv written as a flight-controller log on a boot clock (5 s after boot)."""
    t_s, cmds = _csv_commands(flight)
    assert t_s[0] == 0.0 and all(abs(t - i * STEP_US / 1e6) < 1e-9 for i, t in enumerate(t_s))
    if kind == "bbl":
        return write_bbl(out / "flight.bbl", bb_log(bb_rows(cmds)))
    if kind == "bbcsv":
        return write_bb_csv(out / "flight.bb.csv", cmds)
    if kind == "ulg":
        return write_ulog(out / "flight.ulg", cmds)
    return write_dataflash(out / "flight.bin", cmds)


def _stabilize(video: Path, out: Path, log: Path, *extra: str) -> list[dict[str, str]]:
    r = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(log), "-o", str(out), "-q",
                                 "--no-side-by-side", *extra])
    assert r.exit_code == 0, r.output
    return list(csv.DictReader((out / f"{video.stem}.params.csv").open()))


def _same_run(a: list[dict[str, str]], b: list[dict[str, str]], cmd_tol: float, hover: bool = False) -> None:
    """The same motion and commands; ``hover``: the altitude is a blackbox throttle centred on its hover point
    (:mod:`stabcli.io.logs.sticks`), the CSV's altitude up to a shift and a scale."""
    assert len(a) == len(b)
    for col in ("acc_x_px", "acc_y_px", "intended_x_px", "intended_y_px", "intended_angle_deg", "corr_x_px",
                "corr_y_px"):
        da = np.array([float(r[col]) for r in a])
        db = np.array([float(r[col]) for r in b])
        assert np.max(np.abs(da - db)) < 0.5, col
    cmds: tuple[str, ...] = ("cmd_roll", "cmd_pitch", "cmd_yaw", "cmd_altitude")
    if hover:
        cmds = cmds[:3]
        alt_a = np.array([float(r["cmd_altitude"]) for r in a])
        alt_b = np.array([float(r["cmd_altitude"]) for r in b])
        assert np.corrcoef(alt_a, alt_b)[0, 1] > 0.999
    same = np.mean([all(abs(float(ra[c]) - float(rb[c])) <= cmd_tol for c in cmds) for ra, rb in zip(a, b)])
    assert same > 0.9


# the command resolution of each format: rcCommand and RC pulses 1/500, ULog float32
RESOLUTION = {"bbl": 0.001, "bbcsv": 0.001, "ulg": 1e-6, "bin": 0.001}


@pytest.fixture(scope="module")
def tiny_csv_run(tiny_flight: Path, tmp_path_factory: pytest.TempPathFactory) -> list[dict[str, str]]:
    """The tiny flight stabilized with its CSV log: what every format must reproduce."""
    return _stabilize(tiny_flight / "flight.mp4", tmp_path_factory.mktemp("csvrun"), tiny_flight / "controls.csv")


@pytest.mark.parametrize("kind", list(RESOLUTION))
def test_each_format_stabilizes_like_the_csv(tiny_flight: Path, tiny_csv_run: list[dict[str, str]],
                                             tmp_path: Path, kind: str) -> None:
    _need({"bbcsv": "csv"}.get(kind, kind))
    video = tiny_flight / "flight.mp4"
    base = tiny_csv_run
    log = write_flight_log(tiny_flight, tmp_path, kind)
    rows = _stabilize(video, tmp_path / kind, log)
    _same_run(base, rows, RESOLUTION[kind])
    summary = json.loads((tmp_path / kind / "flight.summary.json").read_text())
    assert summary["controls"]["format"] == {"bbl": "blackbox", "bbcsv": "blackbox-csv", "ulg": "ulog",
                                             "bin": "dataflash"}[kind]


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(RESOLUTION))
def test_each_format_stabilizes_like_the_csv_on_a_longer_flight(small_flight: Path, tmp_path: Path,
                                                                kind: str) -> None:
    _need({"bbcsv": "csv"}.get(kind, kind))
    video = small_flight / "flight.mp4"
    base = _stabilize(video, tmp_path / "csv", small_flight / "controls.csv")
    rows = _stabilize(video, tmp_path / kind, write_flight_log(small_flight, tmp_path, kind))
    _same_run(base, rows, RESOLUTION[kind], hover=kind in ("bbl", "bbcsv"))


def _with_creation_time(video: Path, out: Path, tag: str) -> Path:
    """A stream copy of ``video`` whose container says ``creation_time = tag``."""
    import av

    with av.open(str(video)) as src, av.open(str(out), "w", options={"movflags": "use_metadata_tags"}) as dst:
        dst.metadata["creation_time"] = tag
        stream = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                dst.mux(packet)
    return out


def test_creation_time_offset_from_the_gps_clock(tiny_flight: Path, tmp_path: Path) -> None:
    """A ULog whose GPS clock puts its first sample 0.3 s before the video's creation_time."""
    from datetime import UTC, datetime

    start = datetime.fromtimestamp(UTC_2024 + BOOT_US / 1e6 + 0.3, UTC)
    video = _with_creation_time(tiny_flight / "flight.mp4", tmp_path / "flight.mp4",
                                start.strftime("%Y-%m-%dT%H:%M:%S.%fZ"))
    log = write_flight_log(tiny_flight, tmp_path, "ulg")
    r = CliRunner().invoke(cli, ["stabilize", str(video), "--controls", str(log), "--controls-offset",
                                 "creation-time", "-o", str(tmp_path / "o"), "-q", "--no-side-by-side"])
    assert r.exit_code == 0, r.output
    controls = json.loads((tmp_path / "o" / "flight.summary.json").read_text())["controls"]
    assert controls["offset_method"].startswith("creation-time")
    assert controls["offset_s"] == pytest.approx(-0.3, abs=1e-3)


def test_a_broken_log_through_the_cli_is_one_line(tiny_flight: Path, tmp_path: Path) -> None:
    bad = tmp_path / "broken.ulg"
    bad.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(8) + b"\xff" * 64)
    r = CliRunner().invoke(cli, ["stabilize", str(tiny_flight / "flight.mp4"), "--controls", str(bad),
                                 "-o", str(tmp_path / "o"), "-q"])
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"Error: {bad}: "), r.output


# ---------------------------------------------------------------- the real logs in ../shared/logs

needs_logs = pytest.mark.skipif(not (LOGS / "btfl_002.bbl").is_file(), reason="../shared/logs is absent")


@pytest.mark.slow
@needs_logs
def test_real_betaflight_logs_parse() -> None:
    path = LOGS / "btfl_002.bbl"
    text = one_line_error(path)
    assert "holds 3 logs" in text
    lengths = []
    for n in (1, 2, 3):
        series, info = read_controls(path, topic=str(n))
        assert info["log_index"] == n and info["start_ns"] is not None
        lengths.append((series.end_us - series.start_us) / 1e6)
        assert np.all(np.abs(series.values) <= 1.0)
    assert lengths == pytest.approx([4.5, 0.15, 46.6], abs=0.05)
    series, info = read_controls(path, topic="setpoint:3")
    assert np.abs(series.values[:, :3]).max() > 0.2  # the sticks moved in the 46.6 s log


@needs_logs
@pytest.mark.slow
def test_real_betaflight_long_logs_parse() -> None:
    for n, seconds in ((1, 65.9), (2, 89.0), (3, 130.0)):
        series, info = read_controls(LOGS / "btfl_001.bbl", topic=str(n))
        assert (series.end_us - series.start_us) / 1e6 == pytest.approx(seconds, abs=0.1)
        assert np.abs(series.values[:, :2]).max() > 0.6  # rcCommand roll/pitch reached about +-400-500
        assert info["count"] / seconds == pytest.approx(249, rel=0.02)
