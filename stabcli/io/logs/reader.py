"""Read a control log of any supported format: tell the format, then call its reader.

:func:`detect_format` tells the formats apart by the file's first bytes (the
MCAP, ROS 1 bag, ULog, dataflash and blackbox magic; a ``blackbox_decode``
CSV header), then by its suffix and, for a directory, a ``metadata.yaml`` in
it. :func:`read_controls`, what ``stabcli`` calls for ``--controls``, reads
any of them and applies the time offset:

* CSV (:mod:`stabcli.io.logs.csvlog`): without a mapping the strict
  :func:`~stabcli.io.logs.csvlog.read_controls_csv` (a command outside
  ``[-1, 1]`` is an error); with a mapping spec the columns it names, with
  commands outside ``[-1, 1]`` clipped. The offset is added to the time
  column, which is already video time.
* MCAP, ROS 1 bag, ROS 2 bag (:mod:`stabcli.io.logs.ros`), through
  :func:`read_ros_controls`: video time = time since the first message +
  offset.
* Flight-controller logs: Betaflight/INAV blackbox, binary or
  ``blackbox_decode`` CSV (:mod:`stabcli.io.logs.blackbox`), PX4 ULog
  (:mod:`stabcli.io.logs.ulog`) and ArduPilot dataflash
  (:mod:`stabcli.io.logs.dataflash`), and the radio's own log, EdgeTX/OpenTX
  (:mod:`stabcli.io.logs.edgetx`): video time = time since the first
  sample + offset; ``--topic`` picks the topic (message) and, where a format
  has several, the default is the sticks.

It returns the :class:`~stabcli.io.logs.series.ControlSeries` and a dict
describing the read for the run summary.

A log that is not a regular file (a FIFO, a pipe, ``/dev/stdin`` piped into)
is opened once: its first bytes tell the format (:class:`~stabcli.io.logs.stream.LogStream`
keeps them for the parser) and it is read front to back. CSV (a
``blackbox_decode`` CSV too) and MCAP can be read so; a ROS bag and the
binary flight-controller logs need seeking and are refused with a message
that says so.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.blackbox import BLACKBOX_MAGIC, is_blackbox_csv_header, read_blackbox, read_blackbox_csv
from stabcli.io.logs.csvlog import read_csv_log
from stabcli.io.logs.dataflash import DATAFLASH_MAGIC, is_text_dataflash, read_dataflash
from stabcli.io.logs.edgetx import is_edgetx_header, read_edgetx
from stabcli.io.logs.flightlog import FcControls
from stabcli.io.logs.flightlog import needs_regular_file as fc_needs_regular_file
from stabcli.io.logs.mapping import CSV_MAPPING, Mapping, parse_mapping
from stabcli.io.logs.mcaplog import MCAP_MAGIC
from stabcli.io.logs.messages import read_error
from stabcli.io.logs.ros import DEFAULT_TOPIC, needs_regular_file, read_ros_log, ros_mapping
from stabcli.io.logs.rosbag import BAG1_MAGIC
from stabcli.io.logs.roscollect import RosControls
from stabcli.io.logs.series import ControlSeries, GyroSeries, offset_to_us
from stabcli.io.logs.sticks import on_the_ground_still
from stabcli.io.logs.stream import LogStream, is_stream
from stabcli.io.logs.ulog import ULOG_MAGIC, read_ulog

__all__ = ["FC_FORMATS", "LogFormat", "detect_format", "read_controls", "read_controls_and_gyro", "read_fc_controls",
           "read_ros_controls"]

LogFormat = Literal["csv", "mcap", "rosbag1", "rosbag2", "blackbox", "blackbox-csv", "ulog", "dataflash", "edgetx"]
"""The kinds of control log :func:`detect_format` tells apart."""

FC_FORMATS: tuple[LogFormat, ...] = ("blackbox", "blackbox-csv", "ulog", "dataflash", "edgetx")
"""The flight-controller (and radio) log formats."""

_SQLITE_MAGIC = b"SQLite format 3\x00"  # a ROS 2 bag's .db3 file
_HEAD_BYTES = 4096  # enough for the magic of every format and a blackbox_decode CSV header
_MAX_HEADER_PEEK = 1 << 20  # a stream's CSV header line is looked for in at most this many bytes
_FC_WHAT = {"blackbox": "Betaflight/INAV blackbox log", "ulog": "ULog file", "dataflash": "dataflash log"}


def detect_format(path: Path) -> LogFormat:
    """Tell what kind of control log ``path`` is.

    Files are recognised by their first bytes (the MCAP magic, ``#ROSBAG
    V2.0``, ``ULog``, a binary dataflash ``FMT`` record, ``H Product:Blackbox``),
    then by their suffix (``.mcap``, ``.bag``, ``.ulg``, ``.bbl``/``.bfl``,
    ``.bin``; ``.db3`` and ``metadata.yaml`` inside a ROS 2 bag folder), then
    by the weaker text signatures (a text dataflash log's ``FMT,`` line, the
    header of a ``blackbox_decode`` CSV or of an EdgeTX/OpenTX log). A
    directory holding ``metadata.yaml`` is a ROS 2 bag. Anything else is
    taken as CSV.

    A FIFO, pipe or device is not opened (the bytes read to tell its format
    could not be read again): it is told by its suffix alone.
    :func:`read_controls` reads such a log once and tells it by its first
    bytes too.

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    {"csv", "mcap", "rosbag1", "rosbag2", "blackbox", "blackbox-csv", "ulog", "dataflash", "edgetx"}

    Raises
    ------
    ControlLogError
        If the path does not exist, cannot be read, or is a directory that
        is not a ROS 2 bag.
    """
    name = str(path)
    if is_stream(path):
        return _format_of(path, b"", stream=True)
    try:
        if path.is_dir():
            if (path / "metadata.yaml").is_file():
                return "rosbag2"
            raise ControlLogError(f"{name}: is a directory, not a ROS 2 bag folder (no metadata.yaml in it)")
        with open(path, "rb") as fh:
            head = fh.read(_HEAD_BYTES)
            if _csv_header_cut(head):  # a long CSV header: read on to its end (bounded)
                head += fh.read(_MAX_HEADER_PEEK - len(head))
    except OSError as exc:
        raise read_error(name, exc) from None
    return _format_of(path, head, stream=False)


def _csv_header_cut(head: bytes) -> bool:
    """True when ``head`` is the start of a text line that goes on beyond it."""
    return len(head) >= _HEAD_BYTES and b"\n" not in head and b"\r" not in head


def _format_of(path: Path, head: bytes, *, stream: bool) -> LogFormat:
    """The format from a log's first bytes, then its name (a stream: no folder to look into)."""
    suffix = path.suffix.lower()
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(BAG1_MAGIC) or (stream and head.startswith(b"#ROSBAG")):
        return "rosbag1"
    if stream and head.startswith(_SQLITE_MAGIC):
        return "rosbag2"
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if head.startswith(DATAFLASH_MAGIC):
        return "dataflash"
    if head.startswith(BLACKBOX_MAGIC):
        return "blackbox"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "rosbag1"
    if suffix == ".db3" and stream:
        return "rosbag2"
    if (suffix == ".db3" or path.name == "metadata.yaml") and (path.parent / "metadata.yaml").is_file():
        return "rosbag2"
    if suffix == ".ulg":
        return "ulog"
    if suffix in (".bbl", ".bfl"):
        return "blackbox"
    if suffix == ".bin":
        return "dataflash"
    # text signatures are weaker than a binary magic or a suffix
    if is_text_dataflash(head):
        return "dataflash"
    if head and is_blackbox_csv_header(_first_line(head)):
        return "blackbox-csv"
    if head and is_edgetx_header(_first_line(head)):
        return "edgetx"
    return "csv"


def _first_line(head: bytes) -> str:
    """The first line of a text file's first bytes (comment lines before it skipped)."""
    text = head.decode("utf-8", errors="replace")
    for line in text.replace("\r", "\n").split("\n"):
        if line.strip() and not line.lstrip().startswith("#"):
            return line
    return ""


def read_ros_controls(
    path: Path,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: Mapping | str | None = None,
) -> RosControls:
    """Read control commands from an MCAP file, a ROS 1 bag or a ROS 2 bag folder.

    Parameters
    ----------
    path : pathlib.Path
        The log (see :func:`detect_format`).
    topic : str, optional
        The topic holding ``Twist`` or ``TwistStamped`` messages.
    mapping : Mapping or str or None, optional
        A :class:`~stabcli.io.logs.mapping.Mapping`, a spec for
        :func:`~stabcli.io.logs.mapping.parse_mapping` (overriding
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`), or ``None`` for
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`.

    Returns
    -------
    RosControls
        The series starts at time 0 (the first message); ``start_ns`` is the
        absolute time of that message.

    Raises
    ------
    ControlLogError
        If the log cannot be read, is truncated or corrupt, has no such
        topic, no messages on it or an unsupported type on it, or holds a
        non-finite or non-numeric value, or is named ``.mcap``/``.bag``/``.db3``
        but holds another format. The message starts with the path.
    ConfigError
        If the mapping spec is bad, the log is CSV (or another non-ROS format,
        under a name that says so), or the package needed for the format is not installed.
    """
    maps = ros_mapping(mapping)  # a bad spec fails before the file is looked at
    if is_stream(path):  # a pipe: opened once, told by its first bytes
        with _opened_stream(path) as (kind, stream):
            if kind != "mcap":
                raise ConfigError(f"{path}: not a ROS log (an MCAP stream); read CSV files with read_controls")
            return read_ros_log(path, "mcap", topic=topic, mapping=maps, stream=stream)
    fmt = detect_format(path)
    if fmt not in ("mcap", "rosbag1", "rosbag2"):
        if path.suffix.lower() in (".mcap", ".bag", ".db3"):
            # Named as a ROS log, holding something else: the file is the problem, not the call.
            raise ControlLogError(f"{path}: not a ROS log: its content looks like a {fmt} log, not {path.suffix}")
        raise ConfigError(
            f"{path}: not a ROS log (MCAP, .bag or ROS 2 bag folder); read {fmt} logs with read_controls"
        )
    return read_ros_log(path, fmt, topic=topic, mapping=maps)


def read_fc_controls(
    path: Path,
    fmt: LogFormat | None = None,
    *,
    topic: str | None = None,
    mapping: Mapping | str | None = None,
    stream: LogStream | None = None,
    log_number: int | None = None,
) -> FcControls:
    """Read control commands from a flight-controller log (blackbox, ULog, dataflash).

    Parameters
    ----------
    path : pathlib.Path
    fmt : {"blackbox", "blackbox-csv", "ulog", "dataflash", "edgetx"} or None, optional
        Its format; ``None``: told by :func:`detect_format`.
    topic : str or None, optional
        The topic (message); ``None`` or ``"/cmd_vel"`` (the ROS default,
        what the CLI passes without ``--topic``): the format's default, the
        sticks.
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the topic's default mapping.
    stream : LogStream or None, optional
        A ``blackbox_decode`` CSV or radio log already open as a stream.
    log_number : int or None, optional
        The log of a file holding several (binary blackbox), from 1
        (``--log N``); any other format holds one log.

    Returns
    -------
    FcControls
        The series starts at time 0 (the first sample); ``start_ns`` is its
        absolute UTC time when the log has one.

    Raises
    ------
    ControlLogError
        If the log cannot be read or is malformed (the message starts with
        the path).
    ConfigError
        If the log is not a flight-controller log, the mapping is bad, or
        the package the format needs is not installed.
    """
    kind = detect_format(path) if fmt is None else fmt
    if kind == "blackbox":
        return read_blackbox(path, topic=topic, mapping=mapping, default_topic=DEFAULT_TOPIC, log_number=log_number)
    if log_number is not None and log_number != 1:
        raise ControlLogError(f"{path}: a {kind} log holds one log; there is no log {log_number} (--log)")
    if kind == "blackbox-csv":
        return read_blackbox_csv(path, topic=topic, mapping=mapping, default_topic=DEFAULT_TOPIC, stream=stream)
    if kind == "ulog":
        return read_ulog(path, topic=topic, mapping=mapping, default_topic=DEFAULT_TOPIC)
    if kind == "dataflash":
        return read_dataflash(path, topic=topic, mapping=mapping, default_topic=DEFAULT_TOPIC)
    if kind == "edgetx":
        return read_edgetx(path, topic=topic, mapping=mapping, default_topic=DEFAULT_TOPIC, stream=stream)
    raise ConfigError(f"{path}: not a flight-controller log (it is {kind}); read it with read_controls")


@contextlib.contextmanager
def _opened_stream(path: Path) -> Iterator[tuple[Literal["csv", "mcap", "blackbox-csv", "edgetx"], LogStream]]:
    """A FIFO, pipe or device opened once, and its format told by its first bytes (kept for the parser).

    A bag and a binary flight-controller log are refused: they need seeking.
    """
    name = str(path)
    try:
        with open(path, "rb") as fh:
            stream = LogStream(fh, name)
            head = stream.peek(_HEAD_BYTES)
            size = _HEAD_BYTES
            while _csv_header_cut(head[-_HEAD_BYTES:]) and size < _MAX_HEADER_PEEK:
                size *= 4
                head = stream.peek(size)
            fmt = _format_of(path, head, stream=True)
            if fmt == "rosbag1" or fmt == "rosbag2":
                raise needs_regular_file(name, fmt)
            if fmt in ("blackbox", "ulog", "dataflash"):
                raise fc_needs_regular_file(name, _FC_WHAT[fmt])
            assert fmt in ("csv", "mcap", "blackbox-csv", "edgetx")
            yield fmt, stream
    except OSError as exc:
        raise read_error(name, exc) from None


def read_controls(
    path: Path,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: str | None = None,
    offset_s: float = 0.0,
    log_number: int | None = None,
) -> tuple[ControlSeries, dict[str, Any]]:
    """Read a control log of any supported format (CSV, MCAP, ROS 1/2 bag, blackbox, ULog, dataflash).

    Parameters
    ----------
    path : pathlib.Path
    topic : str, optional
        ROS logs: the topic to read. Flight-controller logs: the topic
        (message) to read; the default (``/cmd_vel``, the ROS default) means
        the format's own default, the sticks. Ignored for CSV.
    mapping : str or None, optional
        A mapping spec overriding :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`
        (ROS logs), the topic's default mapping (flight-controller logs) or
        :data:`~stabcli.io.logs.mapping.CSV_MAPPING` (CSV); ``None``: the
        default (for CSV, the strict
        :func:`~stabcli.io.logs.csvlog.read_controls_csv`).
    offset_s : float, optional
        ROS and flight-controller logs: video time = time since the first
        message (sample) + ``offset_s``. CSV: added to the ``time`` column
        (already video time).

    Returns
    -------
    series : ControlSeries
        With the offset applied.
    info : dict
        For the run summary: ``format``, ``path``, ``topic``,
        ``message_type``, ``count``, ``time_source``, ``start_ns`` (the
        absolute UTC time of the first sample in ns; ``None`` for CSV and
        for flight-controller logs without a GPS or real-time clock),
        ``offset_s``, ``clipped``, ``clipped_by_command`` and ``mapping``
        (the spec string used); for a flight-controller or radio log
        also ``complete`` (False: cut short, read up to its last whole
        record), ``padding_bytes`` (bytes after the last record not read
        as records) and ``dropped_bad_times`` (samples dropped for a time
        far outside the log), for a binary blackbox log ``log_index`` and
        ``log_count``, for a ULog ``instance``.

    Raises
    ------
    ControlLogError
        If the log cannot be read or is malformed.
    ConfigError
        If ``mapping`` or ``offset_s`` is invalid, or an optional package is
        missing.
    """
    series, info, _ = read_controls_and_gyro(path, topic=topic, mapping=mapping, offset_s=offset_s,
                                             log_number=log_number)
    return series, info


def read_controls_and_gyro(
    path: Path,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: str | None = None,
    offset_s: float = 0.0,
    log_number: int | None = None,
) -> tuple[ControlSeries, dict[str, Any], GyroSeries | None]:
    """:func:`read_controls`, and the log's gyro when it has one (flight-controller logs).

    The gyro's times are on the log's own clock, as the series' before ``offset_s`` (a
    ``--controls-offset auto`` run reads with offset 0 and syncs by the gyro); ``info["gyro"]``
    says what it is (source, axes, samples, rate).
    """
    offset_to_us(offset_s)  # bad options fail before a long read
    with _interrupts_kept() as arrived:
        try:
            if is_stream(path):
                return _read_stream(path, topic=topic, mapping=mapping, offset_s=offset_s, log_number=log_number)
            return _read(path, detect_format(path), None, topic=topic, mapping=mapping, offset_s=offset_s,
                         log_number=log_number)
        except Exception:
            if arrived:
                # A library's C code turned the interruption into an error of its own (pymavlink:
                # SystemError, MemoryError): the user interrupted, the log is not corrupt.
                raise arrived[0] from None
            raise


@contextlib.contextmanager
def _interrupts_kept() -> Iterator[list[BaseException]]:
    """Within the block, remember each Ctrl-C (and each signal whose handler raises) that arrives.

    The previous handlers still run (and raise as they do); the list they
    yield gets the interruption, so the caller can raise it again when a
    library caught it and raised something else. Only in the main thread,
    where signal handlers run; elsewhere the list stays empty.
    """
    arrived: list[BaseException] = []
    if threading.current_thread() is not threading.main_thread():
        yield arrived
        return
    previous: dict[int, Any] = {}

    def keep(signum: int, frame: Any) -> None:
        handler = previous[signum]
        try:
            if callable(handler):
                handler(signum, frame)
            elif signum == signal.SIGINT:
                raise KeyboardInterrupt
        except BaseException as exc:
            arrived.append(exc)
            raise

    for sig in _KEPT_SIGNALS:
        handler = signal.getsignal(sig)
        if handler in (signal.SIG_IGN, None):
            continue
        previous[sig] = handler
        signal.signal(sig, keep)
    try:
        yield arrived
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


#: Signals whose interruption a reader must not turn into "a corrupt log".
_KEPT_SIGNALS = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def _read_stream(path: Path, *, topic: str, mapping: str | None, offset_s: float,
                 log_number: int | None = None) -> tuple[ControlSeries, dict[str, Any], GyroSeries | None]:
    """:func:`read_controls` for a FIFO, pipe or device: opened once, told by its first bytes, read once."""
    with _opened_stream(path) as (fmt, stream):
        return _read(path, fmt, stream, topic=topic, mapping=mapping, offset_s=offset_s, log_number=log_number)


def _read(
    path: Path, fmt: LogFormat, stream: LogStream | None, *, topic: str, mapping: str | None, offset_s: float,
    log_number: int | None = None,
) -> tuple[ControlSeries, dict[str, Any], GyroSeries | None]:
    """Read a log of a known format (from ``stream`` when it is not a regular file)."""
    if fmt not in FC_FORMATS and log_number is not None and log_number != 1:
        raise ControlLogError(f"{path}: a {fmt} log holds one log; there is no log {log_number} (--log)")
    info: dict[str, Any] = {"format": fmt, "path": str(path), "offset_s": float(offset_s)}
    if fmt == "csv":
        if mapping is None:
            csv_log = read_csv_log(path, CSV_MAPPING, offset_s, clip=False, stream=stream)
        else:
            csv_log = read_csv_log(path, parse_mapping(mapping, base=CSV_MAPPING), offset_s, clip=True, stream=stream)
        info.update(
            topic=None,
            message_type=None,
            count=len(csv_log.series),
            time_source=f"column {csv_log.mapping.time}",
            start_ns=None,
            clipped=csv_log.clipped,
            clipped_by_command=dict(csv_log.clipped_by_command),
            mapping=csv_log.mapping.spec(),
        )
        return csv_log.series, info, None
    if fmt in FC_FORMATS:
        fc = read_fc_controls(path, fmt, topic=topic, mapping=mapping, stream=stream, log_number=log_number)
        info.update(
            topic=fc.topic,
            message_type=fc.message_type,
            count=fc.count,
            time_source=fc.time_source,
            start_ns=fc.start_ns,
            clipped=fc.clipped,
            clipped_by_command=dict(fc.clipped_by_command),
            mapping=fc.mapping.spec(),
            **fc.extra,
        )
        series = on_the_ground_still(fc.series, fc.extra.get("airborne_from_s"))
        if series is not fc.series:
            info["ground_commands_zeroed_s"] = fc.extra.get("airborne_from_s")
        fc = dataclasses.replace(fc, series=series)
        if fc.gyro is not None:
            g = fc.gyro
            span = float(g.t_us[-1] - g.t_us[0]) / 1e6 if len(g.t_us) > 1 else 0.0
            info["gyro"] = {"source": g.source, "frame": g.frame, "samples": len(g.t_us),
                            "rate_hz": round((len(g.t_us) - 1) / span, 1) if span > 0 else None}
        return (fc.series.shifted(offset_s) if offset_s else fc.series), info, fc.gyro
    if stream is None:
        ros = read_ros_controls(path, topic=topic, mapping=mapping)
    else:
        ros = read_ros_log(path, "mcap", topic=topic, mapping=ros_mapping(mapping), stream=stream)
    info.update(
        topic=ros.topic,
        message_type=ros.message_type,
        count=ros.count,
        time_source=ros.time_source,
        start_ns=ros.start_ns,
        clipped=ros.clipped,
        clipped_by_command=dict(ros.clipped_by_command),
        mapping=ros.mapping.spec(),
    )
    series = ros.series.shifted(offset_s) if offset_s else ros.series
    return series, info, None
