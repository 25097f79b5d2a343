"""Control commands from PX4 ULog files (``.ulg``), read with ``pyulog``.

A ULog holds uORB topics, each a table of fields with a ``timestamp`` in
microseconds of the boot clock. ``--topic`` picks the topic (``NAME`` or
``NAME:INSTANCE`` for a multi-instance topic; instance 0 by default); three
have a default mapping, and any other can be read with ``--map``. Field
names are pyulog's (arrays flattened as ``thrust_body[2]``).

``manual_control_setpoint`` (the default): the sticks, already normalised.
PX4 1.14 and later name them ``roll, pitch, yaw, throttle`` (all in
``[-1, 1]``; roll + right, pitch + forward (nose down), yaw + clockwise seen
from above, throttle + up); earlier versions ``y, x, r, z`` (the same signs,
throttle ``z`` in ``[0, 1]``). The first set whose fields exist is used:

=========  ==========================  ============================
command    PX4 >= 1.14                 PX4 < 1.14
=========  ==========================  ============================
roll       ``roll``                    ``y``
pitch      ``pitch``                   ``x``
yaw        ``yaw``                     ``r``
altitude   ``throttle``                ``2*(z-0.5)``
=========  ==========================  ============================

``vehicle_rates_setpoint``: body rates in rad/s (FRD: roll + right, pitch +
nose up, yaw + clockwise), normalised by PX4's default acro maximum rates,
720 deg/s (``MC_ACRO_R_MAX``, ``MC_ACRO_P_MAX``: 12.567 rad/s, rounded up)
and 540 deg/s (``MC_ACRO_Y_MAX``: 9.4248 rad/s); the thrust
``thrust_body[2]`` (``-1..0``, negative up) around a hover thrust of 0.5:
``roll=roll/12.567, pitch=-pitch/12.567, yaw=yaw/9.4248,
altitude=-2*(thrust_body[2]+0.5)`` (PX4 before 1.10: ``altitude=2*(thrust-0.5)``).

``vehicle_attitude_setpoint``: the attitude setpoint, normalised by PX4's
default maximum tilt of 35 deg (``MPC_MAN_TILT_MAX``: 0.61087 rad) and yaw
rate of 150 deg/s (``MPC_MAN_Y_MAX``: 2.618 rad/s):
``roll=roll_body/0.61087, pitch=-pitch_body/0.61087,
yaw=yaw_sp_move_rate/2.618, altitude=-2*(thrust_body[2]+0.5)``. Logs of PX4
1.14 and later hold only the quaternion ``q_d``; ``roll_body``, ``pitch_body``
and ``yaw_body`` are then computed from it (ZYX Euler angles).

Clock
-----
``timestamp`` is the boot clock in microseconds. When the log holds a GPS
topic (``vehicle_gps_position`` or ``sensor_gps``) with ``time_utc_usec``,
the boot clock's UTC offset is the median of ``time_utc_usec - timestamp``
(within the receiver's latency, about 0.1 s), and ``start_ns`` is set.

Gyro
----
``FcControls.gyro`` holds the body rates (rad/s, FRD) of
``vehicle_angular_velocity.xyz`` (timed by its ``timestamp_sample`` when
logged), else of ``sensor_combined.gyro_rad``; ``None`` when neither is logged.

A file cut short is read up to its last whole message (``complete`` false in
the result); damaged messages are skipped, with a warning. Padding after the
last message (zeros, 0xFF or other bytes: :mod:`stabcli.io.logs.padding`) is
not given to pyulog; ``padding_bytes`` counts it.
"""

from __future__ import annotations

import io
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from stabcli.errors import ControlLogError, StabcliError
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
    report_extent,
    split_topic,
    usable_times,
)
from stabcli.io.logs.mapping import Mapping, Source, parse_mapping
from stabcli.io.logs.messages import read_error
from stabcli.io.logs.padding import Extent, Window, ulog_extent
from stabcli.io.logs.series import GyroSeries
from stabcli.io.logs.stream import is_stream

__all__ = ["DEFAULT_TOPIC", "PRESETS", "ULOG_MAGIC", "read_ulog"]

log = logging.getLogger(__name__)

ULOG_MAGIC = b"ULog\x01\x12\x35"
"""The first bytes of a ULog file (before its version byte)."""

DEFAULT_TOPIC = "manual_control_setpoint"
"""The topic read when none is given: the sticks."""

# Full scales in rad/s and rad, rounded up so that the firmware's own maximum maps within [-1, 1]
_RATE_RP = "12.567"  # 720 deg/s (MC_ACRO_R_MAX, MC_ACRO_P_MAX) = 12.56637 rad/s
_RATE_Y = "9.4248"  # 540 deg/s (MC_ACRO_Y_MAX) = 9.42478 rad/s
_TILT = "0.61087"  # 35 deg (MPC_MAN_TILT_MAX) = 0.610865 rad
_YAW_RATE = "2.618"  # 150 deg/s (MPC_MAN_Y_MAX) = 2.617994 rad/s
_BASE = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))


def _spec(text: str) -> Mapping:
    return parse_mapping(text, base=_BASE)


PRESETS: dict[str, Preset] = {
    "manual_control_setpoint": Preset(
        "manual_control_setpoint",
        (_spec("roll=roll,pitch=pitch,yaw=yaw,altitude=throttle"),
         _spec("roll=y,pitch=x,yaw=r,altitude=2*(z-0.5)")),
        "sticks",
    ),
    "vehicle_rates_setpoint": Preset(
        "vehicle_rates_setpoint",
        (_spec(f"roll=roll/{_RATE_RP},pitch=-pitch/{_RATE_RP},yaw=yaw/{_RATE_Y},altitude=-2*(thrust_body[2]+0.5)"),
         _spec(f"roll=roll/{_RATE_RP},pitch=-pitch/{_RATE_RP},yaw=yaw/{_RATE_Y},altitude=2*(thrust-0.5)")),
        "rate setpoints, 720/720/540 deg/s full scale",
    ),
    "vehicle_attitude_setpoint": Preset(
        "vehicle_attitude_setpoint",
        (_spec(f"roll=roll_body/{_TILT},pitch=-pitch_body/{_TILT},yaw=yaw_sp_move_rate/{_YAW_RATE},"
               "altitude=-2*(thrust_body[2]+0.5)"),
         _spec(f"roll=roll_body/{_TILT},pitch=-pitch_body/{_TILT},yaw=yaw_sp_move_rate/{_YAW_RATE},"
               "altitude=2*(thrust-0.5)")),
        "attitude setpoints, 35 deg tilt and 150 deg/s yaw full scale",
    ),
}
"""The topics with a default mapping (tables in the module docstring)."""

_GPS_TOPICS = ("vehicle_gps_position", "sensor_gps")
_MIN_UTC_US = 946_684_800 * 10**6  # 2000-01-01: earlier GPS times are unset or bogus
_MAX_LIST_BYTES = 256 << 20  # a missing topic: list the others only for files up to this size


def read_ulog(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
              default_topic: str | None = None) -> FcControls:
    """Read control commands from a PX4 ULog file.

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        The uORB topic, optionally ``:INSTANCE`` (default
        :data:`DEFAULT_TOPIC`, instance 0).
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the topic's default mapping (required
        for a topic without one).
    default_topic : str or None, optional
        A topic value that means "the default" (the CLI's ROS default).

    Returns
    -------
    FcControls

    Raises
    ------
    ControlLogError
        If the file cannot be read, is not a ULog, lacks the topic (the
        message lists those it has), has no samples on it, lacks a mapped
        field or holds a non-finite value. The message starts with the path.
    ConfigError
        If ``pyulog`` is not installed or the mapping spec is bad.
    """
    name = str(path)
    tname, instance = split_topic(topic, default_topic)
    tname = tname or DEFAULT_TOPIC
    instance = instance or 0
    preset = PRESETS.get(tname)
    try:
        from pyulog import ULog
    except ImportError as exc:
        raise missing_package("PX4 ULog files", "pyulog", None) from exc
    _check_head(path, name)
    shown = tname if instance == 0 else f"{tname}:{instance}"
    where = f"{name}: topic '{shown}'"
    try:
        extent = _extent(name)
        with quiet_library(name):
            ulog = _load(ULog, name, extent, [tname, *_GPS_TOPICS, *_GYRO_TOPICS])
        datasets = {(d.name, d.multi_id): d for d in ulog.data_list}
        data = datasets.get((tname, instance))
        if data is None:
            raise _missing_topic(name, extent, shown, ULog)
        columns: dict[str, npt.NDArray[Any]] = dict(data.data)
        if tname == "vehicle_attitude_setpoint":
            _add_euler(columns)
        fields = [f for f in columns if f != "timestamp"]
        maps = choose_mapping(preset, mapping, fields, where)
        check_fields(maps, fields, where)
        times = columns.get("timestamp")
        if times is None:  # pragma: no cover - pyulog needs a timestamp field
            raise ControlLogError(f"{where}: no timestamp field")
        if int(np.asarray(times).shape[0]) == 0:
            raise ControlLogError(f"{where}: no samples (the topic is declared but never logged)")
        times, columns, dropped = usable_times(times, columns, where)
        values, clipped = map_columns(columns, maps, int(times.shape[0]), where)
        if ulog.file_corruption:
            log.warning("%s: the file is damaged; the messages pyulog could not read were skipped", name)
        utc = _utc_of_boot_us(datasets)
        gyro = _gyro(datasets)
    except StabcliError:
        raise
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this ULog file") from exc
    except OSError as exc:
        raise read_error(name, exc) from exc
    except Exception as exc:  # pyulog raises many kinds on damaged files
        raise ControlLogError(f"{name}: corrupt ULog file ({describe(exc)})") from exc
    source = "boot clock (timestamp, us)" + ("; UTC from the GPS time_utc_usec" if utc is not None else "")
    report_extent(name, extent, "message")
    return build_controls(
        times, values, clipped, name=name, where=where, utc_of_boot_us=utc, topic=shown,
        message_type=f"uORB {tname}", time_source=source, mapping=maps, fmt="ulog", dropped=dropped,
        complete=not extent.cut, extra={"instance": instance, "padding_bytes": extent.padding}, gyro=gyro,
    )


_GYRO_TOPICS = ("vehicle_angular_velocity", "sensor_combined")
_GYRO_FIELDS = {"vehicle_angular_velocity": "xyz", "sensor_combined": "gyro_rad"}


def _gyro(datasets: dict[tuple[str, int], Any]) -> GyroSeries | None:
    """The body rates (rad/s, FRD): ``vehicle_angular_velocity.xyz`` (the rate controller's input, timed by
    ``timestamp_sample`` when logged), else ``sensor_combined.gyro_rad``; ``None`` when neither is logged."""
    for topic in _GYRO_TOPICS:
        data = datasets.get((topic, 0))
        field = _GYRO_FIELDS[topic]
        if data is None or any(f"{field}[{i}]" not in data.data for i in range(3)):
            continue
        cols = data.data
        t = np.asarray(cols.get("timestamp_sample", cols["timestamp"]), dtype=np.int64)
        rates = np.stack([np.asarray(cols[f"{field}[{i}]"], dtype=np.float64) for i in range(3)], axis=1)
        good = np.all(np.isfinite(rates), axis=1)
        t, rates = t[good], rates[good]
        if t.shape[0] == 0:
            continue
        order = np.argsort(t, kind="stable")
        t, rates = t[order], rates[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        return GyroSeries(t[keep], np.ascontiguousarray(rates[keep]), "FRD", f"{topic}.{field}")
    return None


def _extent(name: str) -> Extent:
    """Where the file's last whole message ends (padding after it is not given to pyulog)."""
    with open(name, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        return ulog_extent(fh, size)


def _load(ulog_class: Any, name: str, extent: Extent, topics: list[str] | None) -> Any:
    """pyulog's ULog of the file's messages (the file read only up to ``extent.end``)."""
    if extent.end >= extent.size:
        return ulog_class(name, topics, True)
    view = io.BufferedReader(Window(name, extent.end), buffer_size=1 << 16)
    try:
        return ulog_class(view, topics, True)
    finally:
        view.close()


def _check_head(path: Path, name: str) -> None:
    if is_stream(path):
        raise needs_regular_file(name, "ULog file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError as exc:
        raise read_error(name, exc) from None
    if not head:
        raise ControlLogError(f"{name}: empty file, not a ULog file")
    if not head.startswith(ULOG_MAGIC):
        raise ControlLogError(f"{name}: not a ULog file (it does not start with the ULog magic bytes)")
    if len(head) < 16:
        raise ControlLogError(f"{name}: truncated ULog file (it ends inside its 16-byte header)")


def _missing_topic(name: str, extent: Extent, shown: str, ulog_class: Any) -> ControlLogError:
    """The no-topic error, listing the topics (and instances) the file logs."""
    topics: list[str] = []
    try:
        if extent.end <= _MAX_LIST_BYTES:
            with quiet_library(name):
                full = _load(ulog_class, name, extent, None)
            topics = sorted({d.name if d.multi_id == 0 else f"{d.name}:{d.multi_id}" for d in full.data_list})
    except Exception:
        topics = []
    return no_topic(name, shown, topics)


def _add_euler(columns: dict[str, npt.NDArray[Any]]) -> None:
    """``roll_body``, ``pitch_body``, ``yaw_body`` (rad, ZYX) from the quaternion ``q_d`` when the log lacks them."""
    if "roll_body" in columns or not all(f"q_d[{i}]" in columns for i in range(4)):
        return
    w, x, y, z = (np.asarray(columns[f"q_d[{i}]"], dtype=np.float64) for i in range(4))
    with np.errstate(all="ignore"):
        columns["roll_body"] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        columns["pitch_body"] = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
        columns["yaw_body"] = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _utc_of_boot_us(datasets: dict[tuple[str, int], Any]) -> float | None:
    """UTC (us since the epoch) of boot-clock 0 from a GPS topic's ``time_utc_usec``, if any."""
    for gps_topic in _GPS_TOPICS:
        gps = datasets.get((gps_topic, 0))
        if gps is None or "time_utc_usec" not in gps.data or "timestamp" not in gps.data:
            continue
        utc = np.asarray(gps.data["time_utc_usec"], dtype=np.float64)
        ts = np.asarray(gps.data["timestamp"], dtype=np.float64)
        good = utc > _MIN_UTC_US
        if good.any():
            return float(np.median(utc[good] - ts[good]))
    return None
