"""Control commands from Betaflight and INAV blackbox logs: the binary ``.bbl``/``.bfl``/``.txt`` and ``blackbox_decode`` CSV.

A blackbox log records, at hundreds of hertz, the main frame fields
``loopIteration, time, axisP[0..2], ..., rcCommand[0..3], setpoint[0..3],
gyroADC[0..2], ...``. The binary form is decoded with ``telemetry-parser``
(MIT/Apache-2.0, the parser behind Gyroflow; a default dependency), one log
at a time, through its text output (``telemetry(human_readable=True)``: a
fraction of the time and memory of its dicts, one per sample); the CSV that
``blackbox_decode`` writes (header ``loopIteration, time (us), axisP[0], ...``)
is read with stabcli's own CSV parser (:mod:`stabcli.io.logs.csvlog`).
Both give the gyro, ``gyroADC`` (deg/s, x forward, y left, z up) in rad/s,
as ``FcControls.gyro``; :func:`read_blackbox_gyro` reads it from a log
without sticks (Gyroflow's blackbox preset turns RC logging off, and such a
log is refused by :func:`read_blackbox` in one line saying so).

Topics and default mappings
---------------------------
``--topic`` picks what the commands are taken from (the field names are
the log's and ``blackbox_decode``'s):

* ``rcCommand`` (the default), the sticks after deadband and expo: roll and
  pitch ``-500..500`` (+ = stick right / forward), yaw ``-500..500`` with
  **+ = stick left** (Betaflight's and INAV's ``rcCommand[YAW]`` is negated:
  ``rc.c`` sets ``rcCommand[YAW] = tmp * -GET_DIRECTION(yaw_control_reversed)``
  so that it matches the gyro's z axis, counter-clockwise positive), and
  throttle ``1000..2000``:

  =========  ==============================  =====================================
  command    source                          why
  =========  ==============================  =====================================
  roll       ``rcCommand[0]/500``            +-500 full stick, + is right
  pitch      ``rcCommand[1]/500``            + is stick forward (nose down)
  yaw        ``-rcCommand[2]/500``           Betaflight/INAV yaw + is left
  altitude   ``(rcCommand[3]-hover)/h``      throttle around its hover point, + climbs
  =========  ==============================  =====================================

* ``setpoint``, the rate setpoints of the PID loop in deg/s (and throttle
  ``0..1000`` in ``setpoint[3]``), normalised by a full-scale rate of
  :data:`FULL_SCALE_DEG_S` = 670 deg/s, Betaflight's default maximum rate
  (4.3's "Actual" rates; 4.2's default rc_rate 1.0 / super rate 0.7 give
  667 deg/s), so on default rates full stick is about +-1 as for
  ``rcCommand``: ``roll=setpoint[0]/670, pitch=setpoint[1]/670,
  yaw=-setpoint[2]/670``, altitude around the hover point as for ``rcCommand``.

The altitude's hover point ``hover`` and scale ``h``, and the take-off time,
follow the rule of :mod:`stabcli.io.logs.sticks` (a ``--map`` item for
``altitude`` replaces them).

A binary file may hold several logs (one per arming). ``--log N`` reads the
N-th, from 1 (the older spellings ``--topic N``, ``rcCommand:N`` and
``setpoint:N`` still work); a file with several logs and no number is
refused with the list of its logs, each with its duration, the boot-clock
time of its first frame and its UTC start when the header has one, since
the commands of the wrong flight would silently spoil the result.

Clock
-----
``time`` is the flight controller's boot clock in microseconds (32 bits in
Betaflight: unwrapped after 71.6 minutes). The ``Log start datetime`` header,
when the flight controller had a real-time clock (set by the configurator or
a GPS), gives the absolute time of the log's start (taken as its first frame).
A ``blackbox_decode`` CSV has no such header, so no absolute time.

A log cut short (a battery pulled, a crash: no "End of log" marker) is read
up to its last whole frame, with a warning (``complete`` false in the
result); a log with no frame is an error. A zero/0xFF fill after the last
log (an SD card's unused space) is not given to the parser;
``padding_bytes`` counts the bytes after the end marker (or the fill).
telemetry-parser ends a log where its time or loop iteration goes back
(damage): the frames after it are not read. Its 0.3 release (the latest)
reads the time as a signed 32-bit number, so it reads no frame timed after
2^31 us, 35.8 minutes after the flight controller's power-on: a log that
reaches it is read up to it, with a warning; one that starts after it has
no frames (an error that says so).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import mmap
import os
import re
import tempfile
import warnings
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from stabcli.errors import ConfigError, ControlLogError, StabcliError
from stabcli.io.logs.csvlog import MAX_LINE_BYTES, read_csv_log
from stabcli.io.logs.flightlog import (
    FcControls,
    Preset,
    build_controls,
    check_fields,
    choose_mapping,
    describe,
    map_columns,
    needs_regular_file,
    no_topic,
    split_topic,
    usable_times,
)
from stabcli.io.logs.mapping import Mapping, Source, parse_mapping
from stabcli.io.logs.messages import format_s, format_size, read_error
from stabcli.io.logs.padding import fill_start, noise_start
from stabcli.io.logs.series import GyroSeries
from stabcli.io.logs.sticks import THROTTLE, clamp_endpoints, hover_source, sticks_mapping
from stabcli.io.logs.stream import LogStream, is_stream
from stabcli.types import COMMAND_NAMES

__all__ = [
    "BLACKBOX_MAGIC",
    "DEFAULT_TOPIC",
    "FULL_SCALE_DEG_S",
    "PRESETS",
    "is_blackbox_csv_header",
    "read_blackbox",
    "read_blackbox_csv",
    "read_blackbox_gyro",
]

log = logging.getLogger(__name__)

BLACKBOX_MAGIC = b"H Product:Blackbox"
"""The first bytes of every log in a binary blackbox file."""

FULL_SCALE_DEG_S = 670.0
"""The rate (deg/s) that the ``setpoint`` topic maps to a command of 1."""

DEFAULT_TOPIC = "rcCommand"
"""The topic read when none is given: the sticks."""

_BASE = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))

PRESETS: dict[str, Preset] = {
    "rcCommand": Preset(
        "rcCommand",
        (parse_mapping("roll=rcCommand[0]/500,pitch=rcCommand[1]/500,yaw=-rcCommand[2]/500,"
                       "altitude=(rcCommand[3]-1500)/500", base=_BASE),),
        "sticks",
    ),
    "setpoint": Preset(
        "setpoint",
        (parse_mapping(f"roll=setpoint[0]/{FULL_SCALE_DEG_S:g},pitch=setpoint[1]/{FULL_SCALE_DEG_S:g},"
                       f"yaw=-setpoint[2]/{FULL_SCALE_DEG_S:g},altitude=(setpoint[3]-500)/500", base=_BASE),),
        f"rate setpoints, {FULL_SCALE_DEG_S:g} deg/s full scale",
    ),
}
"""The topics of a blackbox log and their default mappings (table in the module docstring)."""

_TIME_FIELD = "time"
_UNSET_DATETIME = "0000-01-01"
_WHAT = "Betaflight/INAV blackbox log"


def _preset(name: str | None, where: str) -> Preset:
    if name is None:
        return PRESETS[DEFAULT_TOPIC]
    for key, preset in PRESETS.items():
        if name.lower() == key.lower():
            return preset
    raise no_topic(where, name, list(PRESETS))


# ------------------------------------------------------------------ binary logs


def read_blackbox(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
                  default_topic: str | None = None, log_number: int | None = None) -> FcControls:
    """Read control commands (and the gyro) from a binary blackbox log (``.bbl``, ``.bfl``, ``.txt``).

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        ``rcCommand`` (default), ``setpoint``, optionally ``:N`` for the N-th
        log of the file, or ``N`` alone (the older spelling of ``log_number``).
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the topic's default mapping.
    default_topic : str or None, optional
        A topic value that means "the default" (the CLI's ROS default).
    log_number : int or None, optional
        The log of the file to read, from 1 (``--log N``).

    Returns
    -------
    FcControls
        ``gyro`` holds ``gyroADC`` when the log has it; ``extra`` the log's
        number and count, ``padding_bytes`` and the take-off facts of
        :func:`ground_and_hover`.

    Raises
    ------
    ControlLogError
        If the file cannot be read, is not a blackbox log, holds several
        logs and none was chosen, has no frames, lacks a mapped field (or
        holds no sticks at all: RC logging off) or holds a non-finite value.
        The message starts with the path.
    ConfigError
        If the mapping spec is bad, or the log is chosen twice differently.
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    number = _one_number(name, number, log_number)
    preset = _preset(tname, name)
    log_ = _open_log(path, name, number)
    return _controls(log_, name, preset, mapping)


def read_blackbox_gyro(path: Path, *, log_number: int | None = None) -> GyroSeries:
    """The gyro of a binary blackbox log alone, on its boot clock (microseconds): a log without sticks too.

    Raises
    ------
    ControlLogError
        As :func:`read_blackbox`, and when the log has no ``gyroADC``.
    """
    name = str(path)
    log_ = _open_log(path, name, log_number)
    gyro = _gyro(log_)
    if gyro is None:
        raise ControlLogError(f"{log_.where}: no gyro (gyroADC) in the log")
    return gyro


def _one_number(name: str, number: int | None, log_number: int | None) -> int | None:
    if log_number is not None and number is not None and log_number != number:
        raise ConfigError(f"{name}: log {log_number} (--log) and log {number} (--topic) both chosen; give one")
    return log_number if log_number is not None else number


@dataclasses.dataclass
class _Log:
    """One log of a blackbox file as telemetry-parser decodes it: its tags as text, and where it is."""

    tags: dict[str, Any]
    index: int
    count: int
    where: str
    complete: bool
    padding: int
    table: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)


def _open_log(path: Path, name: str, number: int | None) -> _Log:
    if number is not None and number < 1:
        raise ControlLogError(f"{name}: log numbers start at 1 (--log 1 is the first log)")
    _check_head(path, name)
    try:
        size = os.path.getsize(name)
        starts = _log_starts(name)
        count = len(starts)
        if number is not None and number > count:
            raise ControlLogError(f"{name}: has {_logs(count)}; there is no log {number} "
                                  f"({_log_list(name, starts, size)})")
        if number is None and count > 1:
            raise ControlLogError(
                f"{name}: holds {count} logs ({_log_list(name, starts, size)}); choose one with --log N "
                f"(N from 1 to {count})")
        index = number or 1
        where = f"{name}: log {index}" if count > 1 else name
        return _parse_log(name, starts, index, size, where)
    except StabcliError:
        raise
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this blackbox log") from exc
    except OSError as exc:
        raise read_error(name, exc) from exc


def _check_head(path: Path, name: str) -> None:
    if is_stream(path):
        raise needs_regular_file(name, _WHAT)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(BLACKBOX_MAGIC))
    except OSError as exc:
        raise read_error(name, exc) from None
    if not head:
        raise ControlLogError(f"{name}: empty file, not a blackbox log")
    if head != BLACKBOX_MAGIC:
        raise ControlLogError(f"{name}: not a blackbox log (it does not start with 'H Product:Blackbox')")


def _log_starts(name: str) -> list[int]:
    """Where each log of the file begins: every ``H Product:Blackbox`` (the first at 0)."""
    starts = []
    keep = len(BLACKBOX_MAGIC) - 1  # a magic across two blocks: its first bytes kept from the last
    with open(name, "rb") as fh:
        tail = b""
        offset = 0  # the file offset of the block's first byte
        while block := fh.read(_SCAN_BYTES):
            buf = tail + block
            at = buf.find(BLACKBOX_MAGIC)
            while at >= 0:
                starts.append(offset - len(tail) + at)
                at = buf.find(BLACKBOX_MAGIC, at + 1)
            tail = buf[-keep:]
            offset += len(block)
    return starts


_SCAN_BYTES = 1 << 22  # bytes read at a time looking for the logs' starts


def _logs(count: int) -> str:
    return "1 log" if count == 1 else f"{count} logs"


def _log_list(name: str, starts: list[int], size: int) -> str:
    """``1: 65.9 s, frames from 220.2 s after boot, started 2022-02-05 21:36:29 UTC; 2: ...`` (each log decoded)."""
    items = []
    count = len(starts)
    for i in range(1, count + 1):
        if i > _LOGS_SHOWN:
            items.append(f"and {count - _LOGS_SHOWN} more")
            break
        try:
            one = _parse_log(name, starts, i, size, f"{name}: log {i}")
            t = _time(one)[:, 1]
            span = (t[-1] - t[0]) / 1e6
            text = f"{i}: {span:.{1 if span >= 1 else 2}f} s long, from {t[0] / 1e6:.1f} s after boot"
            start = _start_datetime(_headers(one).get("Log start datetime"))
            if start is not None:
                text += f", started {datetime.fromtimestamp(start / 1e6, UTC):%Y-%m-%d %H:%M:%S} UTC"
        except StabcliError:
            text = f"{i}: unreadable"
        items.append(text)
    return "; ".join(items)


_LOGS_SHOWN = 12
_I32_US = 1 << 31  # telemetry-parser 0.3 (fc-blackbox before its July 2024 fix) reads times as 32-bit signed
_NEAR_I32_US = 2_000_000  # frames ending this close to it were cut there
_END_OF_LOG = b"End of log\x00"
_MAX_FRAME_BYTES = 256  # a frame's worth of a zero/0xFF fill kept: the last frame may end in zero bytes
_TAIL = 4096  # bytes at a log's end searched for its end marker


def _parse_log(name: str, starts: list[int], index: int, size: int, where: str) -> _Log:
    """Decode log ``index`` of the file with telemetry-parser: only its bytes, without a trailing fill."""
    start = starts[index - 1]
    end = starts[index] if index < len(starts) else size
    fill = 0
    if index == len(starts):
        with open(name, "rb") as fh:
            fill_at = fill_start(fh, size, start)
            noise = noise_start(fh, fill_at, start)
        fill = size - fill_at
        end = min(size, fill_at + _MAX_FRAME_BYTES)
        if noise < fill_at:  # random bytes (an older file's leftovers) before the fill: not frames
            fill, end = size - noise, noise
    with open(name, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as data:
        marker = data.rfind(_END_OF_LOG, max(start, end - fill - _TAIL if fill else end - _TAIL), end)
        whole = start == 0 and end == size
        with tempfile.TemporaryDirectory(prefix="stabcli-log-") if not whole else contextlib.nullcontext("") as tmp:
            source = name
            if not whole:
                source = os.path.join(tmp, "log.bbl")
                with open(source, "wb") as out:
                    for at in range(start, end, 1 << 24):
                        out.write(data[at:min(end, at + (1 << 24))])
            tags = _telemetry(source, where)
    complete = marker >= 0
    padding = (end - marker - len(_END_OF_LOG) + (fill - min(fill, _MAX_FRAME_BYTES))) if complete else fill
    return _Log(tags, index, len(starts), where, complete, max(0, padding))


def _telemetry(source: str, where: str) -> dict[str, Any]:
    """telemetry-parser's tags of the one log in ``source``, as text (its cheapest output: no dict per sample)."""
    try:
        import telemetry_parser
    except ImportError as exc:  # a default dependency, but with wheels for CPython 3.10-3.12 only
        raise ConfigError(f"{where}: reading binary blackbox logs needs the package telemetry-parser (wheels for "
                          "Python 3.10-3.12): pip install telemetry-parser, or convert the log with "
                          "blackbox_decode and give its CSV") from exc
    try:
        logs = telemetry_parser.Parser(source).telemetry(human_readable=True)
    except MemoryError:
        raise
    except BaseException as exc:  # the Rust library's panics are BaseException
        if isinstance(exc, (KeyboardInterrupt, SystemExit, GeneratorExit)):
            raise
        raise ControlLogError(f"{where}: corrupt blackbox log ({describe(exc)})") from None
    if not logs or _TIME_FIELD not in logs[0]:
        raise ControlLogError(f"{where}: no frames (the log is empty, cut short before its first frame, or its "
                              "headers are incomplete; telemetry-parser 0.3 also reads no frame timed after 35.8 "
                              "min of the flight controller's power-on)")
    return dict(logs[0])


def _headers(one: _Log) -> dict[str, Any]:
    meta = one.tags.get("Default", {}).get("Metadata", {})
    if isinstance(meta, str):  # the text form: Object {"name": String("value"), ...}
        return {k: v for k, v in re.findall(r'"([^"]*)": String\("((?:[^"\\]|\\.)*)"\)', meta)}
    return dict(meta) if isinstance(meta, dict) else {}


_KINDS = {"TimeScalar": 1, "TimeArray2": 2, "TimeVector3": 3, "TimeArray4": 4, "TimeArray8": 8}
_DROP = str.maketrans("[]{}:,tvxyz", "           ")
_GROUPS = {"gyroADC": ("Gyroscope", "Data"), "accSmooth": ("Accelerometer", "Data")}


def _tag_text(one: _Log, base: str) -> str | None:
    group, tag = _GROUPS.get(base, (base, base))
    text = one.tags.get(group, {}).get(tag)
    return text if isinstance(text, str) and text.startswith("[") and len(text) > 2 else None


def _table(one: _Log, base: str) -> np.ndarray | None:
    """Field ``base``'s samples as rows ``(t, v0, v1, ...)``, parsed from telemetry-parser's text."""
    if base in one.table:
        return one.table[base]
    text = _tag_text(one, base)
    if text is None:
        return None
    kind = text[1:text.find(" ")]
    width = _KINDS.get(kind)
    if width is None:
        raise ControlLogError(f"{one.where}: field {base}: telemetry-parser gave {kind!r}, not a known sample type")
    n = text.count(kind)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy warns, and stops, where the text is not numbers
        try:
            flat = np.fromstring(text.replace(kind, " ").translate(_DROP), dtype=np.float64, sep=" ")
        except (DeprecationWarning, ValueError):
            flat = np.zeros(0)
    if flat.size != n * (width + 1):
        raise ControlLogError(f"{one.where}: field {base}: telemetry-parser's output did not parse")
    rows = flat.reshape(n, width + 1)
    one.table[base] = rows
    group, tag = _GROUPS.get(base, (base, base))
    one.tags[group][tag] = f"[{kind} (parsed)]"  # the text freed; its kind kept for the field list
    return rows


def _fields(one: _Log) -> list[str]:
    """The main-frame fields the log has, named as in the log (``rcCommand[0]``, ``gyroADC[2]``, ``time``)."""
    names: list[str] = []
    back = {v: k for k, v in _GROUPS.items()}
    for group, tags in one.tags.items():
        if group == "Default" or not isinstance(tags, dict):
            continue
        for tag, text in tags.items():
            if not (isinstance(text, str) and text.startswith("[") and len(text) > 2):
                continue
            base = str(back.get((group, tag), tag))
            width = _KINDS.get(text[1:text.find(" ")], 1)
            names += [base] if width == 1 else [f"{base}[{i}]" for i in range(width)]
    return names


def _time(one: _Log) -> np.ndarray:
    """The ``time`` field's rows: telemetry-parser's time in seconds, and the log's boot-clock microseconds."""
    rows = _table(one, _TIME_FIELD)
    if rows is None or not rows.shape[0]:
        raise ControlLogError(f"{one.where}: no frames (the log is empty or cut short before its first frame)")
    return rows


def _column(one: _Log, field: str, t: np.ndarray) -> np.ndarray | None:
    """One field on the frames of the ``time`` field (NaN where telemetry-parser left a frame's value out)."""
    base, _, rest = field.partition("[")
    i = int(rest.rstrip("]")) if rest else 0
    rows = _table(one, base)
    if rows is None or i + 1 >= rows.shape[1]:
        return None
    if rows.shape[0] == t.shape[0] and np.array_equal(rows[:, 0], t):
        return rows[:, i + 1]
    out = np.full(t.shape[0], np.nan)
    k = np.clip(np.searchsorted(t, rows[:, 0]), 0, t.shape[0] - 1)
    same = t[k] == rows[:, 0]
    out[k[same]] = rows[same, i + 1]
    return out


def _gyro(one: _Log) -> GyroSeries | None:
    """``gyroADC`` in rad/s (Betaflight logs deg/s times the ``gyro_scale`` header, 1.0 since 3.x), FLU axes."""
    rows = _table(one, "gyroADC")
    if rows is None or rows.shape[1] < 4 or not rows.shape[0]:
        return None
    t_us = np.round(rows[:, 0] * 1e6).astype(np.int64)
    keep = np.concatenate([[True], np.diff(t_us) > 0])  # strictly increasing (the clock's wrap ends the log)
    scale_text = one.tags.get("Gyroscope", {}).get("Scale", "1.0")
    try:
        scale = float(scale_text)
    except (TypeError, ValueError):
        scale = 1.0
    rates = rows[keep, 1:4] * (scale * math.pi / 180.0)
    return GyroSeries(t_us[keep], np.ascontiguousarray(rates), "FLU", "gyroADC (deg/s)")


def _controls(one: _Log, name: str, preset: Preset, spec: Mapping | str | None) -> FcControls:
    fields = _fields(one)
    where = one.where
    topic_where = f"{where}: topic '{preset.topic}'"
    if spec is None and not any(f.startswith(("rcCommand[", "setpoint[")) for f in fields):
        gyro = " the gyro (gyroADC) but" if "gyroADC[0]" in fields else ""
        raise ControlLogError(f"{where}: has{gyro} no sticks (no rcCommand or setpoint: RC logging is off, as in "
                              "Gyroflow's blackbox preset); stabcli needs the commands")
    maps = choose_mapping(preset, spec, fields, topic_where)
    check_fields(maps, fields, topic_where)
    rows = _time(one)
    t = rows[:, 0]
    times_raw = rows[:, 1]
    cols = {_TIME_FIELD: times_raw}
    for src in maps.commands():
        if src.field is not None and src.field not in cols:
            col = _column(one, src.field, t)
            if col is None:  # pragma: no cover - check_fields found it
                raise ControlLogError(f"{topic_where}: no field {src.field}")
            cols[src.field] = col
    times, cols, dropped = usable_times(times_raw, cols, topic_where, wrap_bits=32)
    maps, ground = sticks_mapping(maps, preset, cols, times)
    ground["stick_endpoint_values"] = clamp_endpoints(maps, preset, cols)
    values, clipped = map_columns(cols, maps, int(times.shape[0]), topic_where)
    headers = _headers(one)
    firmware = str(headers.get("Firmware revision", "") or "").strip()
    start = _start_datetime(headers.get("Log start datetime"))
    utc_of_boot_us = None if start is None else start - float(times[0])
    if float(times_raw[-1]) >= _I32_US - _NEAR_I32_US:
        log.warning("%s: the frames stop at %s s of the boot clock, where telemetry-parser 0.3 stops reading "
                    "(35.8 min after power-on): the rest of the log is not read", where, format_s(int(times_raw[-1])))
    if not one.complete:
        log.warning("%s: the log ends without its end marker (cut short?); read %d frames, %s s",
                    where, int(times.shape[0]), format_s(int(times.max() - times.min())))
    elif one.padding:
        log.info("%s: %s after the end marker, not read", where, format_size(one.padding))
    source = "boot clock (time, us)" + ("; UTC from the 'Log start datetime' header" if start is not None else "")
    return build_controls(
        times, values, clipped, name=name, where=topic_where,
        utc_of_boot_us=utc_of_boot_us, topic=preset.topic,
        message_type=f"{firmware or 'blackbox'} blackbox main frames, log {one.index} of {one.count}",
        time_source=source, mapping=maps, fmt="blackbox", dropped=dropped, complete=one.complete,
        extra={"log_index": one.index, "log_count": one.count, "padding_bytes": one.padding, **ground},
        gyro=_gyro(one),
    )


def _start_datetime(value: Any) -> float | None:
    """The ``Log start datetime`` header in microseconds since the epoch (``None`` when unset or unreadable)."""
    if not isinstance(value, str) or not value.strip() or value.strip().startswith(_UNSET_DATETIME):
        return None
    text = value.strip().replace("Z", "+00:00")
    try:
        when = datetime.fromisoformat(text)
    except ValueError:
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    if when.year < 2000:
        return None
    return when.timestamp() * 1e6


# ------------------------------------------------------------------ blackbox_decode CSV

_TIME_COLUMNS = {"time (us)": 1e-6, "time (ms)": 1e-3, "time (s)": 1.0, "time": 1e-6}


def is_blackbox_csv_header(line: str) -> bool:
    """True when a CSV header line is ``blackbox_decode``'s (``loopIteration, time (us), ...``)."""
    names = [c.strip().strip('"') for c in line.lstrip("\ufeff").split(",")]
    return "loopIteration" in names and any(n in _TIME_COLUMNS for n in names)


def read_blackbox_csv(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
                      default_topic: str | None = None, stream: LogStream | None = None) -> FcControls:
    """Read control commands from the CSV that ``blackbox_decode`` writes.

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        ``rcCommand`` (default) or ``setpoint`` (one CSV holds one log).
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the topic's default mapping.
    default_topic : str or None, optional
        A topic value that means "the default".
    stream : LogStream or None, optional
        The log already open (a pipe), read once.

    Returns
    -------
    FcControls
        ``start_ns`` is ``None``: the CSV has no absolute time.

    Raises
    ------
    ControlLogError
        As :func:`~stabcli.io.logs.csvlog.read_csv_log` (line numbers in
        messages), and when the header has no time column.
    ConfigError
        If the mapping spec is bad.
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    preset = _preset(tname, name)
    if number is not None and number != 1:
        raise ControlLogError(f"{name}: a blackbox_decode CSV holds one log; there is no log {number}")
    header = _first_line(path, name, stream)
    names = [c.strip().strip('"') for c in header.lstrip("\ufeff").split(",")]
    time_col = next((c for c in _TIME_COLUMNS if c in names), None)
    if time_col is None:
        raise ControlLogError(f"{name}: no time column ('time (us)') in the blackbox_decode header")
    maps = choose_mapping(preset, mapping, names, f"{name}: topic '{preset.topic}'")
    time_src = Source(time_col, _TIME_COLUMNS[time_col])
    hover = preset.topic in THROTTLE and maps.altitude == preset.mappings[0].altitude
    thr_field = THROTTLE[preset.topic][0] if hover else ""
    # the throttle read raw (scaled into [-1, 1]), then centred on its hover point
    wide = dataclasses.replace(maps, altitude=Source(thr_field, _WIDE)) if hover else maps
    csv_log = read_csv_log(path, dataclasses.replace(wide, time=time_src), 0.0, clip=True, stream=stream,
                           allow_cut=True)
    series = csv_log.series
    values = np.array(series.values)
    facts: dict[str, Any] = {}
    if hover:
        thr = np.round(values[:, 3] / _WIDE, 6)
        maps, facts = hover_source(preset, thr, series.times_us, values[:, :3], maps)
        values[:, 3] = maps.altitude.scale * (thr + maps.altitude.offset)
    clipped = np.array([csv_log.clipped_by_command[c] for c in COMMAND_NAMES], dtype=np.int64)
    gyro = None
    if all(f"gyroADC[{i}]" in names for i in range(3)):
        if stream is None:
            gyro = _csv_gyro(path, time_src)
        else:
            log.info("%s: the gyro of a blackbox_decode CSV read from a pipe is not read (one pass)", name)
    return build_controls(
        series.times_us, values, clipped, name=name, where=f"{name}: topic '{preset.topic}'",
        utc_of_boot_us=None, topic=preset.topic, message_type="blackbox_decode CSV",
        time_source=f"boot clock (column '{time_col}')", mapping=maps, fmt="blackbox-csv",
        complete=csv_log.complete, extra={"padding_bytes": 0, **facts}, gyro=gyro,
    )


_WIDE = 1e-4  # a factor that puts any raw throttle or gyro value (|v| < 10^4) inside [-1, 1]


def _csv_gyro(path: Path, time_src: Source) -> GyroSeries:
    """``gyroADC[0..2]`` (deg/s, FLU) of a blackbox_decode CSV in rad/s, on its boot clock."""
    gmap = Mapping(Source("gyroADC[0]", _WIDE), Source("gyroADC[1]", _WIDE), Source("gyroADC[2]", _WIDE),
                   Source(None, 0.0), time=time_src)
    g = read_csv_log(path, gmap, 0.0, clip=True, allow_cut=True).series
    rates = np.array(g.values)[:, :3] * (math.pi / 180.0 / _WIDE)
    return GyroSeries(np.asarray(g.times_us, dtype=np.int64), rates, "FLU", "gyroADC (deg/s)")


def _first_line(path: Path, name: str, stream: LogStream | None) -> str:
    """The header line of a CSV, after any comment (``#``) and blank lines (a stream: peeked, so the parser still reads it)."""
    size = 4096
    while True:
        if stream is not None:
            head = stream.peek(size)
        else:
            try:
                with open(path, "rb") as fh:
                    head = fh.read(size)
            except OSError as exc:
                raise read_error(name, exc) from None
        at_end = len(head) < size or size > _MAX_HEAD_BYTES
        pieces = head.replace(b"\r", b"\n").split(b"\n")
        for piece in pieces if at_end else pieces[:-1]:  # the last piece may be cut
            line = piece.decode("utf-8", errors="replace")
            if line.strip() and not line.lstrip("\ufeff").lstrip().startswith("#"):
                return line
        if at_end:
            return ""
        size *= 4


_MAX_HEAD_BYTES = 4 * MAX_LINE_BYTES  # comment lines and the header are looked for in at most this many bytes
