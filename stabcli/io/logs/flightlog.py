"""What the flight-controller log readers share: presets, field mapping, clocks and quiet libraries.

The readers of :mod:`stabcli.io.logs.blackbox` (Betaflight/INAV),
:mod:`stabcli.io.logs.ulog` (PX4) and :mod:`stabcli.io.logs.dataflash`
(ArduPilot) each decode their format with a library into columns: one array
of boot-clock times in microseconds and one array per field, named as the
library names it (``rcCommand[0]``, ``roll``, ``C1``). From there on the
work is the same and lives here:

* :class:`Preset`: a topic (message) a format reads by default or on
  ``--topic NAME``, with its documented default mapping (or several, for
  firmware versions whose field names differ: the first whose fields all
  exist is used);
* :func:`fc_mapping`: the mapping of a read, a ``--map`` spec over the
  preset's; a ``time=`` item is refused (the log's own clock is used);
* :func:`map_columns`: the commands from the columns through a mapping,
  checked finite and clipped to ``[-1, 1]`` (counted, as the ROS readers do);
* :func:`usable_times`: the boot-clock times as integers, unwrapped, with
  the samples whose time is far outside the log (a corrupt record's 0 or
  ``2**64 - 1``) dropped and counted;
* :func:`build_controls`: the :class:`FcControls` result, its series starting
  at time 0 (the first sample), sorted and checked, with ``complete`` and
  ``dropped_bad_times`` in its ``extra``;
* :func:`quiet_library`: the libraries print to stdout/stderr and log
  warnings without naming the file; while they decode, their output is held
  back and at most a summary is logged, naming the file;
* the shared errors: a missing package naming its extra, a log given as a
  pipe, a topic that does not exist (with the list of those that do).

Clocks
------
Every flight controller times its records by its boot clock (microseconds
since power-on). :attr:`FcControls.start_ns` is the absolute UTC time of the
first sample when the log holds one (a GPS time or a real-time clock header),
else ``None``; ``--controls-offset creation-time`` needs it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.mapping import Mapping, Source, as_mapping, not_finite, number_text
from stabcli.io.logs.messages import clip_text, format_s, format_size, show_name
from stabcli.io.logs.padding import Extent
from stabcli.io.logs.series import MAX_ABS_TIME_S, ControlSeries, GyroSeries, clip_commands
from stabcli.types import COMMAND_NAMES

__all__ = [
    "ZERO_MAPPING",
    "FcControls",
    "Preset",
    "build_controls",
    "check_fields",
    "choose_mapping",
    "describe",
    "fc_mapping",
    "field_list",
    "map_columns",
    "missing_package",
    "needs_regular_file",
    "no_topic",
    "quiet_library",
    "report_extent",
    "split_topic",
    "usable_times",
]

log = logging.getLogger(__name__)

_NS_PER_US = 1_000
_MAX_FIELDS_SHOWN = 300  # characters of a field list in a message

ZERO_MAPPING = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))
"""All four commands constant 0: the base a ``--map`` spec overrides on a topic without a preset."""


@dataclass(frozen=True)
class Preset:
    """A topic (message) of a flight-controller log with a documented default mapping.

    Parameters
    ----------
    topic : str
        The name ``--topic`` selects it by (the message or topic name).
    mappings : tuple of Mapping
        The default mappings, tried in order: the first whose fields all
        exist in the log is used (firmware versions name fields differently).
    what : str
        A short description for messages and docs/guide.md (``"sticks"``).
    """

    topic: str
    mappings: tuple[Mapping, ...]
    what: str


@dataclass(frozen=True)
class FcControls:
    """Commands read from a flight-controller log.

    Parameters
    ----------
    series : ControlSeries
        The mapped, clipped commands; time 0 is the first sample.
    start_ns : int or None
        Absolute UTC time of the first sample in nanoseconds since the
        epoch, when the log has a clock for it; else ``None``.
    topic : str
        The topic (message) read, e.g. ``rcCommand`` or ``RCIN``.
    message_type : str
        What the records are (``"Betaflight 4.2.9 blackbox, log 2 of 3"``).
    count : int
        Number of samples read.
    time_source : str
        The clock of the times, e.g. ``"boot clock (time, us)"``.
    clipped_by_command : dict of str to int
        Number of values clipped to ``[-1, 1]``, per command.
    mapping : Mapping
        The mapping used.
    format : str
        ``"blackbox"``, ``"blackbox-csv"``, ``"ulog"``, ``"dataflash"`` or ``"edgetx"``.
    extra : dict
        Format-specific facts for the run summary (``log_index``, ...).
    gyro : GyroSeries or None, optional
        The log's rotation rates on the same time base as ``series``
        (``None`` when the log has no gyro).
    """

    series: ControlSeries
    start_ns: int | None
    topic: str
    message_type: str
    count: int
    time_source: str
    clipped_by_command: dict[str, int]
    mapping: Mapping
    format: str
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    gyro: GyroSeries | None = None

    @property
    def clipped(self) -> int:
        """Total number of command values clipped to ``[-1, 1]``."""
        return sum(self.clipped_by_command.values())


def split_topic(topic: str | None, default_topic: str | None) -> tuple[str | None, int | None]:
    """Split a ``--topic`` value into a name and a number: ``"setpoint:2"`` -> ``("setpoint", 2)``.

    ``None`` or ``default_topic`` (the ROS default, ``/cmd_vel``, which the
    CLI passes when ``--topic`` is not given) mean "the format's default".
    A bare number (``"2"``) is a number without a name. What the number
    selects is the format's business (a blackbox log in a file, a ULog
    topic instance).

    Returns
    -------
    name : str or None
    number : int or None

    Raises
    ------
    ConfigError
        If the number is beyond a million.
    """
    if topic is None or topic == default_topic or not topic.strip():
        return None, None
    text = topic.strip()
    if text.isdigit():
        return None, _topic_number(text, topic)
    name, colon, number = text.rpartition(":")
    if colon and number.strip().isdigit() and name.strip():
        return name.strip(), _topic_number(number.strip(), topic)
    return text, None


def _topic_number(text: str, topic: str) -> int:
    n = int(text)
    if n > 1_000_000:
        raise ConfigError(f"--topic {clip_text(topic)!r}: the number is too large")
    return n


def fc_mapping(spec: Mapping | str | None, base: Mapping) -> Mapping:
    """The mapping of a read: ``spec`` over ``base``; a ``time`` item is refused.

    Raises
    ------
    ConfigError
        If the spec is bad or maps ``time``.
    """
    maps = as_mapping(spec, base)
    if maps.time is not None:
        raise ConfigError(
            f"control mapping time={maps.time}: a flight-controller log is timed by its own clock "
            "(boot time); shift it with --controls-offset instead"
        )
    return maps


def choose_mapping(
    preset: Preset | None, spec: Mapping | str | None, fields: Sequence[str], where: str
) -> Mapping:
    """The mapping of a read: the preset's first default whose fields exist, overridden by ``spec``.

    Without a preset (a topic stabcli has no default for) the base is
    :data:`ZERO_MAPPING`, and a spec is required.

    Raises
    ------
    ConfigError
        If the spec is bad or maps ``time``.
    ControlLogError
        If there is no preset and no spec.
    """
    if preset is None:
        if spec is None:
            raise ControlLogError(
                f"{where} has no default mapping in stabcli; say which fields give the commands with --map "
                f"(fields: {field_list(fields)})"
            )
        return fc_mapping(spec, ZERO_MAPPING)
    have = set(fields)
    base = preset.mappings[0]
    for candidate in preset.mappings:
        if all(s.field is None or s.field in have for s in candidate.commands()):
            base = candidate
            break
    return fc_mapping(spec, base)


def check_fields(mapping: Mapping, fields: Sequence[str], where: str) -> None:
    """Raise when a mapped field is not among ``fields`` (before the data are decoded).

    Raises
    ------
    ControlLogError
        ``"<where>: no field 'x' (for roll=x; fields: ...)"``.
    """
    have = set(fields)
    for cname, src in zip(COMMAND_NAMES, mapping.commands()):
        if src.field is not None and src.field not in have:
            raise _no_field(where, cname, src, fields)


def _no_field(where: str, cname: str, src: Source, fields: Sequence[str]) -> ControlLogError:
    return ControlLogError(f"{where}: no field '{show_name(src.field or '')}' (for {cname}={src}; fields: {field_list(fields)})")


def field_list(fields: Sequence[str]) -> str:
    """Field names for a message, cut to a readable length."""
    return clip_text(", ".join(show_name(f) for f in fields), _MAX_FIELDS_SHOWN) if fields else "none"


def map_columns(
    columns: dict[str, npt.NDArray[Any]], mapping: Mapping, n: int, where: str
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """The four commands of ``n`` samples from named columns, clipped to ``[-1, 1]``.

    Parameters
    ----------
    columns : dict of str to numpy.ndarray
        Each of shape ``(n,)``, numeric.
    mapping : Mapping
    n : int
    where : str
        The file and topic, for messages.

    Returns
    -------
    values : numpy.ndarray
        Shape ``(n, 4)``, float64, within ``[-1, 1]``.
    clipped : numpy.ndarray
        Shape ``(4,)``, int64: values clipped per command.

    Raises
    ------
    ControlLogError
        If a mapped field does not exist or holds a non-finite value.
    """
    values = np.empty((n, len(COMMAND_NAMES)), dtype=np.float64)
    for j, (cname, src) in enumerate(zip(COMMAND_NAMES, mapping.commands())):
        if src.field is None:
            values[:, j] = src.scale
            continue
        col = columns.get(src.field)
        if col is None:
            raise _no_field(where, cname, src, list(columns))
        with np.errstate(all="ignore"):
            raw = np.asarray(col, dtype=np.float64)
            mapped = src.scale * (raw + src.offset) if src.offset else src.scale * raw
        bad = ~np.isfinite(mapped)
        if bad.any():
            i = int(np.argmax(bad))
            raise ControlLogError(f"{where} sample {i}: {not_finite(cname, src, float(raw[i]))}")
        values[:, j] = mapped + 0.0  # no negative zero
    return clip_commands(values, where)


_TIME_LIMIT_US = 1 << 61  # boot-clock values are clipped to +-2^61 us (73,000 years), so differences fit int64
_ROBUST_MIN_SAMPLES = 20  # samples a log needs before times far outside it are dropped


def usable_times(
    times_us: npt.NDArray[Any], columns: dict[str, npt.NDArray[Any]], where: str, *, wrap_bits: int | None = None
) -> tuple[npt.NDArray[np.int64], dict[str, npt.NDArray[Any]], int]:
    """Boot-clock sample times as int64 microseconds, unwrapped, the samples with a time far outside the log dropped.

    A corrupt record can carry any time: 0, or ``2**64 - 1`` (``-1`` as a
    signed number). Sorted first or last, it would shift the whole log by the
    boot time. A time is dropped when it is farther from the log's median
    time than the log's robust span (its 1st to 99th percentile) and it
    breaks the order of the log: it is earlier than a time before it or later
    than one after it, or it is the first or last sample and that far from
    its neighbour (a log needs :data:`_ROBUST_MIN_SAMPLES` samples for this).
    A warning names the number dropped and the first of them.

    Parameters
    ----------
    times_us : numpy.ndarray
        Shape ``(n,)``, in log order; integer or float (rounded; values
        beyond +-2**61 us, and unsigned ones beyond, are clipped rather than
        wrapped).
    columns : dict of str to numpy.ndarray
        The samples' fields, each of shape ``(n,)``: returned with the same rows dropped.
    where : str
        The file and topic, for messages.
    wrap_bits : int or None, optional
        The width of a boot clock that wraps (Betaflight's 32-bit
        microseconds wrap after 71.6 minutes): backward jumps by more than
        half its range are unwrapped.

    Returns
    -------
    times : numpy.ndarray
        Shape ``(m,)``, int64.
    columns : dict
        The columns of the kept samples.
    dropped : int
        ``n - m``.

    Raises
    ------
    ControlLogError
        If a time is not finite.
    """
    raw = np.asarray(times_us)
    if raw.dtype.kind == "f" and not np.all(np.isfinite(raw)):
        raise ControlLogError(f"{where}: a sample time is not finite")
    limit = _TIME_LIMIT_US
    if raw.dtype.kind == "f":
        t = np.round(np.clip(raw.astype(np.float64), -limit, limit)).astype(np.int64)
    elif raw.dtype.kind == "u":
        t = np.minimum(raw, np.uint64(limit)).astype(np.int64)
    else:
        t = np.clip(raw.astype(np.int64), -limit, limit)
    if wrap_bits is not None and t.shape[0] > 1:
        # A step back by more than half the clock's range is a wrap; one forward by as much is a step
        # back over a wrap (a bad time near the top of the range, and back): counted against it.
        steps = np.diff(t)
        half = (np.int64(1) << np.int64(wrap_bits)) // 2
        wraps = np.concatenate([[0], np.cumsum(steps < -half) - np.cumsum(steps > half)]).astype(np.int64)
        if wraps.any():
            log.debug("%s: the %d-bit boot clock wrapped %d times; unwrapped", where, wrap_bits, int(wraps[-1]))
            t = t + wraps * (2 * half)
    keep = _in_the_log(t)
    dropped = int(t.shape[0] - np.count_nonzero(keep))
    if not dropped:
        return t, columns, 0
    first = int(np.argmin(keep))
    log.warning("%s: %d %s dropped: a time far outside the log (the first: %s us, sample %d; the log runs "
                "from %s s to %s s of the boot clock)", where, dropped, "sample" if dropped == 1 else "samples",
                number_text(raw[first]) if raw.dtype.kind == "f" else int(raw[first]), first,
                format_s(int(t[keep].min())), format_s(int(t[keep].max())))
    return t[keep], {k: np.asarray(v)[keep] for k, v in columns.items()}, dropped


def _in_the_log(t: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
    """Which times to keep: False for those far outside the log that break its order (see :func:`usable_times`)."""
    n = int(t.shape[0])
    keep = np.ones(n, dtype=bool)
    if n < _ROBUST_MIN_SAMPLES:
        return keep
    tf = t.astype(np.float64)
    lo, mid, hi = np.percentile(tf, [1.0, 50.0, 99.0])
    span = float(hi - lo)
    far = np.abs(tf - mid) > span
    if not far.any():
        return keep
    before = np.maximum.accumulate(t)  # the latest time up to each sample
    after = np.minimum.accumulate(t[::-1])[::-1]  # the earliest time from each sample on
    disorder = np.zeros(n, dtype=bool)
    disorder[1:] |= t[1:] < before[:-1]
    disorder[:-1] |= t[:-1] > after[1:]
    disorder[0] |= float(t[1] - t[0]) > span
    disorder[-1] |= float(t[-1] - t[-2]) > span
    keep &= ~(far & disorder)
    return keep


def build_controls(
    times_us: npt.NDArray[Any],
    values: npt.NDArray[np.float64],
    clipped: npt.NDArray[np.int64],
    *,
    name: str,
    where: str,
    utc_of_boot_us: float | None,
    topic: str,
    message_type: str,
    time_source: str,
    mapping: Mapping,
    fmt: str,
    dropped: int = 0,
    complete: bool = True,
    extra: dict[str, Any] | None = None,
    gyro: GyroSeries | None = None,
) -> FcControls:
    """The result of a read: a series whose time 0 is the first sample, and its clock.

    Parameters
    ----------
    times_us : numpy.ndarray
        Shape ``(n,)``, int64 boot-clock times in microseconds, in log order
        (from :func:`usable_times` for a binary log).
    values, clipped : numpy.ndarray
        From :func:`map_columns`.
    name : str
        The path (the series' source).
    where : str
        The path and topic, for messages.
    utc_of_boot_us : float or None
        UTC time of boot-clock 0 in microseconds since the epoch, when known.
    dropped : int, optional
        Samples :func:`usable_times` dropped: ``extra["dropped_bad_times"]``.
    complete : bool, optional
        False when the log was cut short (read up to its last whole
        record): ``extra["complete"]``.
    topic, message_type, time_source, mapping, fmt, extra
        Copied into the :class:`FcControls`.
    gyro : GyroSeries or None, optional
        The gyro on the boot clock of ``times_us``: shifted by the same
        amount as the commands (its first sample may be before 0).

    Raises
    ------
    ControlLogError
        If there are no samples, or the samples span more than
        :data:`~stabcli.io.logs.series.MAX_ABS_TIME_S`.
    """
    n = int(values.shape[0])
    if n == 0:
        raise ControlLogError(f"{where}: no samples (an empty log)")
    t = np.asarray(times_us)
    t = np.asarray(np.round(t) if t.dtype.kind == "f" else t, dtype=np.int64)
    back = int(np.count_nonzero(np.diff(t) < 0)) if n > 1 else 0
    if back:
        log.warning("%s: %d %s out of time order; sorted by time", where, back, "sample" if back == 1 else "samples")
        order = np.argsort(t, kind="stable")
        t = t[order]
        values = values[order]
    start_us = int(t[0])
    rel = t - np.int64(start_us)
    span_s = int(rel[-1]) / 1e6
    if span_s > MAX_ABS_TIME_S:
        raise ControlLogError(f"{where}: samples span {span_s:.0f} s, more than {MAX_ABS_TIME_S:g} s (a corrupt clock?)")
    start_ns: int | None = None
    if utc_of_boot_us is not None:
        start_ns = round(utc_of_boot_us + start_us) * _NS_PER_US
    # rel is new, and values is the readers' own (from map_columns): handed over, not copied
    series = ControlSeries(rel, values, name, copy=False)
    log.debug("%s: read %d samples (%s, %s s long)", where, n, time_source, format_s(int(rel[-1])))
    return FcControls(
        series=series,
        start_ns=start_ns,
        topic=topic,
        message_type=message_type,
        count=n,
        time_source=time_source,
        clipped_by_command={c: int(k) for c, k in zip(COMMAND_NAMES, clipped)},
        mapping=mapping,
        format=fmt,
        extra={"complete": complete, "dropped_bad_times": dropped, **(extra or {})},
        gyro=None if gyro is None else dataclasses.replace(gyro, t_us=gyro.t_us - np.int64(start_us)),
    )


class _Held(logging.Handler):
    """Collects the records of a library's logger while it decodes."""

    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.WARNING:
            self.records.append(record)


class _Sink(io.TextIOBase):
    """Where a library's ``print`` goes while it decodes: counted, its first line kept, the rest dropped."""

    def __init__(self) -> None:
        super().__init__()
        self.lines = 0
        self.first = ""

    def write(self, text: str) -> int:
        if not self.first and text.strip():
            self.first = text.strip().split("\n", 1)[0][:_FIRST_LINE_CHARS]
        self.lines += text.count("\n")
        return len(text)


_FIRST_LINE_CHARS = 200


@contextlib.contextmanager
def _native_stderr(sink: _Sink) -> Iterator[None]:
    """File descriptor 2 pointed at a temporary file (what compiled code prints there), counted into ``sink``.

    Python's own streams are flushed first, so nothing they held back is
    caught; the descriptor is restored on exit. A process without a usable
    descriptor 2 is left as it is.
    """
    for stream in (sys.stdout, sys.stderr, sys.__stdout__, sys.__stderr__):
        with contextlib.suppress(Exception):
            if stream is not None:
                stream.flush()
    try:
        saved = os.dup(2)
    except OSError:
        yield
        return
    try:
        with tempfile.TemporaryFile() as held:
            os.dup2(held.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
                held.seek(0)
                while chunk := held.read(1 << 20):
                    if not sink.first and chunk.strip():
                        sink.first = chunk.strip().split(b"\n", 1)[0][:_FIRST_LINE_CHARS].decode(errors="replace")
                    sink.lines += chunk.count(b"\n")
    finally:
        os.close(saved)


@contextlib.contextmanager
def quiet_library(name: str, loggers: Sequence[str] = (), *, native: bool = False) -> Iterator[None]:
    """Hold back what a decoding library prints and logs; log at most one summary naming the file.

    ``print`` output to stdout and stderr is dropped (the libraries print
    progress and "skipped bad bytes" notes), and with ``native`` so is what
    compiled code writes to file descriptor 2 (pymavlink's indexer prints a
    line per bad byte); warnings of ``loggers`` are collected. One debug line
    names the file, the number of lines printed and problems noted, and the
    first of each. Everything is restored on exit.
    """
    held = _Held()
    saved: list[tuple[logging.Logger, bool]] = []
    for lname in loggers:
        lg = logging.getLogger(lname)
        saved.append((lg, lg.propagate))
        lg.addHandler(held)
        lg.propagate = False
    sink = _Sink()
    try:
        with contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink), \
                (_native_stderr(sink) if native else contextlib.nullcontext()):
            yield
    finally:
        for lg, propagate in saved:
            lg.removeHandler(held)
            lg.propagate = propagate
        if sink.lines:
            log.debug("%s: the decoder printed %d lines (first: %s)", name, sink.lines, clip_text(sink.first, 120))
        if held.records:
            first = " ".join(held.records[0].getMessage().split())
            log.debug("%s: the decoder noted %d problems (first: %s)", name, len(held.records), clip_text(first, 120))


def report_extent(name: str, extent: Extent, what: str) -> None:
    """Log what was left out of a binary log: a record cut short (a warning) or padding after the last one.

    A zero/0xFF fill is what SD cards hold after a log (info); other bytes
    there are damage or the rest of an older file (a warning).
    """
    if extent.cut:
        log.warning("%s: the file ends inside a %s (cut short?); read up to the last whole one", name, what)
    elif extent.padding and extent.filled:
        log.info("%s: %s of zero/0xFF padding after the last %s, not read", name, format_size(extent.padding), what)
    elif extent.padding:
        log.warning("%s: the last %s of the file are not %ss (padding or damage); not read",
                    name, format_size(extent.padding), what)


def missing_package(what: str, package: str, extra: str | None) -> ConfigError:
    """The error for a decoding library that is not installed, naming what to install."""
    hint = f"pip install 'stabcli[{extra}]'" if extra else f"pip install {package} (a stabcli dependency: reinstall stabcli)"
    return ConfigError(f"reading {what} needs the package {package}: {hint}")


def needs_regular_file(name: str, what: str) -> ControlLogError:
    """The error for a binary flight log given as a pipe, FIFO or device (its decoder seeks)."""
    return ControlLogError(
        f"{name}: a {what} needs a regular file (its decoder reads by seeking, and this is a pipe, FIFO or device); "
        "save it to a file first"
    )


def no_topic(where: str, topic: str, topics: Sequence[str]) -> ControlLogError:
    """The error for a topic (message) the log does not hold, listing those it does."""
    shown = clip_text(", ".join(show_name(t) for t in topics), _MAX_FIELDS_SHOWN) if topics else "none"
    return ControlLogError(f"{where}: no topic '{show_name(topic)}' (topics: {shown})")


_DESCRIBE_LIMIT = 160
_SPACES = re.compile(r"\s+")


def describe(exc: BaseException) -> str:
    """A library exception as a short single printable line."""
    text = _SPACES.sub(" ", str(exc)).strip()
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    kind = type(exc).__name__
    return clip_text(f"{kind}: {text}" if text else kind, _DESCRIBE_LIMIT)
