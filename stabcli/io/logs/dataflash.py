"""Control commands from ArduPilot dataflash logs (``.bin``, and the text ``.log`` form), read with ``pymavlink``.

A dataflash log describes its own records: ``FMT`` messages give each
message type's name and fields, then come the messages, each with
``TimeUS``, the boot clock in microseconds (``TimeMS`` in logs older than
2015). ``pymavlink``'s ``DFReader`` decodes both the binary and the text
form. It is an optional package (``pip install 'stabcli[ardupilot]'``): with
its generated MAVLink dialects and lxml it installs about 110 MB.

``--topic`` names the message type; three have a default mapping, any other
can be read with ``--map`` (field names as the log's ``FMT`` gives them):

``RCIN`` (the default): the radio's channels in microseconds, with
ArduPilot's default channel map (``RCMAP_*``: 1 roll, 2 pitch, 3 throttle,
4 yaw) and a 1000-2000 us range around 1500. ArduPilot expects the pitch
channel **low** for stick forward (the radio calibration screen shows the
pitch bar moving opposite to the stick), hence the sign:

=========  =======================  ===========================================
command    source                   why
=========  =======================  ===========================================
roll       ``(C1-1500)/500``        high is right
pitch      ``-(C2-1500)/500``       low is forward (nose down)
yaw        ``(C4-1500)/500``        high is right (clockwise)
altitude   ``(C3-1500)/500``        throttle around mid-stick (the altitude
                                    hold modes' climb-rate centre), + climbs
=========  =======================  ===========================================

``ATT``: the attitude controller's targets in degrees, normalised by
ArduCopter's default ``ANGLE_MAX`` of 30 deg and ``PILOT_Y_RATE`` of
202.5 deg/s; ArduPilot's pitch is + nose up. ``DesYaw`` is a heading, so the
yaw command is its rate of change, ``DesYawRate`` (deg/s, computed here from
consecutive messages, wrapped to +-180 deg). ``ATT`` has no throttle:
``roll=DesRoll/30, pitch=-DesPitch/30, yaw=DesYawRate/202.5, altitude=0``.

``RATE``: the rate controller's targets in deg/s, normalised by ArduCopter's
default ``ACRO_RP_RATE`` of 360 deg/s and ``PILOT_Y_RATE`` of 202.5 deg/s:
``roll=RDes/360, pitch=-PDes/360, yaw=YDes/202.5, altitude=0``.

Clock
-----
When the log has ``GPS`` messages with a fix (``GWk`` > 0), the boot
clock's UTC offset is the median of ``GPS time - TimeUS`` (GPS week and
milliseconds of the week, less the leap seconds of that date), and
``start_ns`` is set.

A log cut short (ArduPilot logs have no end marker) is read up to its last
whole message (``complete`` false in the result); stray bytes are skipped by
DFReader. Padding after the last message (zeros, 0xFF or other bytes:
:mod:`stabcli.io.logs.padding`; for a text log a zero/0xFF fill) is not
given to pymavlink, and what pymavlink prints, from Python or its compiled
indexer, never reaches the terminal.

``FcControls.gyro`` holds the first IMU's gyro (``IMU`` messages with
``I`` = 0: ``GyrX, GyrY, GyrZ``, rad/s, FRD) on the boot clock ``TimeUS``;
``None`` when the log has no ``IMU`` messages.
"""

from __future__ import annotations

import array
import contextlib
import logging
import math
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
from stabcli.io.logs.padding import Extent, dataflash_extent, fill_start, records_copy
from stabcli.io.logs.series import GyroSeries
from stabcli.io.logs.stream import is_stream

__all__ = ["DATAFLASH_MAGIC", "DEFAULT_TOPIC", "PRESETS", "is_text_dataflash", "read_dataflash"]

log = logging.getLogger(__name__)

DATAFLASH_MAGIC = b"\xa3\x95\x80"
"""The first bytes of a binary dataflash log: the header of its first ``FMT`` message."""

DEFAULT_TOPIC = "RCIN"
"""The message read when none is given: the radio's sticks."""

_BASE = Mapping(Source(None, 0.0), Source(None, 0.0), Source(None, 0.0), Source(None, 0.0))

PRESETS: dict[str, Preset] = {
    "RCIN": Preset("RCIN", (parse_mapping(
        "roll=(C1-1500)/500,pitch=-(C2-1500)/500,yaw=(C4-1500)/500,altitude=(C3-1500)/500", base=_BASE),),
        "sticks (RC input, default RCMAP)"),
    "ATT": Preset("ATT", (parse_mapping(
        "roll=DesRoll/30,pitch=-DesPitch/30,yaw=DesYawRate/202.5,altitude=0", base=_BASE),),
        "attitude targets, 30 deg and 202.5 deg/s full scale"),
    "RATE": Preset("RATE", (parse_mapping(
        "roll=RDes/360,pitch=-PDes/360,yaw=YDes/202.5,altitude=0", base=_BASE),),
        "rate targets, 360/360/202.5 deg/s full scale"),
}
"""The messages with a default mapping (table in the module docstring)."""

_GPS = "GPS"
_GPS_EPOCH_S = 315_964_800  # 1980-01-06T00:00:00Z
_WEEK_S = 604_800
# GPS - UTC leap seconds: (first UTC second it applies from, count)
_LEAP_SECONDS = ((1_483_228_800, 18), (1_435_708_800, 17), (1_341_100_800, 16), (1_230_768_000, 15))
_MAX_TOPICS_SHOWN = 60
_COPY_FROM = 512  # bytes after the last message from which pymavlink is given a copy without them (it ignores
# up to 528 bytes of end-of-file garbage itself, and prints a line per byte of more)


def is_text_dataflash(head: bytes) -> bool:
    """True when a file's first bytes are those of a text dataflash log (``FMT, 128, 89, FMT, ...``)."""
    return head.lstrip().startswith((b"FMT, ", b"FMT,"))


def read_dataflash(path: Path, *, topic: str | None = None, mapping: Mapping | str | None = None,
                   default_topic: str | None = None) -> FcControls:
    """Read control commands from an ArduPilot dataflash log (binary ``.bin`` or text ``.log``).

    Parameters
    ----------
    path : pathlib.Path
    topic : str or None, optional
        The message type (default :data:`DEFAULT_TOPIC`).
    mapping : Mapping or str or None, optional
        A ``--map`` spec overriding the message's default mapping (required
        for a message without one).
    default_topic : str or None, optional
        A topic value that means "the default" (the CLI's ROS default).

    Returns
    -------
    FcControls

    Raises
    ------
    ControlLogError
        If the file cannot be read, is not a dataflash log, lacks the
        message (the error lists those it has), has none of it, lacks a
        mapped field or holds a non-finite value. The message starts with
        the path.
    ConfigError
        If ``pymavlink`` is not installed or the mapping spec is bad.
    """
    name = str(path)
    tname, number = split_topic(topic, default_topic)
    tname = tname or DEFAULT_TOPIC
    if number is not None:
        raise ControlLogError(f"{name}: a dataflash message is named without a number (--topic {tname})")
    preset = next((p for key, p in PRESETS.items() if key.upper() == tname.upper()), None)
    tname = preset.topic if preset is not None else tname
    where = f"{name}: message '{tname}'"
    text = _check_head(path, name)
    try:
        from pymavlink import DFReader
    except ImportError as exc:
        raise missing_package("ArduPilot dataflash logs", "pymavlink", "ardupilot") from exc
    try:
        extent = _extent(name, text)
        copy = extent.size - extent.end > _COPY_FROM
        with (records_copy(name, extent.end) if copy else contextlib.nullcontext(name)) as source, \
                quiet_library(name, native=True):
            reader = DFReader.DFReader_text(source, True) if text else DFReader.DFReader_binary(source, True)
            try:
                present = _present_types(reader)
                if tname not in present:
                    raise no_topic(name, tname, sorted(present)[:_MAX_TOPICS_SHOWN])
                fields, columns, gps, imu = _collect(reader, tname)
            finally:
                _close(reader)
        clock = next((c for c in ("TimeUS", "TimeMS") if c in columns), None)
        dropped = 0
        times: npt.NDArray[np.int64] = np.zeros(0, dtype=np.int64)
        if clock is not None and columns[clock].shape[0]:
            scale = 1.0 if clock == "TimeUS" else 1000.0
            times, columns, dropped = usable_times(columns[clock] * scale, columns, where)
        if tname == "ATT":
            _add_yaw_rate(columns)
        maps = choose_mapping(preset, mapping, [f for f in fields if f not in ("TimeUS", "TimeMS")], where)
        check_fields(maps, list(columns), where)
        if clock is None:
            raise ControlLogError(f"{where}: no TimeUS or TimeMS field")
        n = int(times.shape[0])
        if n == 0:
            raise ControlLogError(f"{where}: no messages (the log is empty or cut short)")
        values, clipped = map_columns(columns, maps, n, where)
        utc = _utc_of_boot_us(gps)
        gyro = _gyro(imu)
    except StabcliError:
        raise
    except MemoryError as exc:
        raise ControlLogError(f"{name}: not enough memory to read this dataflash log") from exc
    except OSError as exc:
        raise read_error(name, exc) from exc
    except Exception as exc:  # DFReader raises many kinds on damaged files
        raise ControlLogError(f"{name}: corrupt dataflash log ({describe(exc)})") from exc
    clock_source = f"boot clock ({clock}, us)" + ("; UTC from GPS week and time of week" if utc is not None else "")
    report_extent(name, extent, "line" if text else "message")
    return build_controls(
        times, values, clipped, name=name, where=where, utc_of_boot_us=utc, topic=tname,
        message_type=f"dataflash {tname}" + (" (text log)" if text else ""), time_source=clock_source,
        mapping=maps, fmt="dataflash", dropped=dropped, complete=not extent.cut,
        extra={"padding_bytes": extent.padding}, gyro=gyro,
    )


def _check_head(path: Path, name: str) -> bool:
    """Check the file's first bytes; True for the text form."""
    if is_stream(path):
        raise needs_regular_file(name, "dataflash log")
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise read_error(name, exc) from None
    if not head:
        raise ControlLogError(f"{name}: empty file, not a dataflash log")
    if head.startswith(DATAFLASH_MAGIC):
        return False
    if is_text_dataflash(head):
        return True
    raise ControlLogError(f"{name}: not a dataflash log (it does not start with an FMT message)")


def _extent(name: str, text: bool) -> Extent:
    """Where the log's last whole message (binary) or line (text, before a zero/0xFF fill) ends."""
    with open(name, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if not text:
            return dataflash_extent(fh, size)
        end = fill_start(fh, size)
        fh.seek(max(0, end - 1))
        last = fh.read(1)
    return Extent(end, size, cut=last not in (b"\n", b"\r"))


def _present_types(reader: Any) -> set[str]:
    """The message types the log holds at least one of."""
    counts = getattr(reader, "counts", None)
    if isinstance(counts, dict):  # the text reader: by name
        return {str(k) for k, c in counts.items() if c}
    id_to_name = getattr(reader, "id_to_name", {})
    if counts is None:  # pragma: no cover - every DFReader has counts
        return set()
    return {str(id_to_name[i]) for i, c in enumerate(counts) if c and i in id_to_name}


def _collect(reader: Any, tname: str) -> tuple[list[str], dict[str, npt.NDArray[np.float64]], dict[str, Any],
                                              dict[str, npt.NDArray[np.float64]]]:
    """The fields and columns of every ``tname`` message, the GPS columns (for the clock) and the first
    IMU's ``TimeUS, GyrX, GyrY, GyrZ`` (the gyro)."""
    fields: list[str] = []
    store: dict[str, array.array[float]] = {}
    gps: dict[str, array.array[float]] = {k: array.array("d") for k in ("TimeUS", "GWk", "GMS", "Status")}
    imu: dict[str, array.array[float]] = {k: array.array("d") for k in _IMU_FIELDS}
    wanted = list(dict.fromkeys([tname, _GPS, _IMU]))
    while True:
        m = reader.recv_match(type=wanted)
        if m is None:
            break
        mtype = m.get_type()
        if mtype == _IMU and getattr(m, "I", 0) == 0:
            row = [getattr(m, k, None) for k in _IMU_FIELDS]
            if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in row):
                for k, x in zip(_IMU_FIELDS, row):
                    imu[k].append(float(x))  # type: ignore[arg-type]
        if mtype == _GPS:
            row = [getattr(m, k, None) for k in gps]
            numbers = [float(v) for v in row if isinstance(v, (int, float))]
            if len(numbers) == len(row):
                for k, x in zip(gps, numbers):
                    gps[k].append(x)
        if mtype != tname:
            continue
        if not fields:
            fields = [str(f) for f in m.get_fieldnames()]
            store = {f: array.array("d") for f in fields}
        for f in fields:
            v = getattr(m, f, math.nan)
            store[f].append(float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan)
    columns = {f: np.frombuffer(a, dtype=np.float64) for f, a in store.items()}
    return (fields, columns, {k: np.frombuffer(a, dtype=np.float64) for k, a in gps.items()},
            {k: np.frombuffer(a, dtype=np.float64) for k, a in imu.items()})


_IMU = "IMU"
_IMU_FIELDS = ("TimeUS", "GyrX", "GyrY", "GyrZ")


def _gyro(imu: dict[str, npt.NDArray[np.float64]]) -> GyroSeries | None:
    """The first IMU's gyro (``IMU`` GyrX/GyrY/GyrZ, rad/s, FRD) on the boot clock; ``None`` without IMU messages."""
    t = np.round(imu["TimeUS"]).astype(np.int64)
    rates = np.stack([imu[k] for k in _IMU_FIELDS[1:]], axis=1)
    good = np.all(np.isfinite(rates), axis=1)
    t, rates = t[good], rates[good]
    if not t.shape[0]:
        return None
    order = np.argsort(t, kind="stable")
    t, rates = t[order], rates[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return GyroSeries(t[keep], np.ascontiguousarray(rates[keep]), "FRD", "IMU.GyrX/GyrY/GyrZ")


def _close(reader: Any) -> None:
    try:
        reader.close()
    except Exception:
        log.debug("closing the dataflash reader failed", exc_info=True)


def _add_yaw_rate(columns: dict[str, npt.NDArray[np.float64]]) -> None:
    """``DesYawRate`` (deg/s): the rate of change of the heading target ``DesYaw``, wrapped to +-180 deg."""
    if "DesYaw" not in columns or "DesYawRate" in columns:
        return
    yaw = columns["DesYaw"]
    t_us = columns.get("TimeUS")
    if t_us is None and "TimeMS" in columns:
        t_us = columns["TimeMS"] * 1000.0
    rate = np.zeros_like(yaw)
    if t_us is not None and yaw.shape[0] > 1:
        with np.errstate(all="ignore"):
            step = (np.diff(yaw) + 180.0) % 360.0 - 180.0
            dt = np.diff(t_us) / 1e6
            r = np.where(dt > 0, step / np.where(dt > 0, dt, 1.0), 0.0)
        rate[1:] = r
    columns["DesYawRate"] = rate


def _leap_seconds(gps_s: float) -> int:
    for since, leap in _LEAP_SECONDS:
        if gps_s - leap >= since:
            return leap
    return 14


def _utc_of_boot_us(gps: dict[str, npt.NDArray[np.float64]]) -> float | None:
    """UTC (us since the epoch) of boot-clock 0 from the GPS messages with a fix, if any."""
    wk, ms, t_us, status = gps["GWk"], gps["GMS"], gps["TimeUS"], gps["Status"]
    good = (wk > 0) & (status >= 3) & np.isfinite(ms) & np.isfinite(t_us)
    if not good.any():
        return None
    gps_s = _GPS_EPOCH_S + wk[good] * _WEEK_S + ms[good] / 1000.0
    utc_us = (gps_s - _leap_seconds(float(gps_s[0]))) * 1e6
    return float(np.median(utc_us - t_us[good]))
