"""Control commands held over time: the data every control-log reader returns.

A :class:`ControlSeries` holds the pilot's commands (roll, pitch, yaw and
altitude, in the order of :data:`~stabcli.types.COMMAND_NAMES`, each
normalised to ``[-1, 1]``) at integer-microsecond sample times, and reads them
as a zero-order hold: the command at video time ``t`` is the last one logged
at or before ``t``; outside the log's span it is :data:`ZERO_COMMAND`, and
:func:`coverage` counts such timestamps.

The module parses no files: the readers in :mod:`stabcli.io.logs.csvlog`
(CSV) and :mod:`stabcli.io.logs.ros` (MCAP, ROS bags), dispatched by
:mod:`stabcli.io.logs.reader`, build the series. They share from here the time
limits (:data:`MAX_ABS_TIME_S`, :func:`offset_to_us`) and :func:`clip_commands`,
which clips mapped commands to ``[-1, 1]`` and logs how many it clipped.

A series that is empty, unsorted or holds a command outside ``[-1, 1]`` raises
:class:`~stabcli.errors.ControlLogError` with a one-line message that starts
with its ``source`` (the path of the log).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.messages import format_s
from stabcli.types import COMMAND_NAMES

__all__ = [
    "MAX_ABS_TIME_S",
    "ZERO_COMMAND",
    "Command",
    "CommandSample",
    "ControlSeries",
    "GyroSeries",
    "clip_commands",
    "coverage",
    "offset_to_us",
]

log = logging.getLogger(__name__)

MAX_ABS_TIME_S = 1e7
"""Largest accepted ``|time|`` of a log (or offset), in seconds (about 116 days)."""

_US_PER_S = 1_000_000


@dataclass(frozen=True)
class GyroSeries:
    """Body rotation rates of the flight controller, on the same clock as the log's :class:`ControlSeries`.

    Parameters
    ----------
    t_us : numpy.ndarray
        Shape ``(n,)``, int64, strictly increasing; the same time base as
        ``FcControls.series`` (the log shifted so that its first command
        sample is 0; the gyro is shifted by the same amount).
    rates : numpy.ndarray
        Shape ``(n, 3)``, float64, rad/s, the log's own axes in the order
        roll, pitch, yaw.
    frame : str
        ``"FLU"`` (Betaflight/INAV: x forward, y left, z up; roll + right
        side down, pitch + nose down, yaw + counter-clockwise seen from
        above), ``"FRD"`` (PX4/ArduPilot) or ``"camera"`` (a camera's own,
        :mod:`stabcli.io.logs.gyro`: its axes are fitted, not assumed).
    source : str
        What was read, e.g. ``"gyroADC (deg/s)"``.
    """

    t_us: npt.NDArray[np.int64]
    rates: npt.NDArray[np.float64]
    frame: str
    source: str


@dataclass(frozen=True)
class Command:
    """One control command, each channel normalised to ``[-1, 1]``.

    Parameters
    ----------
    roll, pitch, yaw, altitude : float
        The commands (dimensionless stick positions).
    """

    roll: float
    pitch: float
    yaw: float
    altitude: float

    def as_array(self) -> npt.NDArray[np.float64]:
        """Return the command as an array.

        Returns
        -------
        numpy.ndarray
            Shape ``(4,)``, float64, in the order of :data:`~stabcli.types.COMMAND_NAMES`.

        Examples
        --------
        >>> Command(0.1, -0.2, 0.0, 1.0).as_array().tolist()
        [0.1, -0.2, 0.0, 1.0]
        """
        return np.array([self.roll, self.pitch, self.yaw, self.altitude], dtype=np.float64)

    @classmethod
    def from_array(cls, values: npt.ArrayLike) -> Command:
        """Build a command from an array in the order of :data:`~stabcli.types.COMMAND_NAMES`.

        Parameters
        ----------
        values : array_like
            Shape ``(4,)``.

        Returns
        -------
        Command
        """
        arr = np.asarray(values, dtype=np.float64)
        if arr.shape != (len(COMMAND_NAMES),):
            raise ValueError(f"a command needs shape (4,), got {arr.shape}")
        return cls(float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3]))


ZERO_COMMAND = Command(0.0, 0.0, 0.0, 0.0)
"""The command used where the log has nothing to say (all channels zero)."""


@dataclass(frozen=True)
class CommandSample:
    """The command at one timestamp, and whether the log covers that timestamp.

    Parameters
    ----------
    command : Command
        The held command; :data:`ZERO_COMMAND` when ``in_log`` is false.
    in_log : bool
        False when the timestamp is outside the log's time span
        ``[ControlSeries.start_us, ControlSeries.end_us]``.
    """

    command: Command
    in_log: bool


_OUT_OF_LOG = CommandSample(ZERO_COMMAND, False)


class ControlSeries:
    """Commands as a zero-order hold over time. Times are integer microseconds.

    The command at time ``t`` is the one of the last sample with time ``<= t``
    (of several samples with the same time, the last one wins). A timestamp is
    in the log when ``start_us <= t <= end_us``, where ``start_us`` is the first
    sample time and ``end_us`` is the last sample time plus :attr:`hold_us`, the
    median interval between distinct sample times of the whole series (fixed
    by the constructor). Outside that span the command is :data:`ZERO_COMMAND`
    and ``in_log`` is false.

    Lookups are causal: for ``t`` up to the last sample time, the result
    depends only on samples with time ``<= t``.

    Parameters
    ----------
    times_us : numpy.ndarray
        Shape ``(n,)``, integer sample times in microseconds, non-decreasing,
        ``n >= 1``.
    values : numpy.ndarray
        Shape ``(n, 4)``, commands in the order of :data:`~stabcli.types.COMMAND_NAMES`,
        finite and within ``[-1, 1]``.
    source : str
        Where the commands came from (a file path or a description); starts
        every error message.
    copy : bool, optional
        True (the default): the series holds copies of the arrays. False:
        it holds the arrays themselves (when they have the dtypes above) and
        makes them read-only; for a caller that hands over arrays it has
        just made (a reader of a large log, saving a copy of each).

    Raises
    ------
    ControlLogError
        If the series is empty, not sorted by time, or holds a non-finite or
        out-of-range command.
    ValueError
        If the arrays have the wrong shapes or ``times_us`` is not integer.

    Attributes
    ----------
    times_us : numpy.ndarray
        Shape ``(n,)``, int64, read-only.
    values : numpy.ndarray
        Shape ``(n, 4)``, float64, read-only.
    source : str
    """

    __slots__ = ("_hold_us", "source", "times_us", "values")

    times_us: npt.NDArray[np.int64]
    values: npt.NDArray[np.float64]
    source: str

    def __init__(
        self,
        times_us: npt.NDArray[np.integer[Any]],
        values: npt.NDArray[np.floating[Any]],
        source: str,
        *,
        copy: bool = True,
    ) -> None:
        times_in = np.asarray(times_us)
        if times_in.ndim != 1:
            raise ValueError(f"times_us must have shape (n,), got {times_in.shape}")
        if times_in.size and not np.issubdtype(times_in.dtype, np.integer):
            raise ValueError(f"times_us must be integer microseconds, got dtype {times_in.dtype}")
        as_array = np.array if copy else np.asarray  # asarray: no copy of an array of the right dtype
        times = as_array(times_in, dtype=np.int64)
        vals = as_array(values, dtype=np.float64)
        if vals.ndim != 2 or vals.shape[1] != len(COMMAND_NAMES):
            raise ValueError(f"values must have shape (n, 4), got {vals.shape}")
        if vals.shape[0] != times.shape[0]:
            raise ValueError(f"{times.shape[0]} times but {vals.shape[0]} rows of values")
        if times.size == 0:
            raise ControlLogError(f"{source}: no data rows")
        steps = np.diff(times)
        if np.any(steps < 0):
            i = int(np.argmax(steps < 0)) + 1
            raise ControlLogError(
                f"{source}: sample {i}: time goes backwards "
                f"({format_s(int(times[i]))} s after {format_s(int(times[i - 1]))} s)"
            )
        bad = ~((vals >= -1.0) & (vals <= 1.0))  # NaN compares false: caught too
        if np.any(bad):
            i, j = (int(k) for k in np.argwhere(bad)[0])
            raise ControlLogError(
                f"{source}: sample {i}: {COMMAND_NAMES[j]} = {vals[i, j]} is not within [-1, 1]"
            )
        positive = steps[steps > 0]
        # The hold after the last sample is one typical sample interval: long
        # enough to cover a frame between the last two log rows, short enough
        # that a log which stopped early is not stretched over the video.
        self._hold_us = round(float(np.median(positive))) if positive.size else 0
        times.setflags(write=False)
        vals.setflags(write=False)
        self.times_us = times
        self.values = vals
        self.source = source

    def __len__(self) -> int:
        """Return the number of samples (rows), duplicates included."""
        return int(self.times_us.shape[0])

    def __repr__(self) -> str:
        return (
            f"ControlSeries({self.source!r}, {len(self)} samples, "
            f"{self.start_us} us .. {self.end_us} us)"
        )

    @property
    def start_us(self) -> int:
        """First timestamp in the log: the first sample time, in microseconds."""
        return int(self.times_us[0])

    @property
    def hold_us(self) -> int:
        """How long the last sample is held after its time, in microseconds.

        The median interval between distinct sample times; 0 when all samples
        share one time.
        """
        return self._hold_us

    @property
    def end_us(self) -> int:
        """Last timestamp in the log: last sample time plus :attr:`hold_us`."""
        return int(self.times_us[-1]) + self._hold_us

    def shifted(self, offset_s: float) -> ControlSeries:
        """Return the series moved in time: log time ``t`` maps to ``t + offset_s``.

        Parameters
        ----------
        offset_s : float
            Offset in seconds, rounded to whole microseconds.

        Returns
        -------
        ControlSeries
            A new series with the same values, source and hold interval.

        Raises
        ------
        ConfigError
            If ``offset_s`` is not finite or ``|offset_s|`` exceeds
            :data:`MAX_ABS_TIME_S`.
        """
        offset_us = offset_to_us(offset_s)
        return ControlSeries(self.times_us + np.int64(offset_us), self.values, self.source)

    def at(self, timestamp_us: int) -> CommandSample:
        """Return the command held at one timestamp.

        Parameters
        ----------
        timestamp_us : int
            Video time in microseconds.

        Returns
        -------
        CommandSample
            The command of the last sample with time ``<= timestamp_us``, or
            :data:`ZERO_COMMAND` with ``in_log=False`` outside
            ``[start_us, end_us]``.
        """
        t = int(timestamp_us)
        if t < self.start_us or t > self.end_us:
            return _OUT_OF_LOG
        # side="right": the last of several samples with time == t wins.
        i = int(np.searchsorted(self.times_us, t, side="right")) - 1
        return CommandSample(Command.from_array(self.values[i]), True)

    def mean_between(self, t0_us: int, t1_us: int) -> npt.NDArray[np.float64]:
        """The time average of the held commands over the interval ``(t0_us, t1_us]``.

        What the vehicle was commanded during one frame interval, from the
        samples at their own times (a sample inside the interval counts for
        the part of the interval after it). Outside ``[start_us, end_us]``
        the commands count as zero, as in :meth:`at`. An empty interval
        (``t1_us <= t0_us``) gives the command held at ``t1_us``.
        """
        t0, t1 = int(t0_us), int(t1_us)
        if t1 <= t0:
            return self.at(t1).command.as_array()
        lo, hi = max(t0, self.start_us), min(t1, self.end_us)
        if hi <= lo:
            return np.zeros(len(COMMAND_NAMES))
        i0 = int(np.searchsorted(self.times_us, lo, side="right")) - 1
        i1 = int(np.searchsorted(self.times_us, hi, side="left"))
        edges = np.concatenate([[lo], self.times_us[i0 + 1:i1], [hi]]).astype(np.float64)
        widths = np.diff(edges)
        return np.asarray(widths @ self.values[i0:i0 + len(widths)] / float(t1 - t0), dtype=np.float64)

    def values_at(
        self, timestamps_us: npt.NDArray[np.integer[Any]]
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
        """Return the commands held at many timestamps (vectorised :meth:`at`).

        Parameters
        ----------
        timestamps_us : numpy.ndarray
            Shape ``(m,)``, integer video times in microseconds, in any order.

        Returns
        -------
        values : numpy.ndarray
            Shape ``(m, 4)``, float64; zero rows where ``in_log`` is false.
        in_log : numpy.ndarray
            Shape ``(m,)``, bool.

        Raises
        ------
        ValueError
            If ``timestamps_us`` is not a 1-D integer array.
        """
        ts_in = np.asarray(timestamps_us)
        if ts_in.ndim != 1:
            raise ValueError(f"timestamps_us must have shape (m,), got {ts_in.shape}")
        if ts_in.size and not np.issubdtype(ts_in.dtype, np.integer):
            raise ValueError(
                f"timestamps_us must be integer microseconds, got dtype {ts_in.dtype}"
            )
        ts = ts_in.astype(np.int64, copy=False)
        idx = np.searchsorted(self.times_us, ts, side="right") - 1
        in_log = (ts >= self.start_us) & (ts <= self.end_us)
        out = np.zeros((ts.shape[0], len(COMMAND_NAMES)), dtype=np.float64)
        out[in_log] = self.values[idx[in_log]]
        return out, in_log


def coverage(
    series: ControlSeries, timestamps_us: npt.NDArray[np.integer[Any]]
) -> int:
    """Count the timestamps that the log does not cover.

    Parameters
    ----------
    series : ControlSeries
    timestamps_us : numpy.ndarray
        Shape ``(m,)``, integer video times in microseconds.

    Returns
    -------
    int
        How many of ``timestamps_us`` have ``in_log`` false (their command is
        :data:`ZERO_COMMAND`).
    """
    _, in_log = series.values_at(timestamps_us)
    return int(np.count_nonzero(~in_log))


def clip_commands(
    values: npt.NDArray[np.float64], where: str
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.int64]]:
    """Clip commands to ``[-1, 1]`` and count the values clipped.

    A warning names ``where`` and the count per command when any value is clipped.

    Parameters
    ----------
    values : numpy.ndarray
        Shape ``(n, 4)``, float64, finite, in the order of
        :data:`~stabcli.types.COMMAND_NAMES`.
    where : str
        What the commands came from (a path, or a path and topic), for the warning.

    Returns
    -------
    values : numpy.ndarray
        Shape ``(n, 4)``: ``values`` itself when nothing is out of range, else a clipped copy.
    clipped : numpy.ndarray
        Shape ``(4,)``, int64: the number of values clipped per command.
    """
    over = np.abs(values) > 1.0
    clipped = over.sum(axis=0).astype(np.int64)
    if clipped.any():
        per = ", ".join(f"{c} {int(k)}" for c, k in zip(COMMAND_NAMES, clipped) if k)
        log.warning("%s: %d command values outside [-1, 1] clipped (%s)", where, int(clipped.sum()), per)
        values = np.clip(values, -1.0, 1.0)
    return values, clipped


def offset_to_us(offset_s: float) -> int:
    """Convert a log time offset to whole microseconds, checking its range.

    Parameters
    ----------
    offset_s : float
        Offset in seconds.

    Returns
    -------
    int
        ``offset_s`` in microseconds, rounded to the nearest.

    Raises
    ------
    ConfigError
        If ``offset_s`` is not finite or ``|offset_s|`` exceeds :data:`MAX_ABS_TIME_S`.
    """
    if not math.isfinite(offset_s) or abs(offset_s) > MAX_ABS_TIME_S:
        raise ConfigError(
            f"control log offset must be finite and at most {MAX_ABS_TIME_S:g} s, got {offset_s}"
        )
    return round(offset_s * _US_PER_S)
