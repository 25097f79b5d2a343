"""The files of a synthetic flight-controller log (:mod:`stabcli.synth.fclog`).

* ``fc_log.csv``, as Betaflight's ``blackbox_decode`` writes a log (``", "``
  between fields): ``loopIteration, time (us), rcCommand[0..3], setpoint[0..3],
  gyroADC[0..2]``, one row per gyro sample, integers (``gyroADC`` in deg/s,
  FLU). ``stabcli stabilize --controls fc_log.csv --controls-offset OFFSET``
  reads it (:func:`stabcli.io.logs.blackbox.read_blackbox_csv`).
* ``fc_log_manual_control_setpoint_0.csv`` and ``fc_log_sensor_combined_0.csv``,
  as PX4's ``ulog2csv`` writes the topics of a ULog named ``fc_log.ulg``:
  ``timestamp`` (us, the boot clock, the same first sample in both),
  ``roll, pitch, yaw, throttle`` (sticks in ``[-1, 1]``, yaw + clockwise,
  throttle -1 at zero thrust) at the flight's command rate, and
  ``gyro_rad[0..2]`` (rad/s, FRD) and ``gyro_integral_dt`` (us) at the gyro rate.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from stabcli.io.files import text_output
from stabcli.synth.fclog import RC_HALF_RANGE, FcLog
from stabcli.types import FloatArray

BLACKBOX_NAME = "fc_log.csv"
ULOG_SETPOINT_NAME = "fc_log_manual_control_setpoint_0.csv"
ULOG_SENSOR_NAME = "fc_log_sensor_combined_0.csv"

BLACKBOX_FIELDS = (
    "loopIteration", "time (us)",
    *(f"rcCommand[{i}]" for i in range(4)), *(f"setpoint[{i}]" for i in range(4)), *(f"gyroADC[{i}]" for i in range(3)),
)
ULOG_SETPOINT_FIELDS = ("timestamp", "timestamp_sample", "valid", "data_source", "roll", "pitch", "yaw", "throttle")
ULOG_SENSOR_FIELDS = ("timestamp", "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]", "gyro_integral_dt")
_ROWS_AT_ONCE = 1 << 15


def _write_rows(path: Path, header: tuple[str, ...], table: np.ndarray[Any, Any], fmt: str | list[str],
                sep: str) -> None:
    with text_output(path) as fh:
        fh.write(sep.join(header) + "\n")
        for s in range(0, table.shape[0], _ROWS_AT_ONCE):
            np.savetxt(fh, table[s : s + _ROWS_AT_ONCE], fmt=fmt, delimiter=sep)


def write_blackbox_csv(path: Path, log: FcLog) -> None:
    """``fc_log.csv``: the log as ``blackbox_decode`` writes it (module docstring)."""
    n = log.log_time_s.shape[0]
    gyro = np.round(np.degrees(log.gyro_rates)).astype(np.int64)
    table = np.column_stack([np.arange(n, dtype=np.int64), log.time_us, log.rc, log.setpoint, gyro])
    _write_rows(path, BLACKBOX_FIELDS, table, "%d", ", ")


def ulog_setpoint_rows(log: FcLog, rate_hz: float) -> FloatArray:
    """``manual_control_setpoint`` rows at ``rate_hz`` on the log's clock: the log's RC values read at each instant."""
    tau = log.log_time_s
    m = int(np.floor(tau[-1] * rate_hz + 1e-9)) + 1
    at = np.arange(m, dtype=np.float64) / rate_hz
    idx = np.clip(np.searchsorted(tau, at + 1e-9, side="right") - 1, 0, tau.shape[0] - 1)
    rc = log.rc[idx].astype(np.float64)
    stamp = (log.boot_time_us + np.round(at * 1e6)).astype(np.float64)
    rows = np.column_stack([stamp, stamp, np.ones(m), np.ones(m), rc[:, 0] / RC_HALF_RANGE, rc[:, 1] / RC_HALF_RANGE,
                            -rc[:, 2] / RC_HALF_RANGE, (rc[:, 3] - 1500.0) / RC_HALF_RANGE])
    return np.asarray(rows + 0.0, dtype=np.float64)  # -0.0 -> 0.0


def write_ulog_setpoint_csv(path: Path, log: FcLog, rate_hz: float) -> None:
    """``fc_log_manual_control_setpoint_0.csv`` (module docstring); sticks at ``rate_hz`` (the flight's command rate)."""
    _write_rows(path, ULOG_SETPOINT_FIELDS, ulog_setpoint_rows(log, rate_hz), ["%d"] * 4 + ["%.3f"] * 4, ",")


def write_ulog_sensor_csv(path: Path, log: FcLog) -> None:
    """``fc_log_sensor_combined_0.csv`` (module docstring): the gyro in rad/s, FRD."""
    frd = log.gyro_rates * np.array([1.0, -1.0, -1.0])
    step_us = round(1e6 / log.rate_hz)  # gyro_integral_dt: the sampling interval, us
    table = np.column_stack([log.time_us.astype(np.float64), frd, np.full(frd.shape[0], float(step_us))])
    _write_rows(path, ULOG_SENSOR_FIELDS, table, ["%d", "%.6f", "%.6f", "%.6f", "%d"], ",")
