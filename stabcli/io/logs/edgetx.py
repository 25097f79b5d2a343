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

The rows are streamed; comment lines before the header are skipped; a last
row cut short is left out (``complete`` false in the result); a file larger
than :data:`MAX_BYTES` is refused from its size.
"""

from __future__ import annotations

import array
import csv
import logging
import math
import os
from datetime import datetime
from pathlib import Path

import numpy as np
import numpy.typing as npt

from stabcli.errors import ControlLogError
from stabcli.io.logs.csvlog import Lines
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
from stabcli.io.logs.messages import clip_text, format_size, read_error, show_name
from stabcli.io.logs.padding import fill_start
from stabcli.io.logs.stream import Readable

__all__ = ["MAX_BYTES", "PRESET", "is_edgetx_header", "read_edgetx"]

log = logging.getLogger(__name__)

_BASE = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))

PRESET = Preset("channels", (parse_mapping(
    "roll=(CH1(us)-1500)/512,pitch=(CH2(us)-1500)/512,yaw=(CH4(us)-1500)/512,altitude=(CH3(us)-1500)/512",
    base=_BASE),), "radio channels, AETR")
"""The default mapping (table in the module docstring)."""

MAX_BYTES = 128 << 20
"""Largest radio log read, in bytes (a 10 Hz log of 300-byte rows grows 10 MB an hour)."""


def is_edgetx_header(line: str) -> bool:
    """True for the header of an EdgeTX/OpenTX log: ``Date,Time,...`` with stick or channel columns."""
    names = [c.strip() for c in line.lstrip("\ufeff").split(",")]
    return names[:2] == ["Date", "Time"] and ("CH1(us)" in names or "Ail" in names)


class _Capped:
    """A stream read up to ``limit`` bytes; reading beyond them is refused (a file too large for a radio log)."""

    def __init__(self, fh: Readable, limit: int, name: str, refuse: bool) -> None:
        self._fh = fh
        self._left = limit
        self._name = name
        self._refuse = refuse

    def read(self, n: int = -1, /) -> bytes:
        if self._left <= 0:
            if self._refuse and self._fh.read(1):
                raise _too_large(self._name, None)
            return b""
        data = self._fh.read(self._left if n < 0 else min(n, self._left))
        self._left -= len(data)
        return data


def _too_large(name: str, size: int | None) -> ControlLogError:
    what = f"{format_size(size)}, " if size is not None else ""
    return ControlLogError(f"{name}: {what}larger than {MAX_BYTES >> 20} MiB, not a radio log")


def read_edgetx(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
                default_topic: str | None = None, stream: Readable | None = None) -> FcControls:
    """Read control commands from an EdgeTX/OpenTX radio log.

    The rows are read one at a time (memory grows with the few columns
    kept, not with the file). Comment (``#``) and blank lines before the
    header are skipped. A file larger than :data:`MAX_BYTES` (not counting a
    trailing zero/0xFF fill, which is not read) is refused from its size,
    before it is read; a stream, once it has given that many bytes. A last
    line without its line end is a log cut short: ``extra["complete"]`` is
    False, and the line is left out with a warning unless it has all its
    fields and the cut can only be inside its last one, which is not read.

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
        If the file cannot be read, is too large, a row has an unreadable
        date/time or number, times go backwards, or a mapped column is
        missing. The message starts with the path (and the line).
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    if tname is not None or number is not None:
        raise ControlLogError(f"{name}: an EdgeTX/OpenTX log has one table; give no --topic (got {topic!r})")
    try:
        if stream is not None:
            return _read(_Capped(stream, MAX_BYTES, name, refuse=True), name, mapping, 0)
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            end = fill_start(fh, size)
            if end > MAX_BYTES:
                raise _too_large(name, end)
            fh.seek(0)
            return _read(_Capped(fh, end, name, refuse=False), name, mapping, size - end)
    except OSError as exc:
        raise read_error(name, exc) from None


def _read(fh: Readable, name: str, mapping: Mapping | str | None, fill: int) -> FcControls:
    """Parse the rows of an open radio log (``fill``: bytes of zero/0xFF padding left unread after them)."""
    lines = Lines(fh, name)
    first = ""
    for line in lines:
        if line.strip() and not line.lstrip().startswith("#"):
            first = line
            break
    else:
        raise ControlLogError(f"{name}: empty file (no header)")
    try:
        header = [h.strip() for h in next(csv.reader([first]))]
    except csv.Error as exc:
        raise ControlLogError(f"{name} line {lines.line_no}: malformed CSV ({exc})") from None
    where = name
    maps = choose_mapping(PRESET, mapping, header[2:], where)
    check_fields(maps, header, where)
    wanted = list(dict.fromkeys(s.field for s in maps.commands() if s.field is not None))
    cols = {f: header.index(f) for f in wanted}
    store: dict[str, array.array[float]] = {f: array.array("d") for f in wanted}
    times: array.array[int] = array.array("q")
    rows = csv.reader(lines)
    used = {0, 1, *cols.values()}  # the columns read (Date and Time, the mapped ones)
    cut: str | None = None  # a last line cut short, left out: why
    bare = False  # a last line without its line end, read
    prev_us = 0
    try:
        for row in rows:
            line_no = lines.line_no
            if not row or all(not c.strip() for c in row):
                continue
            try:
                if len(row) != len(header):
                    raise ControlLogError(f"{name} line {line_no}: expected {len(header)} fields, found {len(row)}")
                t_us = _time_us(row[0], row[1], name, line_no)
                got = [_number(row[k], f, name, line_no) for f, k in cols.items()]
                if times and t_us < prev_us:
                    raise ControlLogError(f"{name} line {line_no}: time goes backwards (the radio's clock was set?)")
                if not lines.terminated and len(header) - 1 in used:  # the cut may be inside that last value
                    raise ControlLogError(f"{name} line {line_no}: no line end, and its last field "
                                          f"'{show_name(header[-1])}' is read: it may be cut")
            except ControlLogError as exc:
                if lines.terminated:
                    raise
                cut = str(exc)  # the last line, without its line end: the log was cut inside it
                break
            bare = not lines.terminated
            times.append(t_us)
            prev_us = t_us
            for f, v in zip(cols, got):
                store[f].append(v)
    except csv.Error as exc:
        raise ControlLogError(f"{name} line {lines.line_no}: malformed CSV ({exc})") from None
    n = len(times)
    if cut is not None:
        log.warning("%s: the last line is cut short (%s); read up to the line before", name,
                    cut.removeprefix(f"{name} "))
    elif bare:
        log.warning("%s: the last line has no line end (cut short?); the fields read are before its last, so "
                    "it is read", name)
    if fill:
        log.info("%s: %s of zero/0xFF padding after the last line, not read", name, format_size(fill))
    if n == 0:
        raise ControlLogError(f"{name}: no data rows" + (" (the only one is cut short)" if cut else ""))
    t = np.frombuffer(times, dtype=np.int64)
    columns: dict[str, npt.NDArray[np.float64]] = {f: np.frombuffer(a, dtype=np.float64) for f, a in store.items()}
    values, clipped = map_columns(columns, maps, n, where)
    del columns, store  # only the mapped commands are kept from here on
    return build_controls(
        t, values, clipped, name=name, where=where, utc_of_boot_us=None, topic="channels",
        message_type="EdgeTX/OpenTX radio log", time_source="radio clock (Date, Time; local time, zone unknown)",
        mapping=maps, fmt="edgetx", complete=cut is None and not bare, extra={"padding_bytes": fill},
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
