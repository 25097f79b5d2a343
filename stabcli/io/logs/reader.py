"""Read a control log of any supported format: tell the format, then call its reader.

:func:`detect_format` tells a CSV log from an MCAP file, a ROS 1 bag and a ROS
2 bag folder by the file's first bytes, its suffix and, for a directory, a
``metadata.yaml`` in it. :func:`read_controls`, what ``stabcli`` calls for
``--controls``, reads any of them and applies the time offset:

* CSV (:mod:`stabcli.io.logs.csvlog`): without a mapping the strict
  :func:`~stabcli.io.logs.csvlog.read_controls_csv` (a command outside
  ``[-1, 1]`` is an error); with a mapping spec the columns it names, with
  commands outside ``[-1, 1]`` clipped. The offset is added to the time
  column, which is already video time.
* MCAP, ROS 1 bag, ROS 2 bag (:mod:`stabcli.io.logs.ros`), through
  :func:`read_ros_controls`: video time = time since the first message +
  offset.

It returns the :class:`~stabcli.io.logs.series.ControlSeries` and a dict
describing the read for the run summary.

A log that is not a regular file (a FIFO, a pipe, ``/dev/stdin`` piped into)
is opened once: its first bytes tell the format (:class:`~stabcli.io.logs.stream.LogStream`
keeps them for the parser) and it is read front to back. CSV and MCAP can be
read so; a ROS bag needs seeking and is refused with a message that says so.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.csvlog import read_csv_log
from stabcli.io.logs.mapping import CSV_MAPPING, Mapping, parse_mapping
from stabcli.io.logs.messages import read_error
from stabcli.io.logs.ros import (
    BAG1_MAGIC,
    DEFAULT_TOPIC,
    MCAP_MAGIC,
    RosControls,
    needs_regular_file,
    read_ros_log,
    ros_mapping,
)
from stabcli.io.logs.series import ControlSeries, offset_to_us
from stabcli.io.logs.stream import LogStream, is_stream

__all__ = ["LogFormat", "detect_format", "read_controls", "read_ros_controls"]

LogFormat = Literal["csv", "mcap", "rosbag1", "rosbag2"]
"""The kinds of control log :func:`detect_format` tells apart."""

_SQLITE_MAGIC = b"SQLite format 3\x00"  # a ROS 2 bag's .db3 file
_HEAD_BYTES = max(len(BAG1_MAGIC), len(MCAP_MAGIC), len(_SQLITE_MAGIC))


def detect_format(path: Path) -> LogFormat:
    """Tell what kind of control log ``path`` is.

    Files are recognised by their first bytes (the MCAP magic, ``#ROSBAG
    V2.0``), then by their suffix (``.mcap``, ``.bag``; ``.db3`` and
    ``metadata.yaml`` inside a ROS 2 bag folder). A directory holding
    ``metadata.yaml`` is a ROS 2 bag. Anything else is taken as CSV.

    A FIFO, pipe or device is not opened (the bytes read to tell its format
    could not be read again): it is told by its suffix alone.
    :func:`read_controls` reads such a log once and tells it by its first
    bytes too.

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    {"csv", "mcap", "rosbag1", "rosbag2"}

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
            head = fh.read(len(BAG1_MAGIC))
    except OSError as exc:
        raise read_error(name, exc) from None
    return _format_of(path, head, stream=False)


def _format_of(path: Path, head: bytes, *, stream: bool) -> LogFormat:
    """The format from a log's first bytes, then its name (a stream: no folder to look into)."""
    suffix = path.suffix.lower()
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(BAG1_MAGIC) or (stream and head.startswith(b"#ROSBAG")):
        return "rosbag1"
    if stream and head.startswith(_SQLITE_MAGIC):
        return "rosbag2"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "rosbag1"
    if suffix == ".db3" and stream:
        return "rosbag2"
    if (suffix == ".db3" or path.name == "metadata.yaml") and (path.parent / "metadata.yaml").is_file():
        return "rosbag2"
    return "csv"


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
        non-finite or non-numeric value. The message starts with the path.
    ConfigError
        If the mapping spec is bad, the log is CSV, or the package needed for
        the format is not installed.
    """
    maps = ros_mapping(mapping)  # a bad spec fails before the file is looked at
    if is_stream(path):  # a pipe: opened once, told by its first bytes
        with _opened_stream(path) as (kind, stream):
            if kind == "csv":
                raise ConfigError(f"{path}: not a ROS log (an MCAP stream); read CSV files with read_controls")
            return read_ros_log(path, "mcap", topic=topic, mapping=maps, stream=stream)
    fmt = detect_format(path)
    if fmt == "csv":
        raise ConfigError(f"{path}: not a ROS log (MCAP, .bag or ROS 2 bag folder); read CSV files with read_controls")
    return read_ros_log(path, fmt, topic=topic, mapping=maps)


@contextlib.contextmanager
def _opened_stream(path: Path) -> Iterator[tuple[Literal["csv", "mcap"], LogStream]]:
    """A FIFO, pipe or device opened once, and its format told by its first bytes (kept for the parser).

    A bag is refused: it needs seeking.
    """
    name = str(path)
    try:
        with open(path, "rb") as fh:
            stream = LogStream(fh, name)
            fmt = _format_of(path, stream.peek(_HEAD_BYTES), stream=True)
            if fmt == "rosbag1" or fmt == "rosbag2":
                raise needs_regular_file(name, fmt)
            yield fmt, stream
    except OSError as exc:
        raise read_error(name, exc) from None


def read_controls(
    path: Path,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: str | None = None,
    offset_s: float = 0.0,
) -> tuple[ControlSeries, dict[str, Any]]:
    """Read a control log of any supported format (CSV, MCAP, ROS 1/2 bag).

    Parameters
    ----------
    path : pathlib.Path
    topic : str, optional
        ROS logs: the topic to read. Ignored for CSV.
    mapping : str or None, optional
        A mapping spec overriding :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`
        (ROS logs) or :data:`~stabcli.io.logs.mapping.CSV_MAPPING` (CSV);
        ``None``: the default (for CSV, the strict
        :func:`~stabcli.io.logs.csvlog.read_controls_csv`).
    offset_s : float, optional
        ROS logs: video time = time since the first message + ``offset_s``.
        CSV: added to the ``time`` column (already video time).

    Returns
    -------
    series : ControlSeries
        With the offset applied.
    info : dict
        For the run summary: ``format``, ``path``, ``topic``,
        ``message_type``, ``count``, ``time_source``, ``start_ns`` (``None``
        for CSV), ``offset_s``, ``clipped``, ``clipped_by_command`` and
        ``mapping`` (the spec string used).

    Raises
    ------
    ControlLogError
        If the log cannot be read or is malformed.
    ConfigError
        If ``mapping`` or ``offset_s`` is invalid, or an optional package is
        missing.
    """
    offset_to_us(offset_s)  # bad options fail before a long read
    if is_stream(path):
        return _read_stream(path, topic=topic, mapping=mapping, offset_s=offset_s)
    return _read(path, detect_format(path), None, topic=topic, mapping=mapping, offset_s=offset_s)


def _read_stream(path: Path, *, topic: str, mapping: str | None, offset_s: float) -> tuple[ControlSeries, dict[str, Any]]:
    """:func:`read_controls` for a FIFO, pipe or device: opened once, told by its first bytes, read once."""
    with _opened_stream(path) as (fmt, stream):
        return _read(path, fmt, stream, topic=topic, mapping=mapping, offset_s=offset_s)


def _read(
    path: Path, fmt: LogFormat, stream: LogStream | None, *, topic: str, mapping: str | None, offset_s: float
) -> tuple[ControlSeries, dict[str, Any]]:
    """Read a log of a known format (from ``stream`` when it is not a regular file)."""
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
        return csv_log.series, info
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
    return series, info
