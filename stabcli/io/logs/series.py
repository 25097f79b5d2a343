"""Control commands from a CSV log, held over time.

A control log is a CSV file with (at least) the columns ``time``, ``roll``,
``pitch``, ``yaw`` and ``altitude``, in any order::

    # optional comment lines before the header
    time,roll,pitch,yaw,altitude,battery
    0.000,0.00,0.10,0.0,0.5,12.1
    0.020,0.05,0.10,0.0,0.5,12.1

``time`` is in seconds from the first video frame; the four commands are
normalised to ``[-1, 1]``. Extra columns are ignored, whitespace around names
and values is tolerated, as are a UTF-8 byte-order mark and blank lines at the
end of the file. Anything else that is wrong raises
:class:`~stabcli.errors.ControlLogError` with a one-line message of the form
``"<path> line <N>: <problem>"`` (``"<path>: <problem>"`` when no line applies).

The commands are read as a zero-order hold (:class:`ControlSeries`): the
command at video time ``t`` is the last one logged at or before ``t``. Times
are integer microseconds, like every timestamp in stabcli.
"""

from __future__ import annotations

import array
import csv
import itertools
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, TypeVar

import numpy as np
import numpy.typing as npt

from stabcli.errors import ConfigError, ControlLogError
from stabcli.types import COMMAND_NAMES

__all__ = [
    "COMMAND_NAMES",
    "MAX_ABS_TIME_S",
    "MAX_LINE_BYTES",
    "Command",
    "CommandSample",
    "ControlSeries",
    "ZERO_COMMAND",
    "coverage",
    "read_controls_csv",
]

log = logging.getLogger(__name__)

"""The command channels, in the order of :meth:`Command.as_array` and of the
columns of :attr:`ControlSeries.values`."""

TIME_COLUMN = "time"
"""Name of the time column (seconds from the first video frame)."""

MAX_ABS_TIME_S = 1e7
"""Largest accepted ``|time|`` in a log, in seconds (about 116 days)."""

MAX_LINE_BYTES = 1 << 20
"""Longest accepted line of a log, in bytes, without its line terminator."""

_US_PER_S = 1_000_000
_BOM = b"\xef\xbb\xbf"
_SHOW_CHARS = 40  # longest piece of the file quoted in a message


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
            Shape ``(4,)``, float64, in the order of :data:`COMMAND_NAMES`.

        Examples
        --------
        >>> Command(0.1, -0.2, 0.0, 1.0).as_array().tolist()
        [0.1, -0.2, 0.0, 1.0]
        """
        return np.array([self.roll, self.pitch, self.yaw, self.altitude], dtype=np.float64)

    @classmethod
    def from_array(cls, values: npt.ArrayLike) -> Command:
        """Build a command from an array in the order of :data:`COMMAND_NAMES`.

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
        Shape ``(n, 4)``, commands in the order of :data:`COMMAND_NAMES`,
        finite and within ``[-1, 1]``.
    source : str
        Where the commands came from (a file path or a description); starts
        every error message.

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
    ) -> None:
        times_in = np.asarray(times_us)
        if times_in.ndim != 1:
            raise ValueError(f"times_us must have shape (n,), got {times_in.shape}")
        if times_in.size and not np.issubdtype(times_in.dtype, np.integer):
            raise ValueError(f"times_us must be integer microseconds, got dtype {times_in.dtype}")
        times = np.array(times_in, dtype=np.int64)
        vals = np.array(values, dtype=np.float64)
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
                f"({_format_s(int(times[i]))} s after {_format_s(int(times[i - 1]))} s)"
            )
        bad = ~np.isfinite(vals) | (np.abs(vals) > 1.0)
        if np.any(bad):
            i, j = (int(k) for k in np.argwhere(bad)[0])
            raise ControlLogError(
                f"{source}: sample {i}: {COMMAND_NAMES[j]} = {vals[i, j]} is not within [-1, 1]"
            )
        positive = steps[steps > 0]
        # The hold after the last sample is one typical sample interval: long
        # enough to cover a frame between the last two log rows, short enough
        # that a log which stopped early is not stretched over the video.
        self._hold_us = int(round(float(np.median(positive)))) if positive.size else 0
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
        offset_us = _offset_to_us(offset_s)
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


def read_controls_csv(path: Path, offset_s: float = 0.0) -> ControlSeries:
    """Read a control log CSV file.

    Reading is streaming and linear in the file size; lines longer than
    :data:`MAX_LINE_BYTES` and fields longer than :func:`csv.field_size_limit`
    (131072 characters by default) are rejected.

    Parameters
    ----------
    path : pathlib.Path
        The CSV file (format in the module docstring).
    offset_s : float, optional
        Added to every log time, in seconds: log time ``t`` maps to video time
        ``t + offset_s``.

    Returns
    -------
    ControlSeries
        With ``source`` set to ``str(path)``.

    Raises
    ------
    ControlLogError
        If the file cannot be read or is malformed; the message starts with
        the path and, where one applies, the line number.
    ConfigError
        If ``offset_s`` is not finite or too large.
    """
    offset_us = _offset_to_us(offset_s)
    name = str(path)
    times, flat = _read_log(path, lambda fh: _parse(fh, name))
    times_us = np.frombuffer(times, dtype=np.int64) + np.int64(offset_us)
    values = np.frombuffer(flat, dtype=np.float64).reshape(-1, len(COMMAND_NAMES))
    series = ControlSeries(times_us, values, name)
    log.debug(
        "read %d control samples from %s (%d us .. %d us, hold %d us)",
        len(series), name, series.start_us, series.end_us, series.hold_us,
    )
    return series


# ---------------------------------------------------------------- internals


class _Lines:
    """Physical lines of a binary file, decoded, counted and length-limited."""

    def __init__(self, fh: BinaryIO, name: str) -> None:
        self._fh = fh
        self._name = name
        self.line_no = 0

    def __iter__(self) -> Iterator[str]:
        return self

    def __next__(self) -> str:
        # readline with a limit: a file without newlines (or /dev/zero) is
        # never read into memory whole.
        raw = self._fh.readline(MAX_LINE_BYTES + 2)
        if not raw:
            raise StopIteration
        self.line_no += 1
        if self.line_no == 1 and raw.startswith(_BOM):
            raw = raw[len(_BOM):]
        body = raw[:-1] if raw.endswith(b"\n") else raw
        if body.endswith(b"\r"):
            body = body[:-1]
        if len(body) > MAX_LINE_BYTES or (
            len(raw) >= MAX_LINE_BYTES + 2 and not raw.endswith(b"\n")
        ):
            raise ControlLogError(
                f"{self._name} line {self.line_no}: line too long "
                f"(more than {MAX_LINE_BYTES} bytes)"
            )
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise ControlLogError(
                f"{self._name} line {self.line_no}: not valid UTF-8 text"
            ) from None


def _parse(fh: BinaryIO, name: str) -> tuple[array.array[int], array.array[float]]:
    """Parse an open log into flat arrays of times (us) and commands."""
    lines = _Lines(fh, name)
    first = ""
    for line in lines:
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            first = line
            break
    else:
        raise ControlLogError(f"{name}: empty file (no header)")
    skipped = lines.line_no - 1  # comment and blank lines before the header
    reader = csv.reader(itertools.chain([first], lines), strict=True)
    try:
        header = [h.strip() for h in next(reader)]
        columns = _column_indices(header, name, skipped + reader.line_num)
        times: array.array[int] = array.array("q")
        flat: array.array[float] = array.array("d")
        blank_line = 0  # first blank line since the last data row
        prev_us = 0
        for row in reader:
            line_no = skipped + reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                blank_line = blank_line or line_no
                continue
            where = f"{name} line {line_no}"
            if blank_line:
                raise ControlLogError(
                    f"{name} line {blank_line}: blank line inside the data "
                    "(allowed only at the end)"
                )
            if row[0].lstrip().startswith("#"):
                raise ControlLogError(f"{where}: comment lines are allowed only before the header")
            if len(row) != len(header):
                raise ControlLogError(f"{where}: expected {len(header)} fields, found {len(row)}")
            time_s = _number(row[columns[0]], TIME_COLUMN, where)
            if abs(time_s) > MAX_ABS_TIME_S:
                raise ControlLogError(
                    f"{where}: column 'time' = {time_s} s is out of range "
                    f"(|time| must be <= {MAX_ABS_TIME_S:g} s)"
                )
            t_us = round(time_s * _US_PER_S)
            if times and t_us < prev_us:
                raise ControlLogError(
                    f"{where}: time goes backwards "
                    f"({_format_s(t_us)} s after {_format_s(prev_us)} s)"
                )
            for col, cname in zip(columns[1:], COMMAND_NAMES):
                v = _number(row[col], cname, where)
                if abs(v) > 1.0:
                    raise ControlLogError(f"{where}: column '{cname}' = {v} is outside [-1, 1]")
                flat.append(v)
            times.append(t_us)
            prev_us = t_us
    except csv.Error as exc:
        where = f"{name} line {skipped + reader.line_num}"
        if "field limit" in str(exc):
            # csv's limit is process-wide; a library must not raise it for everyone.
            raise ControlLogError(
                f"{where}: field longer than {csv.field_size_limit()} characters"
            ) from None
        raise ControlLogError(f"{where}: malformed CSV ({exc})") from None
    if not times:
        raise ControlLogError(f"{name}: no data rows")
    return times, flat


_T = TypeVar("_T")


def _read_log(path: Path, parse: Callable[[BinaryIO], _T]) -> _T:
    """Open a control log in binary and parse it; OS errors become one-line ControlLogErrors."""
    name = str(path)
    try:
        with open(path, "rb") as fh:
            return parse(fh)
    except FileNotFoundError:
        raise ControlLogError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise ControlLogError(f"{name}: is a directory") from None
    except PermissionError:
        raise ControlLogError(f"{name}: permission denied") from None
    except OSError as exc:
        raise ControlLogError(f"{name}: cannot read ({exc.strerror or exc})") from None


def _column_indices(header: list[str], name: str, line_no: int) -> list[int]:
    """Indices of the time and command columns, in that order."""
    required = (TIME_COLUMN, *COMMAND_NAMES)
    missing = [c for c in required if c not in header]
    if missing:
        shown = _clip(", ".join(_show_name(h) for h in header), 200)
        raise ControlLogError(
            f"{name}: missing column(s) {', '.join(repr(c) for c in missing)} "
            f"(header has: {shown})"
        )
    for c in required:
        if header.count(c) > 1:
            raise ControlLogError(f"{name} line {line_no}: column '{c}' appears more than once")
    return [header.index(c) for c in required]


def _number(text: str, column: str, where: str) -> float:
    """Parse one finite number, or raise with the column named."""
    s = text.strip()
    try:
        v = float(s)
    except ValueError:
        v = None
    if v is not None and math.isnan(v):
        raise ControlLogError(f"{where}: column '{column}' is NaN")
    if v is not None and math.isinf(v):
        raise ControlLogError(f"{where}: column '{column}' is not finite")
    # float() also takes '1_000' and non-ASCII digits; a machine-written log
    # with those is corrupt, so only plain ASCII decimal notation passes.
    if v is None or not s.isascii() or "_" in s:
        raise ControlLogError(f"{where}: column '{column}' is not a number: {_clip(s)!r}")
    return v


def _offset_to_us(offset_s: float) -> int:
    if not math.isfinite(offset_s) or abs(offset_s) > MAX_ABS_TIME_S:
        raise ConfigError(
            f"control log offset must be finite and at most {MAX_ABS_TIME_S:g} s, got {offset_s}"
        )
    return round(offset_s * _US_PER_S)


def _format_s(t_us: int) -> str:
    """Seconds with at least 2 and at most 6 decimals: 1.2 -> '1.20'."""
    text = f"{t_us / _US_PER_S:.6f}".rstrip("0")
    whole, _, frac = text.partition(".")
    return f"{whole}.{frac.ljust(2, '0')}"


def _clip(text: str, limit: int = _SHOW_CHARS) -> str:
    return text if len(text) <= limit else text[:limit] + "..."


def _show_name(name: str) -> str:
    """A header name for a message: as is when printable, else quoted."""
    return name if name.isprintable() and name else repr(name)
