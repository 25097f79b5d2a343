"""Control commands from ROS logs: MCAP files, ROS 1 bags and ROS 2 bag folders.

Many drones flown through ROS log the pilot's (or the planner's) commands as
``geometry_msgs/Twist`` messages on ``/cmd_vel``. :func:`read_ros_log` reads
them from

* an ``.mcap`` file: ROS 2 CDR messages (decoded with ``mcap`` and
  ``mcap-ros2-support``), JSON-encoded messages (channels with message
  encoding ``json``) or ROS 1 messages (channels with message encoding
  ``ros1``, decoded with ``rosbags``);
* a ROS 1 ``.bag`` file or a ROS 2 bag folder (a directory holding
  ``metadata.yaml`` and ``.db3`` or ``.mcap`` files), read with ``rosbags``
  (pure Python);

maps each message to the four commands through a
:class:`~stabcli.io.logs.mapping.Mapping` (by default
:data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`, the AR.Drone convention),
clips them to ``[-1, 1]`` and returns a :class:`RosControls` holding a
:class:`~stabcli.io.logs.series.ControlSeries`. The packages are in stabcli's
default install (pure Python, small; ``stabcli[ros]`` remains as an alias);
they are imported only when a log of that format is read. Telling the format of a file, and reading CSV logs,
is the job of :mod:`stabcli.io.logs.reader` and :mod:`stabcli.io.logs.csvlog`.

Message types
-------------
``geometry_msgs/msg/Twist`` (ROS 1: ``geometry_msgs/Twist``), timed by the log
time (when the message was recorded), and ``geometry_msgs/msg/TwistStamped``,
timed by its ``header.stamp`` (by the log time instead when any stamp is
zero, i.e. unset). The mapping's ``time`` forces one: ``log`` or
``header.stamp``. Other types on the topic are rejected.

Time
----
ROS times are absolute (nanoseconds since the epoch). :class:`RosControls`
keeps the absolute time of the first message (:attr:`RosControls.start_ns`)
and a series whose time 0 is that first message, in integer microseconds
(rounded to the nearest); :func:`stabcli.io.logs.reader.read_controls` then
adds the offset, so video time = time since the first message + ``offset_s``.

Limits
------
MCAP chunks are decompressed one at a time, and only when their size (the
chunk's ``uncompressed_size`` and, for zstd, the frame header's content size)
is within :func:`chunk_limit`: ``max(64 MiB, 200 x the file size)``, at most
1 GiB. A chunk beyond it (a decompression bomb) is refused before anything is
allocated for it: ``log.mcap: chunk at offset 29 would expand to 3.0 GiB
(limit 64 MiB): refused``. An MCAP can be read from a pipe (scanned front to
back; the limit then grows with the bytes read so far); a bag cannot.

Errors
------
Every problem with a log raises :class:`~stabcli.errors.ControlLogError` with
a one-line message that starts with the path, e.g.
``log.mcap: no topic '/cmd_vel' (topics: /imu [sensor_msgs/msg/Imu])``.
Message indices in messages count from 0, in the order the log stores the
messages of the topic (the series itself is sorted by time). Bad options (a bad
mapping spec, a missing optional package) raise
:class:`~stabcli.errors.ConfigError`.
"""

from __future__ import annotations

import array
import dataclasses
import functools
import importlib
import io
import json
import logging
import math
import os
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal, cast

import numpy as np

from stabcli.errors import ConfigError, ControlLogError, StabcliError
from stabcli.io.logs.mapping import DEFAULT_MAPPING, Mapping, Source, as_mapping
from stabcli.io.logs.messages import clip_text, format_s, read_error, show_name
from stabcli.io.logs.series import MAX_ABS_TIME_S, ControlSeries, clip_commands
from stabcli.io.logs.stream import Readable
from stabcli.types import COMMAND_NAMES

__all__ = [
    "BAG1_MAGIC",
    "CHUNK_RATIO",
    "DEFAULT_TOPIC",
    "MAX_CHUNK_BYTES",
    "MCAP_MAGIC",
    "MIN_CHUNK_LIMIT",
    "SUPPORTED_TYPES",
    "RosControls",
    "RosFormat",
    "chunk_limit",
    "needs_regular_file",
    "read_ros_log",
    "ros_mapping",
]

log = logging.getLogger(__name__)

RosFormat = Literal["mcap", "rosbag1", "rosbag2"]
"""The ROS log formats: an MCAP file, a ROS 1 bag, a ROS 2 bag folder."""

DEFAULT_TOPIC = "/cmd_vel"
"""The topic read when none is given."""

SUPPORTED_TYPES: tuple[str, ...] = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
"""Message types accepted on the topic (ROS 1 names without ``/msg/`` too)."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first (and last) bytes of an MCAP file."""

BAG1_MAGIC = b"#ROSBAG V2.0\n"
"""The first bytes of a ROS 1 bag (format version 2.0, the only one read)."""

_INSTALL_HINT = "pip install 'stabcli[ros]'"
_NS_PER_S = 1_000_000_000
_NS_PER_US = 1_000
_MAX_TOPICS_SHOWN = 20
_TIME_LOG = "log"
_TIME_STAMP = "header.stamp"

MIN_CHUNK_LIMIT = 64 << 20
"""An MCAP chunk may always expand to this many bytes (see :func:`chunk_limit`)."""

CHUNK_RATIO = 200
"""An MCAP chunk may expand to this many times the file's size (see :func:`chunk_limit`)."""

MAX_CHUNK_BYTES = 1 << 30
"""No MCAP chunk may expand beyond this (1 GiB), nor a record read from a stream be longer."""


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


def ros_mapping(mapping: Mapping | str | None) -> Mapping:
    """Return the mapping to read a ROS log with, checking its time source.

    Parameters
    ----------
    mapping : Mapping or str or None
        A :class:`~stabcli.io.logs.mapping.Mapping`, a spec for
        :func:`~stabcli.io.logs.mapping.parse_mapping` (overriding
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`), or ``None`` for
        :data:`~stabcli.io.logs.mapping.DEFAULT_MAPPING`.

    Returns
    -------
    Mapping

    Raises
    ------
    ConfigError
        If the spec is bad, or ``time`` is neither ``log`` nor ``header.stamp``.
    """
    maps = as_mapping(mapping, DEFAULT_MAPPING)
    _check_ros_time(maps)
    return maps


def read_ros_log(
    path: Path,
    fmt: RosFormat,
    *,
    topic: str = DEFAULT_TOPIC,
    mapping: Mapping | str | None = None,
    stream: Readable | None = None,
) -> RosControls:
    """Read control commands from an MCAP file, a ROS 1 bag or a ROS 2 bag folder of a known format.

    Parameters
    ----------
    path : pathlib.Path
        The log: an MCAP file, a ROS 1 ``.bag``, or a ROS 2 bag folder (or
        its ``metadata.yaml`` or a ``.db3`` file in it).
    fmt : {"mcap", "rosbag1", "rosbag2"}
        Its format (:func:`stabcli.io.logs.reader.detect_format` tells it).
    topic : str, optional
        The topic holding ``Twist`` or ``TwistStamped`` messages.
    mapping : Mapping or str or None, optional
        As for :func:`ros_mapping`.
    stream : Readable or None, optional
        The log already open, when it is not a regular file (a pipe or FIFO,
        read once, front to back); ``path`` then only names it. Only MCAP can
        be read so: it is scanned record by record without its summary.

    Returns
    -------
    RosControls
        The series starts at time 0 (the first message); ``start_ns`` is the
        absolute time of that message.

    Raises
    ------
    ControlLogError
        If the log cannot be read, is not of format ``fmt``, is truncated or
        corrupt, has no such topic, no messages on it or an unsupported type
        on it, or holds a non-finite or non-numeric value; or it is a bag
        given as a stream. The message starts with the path.
    ConfigError
        If the mapping spec is bad or the package needed for the format is
        not installed.
    """
    collector = _Collector(str(path), topic, ros_mapping(mapping))
    if stream is not None:
        if fmt != "mcap":
            raise needs_regular_file(str(path), fmt)
        _read_mcap_stream(stream, topic, collector)
    elif fmt == "mcap":
        _read_mcap(path, topic, collector)
    else:
        _read_rosbag(path, fmt, topic, collector)
    return collector.finish(fmt)


def needs_regular_file(name: str, fmt: RosFormat) -> ControlLogError:
    """The error for a bag given as a pipe, FIFO or device (bags are read by seeking)."""
    if fmt == "rosbag1":
        what = "a ROS 1 bag needs a regular file (it is read by seeking"
    else:
        what = "a ROS 2 bag needs its folder (metadata.yaml and its storage files, read by seeking"
    return ControlLogError(f"{name}: {what}, and this is a pipe, FIFO or device); save it to a file first")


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
    if t is not None and (t.field not in (_TIME_LOG, _TIME_STAMP) or t.scale != 1.0 or t.offset):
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
        return f"{self.name}: topic '{show_name(self.topic)}'"

    def kind(self, msgtype: str) -> _Kind:
        """Check a type of the topic; raise for an unsupported one."""
        kind = _kind_of(msgtype)
        if kind is None:
            raise ControlLogError(
                f"{self.where} has message type {show_name(msgtype) if msgtype else '(unknown)'}, "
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
                    f"{self.where} message {i}: {cname} ({'.'.join(parts)}) is not a number: {clip_text(repr(raw))}"
                )
            scaled = src.value(v)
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
                shown = clip_text(", ".join(fields), 200) if fields else "none"
                raise ControlLogError(
                    f"{self.where} message {i}: no field '{show_name(src.field)}' for {cname}={src} "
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
        values, clipped = clip_commands(values, self.where)
        series = ControlSeries(rel_us, values, self.name)
        log.debug(
            "%s: read %d %s messages (%s, start %d ns, %s s long)",
            self.where, n, type_text, source, start_ns, format_s(int(rel_us[-1])),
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


def _describe(exc: BaseException) -> str:
    """A library exception as a short single line."""
    text = " ".join(str(exc).split())
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    name = type(exc).__name__
    return clip_text(f"{name}: {text}" if text else name, 160)


def _missing_package(what: str, packages: str) -> ConfigError:
    return ConfigError(f"reading {what} needs the package(s) {packages}: {_INSTALL_HINT}")


def _topic_list(topics: dict[str, list[str]]) -> str:
    if not topics:
        return "the log has no topics"
    items = [
        f"{show_name(t)} [{', '.join(show_name(x) for x in types) or 'unknown type'}]"
        for t, types in sorted(topics.items())
    ]
    more = len(items) - _MAX_TOPICS_SHOWN
    shown = ", ".join(items[:_MAX_TOPICS_SHOWN])
    return f"topics: {shown}" + (f", and {more} more" if more > 0 else "")


def _no_topic(name: str, topic: str, topics: dict[str, list[str]]) -> ControlLogError:
    return ControlLogError(f"{name}: no topic '{show_name(topic)}' ({_topic_list(topics)})")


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
        from mcap.reader import SeekingReader
        from mcap.records import Message
    except ImportError as exc:
        raise _missing_package("MCAP files", "mcap, mcap-ros2-support") from exc
    name = str(path)
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            if size == 0:
                raise ControlLogError(f"{name}: empty file, not an MCAP file")
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise ControlLogError(f"{name}: not an MCAP file (it does not start with the MCAP magic bytes)")
            fh.seek(-len(MCAP_MAGIC), os.SEEK_END)
            if size < 2 * len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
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
            if summary is not None and summary.channels and summary.chunk_indexes:
                # The chunks that may hold the topic, in file order (the
                # collector sorts by the chosen time itself), each checked
                # against the chunk limit before it is decompressed.
                limit = chunk_limit(size)
                for index in sorted(summary.chunk_indexes, key=lambda c: int(c.chunk_start_offset)):
                    if index.message_index_offsets and not decoders.keys() & index.message_index_offsets.keys():
                        continue
                    offset = int(index.chunk_start_offset)
                    for record in _chunk_records(_chunk_at(fh, offset, size, name), name, offset, limit):
                        if isinstance(record, Message) and record.channel_id in decoders:
                            tname, decode = decoders[record.channel_id]
                            col.add(tname, record.log_time, decode, record.data)
            else:  # no summary section, no channels or no chunk index in it: scan the whole file
                fh.seek(0)
                known = summary if summary is not None and summary.channels else None
                _scan_mcap(_Counted(fh), topic, col, size=size, summary=known, decoders=decoders)
    except StabcliError:
        raise
    except OSError as exc:
        raise read_error(name, exc) from exc
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this MCAP file") from exc
    except Exception as exc:  # mcap raises many kinds (struct, zstd, lz4, ...) on bad bytes
        raise ControlLogError(f"{name}: corrupt MCAP file ({_describe(exc)})") from exc


def chunk_limit(known_size: int) -> int:
    """The largest decompressed MCAP chunk read from a log of ``known_size`` bytes.

    ``max(MIN_CHUNK_LIMIT, CHUNK_RATIO * known_size)``, at most
    :data:`MAX_CHUNK_BYTES`. Writers cut chunks of about 1 to 4 MiB, and
    control messages compress perhaps tenfold; a chunk beyond this is a
    decompression bomb (or corrupt), refused before it is decompressed.
    ``known_size`` is the file size, or for a stream the bytes read so far.
    """
    return min(MAX_CHUNK_BYTES, max(MIN_CHUNK_LIMIT, CHUNK_RATIO * known_size))


def _size_text(n: int) -> str:
    """A byte count in binary units: ``64 MiB``, ``3.0 GiB``, ``512 bytes``."""
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << shift:
            v = n / (1 << shift)
            return f"{v:.0f} {unit}" if v == int(v) else f"{v:.1f} {unit}"
    return f"{n} bytes"


def _chunk_at(fh: Any, offset: int, size: int, name: str) -> Any:
    """The Chunk record at ``offset`` (from the summary's chunk index), read within the file."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Chunk

    if not 0 <= offset <= size - 9:
        raise ControlLogError(f"{name}: corrupt MCAP file (a chunk index points to offset {offset}, outside the file)")
    fh.seek(offset)
    opcode, length = struct.unpack("<BQ", fh.read(9))
    if opcode != Opcode.CHUNK:
        raise ControlLogError(f"{name}: corrupt MCAP file (no chunk at offset {offset}, where the chunk index points)")
    if length > size - offset - 9:
        raise ControlLogError(f"{name}: corrupt MCAP file (the chunk at offset {offset} runs past the end of the file)")
    return Chunk.read(ReadDataStream(io.BytesIO(fh.read(length))))


def _chunk_records(chunk: Any, name: str, offset: int, limit: int) -> list[Any]:
    """The records of an MCAP chunk, decompressed only when they fit ``limit`` bytes.

    The size is taken from the chunk record (``uncompressed_size``) and, for
    zstd, from the frame header too (the size the decompressor allocates);
    either beyond ``limit`` is refused. The records are then parsed by mcap's
    own :func:`mcap.stream_reader.breakup_chunk` (CRC checked).
    """
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    declared = int(chunk.uncompressed_size)
    where = f"{name}: chunk at offset {offset}"

    def refuse(n: int) -> ControlLogError:
        return ControlLogError(f"{where} would expand to {_size_text(n)} (limit {_size_text(limit)}): refused")

    if declared > limit:
        raise refuse(declared)
    compression: str = chunk.compression
    try:
        if compression == "":
            data = chunk.data
        elif compression == "zstd":
            data = _zstd_chunk(chunk.data, declared, where, refuse)
        elif compression == "lz4":
            data = _lz4_chunk(chunk.data, declared, where, refuse)
        else:
            raise ControlLogError(f"{where}: unsupported compression {show_name(compression)!r} (supported: zstd, lz4)")
        if len(data) != declared:
            raise ControlLogError(
                f"{where}: corrupt MCAP file (the chunk holds {len(data)} bytes, its header says {declared})"
            )
        plain = Chunk(compression="", data=data, message_start_time=chunk.message_start_time,
                      message_end_time=chunk.message_end_time, uncompressed_crc=chunk.uncompressed_crc,
                      uncompressed_size=declared)
        return list(breakup_chunk(plain, validate_crc=True))
    except MemoryError as exc:
        raise ControlLogError(
            f"{where}: not enough memory to read it ({_size_text(declared)} decompressed)"
        ) from exc


def _zstd_chunk(data: bytes, declared: int, where: str, refuse: Callable[[int], ControlLogError]) -> bytes:
    try:
        import zstandard
    except ImportError as exc:
        raise _missing_package("zstd-compressed MCAP files", "zstandard") from exc
    framed = int(zstandard.frame_content_size(data))  # -1: not in the frame header
    if framed >= 0 and framed != declared:
        raise refuse(framed) if framed > declared else ControlLogError(
            f"{where}: corrupt MCAP file (its zstd frame holds {framed} bytes, the chunk says {declared})"
        )
    # With the size in the frame header the decompressor allocates exactly
    # that; without it, max_output_size bounds the output.
    return bytes(zstandard.ZstdDecompressor().decompress(data, max_output_size=max(declared, 1)))


def _lz4_chunk(data: bytes, declared: int, where: str, refuse: Callable[[int], ControlLogError]) -> bytes:
    try:
        lz4_frame: Any = importlib.import_module("lz4.frame")
    except ImportError as exc:
        raise _missing_package("lz4-compressed MCAP files", "lz4") from exc
    framed = int(lz4_frame.get_frame_info(data).get("content_size") or 0)  # 0: not in the frame header
    if framed and framed != declared:
        raise refuse(framed) if framed > declared else ControlLogError(
            f"{where}: corrupt MCAP file (its lz4 frame holds {framed} bytes, the chunk says {declared})"
        )
    out = bytes(lz4_frame.LZ4FrameDecompressor().decompress(data, max_length=declared + 1))
    if len(out) > declared:  # bounded: never more than one byte beyond the declared size
        raise ControlLogError(f"{where}: corrupt MCAP file (it expands to more than the {declared} bytes it declares)")
    return out


def _read_mcap_stream(stream: Readable, topic: str, col: _Collector) -> None:
    """Feed the messages of ``topic`` in an MCAP stream (a pipe, read once) to ``col``."""
    try:
        from mcap.exceptions import EndOfFile, InvalidMagic
    except ImportError as exc:
        raise _missing_package("MCAP files", "mcap, mcap-ros2-support") from exc
    name = col.name
    counted = _Counted(stream)
    try:
        _scan_mcap(counted, topic, col, size=None)
    except StabcliError:
        raise
    except OSError as exc:
        raise read_error(name, exc) from exc
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this MCAP stream") from exc
    except (EndOfFile, InvalidMagic) as exc:
        if counted.count == 0:
            raise ControlLogError(f"{name}: empty file, not an MCAP file") from exc
        if isinstance(exc, InvalidMagic) and counted.count <= len(MCAP_MAGIC):
            raise ControlLogError(
                f"{name}: not an MCAP file (it does not start with the MCAP magic bytes)"
            ) from exc
        raise ControlLogError(
            f"{name}: truncated or incomplete MCAP stream (it ends after {counted.count} bytes, "
            "before the MCAP footer; was the recording interrupted?)"
        ) from exc
    except Exception as exc:  # mcap raises many kinds (struct, zstd, lz4, ...) on bad bytes
        raise ControlLogError(f"{name}: corrupt MCAP stream ({_describe(exc)})") from exc


class _Counted:
    """A binary stream that counts the bytes read from it."""

    def __init__(self, fh: Readable) -> None:
        self._fh = fh
        self.count = 0

    def read(self, n: int = -1) -> bytes:
        data = self._fh.read(n)
        self.count += len(data)
        return data


def _scan_mcap(
    fh: _Counted,
    topic: str,
    col: _Collector,
    *,
    size: int | None,
    summary: Any = None,
    decoders: dict[int, tuple[str, Callable[[bytes], Any]]] | None = None,
) -> None:
    """Read an MCAP front to back (no summary needed) and feed the messages of ``topic`` to ``col``.

    ``size``: the file's size, or ``None`` for a stream (a record may then be
    up to :data:`MAX_CHUNK_BYTES` long, and a chunk's limit grows with the
    bytes read so far). Chunks are checked by :func:`chunk_limit` before they
    are decompressed. ``summary`` and ``decoders``: the channels, schemas and
    decoders of a summary section already read (one without chunk indexes).
    """
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    name = col.name
    reader = StreamReader(cast(IO[bytes], fh), emit_chunks=True, validate_crcs=True,
                          record_size_limit=size if size is not None else MAX_CHUNK_BYTES)
    schemas: dict[int, Any] = dict(summary.schemas) if summary is not None else {}
    channels: dict[int, Any] = dict(summary.channels) if summary is not None else {}
    decoders = {} if decoders is None else decoders
    seen: dict[str, list[str]] = {}

    def take(record: Any) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.schema_id != 0 and record.schema_id not in schemas:
                raise ControlLogError(f"{name}: corrupt MCAP file (channel {record.id} has no schema record)")
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise ControlLogError(
                    f"{name}: corrupt MCAP file (a message on channel {record.channel_id}, which has no channel record)"
                )
            schema = schemas.get(channel.schema_id) if channel.schema_id else None
            if channel.topic != topic:
                types = seen.setdefault(channel.topic, [])
                if schema is not None and schema.name not in types:
                    types.append(schema.name)
                return
            if channel.id not in decoders:
                decoders[channel.id] = _mcap_decoder(col, channel, schema)
            tname, decode = decoders[channel.id]
            col.add(tname, record.log_time, decode, record.data)

    for record in reader.records:
        if isinstance(record, Chunk):
            # The offset of the chunk record: where the reader stands, less the record.
            length = 9 + 40 + len(record.compression.encode()) + len(record.data)
            limit = chunk_limit(size if size is not None else fh.count)
            for inner in _chunk_records(record, name, fh.count - length, limit):
                take(inner)
        else:
            take(record)
    if not decoders:
        raise _no_topic(name, topic, seen)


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
            f"{col.where}: channel with message encoding {show_name(encoding)!r} has no schema (type unknown)"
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
        f"{col.where}: message encoding {show_name(encoding)!r} is not supported (supported: cdr, json, ros1)"
    )


# ------------------------------------------------------------------ rosbags


def _read_rosbag(path: Path, fmt: RosFormat, topic: str, col: _Collector) -> None:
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
                head = fh.read(len(BAG1_MAGIC))
        except OSError as exc:
            raise read_error(name, exc) from None
        if not head:
            raise ControlLogError(f"{name}: empty file, not a ROS bag")
        if head != BAG1_MAGIC:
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
            col.where, msgtype, clip_text(digest, 80), have,
        )
