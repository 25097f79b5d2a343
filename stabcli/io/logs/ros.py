"""Control commands from ROS logs (MCAP, ROS 1 bags, ROS 2 bag folders).

Many drones flown through ROS log the pilot's (or the planner's) commands as
``geometry_msgs/Twist`` messages on ``/cmd_vel``. This module reads them from

* an ``.mcap`` file: ROS 2 CDR messages (decoded with ``mcap`` and
  ``mcap-ros2-support``), JSON-encoded messages (channels with message
  encoding ``json``) or ROS 1 messages (channels with message encoding
  ``ros1``, decoded with ``rosbags``);
* a ROS 1 ``.bag`` file or a ROS 2 bag folder (a directory holding
  ``metadata.yaml`` and ``.db3`` or ``.mcap`` files), read with ``rosbags``
  (pure Python);

and turns them into a :class:`~stabcli.io.logs.series.ControlSeries`. The readers
are optional: ``pip install 'stabcli[ros]'``. A ``.csv`` log is still read by
:func:`stabcli.io.logs.series.read_controls_csv`; :func:`read_csv_mapped` reads CSV
files with other column names through a :class:`Mapping`, and
:func:`read_controls` picks the right reader for any of these.

Message types
-------------
``geometry_msgs/msg/Twist`` (ROS 1: ``geometry_msgs/Twist``), timed by the log
time (when the message was recorded), and ``geometry_msgs/msg/TwistStamped``,
timed by its ``header.stamp`` (by the log time instead when any stamp is
zero, i.e. unset). Other types on the topic are rejected.

Default mapping
---------------
The default follows the AR.Drone ROS driver (``ardrone_autonomy``,
``teleop_twist.cpp``), which sends ``-linear.y``, ``-linear.x``, ``linear.z``
and ``-angular.z`` to the SDK's roll (+ right), pitch (+ backward), vertical
speed (+ up) and yaw (+ right). stabcli's convention is roll > 0 moves right,
pitch > 0 flies forward, yaw > 0 turns right (clockwise seen from above) and
altitude > 0 climbs; ROS (REP 103) has x forward, y left, z up and positive
rotations counterclockwise seen from above:

=========  ==============  ======================================================
command    source          why
=========  ==============  ======================================================
roll       ``-linear.y``   ROS +y is to the left; roll > 0 moves right
pitch      ``linear.x``    ROS +x is forward; pitch > 0 flies forward
yaw        ``-angular.z``  ROS +z rotation is counterclockwise (a left turn);
                           yaw > 0 turns right
altitude   ``linear.z``    vertical speed, ROS +z is up; altitude > 0 climbs
=========  ==============  ======================================================

As a mapping spec: ``roll=-linear.y,pitch=linear.x,yaw=-angular.z,altitude=linear.z``.

Mapping specs
-------------
:func:`parse_mapping` reads comma-separated ``NAME=SOURCE`` items; ``NAME`` is
``roll``, ``pitch``, ``yaw``, ``altitude`` or ``time``, and any subset
overrides the base mapping (the default above for ROS logs, the columns of
the same names for CSV files). A ``SOURCE`` is

* a field path of the message (``linear.y``; in a ``TwistStamped`` both
  ``linear.y`` and ``twist.linear.y`` work) or, for a CSV file, a column name;
* optionally signed and scaled: ``-linear.y``, ``-0.5*linear.y``,
  ``2*-Roll``;
* or a number within ``[-1, 1]``, a constant command (``altitude=0``).

(So a CSV column whose name is a number, or contains ``,``, ``=`` or ``*``,
cannot be mapped.)

``time`` names the time column of a CSV file (in seconds, optionally scaled:
``time=0.001*t_ms``); for ROS logs it is ``log`` (the log time) or
``header.stamp``. The mapped commands are clipped to ``[-1, 1]`` (the number
clipped is logged as a warning and reported); a non-finite value is an error.

Time
----
ROS times are absolute (nanoseconds since the epoch). :class:`RosControls`
keeps the absolute time of the first message (:attr:`RosControls.start_ns`)
and a series whose time 0 is that first message; :func:`read_controls` then
adds the offset, so video time = time since the first message + ``offset_s``.

Errors
------
Every problem with a log raises :class:`~stabcli.errors.ControlLogError` with
a one-line message that starts with the path, e.g.
``log.mcap: no topic '/cmd_vel' (topics: /imu [sensor_msgs/msg/Imu])``.
Message indices in messages count from 0, in the order the log stores the
messages of the topic (the series itself is sorted by time). Bad options (a bad
mapping spec, an offset out of range, a missing optional package) raise
:class:`~stabcli.errors.ConfigError`.
"""

from __future__ import annotations

import array
import csv
import dataclasses
import functools
import itertools
import json
import logging
import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Literal

import numpy as np
import numpy.typing as npt

from stabcli.io.logs.series import (
    COMMAND_NAMES,
    MAX_ABS_TIME_S,
    ControlSeries,
    _clip,
    _format_s,
    _Lines,
    _number,
    _offset_to_us,
    _read_log,
    _show_name,
    read_controls_csv,
)
from stabcli.errors import ConfigError, ControlLogError, StabcliError

__all__ = [
    "CSV_MAPPING",
    "DEFAULT_MAPPING",
    "DEFAULT_TOPIC",
    "SUPPORTED_TYPES",
    "LogFormat",
    "Mapping",
    "RosControls",
    "Source",
    "detect_format",
    "parse_mapping",
    "read_controls",
    "read_csv_mapped",
    "read_ros_controls",
]

log = logging.getLogger(__name__)

LogFormat = Literal["csv", "mcap", "rosbag1", "rosbag2"]
"""The kinds of control log :func:`detect_format` tells apart."""

DEFAULT_TOPIC = "/cmd_vel"
"""The topic read when none is given."""

SUPPORTED_TYPES: tuple[str, ...] = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
"""Message types accepted on the topic (ROS 1 names without ``/msg/`` too)."""

_INSTALL_HINT = "pip install 'stabcli[ros]'"
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_BAG1_MAGIC = b"#ROSBAG V2.0\n"
_NS_PER_S = 1_000_000_000
_NS_PER_US = 1_000
_MAX_TOPICS_SHOWN = 20
_TIME_LOG = "log"
_TIME_STAMP = "header.stamp"
_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_MAPPING_KEYS = (*COMMAND_NAMES, "time")


# ------------------------------------------------------------------ mappings


@dataclass(frozen=True)
class Source:
    """Where one mapped value comes from: ``scale * field``, or a constant.

    Parameters
    ----------
    field : str or None
        A message field path (``"linear.y"``) or a CSV column name; ``None``
        for a constant.
    scale : float, optional
        Factor applied to the field (its sign included); the constant itself
        when ``field`` is ``None``.
    """

    field: str | None
    scale: float = 1.0

    def __str__(self) -> str:
        """Return the source in mapping-spec syntax (it parses back to itself)."""
        if self.field is None:
            return repr(float(self.scale))
        if self.scale == 1.0:
            return self.field
        if self.scale == -1.0:
            return f"-{self.field}"
        return f"{float(self.scale)!r}*{self.field}"


@dataclass(frozen=True)
class Mapping:
    """How the four commands (and the time) are taken from a log.

    Parameters
    ----------
    roll, pitch, yaw, altitude : Source
        The source of each command.
    time : Source or None, optional
        CSV: the time column in seconds (``None``: the column ``time``).
        ROS: ``Source("log")`` or ``Source("header.stamp")`` (``None``: the
        header stamp for ``TwistStamped`` messages, else the log time).
    """

    roll: Source
    pitch: Source
    yaw: Source
    altitude: Source
    time: Source | None = None

    def commands(self) -> tuple[Source, Source, Source, Source]:
        """Return the command sources in the order of :data:`~stabcli.io.logs.series.COMMAND_NAMES`."""
        return (self.roll, self.pitch, self.yaw, self.altitude)

    def spec(self) -> str:
        """Return the mapping as a spec string that :func:`parse_mapping` reads back.

        Examples
        --------
        >>> DEFAULT_MAPPING.spec()
        'roll=-linear.y,pitch=linear.x,yaw=-angular.z,altitude=linear.z'
        """
        items = [f"{n}={s}" for n, s in zip(COMMAND_NAMES, self.commands())]
        if self.time is not None:
            items.append(f"time={self.time}")
        return ",".join(items)

    def __str__(self) -> str:
        return self.spec()


DEFAULT_MAPPING = Mapping(
    roll=Source("linear.y", -1.0),
    pitch=Source("linear.x"),
    yaw=Source("angular.z", -1.0),
    altitude=Source("linear.z"),
)
"""The AR.Drone mapping of ``geometry_msgs/Twist`` (table in the module docstring)."""

CSV_MAPPING = Mapping(
    roll=Source("roll"), pitch=Source("pitch"), yaw=Source("yaw"), altitude=Source("altitude")
)
"""The identity mapping of a CSV log: the columns ``roll``, ``pitch``, ... as they are."""


def parse_mapping(spec: str, *, base: Mapping = DEFAULT_MAPPING) -> Mapping:
    """Parse a mapping spec such as ``"roll=-0.5*linear.y,yaw=angular.z"``.

    Parameters
    ----------
    spec : str
        Comma-separated ``NAME=SOURCE`` items (syntax in the module
        docstring). Whitespace around names and sources is ignored.
    base : Mapping, optional
        The mapping whose entries the spec overrides; :data:`DEFAULT_MAPPING`
        (ROS logs) unless given, :data:`CSV_MAPPING` for CSV files.

    Returns
    -------
    Mapping

    Raises
    ------
    ConfigError
        If the spec is empty, an item is not ``NAME=SOURCE``, a name is
        unknown or repeated, a scale is not a finite number, or a constant
        command is outside ``[-1, 1]``.

    Examples
    --------
    >>> parse_mapping("roll=-0.5*linear.y").roll
    Source(field='linear.y', scale=-0.5)
    """
    if not spec.strip():
        raise ConfigError("empty control mapping (expected NAME=SOURCE items, e.g. 'roll=-linear.y')")
    overrides: dict[str, Source] = {}
    for item in spec.split(","):
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"control mapping item {_clip(item.strip())!r} is not NAME=SOURCE (in {spec!r})")
        if key not in _MAPPING_KEYS:
            raise ConfigError(
                f"control mapping: unknown name {_clip(key)!r} (expected one of {', '.join(_MAPPING_KEYS)})"
            )
        if key in overrides:
            raise ConfigError(f"control mapping: {key!r} is given more than once")
        overrides[key] = _parse_source(key, text)
    return dataclasses.replace(base, **overrides)


def _parse_source(key: str, text: str) -> Source:
    """One SOURCE of a mapping spec (``[factor*][sign](path|number)``)."""
    where = f"control mapping {key}={_clip(text.strip())!r}"
    body = text.strip()
    scale = 1.0
    if "*" in body:
        left, _, body = body.partition("*")
        left = left.strip()
        body = body.strip()
        if "*" in body:
            raise ConfigError(f"{where}: at most one '*' (FACTOR*SOURCE)")
        if not _NUMBER.fullmatch(left):
            raise ConfigError(f"{where}: scale factor {_clip(left)!r} is not a number")
        scale = float(left)
        if not math.isfinite(scale):
            raise ConfigError(f"{where}: scale factor is not finite")
    if body[:1] in ("+", "-"):
        if body[0] == "-":
            scale = -scale
        body = body[1:].strip()
    if not body:
        raise ConfigError(f"{where}: missing source (a field, column name or number)")
    if body[0] in "+-":
        raise ConfigError(f"{where}: more than one sign")
    if any(not c.isprintable() for c in body):
        raise ConfigError(f"{where}: source has non-printable characters")
    if _NUMBER.fullmatch(body):
        value = scale * float(body)
        if key == "time":
            raise ConfigError(f"{where}: time must come from a column or the log, not a constant")
        if not math.isfinite(value) or abs(value) > 1.0:
            raise ConfigError(f"{where}: a constant command must be within [-1, 1]")
        return Source(None, value + 0.0)  # + 0.0: no negative zero
    return Source(body, scale + 0.0)


def _as_mapping(mapping: Mapping | str | None, base: Mapping) -> Mapping:
    if mapping is None:
        return base
    if isinstance(mapping, str):
        return parse_mapping(mapping, base=base)
    return mapping


# ------------------------------------------------------------------ formats


def detect_format(path: Path) -> LogFormat:
    """Tell what kind of control log ``path`` is.

    Files are recognised by their first bytes (the MCAP magic, ``#ROSBAG
    V2.0``), then by their suffix (``.mcap``, ``.bag``; ``.db3`` and
    ``metadata.yaml`` inside a ROS 2 bag folder). A directory holding
    ``metadata.yaml`` is a ROS 2 bag. Anything else is taken as CSV.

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
    try:
        if path.is_dir():
            if (path / "metadata.yaml").is_file():
                return "rosbag2"
            raise ControlLogError(f"{name}: is a directory, not a ROS 2 bag folder (no metadata.yaml in it)")
        with open(path, "rb") as fh:
            head = fh.read(len(_BAG1_MAGIC))
    except FileNotFoundError:
        raise ControlLogError(f"{name}: no such file") from None
    except PermissionError:
        raise ControlLogError(f"{name}: permission denied") from None
    except OSError as exc:
        raise ControlLogError(f"{name}: cannot read ({exc.strerror or exc})") from None
    suffix = path.suffix.lower()
    if head.startswith(_MCAP_MAGIC):
        return "mcap"
    if head.startswith(_BAG1_MAGIC):
        return "rosbag1"
    if suffix == ".mcap":
        return "mcap"
    if suffix == ".bag":
        return "rosbag1"
    if (suffix == ".db3" or path.name == "metadata.yaml") and (path.parent / "metadata.yaml").is_file():
        return "rosbag2"
    return "csv"


# ------------------------------------------------------------------ results


@dataclass(frozen=True)
class RosControls:
    """Commands read from a ROS log.

    Parameters
    ----------
    series : ControlSeries
        The mapped, clipped commands; time 0 is the first message.
    start_ns : int
        Absolute time of the first message, in nanoseconds since the epoch
        (of the time source used).
    topic : str
    message_type : str
        The type as the log names it (e.g. ``geometry_msgs/msg/Twist``);
        several types are joined with ``", "``.
    count : int
        Number of messages read (the length of ``series``).
    time_source : {"header.stamp", "log time"}
    clipped : int
        Number of command values clipped to ``[-1, 1]``.
    clipped_by_command : dict of str to int
        The same, per command name.
    mapping : Mapping
        The mapping used.
    format : {"mcap", "rosbag1", "rosbag2"}
    """

    series: ControlSeries
    start_ns: int
    topic: str
    message_type: str
    count: int
    time_source: str
    clipped: int = 0
    clipped_by_command: dict[str, int] = dataclasses.field(default_factory=dict)
    mapping: Mapping = DEFAULT_MAPPING
    format: str = "mcap"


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
        A :class:`Mapping`, a spec for :func:`parse_mapping` (overriding
        :data:`DEFAULT_MAPPING`), or ``None`` for :data:`DEFAULT_MAPPING`.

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
    maps = _as_mapping(mapping, DEFAULT_MAPPING)
    _check_ros_time(maps)
    fmt = detect_format(path)
    if fmt == "csv":
        raise ConfigError(f"{path}: not a ROS log (MCAP, .bag or ROS 2 bag folder); read CSV files with read_controls")
    collector = _Collector(str(path), topic, maps)
    if fmt == "mcap":
        _read_mcap(path, topic, collector)
    else:
        _read_rosbag(path, fmt, topic, collector)
    return collector.finish(fmt)


def read_csv_mapped(path: Path, mapping: Mapping | str, offset_s: float = 0.0) -> ControlSeries:
    """Read a CSV control log whose columns are named or scaled differently.

    The file follows the format of :mod:`stabcli.io.logs.series` (comment lines
    before the header, extra columns ignored, the same limits and one-line
    errors) except that the columns are chosen by ``mapping`` and the mapped
    commands are clipped to ``[-1, 1]`` instead of rejected.

    Parameters
    ----------
    path : pathlib.Path
    mapping : Mapping or str
        Column sources; a spec string overrides :data:`CSV_MAPPING`, so
        ``"roll=-Roll,time=t"`` keeps the columns ``pitch``, ``yaw`` and
        ``altitude``.
    offset_s : float, optional
        Added to every (mapped) log time, in seconds.

    Returns
    -------
    ControlSeries

    Raises
    ------
    ControlLogError
        If the file cannot be read or is malformed, or lacks a mapped column.
    ConfigError
        If the mapping spec or ``offset_s`` is invalid.
    """
    series, _ = _read_csv_mapped(path, _as_mapping(mapping, CSV_MAPPING), offset_s)
    return series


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
        A mapping spec overriding :data:`DEFAULT_MAPPING` (ROS logs) or
        :data:`CSV_MAPPING` (CSV); ``None``: the default (for CSV, the
        strict :func:`~stabcli.io.logs.series.read_controls_csv`).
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
    _offset_to_us(offset_s)  # bad options fail before a long read
    fmt = detect_format(path)
    info: dict[str, Any] = {"format": fmt, "path": str(path), "offset_s": float(offset_s)}
    if fmt == "csv":
        if mapping is None:
            series = read_controls_csv(path, offset_s)
            maps = CSV_MAPPING
            clipped = np.zeros(len(COMMAND_NAMES), dtype=np.int64)
        else:
            maps = parse_mapping(mapping, base=CSV_MAPPING)
            series, clipped = _read_csv_mapped(path, maps, offset_s)
        time_col = maps.time if maps.time is not None else Source("time")
        info.update(
            topic=None,
            message_type=None,
            count=len(series),
            time_source=f"column {time_col}",
            start_ns=None,
            clipped=int(clipped.sum()),
            clipped_by_command={n: int(c) for n, c in zip(COMMAND_NAMES, clipped)},
            mapping=maps.spec() if maps.time is not None else f"{maps.spec()},time=time",
        )
        return series, info
    ros = read_ros_controls(path, topic=topic, mapping=mapping)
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


# ------------------------------------------------------------------ collecting ROS messages

_Kind = Literal["Twist", "TwistStamped"]


def _kind_of(msgtype: str) -> _Kind | None:
    """``Twist``/``TwistStamped`` for the geometry_msgs types, else ``None``."""
    t = msgtype.strip().replace("::", "/")
    if t in ("geometry_msgs/msg/Twist", "geometry_msgs/Twist"):
        return "Twist"
    if t in ("geometry_msgs/msg/TwistStamped", "geometry_msgs/TwistStamped"):
        return "TwistStamped"
    return None


def _ros2_name(msgtype: str) -> str:
    """``geometry_msgs/Twist`` -> ``geometry_msgs/msg/Twist``."""
    t = msgtype.strip().replace("::", "/")
    pkg, _, rest = t.partition("/")
    return t if rest.startswith("msg/") else f"{pkg}/msg/{rest}"


def _check_ros_time(mapping: Mapping) -> None:
    t = mapping.time
    if t is not None and (t.field not in (_TIME_LOG, _TIME_STAMP) or t.scale != 1.0):
        raise ConfigError(
            f"control mapping time={t}: for ROS logs time must be '{_TIME_LOG}' or '{_TIME_STAMP}'"
        )


_MISSING = object()


def _walk(obj: Any, parts: Sequence[str]) -> Any:
    """Follow a field path through message objects or JSON dicts."""
    for p in parts:
        if isinstance(obj, dict):
            obj = obj.get(p, _MISSING)
        elif p.startswith("_") or isinstance(obj, (str, bytes, int, float)):
            return _MISSING
        else:
            obj = getattr(obj, p, _MISSING)
        if obj is _MISSING:
            return _MISSING
    return obj


def _field_names(obj: Any) -> list[str]:
    if isinstance(obj, dict):
        return [str(k) for k in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return [f.name for f in dataclasses.fields(obj) if not f.name.startswith("_")]
    slots = getattr(type(obj), "__slots__", ())
    return [s for s in ([slots] if isinstance(slots, str) else slots) if not s.startswith("_")]


def _leaf_paths(obj: Any, prefix: str = "", depth: int = 0) -> list[str]:
    """Dotted paths of the leaves of a message (for error messages)."""
    names = _field_names(obj) if depth < 4 else []
    if not names:
        return [prefix] if prefix else []
    out: list[str] = []
    for n in names:
        out.extend(_leaf_paths(_walk(obj, [n]), f"{prefix}{n}.", depth + 1))
    return [p.rstrip(".") for p in out]


def _as_number(value: Any) -> float | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float, np.integer, np.floating)):
        try:
            return float(value)
        except OverflowError:  # a huge JSON integer
            return math.inf if value > 0 else -math.inf
    return None


def _stamp_ns(msg: Any) -> int | None:
    """``header.stamp`` in nanoseconds (ROS 2 sec/nanosec or ROS 1 secs/nsecs)."""
    stamp = _walk(msg, ("header", "stamp"))
    if stamp is _MISSING:
        return None
    sec = _walk(stamp, ("sec",))
    if sec is _MISSING:
        sec = _walk(stamp, ("secs",))
    nsec = _walk(stamp, ("nanosec",))
    if nsec is _MISSING:
        nsec = _walk(stamp, ("nsecs",))
    if isinstance(sec, bool) or isinstance(nsec, bool):
        return None
    if not isinstance(sec, (int, np.integer)) or not isinstance(nsec, (int, np.integer)):
        return None
    ns = int(sec) * _NS_PER_S + int(nsec)
    return ns if 0 <= ns < 2**63 else None


class _Collector:
    """Turns decoded messages of one topic into a :class:`RosControls`."""

    def __init__(self, name: str, topic: str, mapping: Mapping) -> None:
        self.name = name
        self.topic = topic
        self.mapping = mapping
        self.types: list[str] = []
        self.log_ns: array.array[int] = array.array("q")
        self.stamp_ns: array.array[int] = array.array("q")
        self.values: array.array[float] = array.array("d")
        self.all_stamped = True
        self._paths: dict[_Kind, list[tuple[str, ...] | None]] = {}

    @property
    def where(self) -> str:
        return f"{self.name}: topic '{_show_name(self.topic)}'"

    def kind(self, msgtype: str) -> _Kind:
        """Check a type of the topic; raise for an unsupported one."""
        kind = _kind_of(msgtype)
        if kind is None:
            raise ControlLogError(
                f"{self.where} has message type {_show_name(msgtype) if msgtype else '(unknown)'}, "
                f"which is not supported (supported: {', '.join(SUPPORTED_TYPES)})"
            )
        if msgtype not in self.types:
            self.types.append(msgtype)
        return kind

    def add(self, msgtype: str, log_ns: int, decode: Callable[[bytes], Any], data: bytes) -> None:
        """Decode one message and store its time and mapped commands."""
        i = len(self.log_ns)
        if not 0 <= log_ns < 2**63:
            raise ControlLogError(f"{self.where} message {i}: log time {log_ns} ns is out of range")
        try:
            msg = decode(data)
        except StabcliError:
            raise
        except Exception as exc:  # the decoders raise many kinds on bad bytes
            raise ControlLogError(f"{self.where} message {i}: cannot decode ({_describe(exc)})") from exc
        if msgtype:
            kind = self.kind(msgtype)
        else:  # JSON without a schema: recognise the type by its fields
            if not isinstance(msg, dict):
                raise ControlLogError(f"{self.where} message {i}: JSON message is not an object")
            kind = "TwistStamped" if "twist" in msg and "header" in msg else "Twist"
            if not self.types:
                self.types.append("(JSON, no schema)")
        paths = self._paths.get(kind)
        if paths is None:
            paths = self._paths[kind] = self._compile(kind, msg, i)
        for cname, src, parts in zip(COMMAND_NAMES, self.mapping.commands(), paths):
            if parts is None:
                self.values.append(src.scale)
                continue
            raw = _walk(msg, parts)
            if raw is _MISSING:
                raise ControlLogError(f"{self.where} message {i}: no field '{'.'.join(parts)}' (for {cname}={src})")
            v = _as_number(raw)
            if v is None:
                raise ControlLogError(
                    f"{self.where} message {i}: {cname} ({'.'.join(parts)}) is not a number: {_clip(repr(raw))}"
                )
            scaled = v * src.scale
            if not math.isfinite(v) or not math.isfinite(scaled):
                raise ControlLogError(
                    f"{self.where} message {i}: {cname} ({'.'.join(parts)} = {v!r}) is not finite"
                )
            self.values.append(scaled)
        stamp = _stamp_ns(msg) if kind == "TwistStamped" else None
        if stamp is None:
            if self.mapping.time == Source(_TIME_STAMP):
                what = "no valid header.stamp" if kind == "TwistStamped" else f"{kind} has no header.stamp"
                raise ControlLogError(f"{self.where} message {i}: {what} (mapping time={_TIME_STAMP})")
            self.all_stamped = False
            stamp = 0
        self.stamp_ns.append(stamp)
        self.log_ns.append(int(log_ns))

    def _compile(self, kind: _Kind, msg: Any, i: int) -> list[tuple[str, ...] | None]:
        """Resolve the mapping's field paths against the first message of a kind."""
        out: list[tuple[str, ...] | None] = []
        for cname, src in zip(COMMAND_NAMES, self.mapping.commands()):
            if src.field is None:
                out.append(None)
                continue
            parts = tuple(p.strip() for p in src.field.split("."))
            candidates = [parts]
            if kind == "TwistStamped" and parts[0] != "twist":
                candidates.append(("twist", *parts))
            elif kind == "Twist" and parts[0] == "twist" and len(parts) > 1:
                candidates.append(parts[1:])
            for cand in candidates:
                if _walk(msg, cand) is not _MISSING:
                    out.append(cand)
                    break
            else:
                fields = _leaf_paths(msg)
                shown = _clip(", ".join(fields), 200) if fields else "none"
                raise ControlLogError(
                    f"{self.where} message {i}: no field '{_show_name(src.field)}' for {cname}={src} "
                    f"(fields: {shown})"
                )
        return out

    def finish(self, fmt: str) -> RosControls:
        n = len(self.log_ns)
        type_text = ", ".join(self.types) if self.types else "(unknown)"
        if n == 0:
            raise ControlLogError(f"{self.where} [{type_text}] has no messages")
        log_ns = np.frombuffer(self.log_ns, dtype=np.int64)
        stamp_ns = np.frombuffer(self.stamp_ns, dtype=np.int64)
        forced = self.mapping.time.field if self.mapping.time is not None else None
        source = "log time"
        times = log_ns
        if forced == _TIME_STAMP or (forced is None and self.all_stamped):
            zero = int(np.count_nonzero(stamp_ns == 0))
            if forced is None and zero:
                log.warning(
                    "%s: header.stamp is zero (unset) in %d of %d messages; timing by the log time instead",
                    self.where, zero, n,
                )
            else:
                times, source = stamp_ns, "header.stamp"
        order = np.argsort(times, kind="stable")
        if np.any(np.diff(times) < 0):
            back = int(np.count_nonzero(np.diff(times) < 0))
            (log.warning if source == "header.stamp" else log.debug)(
                "%s: %d messages out of %s order; sorted by %s", self.where, back, source, source
            )
            times = times[order]
        values = np.frombuffer(self.values, dtype=np.float64).reshape(-1, len(COMMAND_NAMES))[order]
        start_ns = int(times[0])
        rel_ns = times - np.int64(start_ns)
        span_s = int(rel_ns[-1]) / _NS_PER_S
        if span_s > MAX_ABS_TIME_S:
            raise ControlLogError(
                f"{self.where}: messages span {span_s:.0f} s by {source}, more than {MAX_ABS_TIME_S:g} s"
            )
        if n > 1 and span_s == 0:
            log.warning(
                "%s: all %d messages have the same %s; the commands cover a single instant", self.where, n, source
            )
        rel_us = (rel_ns + _NS_PER_US // 2) // _NS_PER_US
        values, clipped = _clip_values(values, self.where)
        series = ControlSeries(rel_us, values, self.name)
        log.debug(
            "%s: read %d %s messages (%s, start %d ns, %s s long)",
            self.where, n, type_text, source, start_ns, _format_s(int(rel_us[-1])),
        )
        return RosControls(
            series=series,
            start_ns=start_ns,
            topic=self.topic,
            message_type=type_text,
            count=n,
            time_source=source,
            clipped=int(clipped.sum()),
            clipped_by_command={c: int(k) for c, k in zip(COMMAND_NAMES, clipped)},
            mapping=self.mapping,
            format=fmt,
        )


def _clip_values(
    values: npt.NDArray[np.float64], where: str
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Clip commands to [-1, 1]; return them and the count clipped per command."""
    over = np.abs(values) > 1.0
    clipped = over.sum(axis=0).astype(np.int64)
    if clipped.any():
        per = ", ".join(f"{c} {int(k)}" for c, k in zip(COMMAND_NAMES, clipped) if k)
        log.warning("%s: %d command values outside [-1, 1] clipped (%s)", where, int(clipped.sum()), per)
        values = np.clip(values, -1.0, 1.0)
    return values, clipped


def _describe(exc: BaseException) -> str:
    """A library exception as a short single line."""
    text = " ".join(str(exc).split())
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    name = type(exc).__name__
    return _clip(f"{name}: {text}" if text else name, 160)


def _missing_package(what: str, packages: str) -> ConfigError:
    return ConfigError(f"reading {what} needs the package(s) {packages}: {_INSTALL_HINT}")


def _topic_list(topics: dict[str, list[str]]) -> str:
    if not topics:
        return "the log has no topics"
    items = [
        f"{_show_name(t)} [{', '.join(_show_name(x) for x in types) or 'unknown type'}]"
        for t, types in sorted(topics.items())
    ]
    more = len(items) - _MAX_TOPICS_SHOWN
    shown = ", ".join(items[:_MAX_TOPICS_SHOWN])
    return f"topics: {shown}" + (f", and {more} more" if more > 0 else "")


def _no_topic(name: str, topic: str, topics: dict[str, list[str]]) -> ControlLogError:
    return ControlLogError(f"{name}: no topic '{_show_name(topic)}' ({_topic_list(topics)})")


def _os_error(name: str, exc: OSError) -> ControlLogError:
    if isinstance(exc, FileNotFoundError):
        return ControlLogError(f"{name}: no such file")
    if isinstance(exc, PermissionError):
        return ControlLogError(f"{name}: permission denied")
    return ControlLogError(f"{name}: cannot read ({exc.strerror or exc})")


# ------------------------------------------------------------------ MCAP


def _decode_json(data: bytes) -> Any:
    return json.loads(data)


@functools.lru_cache(maxsize=2)
def _typestore(ros1: bool) -> Any:
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise _missing_package("ROS 1 bags, ROS 2 bags and ros1/IDL-encoded MCAP channels", "rosbags") from exc
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _read_mcap(path: Path, topic: str, col: _Collector) -> None:
    """Feed the messages of ``topic`` in an MCAP file to ``col``."""
    try:
        from mcap.reader import NonSeekingReader, SeekingReader
    except ImportError as exc:
        raise _missing_package("MCAP files", "mcap, mcap-ros2-support") from exc
    name = str(path)
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size == 0:
                raise ControlLogError(f"{name}: empty file, not an MCAP file")
            if fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                raise ControlLogError(f"{name}: not an MCAP file (it does not start with the MCAP magic bytes)")
            fh.seek(-len(_MCAP_MAGIC), os.SEEK_END)
            if size < 2 * len(_MCAP_MAGIC) or fh.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                raise ControlLogError(
                    f"{name}: truncated or incomplete MCAP file (no end magic; was the recording "
                    "interrupted? 'mcap recover' can salvage its messages)"
                )
            fh.seek(0)
            # No record can be longer than the file: a corrupt length is caught
            # before anything is allocated for it.
            reader = SeekingReader(fh, validate_crcs=True, record_size_limit=size)
            summary = reader.get_summary()
            decoders: dict[int, tuple[str, Callable[[bytes], Any]]] = {}
            if summary is not None and summary.channels:
                topics: dict[str, list[str]] = {}
                wanted = []
                for channel in summary.channels.values():
                    schema = summary.schemas.get(channel.schema_id)
                    tname = schema.name if schema is not None else ""
                    types = topics.setdefault(channel.topic, [])
                    if tname and tname not in types:
                        types.append(tname)
                    if channel.topic == topic:
                        wanted.append((channel, schema))
                if not wanted:
                    raise _no_topic(name, topic, topics)
                for channel, schema in wanted:
                    decoders[channel.id] = _mcap_decoder(col, channel, schema)
                # File order: the collector sorts by the chosen time itself,
                # and mcap's log-time merge costs more than the decoding.
                messages = reader.iter_messages(topics=[topic], log_time_order=False)
                for _, channel, message in messages:
                    tname, decode = decoders[channel.id]
                    col.add(tname, message.log_time, decode, message.data)
            else:  # no summary section (or one without channels): scan the whole file
                fh.seek(0)
                scan = NonSeekingReader(fh, validate_crcs=True, record_size_limit=size)
                seen: dict[str, list[str]] = {}
                for schema, channel, message in scan.iter_messages(log_time_order=False):
                    if channel.topic != topic:
                        types = seen.setdefault(channel.topic, [])
                        if schema is not None and schema.name not in types:
                            types.append(schema.name)
                        continue
                    if channel.id not in decoders:
                        decoders[channel.id] = _mcap_decoder(col, channel, schema)
                    tname, decode = decoders[channel.id]
                    col.add(tname, message.log_time, decode, message.data)
                if not decoders:
                    raise _no_topic(name, topic, seen)
    except StabcliError:
        raise
    except OSError as exc:
        raise _os_error(name, exc) from exc
    except Exception as exc:  # mcap raises many kinds (struct, zstd, lz4, ...) on bad bytes
        raise ControlLogError(f"{name}: corrupt MCAP file ({_describe(exc)})") from exc


def _mcap_decoder(col: _Collector, channel: Any, schema: Any) -> tuple[str, Callable[[bytes], Any]]:
    """The type name and a bytes -> message decoder for one MCAP channel."""
    tname: str = schema.name if schema is not None else ""
    encoding: str = channel.message_encoding
    if tname:
        col.kind(tname)  # unsupported types fail before any decoding
    if encoding == "json":
        return tname, _decode_json
    if not tname:
        raise ControlLogError(
            f"{col.where}: channel with message encoding {_show_name(encoding)!r} has no schema (type unknown)"
        )
    if encoding == "cdr":
        if schema.encoding == "ros2msg":
            try:
                from mcap_ros2.decoder import DecoderFactory
            except ImportError as exc:
                raise _missing_package("ROS 2 MCAP files", "mcap-ros2-support") from exc
            try:
                decoder = DecoderFactory().decoder_for(encoding, schema)
            except Exception as exc:  # bad schema text
                raise ControlLogError(f"{col.where}: cannot parse the schema of {tname} ({_describe(exc)})") from exc
            if decoder is None:  # pragma: no cover - ruled out by the checks above
                raise ControlLogError(f"{col.where}: no decoder for {tname}")
            return tname, decoder
        store = _typestore(False)
        full = _ros2_name(tname)
        return tname, lambda data: store.deserialize_cdr(data, full)
    if encoding == "ros1":
        store1 = _typestore(True)
        full1 = _ros2_name(tname)
        return tname, lambda data: store1.deserialize_ros1(data, full1)
    raise ControlLogError(
        f"{col.where}: message encoding {_show_name(encoding)!r} is not supported (supported: cdr, json, ros1)"
    )


# ------------------------------------------------------------------ rosbags


def _read_rosbag(path: Path, fmt: LogFormat, topic: str, col: _Collector) -> None:
    """Feed the messages of ``topic`` in a ROS 1 bag or ROS 2 bag folder to ``col``.

    The messages are decoded with rosbags' built-in definitions of the
    geometry_msgs types, not with the definitions stored in the bag: those
    of other topics are never parsed (rosbags compiles them to Python code),
    so an exotic or damaged type elsewhere in the bag does not matter.
    """
    try:
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2
    except ImportError as exc:
        raise _missing_package("ROS bags", "rosbags") from exc
    name = str(path)
    ros1 = fmt == "rosbag1"
    root = path.parent if fmt == "rosbag2" and not path.is_dir() else path
    if ros1:
        try:
            with open(path, "rb") as fh:
                head = fh.read(len(_BAG1_MAGIC))
        except OSError as exc:
            raise _os_error(name, exc) from None
        if not head:
            raise ControlLogError(f"{name}: empty file, not a ROS bag")
        if head != _BAG1_MAGIC:
            version = " (a ROS bag of an old version; only V2.0 is supported)" if head.startswith(b"#ROSBAG") else ""
            raise ControlLogError(f"{name}: not a ROS 1 bag (it does not start with '#ROSBAG V2.0'){version}")
    what = "ROS 1 bag" if ros1 else "ROS 2 bag"
    try:
        store = _typestore(ros1)
        reader: Any = Reader1(root) if ros1 else Reader2(root)
        with reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                topics: dict[str, list[str]] = {}
                for c in reader.connections:
                    types = topics.setdefault(c.topic, [])
                    if c.msgtype not in types:
                        types.append(c.msgtype)
                raise _no_topic(name, topic, topics)
            decoders: dict[int, Callable[[bytes], Any]] = {}
            for c in conns:
                col.kind(c.msgtype)
                full = _ros2_name(c.msgtype)
                _check_digest(col, store, ros1, full, c.digest)
                decode = store.deserialize_ros1 if ros1 else store.deserialize_cdr
                decoders[c.id] = functools.partial(decode, typename=full)
            for conn, timestamp, raw in reader.messages(connections=conns):
                col.add(conn.msgtype, timestamp, decoders[conn.id], raw)
    except StabcliError:
        raise
    except FileNotFoundError as exc:
        raise ControlLogError(f"{name}: cannot read {what} ({_describe(exc)})") from exc
    except Exception as exc:  # rosbags and sqlite raise many kinds on bad files
        hint = " (an interrupted recording? 'rosbag reindex' may repair it)" if ros1 else ""
        raise ControlLogError(f"{name}: cannot read {what} ({_describe(exc)}){hint}") from exc


def _check_digest(col: _Collector, store: Any, ros1: bool, msgtype: str, digest: str) -> None:
    """Warn when the bag's definition of a type differs from the standard one."""
    if not digest:
        return
    if ros1:
        have = str(store.generate_msgdef(msgtype)[1])
    elif digest.startswith("RIHS01_"):
        have = str(store.hash_rihs01(msgtype))
    else:
        return
    if have != digest:
        log.warning(
            "%s: the bag's definition of %s differs from the standard one (hash %s, expected %s); "
            "decoding it as the standard type",
            col.where, msgtype, _clip(digest, 80), have,
        )


# ------------------------------------------------------------------ mapped CSV


def _read_csv_mapped(
    path: Path, mapping: Mapping, offset_s: float
) -> tuple[ControlSeries, npt.NDArray[np.int64]]:
    offset_us = _offset_to_us(offset_s)
    if mapping.time is not None and mapping.time.field is None:  # pragma: no cover - parse_mapping forbids it
        raise ConfigError("control mapping: time must come from a column")
    name = str(path)
    times, flat = _read_log(path, lambda fh: _parse_mapped(fh, name, mapping))
    times_us = np.frombuffer(times, dtype=np.int64) + np.int64(offset_us)
    values = np.frombuffer(flat, dtype=np.float64).reshape(-1, len(COMMAND_NAMES))
    values, clipped = _clip_values(values, name)
    series = ControlSeries(times_us, values, name)
    log.debug("read %d control samples from %s with mapping %s", len(series), name, mapping.spec())
    return series, clipped


def _parse_mapped(fh: BinaryIO, name: str, mapping: Mapping) -> tuple[array.array[int], array.array[float]]:
    """Like :func:`stabcli.io.logs.series._parse`, with columns chosen by ``mapping``."""
    time_src = mapping.time if mapping.time is not None else Source("time")
    sources = (time_src, *mapping.commands())
    labels = ("time", *COMMAND_NAMES)
    lines = _Lines(fh, name)
    first = ""
    for line in lines:
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            first = line
            break
    else:
        raise ControlLogError(f"{name}: empty file (no header)")
    skipped = lines.line_no - 1
    reader = csv.reader(itertools.chain([first], lines), strict=True)
    times: array.array[int] = array.array("q")
    flat: array.array[float] = array.array("d")
    try:
        header = [h.strip() for h in next(reader)]
        columns = _mapped_columns(header, sources, labels, name, skipped + reader.line_num)
        blank_line = 0
        prev_us = 0
        for row in reader:
            line_no = skipped + reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                blank_line = blank_line or line_no
                continue
            where = f"{name} line {line_no}"
            if blank_line:
                raise ControlLogError(f"{name} line {blank_line}: blank line inside the data (allowed only at the end)")
            if row[0].lstrip().startswith("#"):
                raise ControlLogError(f"{where}: comment lines are allowed only before the header")
            if len(row) != len(header):
                raise ControlLogError(f"{where}: expected {len(header)} fields, found {len(row)}")
            mapped: list[float] = []
            for label, src, col in zip(labels, sources, columns):
                if col is None:
                    mapped.append(src.scale)
                    continue
                raw = _number(row[col], header[col], where)
                v = raw * src.scale
                if not math.isfinite(v):
                    raise ControlLogError(f"{where}: {label} = {src.scale!r} * {raw!r} is not finite")
                mapped.append(v)
            time_s = mapped[0]
            if abs(time_s) > MAX_ABS_TIME_S:
                raise ControlLogError(
                    f"{where}: time ({time_src}) = {time_s} s is out of range "
                    f"(|time| must be <= {MAX_ABS_TIME_S:g} s)"
                )
            t_us = round(time_s * 1_000_000)
            if times and t_us < prev_us:
                raise ControlLogError(
                    f"{where}: time goes backwards ({_format_s(t_us)} s after {_format_s(prev_us)} s)"
                )
            flat.extend(mapped[1:])
            times.append(t_us)
            prev_us = t_us
    except csv.Error as exc:
        where = f"{name} line {skipped + reader.line_num}"
        if "field limit" in str(exc):
            raise ControlLogError(f"{where}: field longer than {csv.field_size_limit()} characters") from None
        raise ControlLogError(f"{where}: malformed CSV ({exc})") from None
    if not times:
        raise ControlLogError(f"{name}: no data rows")
    return times, flat


def _mapped_columns(
    header: list[str], sources: Sequence[Source], labels: Sequence[str], name: str, line_no: int
) -> list[int | None]:
    """Column index of each source (``None`` for constants)."""
    missing = [
        f"'{_show_name(s.field)}' (for {label}={s})"
        for label, s in zip(labels, sources)
        if s.field is not None and s.field not in header
    ]
    if missing:
        shown = _clip(", ".join(_show_name(h) for h in header), 200)
        raise ControlLogError(f"{name}: missing column(s) {', '.join(missing)} (header has: {shown})")
    out: list[int | None] = []
    for s in sources:
        if s.field is None:
            out.append(None)
            continue
        if header.count(s.field) > 1:
            raise ControlLogError(f"{name} line {line_no}: column '{_show_name(s.field)}' appears more than once")
        out.append(header.index(s.field))
    return out
