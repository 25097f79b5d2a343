"""Control commands from the telemetry log of an EdgeTX or OpenTX radio (its SD card's ``LOGS/*.csv``).

The radio logs, several times a second, a ``Date`` and ``Time`` column (its own
real-time clock, local time), telemetry, the stick positions (``Rud``,
``Ele``, ``Thr``, ``Ail``, -1024..1024) and the channels it sends
(``CH1(us)``..``CH32(us)``; EdgeTX's +-100 % is 988-2012 us, hence the
divisor 512). The stick columns name the radio's physical sticks, which the
stick mode and the mixer route to any channel (in the shared test log the
``Ele`` stick drives the throttle channel), so the default mapping takes what
the flight controller receives: the channels in AETR order, Betaflight's and
INAV's default (``map AETR1234``), with Betaflight's signs (a high pulse is
right, forward, right, up):

=========  ============================  ===============================
command    source                        why
=========  ============================  ===============================
roll       ``(CH1(us)-1500)/512``         aileron, high is right
pitch      ``(CH2(us)-1500)/512``         elevator, high is forward
yaw        ``(CH4(us)-1500)/512``         rudder, high is right
altitude   ``(CH3(us)-1500)/512``         throttle around mid-stick
=========  ============================  ===============================

``--map`` takes any column (``roll=Ail/1024``). Times are the radio's clock
from the first row; it is local time in an unknown zone, so the log has no
absolute start (``start_ns`` is ``None``).
"""

from __future__ import annotations

import array
import csv
import io
import math
from datetime import datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt

from stabcli.errors import ControlLogError
from stabcli.io.logs.csvlog import MAX_LINE_BYTES
from stabcli.io.logs.flightlog import (
    FcControls,
    Preset,
    build_controls,
    check_fields,
    choose_mapping,
    map_columns,
    split_topic,
)
from stabcli.io.logs.mapping import Mapping, Source, parse_mapping
from stabcli.io.logs.messages import clip_text, read_error
from stabcli.io.logs.stream import Readable

__all__ = ["PRESET", "is_edgetx_header", "read_edgetx"]

_BASE = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))

PRESET = Preset("channels", (parse_mapping(
    "roll=(CH1(us)-1500)/512,pitch=(CH2(us)-1500)/512,yaw=(CH4(us)-1500)/512,altitude=(CH3(us)-1500)/512",
    base=_BASE),), "radio channels, AETR")
"""The default mapping (table in the module docstring)."""

_MAX_BYTES = 256 << 20  # a radio log is kilobytes to a few megabytes


def is_edgetx_header(line: str) -> bool:
    """True for the header of an EdgeTX/OpenTX log: ``Date,Time,...`` with stick or channel columns."""
    names = [c.strip() for c in line.lstrip("\ufeff").split(",")]
    return names[:2] == ["Date", "Time"] and ("CH1(us)" in names or "Ail" in names)


def read_edgetx(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
                default_topic: str | None = None, stream: Readable | None = None) -> FcControls:
    """Read control commands from an EdgeTX/OpenTX radio log.

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        Must be empty (or ``default_topic``): a radio log has one table.
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the channel mapping.
    default_topic : str or None, optional
        A topic value that means "the default".
    stream : Readable or None, optional
        The log already open (a pipe).

    Returns
    -------
    FcControls

    Raises
    ------
    ControlLogError
        If the file cannot be read, a row has an unreadable date/time or
        number, times go backwards, or a mapped column is missing. The
        message starts with the path (and the line).
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    if tname is not None or number is not None:
        raise ControlLogError(f"{name}: an EdgeTX/OpenTX log has one table; give no --topic (got {topic!r})")
    try:
        if stream is not None:
            data = stream.read(_MAX_BYTES + 1)
        else:
            with open(path, "rb") as fh:
                data = fh.read(_MAX_BYTES + 1)
    except OSError as exc:
        raise read_error(name, exc) from None
    if len(data) > _MAX_BYTES:
        raise ControlLogError(f"{name}: larger than {_MAX_BYTES >> 20} MiB, not a radio log")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ControlLogError(f"{name}: not valid UTF-8 text") from None
    rows = csv.reader(io.StringIO(text, newline=""))
    try:
        header = [h.strip() for h in next(rows)]
    except StopIteration:
        raise ControlLogError(f"{name}: empty file (no header)") from None
    except csv.Error as exc:
        raise ControlLogError(f"{name} line 1: malformed CSV ({exc})") from None
    where = name
    maps = choose_mapping(PRESET, mapping, header[2:], where)
    check_fields(maps, header, where)
    wanted = list(dict.fromkeys(s.field for s in maps.commands() if s.field is not None))
    cols = {f: header.index(f) for f in wanted}
    store: dict[str, array.array[float]] = {f: array.array("d") for f in wanted}
    times: array.array[int] = array.array("q")
    try:
        for row in rows:
            line = rows.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise ControlLogError(f"{name} line {line}: expected {len(header)} fields, found {len(row)}")
            if any(len(c) > MAX_LINE_BYTES for c in row):  # pragma: no cover - the csv module limits fields
                raise ControlLogError(f"{name} line {line}: field too long")
            times.append(_time_us(row[0], row[1], name, line))
            for f, k in cols.items():
                store[f].append(_number(row[k], f, name, line))
    except csv.Error as exc:
        raise ControlLogError(f"{name} line {rows.line_num}: malformed CSV ({exc})") from None
    n = len(times)
    if n == 0:
        raise ControlLogError(f"{name}: no data rows")
    t = np.frombuffer(times, dtype=np.int64)
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        raise ControlLogError(f"{name}: row {int(back[0]) + 2}: time goes backwards (the radio's clock was set?)")
    columns: dict[str, npt.NDArray[np.float64]] = {f: np.frombuffer(a, dtype=np.float64) for f, a in store.items()}
    values, clipped = map_columns(columns, maps, n, where)
    return build_controls(
        t, values, clipped, name=name, where=where, utc_of_boot_us=None, topic="channels",
        message_type="EdgeTX/OpenTX radio log", time_source="radio clock (Date, Time; local time, zone unknown)",
        mapping=maps, fmt="edgetx",
    )


def _time_us(date: str, clock: str, name: str, line: int) -> int:
    try:
        when = datetime.fromisoformat(f"{date.strip()}T{clock.strip()}")
    except ValueError:
        raise ControlLogError(
            f"{name} line {line}: date/time {clip_text(date.strip())!r} {clip_text(clock.strip())!r} is not "
            "YYYY-MM-DD HH:MM:SS.fff"
        ) from None
    # the radio's local clock, read as if UTC: only differences are used
    return round((when - datetime(1970, 1, 1)).total_seconds() * 1e6)


def _number(text: str, column: str, name: str, line: int) -> float:
    s = text.strip()
    try:
        v = float(s)
    except ValueError:
        v = math.nan
    if not math.isfinite(v) or not s.isascii():
        raise ControlLogError(f"{name} line {line}: column '{column}' is not a number: {clip_text(s)!r}")
    return v
