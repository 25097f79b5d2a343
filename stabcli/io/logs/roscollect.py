"""ROS messages to commands: the collector the MCAP and bag readers feed, and the field walking it does.

:class:`Collector` takes the decoded messages of one topic (ROS message
objects or JSON dicts), maps each to the four commands through a
:class:`~stabcli.io.logs.mapping.Mapping`, and :meth:`Collector.finish` turns
them into a :class:`RosControls`. The readers, :mod:`stabcli.io.logs.mcaplog`
and :mod:`stabcli.io.logs.rosbag`, share the rest of this module: the
one-line description of a library exception, the missing-package and
no-topic errors and the ``rosbags`` type stores.
:func:`stabcli.io.logs.ros.read_ros_log` is the entry point.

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
"""

from __future__ import annotations

import array
import dataclasses
import functools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stabcli.errors import ConfigError, ControlLogError, StabcliError
from stabcli.io.logs.mapping import DEFAULT_MAPPING, Mapping, Source
from stabcli.io.logs.messages import clip_text, format_s, show_name
from stabcli.io.logs.series import MAX_ABS_TIME_S, ControlSeries, clip_commands
from stabcli.types import COMMAND_NAMES

__all__ = [
    "SUPPORTED_TYPES",
    "Collector",
    "RosControls",
    "RosFormat",
    "check_ros_time",
    "describe",
    "missing_package",
    "no_topic",
    "ros2_name",
    "typestore",
]

log = logging.getLogger(__name__)

RosFormat = Literal["mcap", "rosbag1", "rosbag2"]
"""The ROS log formats: an MCAP file, a ROS 1 bag, a ROS 2 bag folder."""

SUPPORTED_TYPES: tuple[str, ...] = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")
"""Message types accepted on the topic (ROS 1 names without ``/msg/`` too)."""

_INSTALL_HINT = "pip install 'stabcli[ros]'"
_NS_PER_S = 1_000_000_000
_NS_PER_US = 1_000
_MAX_TOPICS_SHOWN = 20
_TIME_LOG = "log"
_TIME_STAMP = "header.stamp"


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


def ros2_name(msgtype: str) -> str:
    """``geometry_msgs/Twist`` -> ``geometry_msgs/msg/Twist``."""
    t = msgtype.strip().replace("::", "/")
    pkg, _, rest = t.partition("/")
    return t if rest.startswith("msg/") else f"{pkg}/msg/{rest}"


def check_ros_time(mapping: Mapping) -> None:
    """Refuse a mapping whose time is neither the log time nor ``header.stamp``."""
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


class Collector:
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
            raise ControlLogError(f"{self.where} message {i}: cannot decode ({describe(exc)})") from exc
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


def describe(exc: BaseException) -> str:
    """A library exception as a short single line."""
    text = " ".join(str(exc).split())
    text = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    name = type(exc).__name__
    return clip_text(f"{name}: {text}" if text else name, 160)


def missing_package(what: str, packages: str) -> ConfigError:
    """The error for a ROS package that is not installed, naming what to install."""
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


def no_topic(name: str, topic: str, topics: dict[str, list[str]]) -> ControlLogError:
    """The error for a missing topic, listing the topics (and their types) the log has."""
    return ControlLogError(f"{name}: no topic '{show_name(topic)}' ({_topic_list(topics)})")


@functools.lru_cache(maxsize=2)
def typestore(ros1: bool) -> Any:
    """The ``rosbags`` type store of ROS 1 (Noetic) or ROS 2 (Humble) message definitions."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise missing_package("ROS 1 bags, ROS 2 bags and ros1/IDL-encoded MCAP channels", "rosbags") from exc
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
