"""The mapping language: where each command (and the time) of a control log comes from.

A :class:`Mapping` holds one :class:`Source` per command (roll, pitch, yaw,
altitude) and optionally one for the time. The CSV reader
(:mod:`stabcli.io.logs.csvlog`) reads a source as a column name, the ROS
readers (:mod:`stabcli.io.logs.ros`) as a message field path. This module only
parses and prints mappings; it reads no files.

Mapping specs
-------------
:func:`parse_mapping` reads comma-separated ``NAME=SOURCE`` items; ``NAME`` is
``roll``, ``pitch``, ``yaw``, ``altitude`` or ``time``, and any subset
overrides the base mapping (:data:`DEFAULT_MAPPING` for ROS logs,
:data:`CSV_MAPPING`, the columns of the same names, for CSV files). A
``SOURCE`` is

* a field path of the message (``linear.y``; in a ``TwistStamped`` both
  ``linear.y`` and ``twist.linear.y`` work), a field of a flight-controller
  log (``rcCommand[0]``, ``C1``, ``roll``) or, for a CSV file, a column name;
* optionally signed and scaled: ``-linear.y``, ``-0.5*linear.y``,
  ``2*-Roll``, ``rcCommand[0]/500``;
* optionally offset, in parentheses: ``(C1-1500)/500``, ``-2*(thrust_body[2]+0.5)``
  (the value is ``factor * (field + offset) / divisor``);
* or a number within ``[-1, 1]``, a constant command (``altitude=0``).

Items named after a motion channel (``angle``, ``scale``, ``x``, ``y``) are
not log items: ``angle=roll`` or ``x=roll+yaw`` or ``scale=none`` say which
commands drive that channel of the vehicle model (Table 1 is the default
model's choice, not a law); :func:`split_channel_items` separates them before
the log is read.

(So a CSV column whose name is a number, starts with ``(``, ends with ``/``
and a number, or contains ``,``, ``=`` or ``*``, cannot be mapped.)

``time`` names the time column of a CSV file (in seconds, optionally scaled:
``time=0.001*t_ms``; without it the column :data:`TIME_COLUMN`); for ROS logs
it is ``log`` (the log time) or ``header.stamp``. The readers clip the mapped
commands to ``[-1, 1]`` (the number clipped is logged as a warning and
reported); a non-finite value is an error.

Default mapping
---------------
:data:`DEFAULT_MAPPING`, for ``geometry_msgs/Twist`` messages, follows the
AR.Drone ROS driver (``ardrone_autonomy``, ``teleop_twist.cpp``), which sends
``-linear.y``, ``-linear.x``, ``linear.z`` and ``-angular.z`` to the SDK's roll
(+ right), pitch (+ backward), vertical speed (+ up) and yaw (+ right).
stabcli's convention is roll > 0 moves right, pitch > 0 flies forward, yaw > 0
turns right (clockwise seen from above) and altitude > 0 climbs; ROS (REP 103)
has x forward, y left, z up and positive rotations counterclockwise seen from
above:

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

Errors
------
A bad spec raises :class:`~stabcli.errors.ConfigError` with a one-line
message that quotes the item.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass

from stabcli.errors import ConfigError
from stabcli.io.logs.messages import clip_text
from stabcli.types import CHANNEL_NAMES, COMMAND_NAMES

__all__ = [
    "CSV_MAPPING",
    "DEFAULT_MAPPING",
    "TIME_COLUMN",
    "Mapping",
    "Source",
    "as_mapping",
    "check_map_spec",
    "not_finite",
    "number_text",
    "parse_mapping",
    "split_channel_items",
]

TIME_COLUMN = "time"
"""The time column of a CSV log (seconds) when the mapping names none."""

_NUMBER = re.compile(r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")
_MAPPING_KEYS = (*COMMAND_NAMES, "time")


@dataclass(frozen=True)
class Source:
    """Where one mapped value comes from: ``scale * field``, or a constant.

    The mapped value is ``scale * (field + offset)``.

    Parameters
    ----------
    field : str or None
        A message field path (``"linear.y"``), a log field (``"rcCommand[0]"``)
        or a CSV column name; ``None`` for a constant.
    scale : float, optional
        Factor applied to the field (its sign included); the constant itself
        when ``field`` is ``None``.
    offset : float, optional
        Added to the field before the factor (``(C1-1500)/500`` has offset
        -1500 and scale 0.002); 0 for a constant.
    """

    field: str | None
    scale: float = 1.0
    offset: float = 0.0

    def value(self, raw: float) -> float:
        """Return the mapped value of one raw field value: ``scale * (raw + offset)``."""
        return self.scale * (raw + self.offset) if self.offset else self.scale * raw

    def __str__(self) -> str:
        """Return the source in mapping-spec syntax (it parses back to itself)."""
        if self.field is None:
            return repr(float(self.scale))
        body = self.field
        if self.offset:
            body = f"({self.field}{'+' if self.offset > 0 else '-'}{number_text(abs(self.offset))})"
        if self.scale == 1.0:
            return body
        if self.scale == -1.0:
            return f"-{body}"
        return f"{float(self.scale)!r}*{body}"


def number_text(x: float) -> str:
    """A number as a spec and a message show it: ``1500`` rather than ``1500.0`` (it parses back to ``x``).

    Examples
    --------
    >>> number_text(1500.0), number_text(-0.5), number_text(1e308)
    ('1500', '-0.5', '1e+308')
    """
    text = repr(float(x))
    return text.removesuffix(".0")


def not_finite(label: str, src: Source, raw: float) -> str:
    """Why the value ``src`` maps ``raw`` to is not finite, in plain numbers: the field's value or the arithmetic.

    Examples
    --------
    >>> not_finite("yaw", Source("rcCommand[2]", 1e308), -71.0)
    'yaw=1e+308*rcCommand[2] overflows: rcCommand[2] = -71 is finite, 1e+308 * -71 is not'
    >>> not_finite("roll", Source("C1", 0.002, -1500.0), math.nan)
    'roll=0.002*(C1-1500) is not finite: C1 = nan'
    """
    item = f"{label}={src}"
    if not math.isfinite(raw):
        return f"{item} is not finite: {src.field} = {number_text(raw)}"
    shown = number_text(raw)
    if src.offset:
        shown = f"({shown} {'+' if src.offset > 0 else '-'} {number_text(abs(src.offset))})"
    return f"{item} overflows: {src.field} = {number_text(raw)} is finite, {number_text(src.scale)} * {shown} is not"


@dataclass(frozen=True)
class Mapping:
    """How the four commands (and the time) are taken from a log.

    Parameters
    ----------
    roll, pitch, yaw, altitude : Source
        The source of each command.
    time : Source or None, optional
        CSV: the time column in seconds (``None``: the column
        :data:`TIME_COLUMN`). ROS: ``Source("log")`` or
        ``Source("header.stamp")`` (``None``: the header stamp for
        ``TwistStamped`` messages, else the log time).
    """

    roll: Source
    pitch: Source
    yaw: Source
    altitude: Source
    time: Source | None = None

    def commands(self) -> tuple[Source, Source, Source, Source]:
        """Return the command sources in the order of :data:`~stabcli.types.COMMAND_NAMES`."""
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
            raise ConfigError(f"control mapping item {clip_text(item.strip())!r} is not NAME=SOURCE (in {spec!r})")
        if key not in _MAPPING_KEYS:
            raise ConfigError(
                f"control mapping: unknown name {clip_text(key)!r} (expected one of {', '.join(_MAPPING_KEYS)})"
            )
        if key in overrides:
            raise ConfigError(f"control mapping: {key!r} is given more than once")
        overrides[key] = _parse_source(key, text)
    return dataclasses.replace(base, **overrides)


def split_channel_items(spec: str | None) -> tuple[str | None, dict[str, tuple[str, ...]]]:
    """Split a ``--map`` spec into its log items and its channel items.

    A channel item ``CHANNEL=COMMAND[+COMMAND...]`` or ``CHANNEL=none``
    (``CHANNEL`` one of angle, scale, x, y) says which commands drive a
    motion channel of the vehicle model (``angle=roll``: the roll stick
    rotates the image, as on an acro FPV quad); the other items are the
    log mapping of this module.

    Returns
    -------
    log_spec : str or None
        The remaining items (``None`` when there are none).
    channels : dict
        Channel -> its commands (empty tuple: ``none``, no command drives it).

    Raises
    ------
    ConfigError
        A channel item names an unknown command, a command twice, or a channel twice.
    """
    if spec is None:
        return None, {}
    rest: list[str] = []
    channels: dict[str, tuple[str, ...]] = {}
    for item in spec.split(","):
        key, sep, text = item.partition("=")
        key = key.strip()
        if key not in CHANNEL_NAMES or not sep:
            rest.append(item)
            continue
        if key in channels:
            raise ConfigError(f"control mapping: channel {key!r} is given more than once")
        body = text.strip()
        if body.lower() == "none":
            channels[key] = ()
            continue
        cmds = tuple(c.strip() for c in body.split("+"))
        if not cmds or any(c not in COMMAND_NAMES for c in cmds) or len(set(cmds)) != len(cmds):
            raise ConfigError(
                f"control mapping {key}={clip_text(body)!r}: a channel item names the commands that drive the "
                f"channel, joined by '+' ({', '.join(COMMAND_NAMES)}, each once), or none; e.g. angle=roll, x=roll+yaw")
        channels[key] = cmds
    log_spec = ",".join(rest).strip()
    return (log_spec or None), channels


def as_mapping(mapping: Mapping | str | None, base: Mapping) -> Mapping:
    """Return ``mapping`` as a :class:`Mapping`: ``base`` for ``None``, a spec parsed over ``base``.

    Parameters
    ----------
    mapping : Mapping or str or None
        A mapping (returned as it is), a spec for :func:`parse_mapping`, or ``None``.
    base : Mapping
        The mapping a spec overrides, and the result for ``None``.

    Returns
    -------
    Mapping

    Raises
    ------
    ConfigError
        If the spec is invalid.
    """
    if mapping is None:
        return base
    if isinstance(mapping, str):
        return parse_mapping(mapping, base=base)
    return mapping


def _parse_source(key: str, text: str) -> Source:
    """One SOURCE of a mapping spec (``[factor*][sign](path|number|(path+-number))[/divisor]``)."""
    where = f"control mapping {key}={clip_text(text.strip())!r}"
    body = text.strip()
    scale = 1.0
    head, slash, tail = body.rpartition("/")
    if slash and _NUMBER.fullmatch(tail.strip()) and head.strip():
        divisor = float(tail)
        if not math.isfinite(divisor) or divisor == 0.0:
            raise ConfigError(f"{where}: divisor {clip_text(tail.strip())!r} must be a finite, non-zero number")
        scale = 1.0 / divisor
        body = head.strip()
    if "*" in body:
        left, _, body = body.partition("*")
        left = left.strip()
        body = body.strip()
        if "*" in body:
            raise ConfigError(f"{where}: at most one '*' (FACTOR*SOURCE)")
        if not _NUMBER.fullmatch(left):
            raise ConfigError(f"{where}: scale factor {clip_text(left)!r} is not a number")
        factor = float(left)
        if not math.isfinite(factor):
            raise ConfigError(f"{where}: scale factor is not finite")
        scale *= factor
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
    offset = 0.0
    if body.startswith("("):
        body, offset = _parse_offset(body, where)
    if not math.isfinite(scale):
        raise ConfigError(f"{where}: the factor is not a finite number")
    return Source(body, scale + 0.0, offset + 0.0)


_UNSIGNED = re.compile(r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?")


def _parse_offset(body: str, where: str) -> tuple[str, float]:
    """``(FIELD+NUMBER)`` or ``(FIELD-NUMBER)``: the field and the offset added to it.

    The sign is the first ``+`` or ``-`` after which only a number follows
    (``(C1-1e-5)`` is ``C1`` less 1e-5, ``(a-b-5)`` is ``a-b`` less 5). Such a
    number holds at most one sign, in its exponent, so the sign is one of the
    last two in the body: a few scans of it, linear in its length whatever
    the spaces and signs in it.
    """
    inner = body[1:-1] if body.endswith(")") else None
    problem = ConfigError(f"{where}: expected (FIELD+NUMBER) or (FIELD-NUMBER) in parentheses")
    if inner is None:
        raise problem
    last = max(inner.rfind("+"), inner.rfind("-"))
    before = max(inner.rfind("+", 0, max(last, 0)), inner.rfind("-", 0, max(last, 0)))
    for sign_at in (before, last):
        if sign_at < 0:
            continue
        field = inner[:sign_at].strip()
        number = inner[sign_at + 1:].strip()
        if field and field[0] not in "+-" and _UNSIGNED.fullmatch(number):
            offset = float(number)
            if not math.isfinite(offset):
                raise ConfigError(f"{where}: the offset is not finite")
            return field, -offset if inner[sign_at] == "-" else offset
    raise problem


def check_map_spec(spec: str | None) -> tuple[str | None, dict[str, tuple[str, ...]]]:
    """Check the syntax of a whole ``--map`` spec, with no log: its channel items and its log items.

    What :func:`split_channel_items` returns, once every log item has parsed
    too (over :data:`CSV_MAPPING`: the syntax is that of every format). So a
    caller can refuse any spec error before a log is read. What depends on
    the log (a mapped field it lacks, ``time`` for a flight-controller log)
    is left to the reader.

    Parameters
    ----------
    spec : str or None
        The ``--map`` value (``None``: none given).

    Returns
    -------
    log_spec : str or None
        The log items (``None`` when there are none).
    channels : dict
        Channel -> its commands, as :func:`split_channel_items` gives them.

    Raises
    ------
    ConfigError
        For any syntax error of the spec, with the message
        :func:`split_channel_items` or :func:`parse_mapping` gives it
        (``control mapping roll='roll/0': divisor '0' must be a finite,
        non-zero number``).

    Examples
    --------
    >>> check_map_spec("roll=-Roll/500,angle=roll")
    ('roll=-Roll/500', {'angle': ('roll',)})
    """
    if spec is not None and not spec.strip():
        parse_mapping(spec)  # raises: an empty spec
    log_spec, channels = split_channel_items(spec)
    if log_spec is not None:
        parse_mapping(log_spec, base=CSV_MAPPING)
    return log_spec, channels
