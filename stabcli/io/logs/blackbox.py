"""Control commands from Betaflight and INAV blackbox logs: the binary ``.bbl``/``.bfl``/``.txt`` and ``blackbox_decode`` CSV.

A blackbox log records, at hundreds of hertz, the main frame fields
``loopIteration, time, axisP[0..2], ..., rcCommand[0..3], setpoint[0..3],
gyroADC[0..2], ...``. The binary form is decoded with ``orangebox`` (an
optional package: ``pip install 'stabcli[blackbox]'``; GPL-3.0, so not in
the default install); the CSV that ``blackbox_decode`` writes (header
``loopIteration, time (us), axisP[0], ...``) is read with stabcli's own CSV
parser (:mod:`stabcli.io.logs.csvlog`) and needs nothing.

Topics and default mappings
---------------------------
``--topic`` picks what the commands are taken from (the field names are
orangebox's and ``blackbox_decode``'s):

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
  altitude   ``(rcCommand[3]-1500)/500``     throttle around mid-stick, + climbs
  =========  ==============================  =====================================

* ``setpoint``, the rate setpoints of the PID loop in deg/s (and throttle
  ``0..1000`` in ``setpoint[3]``), normalised by a full-scale rate of
  :data:`FULL_SCALE_DEG_S` = 670 deg/s, Betaflight's default maximum rate
  (4.3's "Actual" rates; 4.2's default rc_rate 1.0 / super rate 0.7 give
  667 deg/s), so on default rates full stick is about +-1 as for
  ``rcCommand``: ``roll=setpoint[0]/670, pitch=setpoint[1]/670,
  yaw=-setpoint[2]/670, altitude=(setpoint[3]-500)/500``.

A binary file may hold several logs (one per arming). ``--topic N`` (or
``rcCommand:N``, ``setpoint:N``) reads the N-th, from 1; a file with several
logs and no number is refused with the list of its logs, since the commands
of the wrong flight would silently spoil the result.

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
frame (an SD card's unused space) is not given to orangebox, and where the
frames stop being valid (no valid frame in 256 kB: random bytes, an older
file's leftovers) the rest of the log is taken as padding, with a warning;
``padding_bytes`` counts what was not read as frames.
"""

from __future__ import annotations

import array
import contextlib
import dataclasses
import logging
import math
import mmap
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from stabcli.errors import ControlLogError, StabcliError
from stabcli.io.logs.csvlog import MAX_LINE_BYTES, read_csv_log
from stabcli.io.logs.flightlog import (
    FcControls,
    Preset,
    build_controls,
    check_fields,
    choose_mapping,
    describe,
    map_columns,
    missing_package,
    needs_regular_file,
    no_topic,
    quiet_library,
    split_topic,
    usable_times,
)
from stabcli.io.logs.mapping import Mapping, Source, parse_mapping
from stabcli.io.logs.messages import format_s, format_size, read_error
from stabcli.io.logs.padding import fill_start, noise_start, records_copy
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
                  default_topic: str | None = None) -> FcControls:
    """Read control commands from a binary blackbox log (``.bbl``, ``.bfl``, ``.txt``).

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        ``rcCommand`` (default), ``setpoint``, optionally ``:N`` for the N-th
        log of the file, or ``N`` alone.
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the topic's default mapping.
    default_topic : str or None, optional
        A topic value that means "the default" (the CLI's ROS default).

    Returns
    -------
    FcControls

    Raises
    ------
    ControlLogError
        If the file cannot be read, is not a blackbox log, holds several
        logs and none was chosen, has no frames, lacks a mapped field or
        holds a non-finite value. The message starts with the path.
    ConfigError
        If ``orangebox`` is not installed or the mapping spec is bad.
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    preset = _preset(tname, name)
    if number is not None and number < 1:
        raise ControlLogError(f"{name}: log numbers start at 1 (--topic {preset.topic}:1 is the first log)")
    try:
        from orangebox import Parser
        from orangebox.reader import Reader
    except ImportError as exc:
        raise missing_package("Betaflight/INAV blackbox logs", "orangebox", "blackbox") from exc
    _check_head(path, name)
    try:
        size = os.path.getsize(name)
        with open(name, "rb") as fh:
            fill = fill_start(fh, size)
            noise = noise_start(fh, fill)
        # The last frame may end in zero bytes: keep a frame's worth of the fill.
        keep = min(size, fill + _MAX_FRAME_BYTES) if noise == fill else noise
        copy = size - keep >= _COPY_FROM
        with (records_copy(name, keep) if copy else contextlib.nullcontext(name)) as source, \
                quiet_library(name, ("orangebox",)):
            reader = Reader(source, None)
            count = int(reader.log_count)
            if count == 0:  # pragma: no cover - the magic check above finds at least one
                raise ControlLogError(f"{name}: not a blackbox log (no 'H Product:Blackbox' header)")
            index = _log_index(reader, number, count, name, preset, keep)
            reader.set_log_index(index)
            last = index == count
            n_bytes = len(reader)
            end = n_bytes - (0 if copy or not last else size - keep)  # the frames, before a fill
            tail = (size - keep if copy else 0) if last else 0  # the fill bytes not in the frames read
            facts: dict[str, Any] = {"fill": size - fill if last else 0, "total": n_bytes + tail,
                                     "noisy": last and noise < fill}
            if _FAST_BOUNDS and all(hasattr(reader, a) for a in _READER_STATE):
                parser = Parser(reader)  # reads the log the reader stands at
                return _decode(parser, _Bounds(reader, end), index, count, name, preset, mapping, **facts)
            with open(source, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mapped, \
                    memoryview(mapped) as whole:
                start = _frame_start(reader, index, count, len(mapped))
                with whole[start:start + n_bytes] as data:
                    guard = _Guard(reader, data, end)
                    return _decode(Parser(guard), guard, index, count, name, preset, mapping, **facts)
    except StabcliError:
        raise
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this blackbox log") from exc
    except OSError as exc:
        raise read_error(name, exc) from exc
    except Exception as exc:  # orangebox raises many kinds on damaged headers
        raise ControlLogError(f"{name}: corrupt blackbox log ({describe(exc)})") from exc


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


def _log_index(reader: Any, number: int | None, count: int, name: str, preset: Preset, size: int) -> int:
    if number is not None:
        if number > count:
            raise ControlLogError(f"{name}: has {_logs(count)}; there is no log {number} ({_log_list(reader, count, size)})")
        return number
    if count == 1:
        return 1
    raise ControlLogError(
        f"{name}: holds {count} logs ({_log_list(reader, count, size)}); choose one with --topic N or "
        f"--topic {preset.topic}:N (N from 1 to {count})"
    )


def _logs(count: int) -> str:
    return "1 log" if count == 1 else f"{count} logs"


def _log_list(reader: Any, count: int, size: int) -> str:
    """``1: 25 kB, started 2022-02-05 21:40:10 UTC; 2: ...`` from each log's headers (no frame decoded)."""
    pointers = list(reader.log_pointers)
    items = []
    for i in range(1, count + 1):
        end = pointers[i] if i < count else size
        text = f"{i}: {format_size(max(0, end - pointers[i - 1]))}"
        try:
            reader.set_log_index(i)
            start = _start_datetime(reader.headers.get("Log start datetime"))
        except Exception:
            start = None
        if start is not None:
            text += f", started {datetime.fromtimestamp(start / 1e6, UTC):%Y-%m-%d %H:%M:%S} UTC"
        items.append(text)
        if len(items) >= _LOGS_SHOWN and count > _LOGS_SHOWN:
            items.append(f"and {count - _LOGS_SHOWN} more")
            break
    return "; ".join(items)


_LOGS_SHOWN = 12


class _Guard:
    """The bytes of one blackbox log as orangebox's parser reads them: they end at :attr:`limit`.

    orangebox reads a log byte by byte and, where bytes are not frames,
    retries one byte further on (seeking back): seconds per megabyte of
    padding, and random bytes decode now and then to a frame of nonsense.
    :func:`_decode` moves the limit on as frames prove valid, to at most
    :data:`_STRETCH` bytes past the last valid frame, so a stretch without
    one ends the log. :attr:`seeks` counts the parser's retries. The bytes
    are those orangebox's reader holds (the log's frames, after its headers),
    read from a map of the file (only the pages parsed are loaded);
    everything else is asked of that reader.

    Parameters
    ----------
    reader : orangebox.reader.Reader
        Standing at the chosen log.
    data : memoryview
        The log's frame bytes (of a map of the file).
    end : int
        How many frame bytes there are (before a zero/0xFF fill).
    """

    __slots__ = ("_data", "_reader", "end", "limit", "pos", "seeks")

    def __init__(self, reader: Any, data: memoryview, end: int) -> None:
        self._reader = reader
        self._data = data
        self.pos = 0
        self.end = end
        self.limit = min(end, _STRETCH)
        self.seeks = 0

    def __iter__(self) -> _Guard:
        return self

    def __next__(self) -> int | None:
        pos = self.pos
        if pos >= self.limit:
            return None  # what orangebox's reader returns at the end of its bytes
        self.pos = pos + 1
        return self._data[pos]

    def seek(self, n: int) -> None:
        self.seeks += 1
        self.pos = n

    def tell(self) -> int:
        return self.pos

    def value(self) -> int:
        if self.pos >= self.end:
            raise IndexError("no byte after the last frame")  # as orangebox's reader at its end
        return self._data[self.pos]

    def has_subsequent(self, data: bytes) -> bool:
        return self._data[self.pos:self.pos + len(data)] == data

    def __len__(self) -> int:
        return self.end

    def __getattr__(self, name: str) -> Any:
        return getattr(self._reader, name)


class _Bounds:
    """orangebox's reader itself, its end moved: what :class:`_Guard` does, without a call per byte.

    orangebox's reader (every release: 0.4 and 0.5) keeps the position of
    its next byte and the number of its bytes in ``_frame_data_ptr`` and
    ``_frame_data_len`` and stops where they meet: :attr:`limit` sets the
    latter. Its ``seek`` is wrapped to count the parser's retries. Used when
    the reader has those attributes (else :class:`_Guard` is).
    """

    def __init__(self, reader: Any, end: int) -> None:
        self._reader = reader
        self.end = end
        self.seeks = 0
        seek = reader.seek

        def counted(n: int) -> None:
            self.seeks += 1
            seek(n)

        reader.seek = counted
        self.limit = min(end, _STRETCH)

    @property
    def limit(self) -> int:
        return int(self._reader._frame_data_len)

    @limit.setter
    def limit(self, n: int) -> None:
        self._reader._frame_data_len = n

    @property
    def pos(self) -> int:
        return int(self._reader._frame_data_ptr)


_READER_STATE = ("_frame_data_len", "_frame_data_ptr")
_FAST_BOUNDS = True  # False: always _Guard (tests check that it reads the same)


def _frame_start(reader: Any, index: int, count: int, size: int) -> int:
    """Offset of log ``index``'s first frame byte: ``len(reader)`` bytes before the next log (or the file's end)."""
    end = int(reader.log_pointers[index]) if index < count else size
    return end - len(reader)


_END_OF_LOG = b"End of log\x00"  # after the end event's type byte
_STRETCH = 256 << 10  # bytes without a valid frame after which the rest of a log is padding
_MAX_FRAME_BYTES = 256  # orangebox's MAX_FRAME_SIZE
_COPY_FROM = 64 << 10  # a zero/0xFF fill at least this long is left out of the copy orangebox reads
_MAX_STEP_US = 10_000_000  # frames further apart than this (orangebox's MAX_TIME_JUMP) do not follow each other
_RESYNC_FRAMES = 8  # frames in a row, no byte skipped between them, that are valid again after skipped bytes
_WRAP = 1 << 32


def _decode(parser: Any, guard: _Guard | _Bounds, index: int, count: int, name: str, preset: Preset,
            spec: Mapping | str | None, *, fill: int, total: int, noisy: bool) -> FcControls:
    """Decode the chosen log's frames and map them.

    ``fill`` is the length of the zero/0xFF run that ends the file (for the
    last log), ``total`` the number of bytes of the log's frames in the file
    (the padding included), ``noisy`` true when random bytes were left out
    before the fill: what is after the end marker or the last valid frame is
    ``padding_bytes``.

    A frame is *valid* when it continues the stream of the last valid one
    (the parser skipped no byte since, and its time is not before it or more
    than 10 s after it), or when it is the :data:`_RESYNC_FRAMES`-th frame
    in a row so parsed since the parser last skipped bytes (damage inside a
    log: the frames after it count again). Random bytes decode to a frame
    now and then, but hardly ever to two in a row: orangebox keeps a frame
    only if the byte after it starts one. The frames after the last valid
    one are dropped when the log ends without its end marker.
    """
    fields = [str(f) for f in parser.field_names]
    where = f"{name}: log {index}" if count > 1 else name
    maps = choose_mapping(preset, spec, fields, f"{where}: topic '{preset.topic}'")
    if _TIME_FIELD not in fields:
        raise ControlLogError(f"{where}: no field 'time' in the main frames (fields: {', '.join(fields[:40])})")
    check_fields(maps, fields, f"{where}: topic '{preset.topic}'")
    wanted = [s.field for s in maps.commands() if s.field is not None]
    cols = [_TIME_FIELD, *dict.fromkeys(wanted)]
    idx = [fields.index(c) for c in cols]
    k_time = fields.index(_TIME_FIELD)
    data: list[array.array[float]] = [array.array("d") for _ in cols]
    cut: str | None = None
    good = 0  # frames up to the last valid one
    good_pos = 0
    good_seeks = 0
    frames = parser.frames()
    good_time = math.nan  # NaN: no valid frame yet (every comparison with it is false)
    prev_time = math.nan
    run = 0  # frames since the parser last skipped bytes, each following the one before
    run_seeks = 0
    end = guard.end
    try:
        for frame in frames:
            row = frame.data
            for store, k in zip(data, idx):
                v = row[k]
                store.append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan)
            t = row[k_time]
            if not isinstance(t, (int, float)):
                run = 0
                continue
            t = float(t)
            if guard.seeks != run_seeks:
                run, run_seeks = 0, guard.seeks
            run = run + 1 if run == 0 or not (t - prev_time) % _WRAP > _MAX_STEP_US else 1
            prev_time = t
            if run >= _RESYNC_FRAMES or (guard.seeks == good_seeks and not (t - good_time) % _WRAP > _MAX_STEP_US):
                good = len(data[0])
                good_pos = guard.pos
                good_seeks = guard.seeks
                good_time = t
                guard.limit = good_pos + _STRETCH if good_pos + _STRETCH < end else end
    except (RuntimeError, TypeError, ValueError, IndexError, KeyError) as exc:
        # orangebox raises when the bytes end inside a frame or before the
        # end marker: a log cut short. The frames before it are good.
        cut = describe(exc)
    n_read = min(len(d) for d in data)  # the last frame may be half-read
    n = good if cut is not None else n_read
    data = [d[:n] for d in data]
    stopped = guard.limit < guard.end and guard.pos >= guard.limit
    if cut is None:  # after the end marker
        padding = max(0, total - guard.pos - len(_END_OF_LOG))
        if padding:
            log.info("%s: %s after the end marker, not read", where, format_size(padding))
    elif n < n_read or stopped or noisy or total - good_pos - fill > _MAX_FRAME_BYTES:
        padding = total - good_pos  # more than a cut frame, and not a fill
        log.warning("%s: after frame %d, the last %s of the log are not valid frames (padding or damage); "
                    "not read", where, n, format_size(padding))
    else:
        padding = fill
        if fill:
            log.info("%s: %s of zero/0xFF padding after the last frame, not read", where, format_size(fill))
    if n == 0:
        raise ControlLogError(f"{where}: no frames (the log is empty or cut short before its first frame)")
    columns = {c: np.frombuffer(d, dtype=np.float64) for c, d in zip(cols, data)}
    headers = parser.headers
    firmware = str(headers.get("Firmware revision", "") or "").strip()
    if not np.all(np.isfinite(columns[_TIME_FIELD])):
        raise ControlLogError(f"{where}: a frame has no time")
    topic_where = f"{where}: topic '{preset.topic}'"
    times, columns, dropped = usable_times(columns[_TIME_FIELD], columns, topic_where, wrap_bits=32)
    values, clipped = map_columns(columns, maps, int(times.shape[0]), topic_where)
    start = _start_datetime(headers.get("Log start datetime"))
    utc_of_boot_us = None if start is None else start - float(times[0])
    if cut is not None:
        log.warning("%s: the log ends without its end marker (cut short?); read %d frames, %s s",
                    where, n, format_s(int(times.max() - times.min())))
    source = "boot clock (time, us)" + ("; UTC from the 'Log start datetime' header" if start is not None else "")
    return build_controls(
        times, values, clipped, name=name, where=topic_where,
        utc_of_boot_us=utc_of_boot_us, topic=preset.topic,
        message_type=f"{firmware or 'blackbox'} blackbox main frames, log {index} of {count}",
        time_source=source, mapping=maps, fmt="blackbox", dropped=dropped, complete=cut is None,
        extra={"log_index": index, "log_count": count, "padding_bytes": padding},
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
    timed = dataclasses.replace(maps, time=Source(time_col, _TIME_COLUMNS[time_col]))
    csv_log = read_csv_log(path, timed, 0.0, clip=True, stream=stream, allow_cut=True)
    series = csv_log.series
    clipped = np.array([csv_log.clipped_by_command[c] for c in COMMAND_NAMES], dtype=np.int64)
    return build_controls(
        series.times_us, np.array(series.values), clipped, name=name, where=f"{name}: topic '{preset.topic}'",
        utc_of_boot_us=None, topic=preset.topic, message_type="blackbox_decode CSV",
        time_source=f"boot clock (column '{time_col}')", mapping=maps, fmt="blackbox-csv",
        complete=csv_log.complete, extra={"padding_bytes": 0},
    )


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
