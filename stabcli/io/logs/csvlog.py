"""Control commands from a CSV log: one streaming parser, columns chosen by a mapping.

A control log is a CSV file with a time column and one column per command,
in any order::

    # optional comment lines before the header
    time,roll,pitch,yaw,altitude,battery
    0.000,0.00,0.10,0.0,0.5,12.1
    0.020,0.05,0.10,0.0,0.5,12.1

The columns are chosen by a :class:`~stabcli.io.logs.mapping.Mapping`:
:data:`~stabcli.io.logs.mapping.CSV_MAPPING` takes the columns ``time``,
``roll``, ``pitch``, ``yaw`` and ``altitude`` as they are; another mapping
names other columns, scales them (``time=0.001*t_ms``, ``pitch=-Pitch``) or
sets a command to a constant. The time is in seconds from the first video
frame; the commands are normalised to ``[-1, 1]``. Extra columns are ignored,
whitespace around names and values is tolerated, as are a UTF-8 byte-order
mark, blank lines at the end of the file and any line ends (LF, CRLF, or CR
alone as old Mac software writes them). Reading is streaming, front to back
and once, linear in the file size; lines longer than :data:`MAX_LINE_BYTES` and fields longer
than :func:`csv.field_size_limit` (131072 characters by default) are rejected.

A command outside ``[-1, 1]`` is an error (:func:`read_controls_csv`: the
file's own columns are taken as they are) or is clipped and counted
(:func:`read_csv_mapped`: a scaled column may overshoot); :func:`read_csv_log`
does either and returns the counts. Anything else that is wrong raises
:class:`~stabcli.errors.ControlLogError` with a one-line message of the form
``"<path> line <N>: <problem>"`` (``"<path>: <problem>"`` when no line
applies). A message names a value by its column (``column 'roll'``) when the
mapping takes that column as it is, else by the mapping item
(``time (0.001*t_ms)``, ``'Roll' (for roll=Roll)``). Each row is checked field
by field: the time (a number, within :data:`~stabcli.io.logs.series.MAX_ABS_TIME_S`,
not before the previous row), then the commands in the order of
:data:`~stabcli.types.COMMAND_NAMES`.

Times are converted to integer microseconds, like every timestamp in
stabcli, and the commands are returned as a
:class:`~stabcli.io.logs.series.ControlSeries`.
"""

from __future__ import annotations

import array
import csv
import dataclasses
import itertools
import logging
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from stabcli.errors import ConfigError, ControlLogError
from stabcli.io.logs.mapping import CSV_MAPPING, TIME_COLUMN, Mapping, Source, as_mapping, not_finite
from stabcli.io.logs.messages import clip_text, format_s, read_error, show_name
from stabcli.io.logs.series import MAX_ABS_TIME_S, ControlSeries, clip_commands, offset_to_us
from stabcli.io.logs.stream import Readable
from stabcli.types import COMMAND_NAMES

__all__ = [
    "MAX_LINE_BYTES",
    "CsvControls",
    "Lines",
    "read_controls_csv",
    "read_csv_log",
    "read_csv_mapped",
]

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 1 << 20
"""Longest accepted line of a log, in bytes, without its line terminator."""

_US_PER_S = 1_000_000
_BOM = b"\xef\xbb\xbf"
_HEADER_SHOWN_CHARS = 200  # longest header quoted in a missing-column message


@dataclass(frozen=True)
class CsvControls:
    """Commands read from a CSV log, and how they were read.

    Parameters
    ----------
    series : ControlSeries
        The commands, with the offset applied; ``source`` is the path.
    mapping : Mapping
        The mapping used, its ``time`` always set (``Source("time")`` when
        the mapping read named none).
    clipped_by_command : dict of str to int
        Number of command values clipped to ``[-1, 1]``, per command name
        (all zero when out-of-range values are errors).
    complete : bool, optional
        False when the last line had no line end (``allow_cut``).
    """

    series: ControlSeries
    mapping: Mapping
    clipped_by_command: dict[str, int]
    complete: bool = True

    @property
    def clipped(self) -> int:
        """Total number of command values clipped to ``[-1, 1]``."""
        return sum(self.clipped_by_command.values())


def read_controls_csv(path: Path, offset_s: float = 0.0) -> ControlSeries:
    """Read a control log CSV file with the columns ``time``, ``roll``, ``pitch``, ``yaw``, ``altitude``.

    :func:`read_csv_log` with :data:`~stabcli.io.logs.mapping.CSV_MAPPING`;
    a command outside ``[-1, 1]`` is an error.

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
    return read_csv_log(path, CSV_MAPPING, offset_s, clip=False).series


def read_csv_mapped(path: Path, mapping: Mapping | str, offset_s: float = 0.0) -> ControlSeries:
    """Read a CSV control log whose columns are named or scaled differently.

    :func:`read_csv_log` with ``mapping``; commands outside ``[-1, 1]`` are
    clipped (and the number clipped logged as a warning).

    Parameters
    ----------
    path : pathlib.Path
    mapping : Mapping or str
        Column sources; a spec string overrides
        :data:`~stabcli.io.logs.mapping.CSV_MAPPING`, so ``"roll=-Roll,time=t"``
        keeps the columns ``pitch``, ``yaw`` and ``altitude``.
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
    return read_csv_log(path, as_mapping(mapping, CSV_MAPPING), offset_s, clip=True).series


def read_csv_log(
    path: Path, mapping: Mapping, offset_s: float = 0.0, *, clip: bool, stream: Readable | None = None,
    allow_cut: bool = False,
) -> CsvControls:
    """Read a CSV control log through a mapping.

    Parameters
    ----------
    path : pathlib.Path
        The CSV file (format in the module docstring).
    mapping : Mapping
        The column of each command and of the time (``mapping.time`` ``None``:
        the column :data:`~stabcli.io.logs.mapping.TIME_COLUMN`).
    offset_s : float, optional
        Added to every (mapped) log time, in seconds: log time ``t`` maps to
        video time ``t + offset_s``.
    clip : bool
        True: clip commands outside ``[-1, 1]`` and count them; False: such a
        command is an error.
    stream : Readable or None, optional
        The log already open (a pipe or FIFO, read once from where it
        stands); ``path`` then only names it. ``None``: open ``path``.
    allow_cut : bool, optional
        True: a last line without its line end is a file cut short
        (``complete`` false in the result, and a warning): it is left out
        unless it is a whole row whose last field, where the cut may be, is
        not read. False (the default): such a line is read as any other.

    Returns
    -------
    CsvControls

    Raises
    ------
    ControlLogError
        If the file cannot be read, is malformed, lacks a mapped column or
        (``clip=False``) holds a command outside ``[-1, 1]``; the message
        starts with the path and, where one applies, the line number.
    ConfigError
        If ``offset_s`` is not finite or too large, or the time is mapped to
        a constant.
    """
    offset_us = offset_to_us(offset_s)
    if mapping.time is not None and mapping.time.field is None:  # pragma: no cover - parse_mapping forbids it
        raise ConfigError("control mapping: time must come from a column")
    time_src = mapping.time if mapping.time is not None else Source(TIME_COLUMN)
    maps = dataclasses.replace(mapping, time=time_src)
    name = str(path)
    try:
        if stream is not None:
            times, flat, cut = _parse(stream, name, time_src, maps.commands(), clip=clip, allow_cut=allow_cut)
        else:
            with open(path, "rb") as fh:
                times, flat, cut = _parse(fh, name, time_src, maps.commands(), clip=clip, allow_cut=allow_cut)
    except OSError as exc:
        raise read_error(name, exc) from None
    times_us = np.frombuffer(times, dtype=np.int64) + np.int64(offset_us)
    values: npt.NDArray[np.float64] = np.frombuffer(flat, dtype=np.float64).reshape(-1, len(COMMAND_NAMES))
    values, clipped = clip_commands(values, name)
    series = ControlSeries(times_us, values, name)
    log.debug(
        "read %d control samples from %s with mapping %s (%d us .. %d us, hold %d us)",
        len(series), name, maps.spec(), series.start_us, series.end_us, series.hold_us,
    )
    if cut:
        log.warning("%s: the last line is cut short (%s); read up to the line before", name,
                    cut.removeprefix(f"{name} "))
    elif cut is not None:
        log.warning("%s: the last line has no line end (cut short?); the fields read are before its last, so "
                    "it is read", name)
    return CsvControls(series, maps, {c: int(k) for c, k in zip(COMMAND_NAMES, clipped)}, complete=cut is None)


# ---------------------------------------------------------------- internals


_READ_BYTES = 1 << 16  # bytes read at a time
_EOL = re.compile(rb"\r\n?|\n")


class Lines:
    """Physical lines of a binary stream, decoded, counted and length-limited.

    Lines end with LF, CRLF or a lone CR (universal newlines, as an old Mac or
    some ground stations write them); each is returned with a single ``"\n"``.
    The stream is read in blocks and only once, front to back, so a pipe works
    as well as a file, and a file without line ends (or ``/dev/zero``) is never
    held in memory beyond :data:`MAX_LINE_BYTES`. :attr:`terminated` says
    whether the line last returned had its line end (only the last line of a
    file can lack one: a file cut inside its last line).
    """

    def __init__(self, fh: Readable, name: str) -> None:
        self._fh = fh
        self._name = name
        self._buf = b""
        self._pos = 0
        self._eof = False
        self.line_no = 0
        self.terminated = True

    def __iter__(self) -> Iterator[str]:
        return self

    def __next__(self) -> str:
        while True:
            m = _EOL.search(self._buf, self._pos)
            # A CR at the end of the buffer may be the first half of a CRLF.
            if m is not None and (m.end() < len(self._buf) or m.group() != b"\r" or self._eof):
                body = self._buf[self._pos:m.start()]
                self._pos = m.end()
                self.terminated = True
                break
            if len(self._buf) - self._pos > MAX_LINE_BYTES + 1:
                self._too_long(self.line_no + 1)
            if self._eof:
                if self._pos >= len(self._buf):
                    raise StopIteration
                body = self._buf[self._pos:]
                self._pos = len(self._buf)
                self.terminated = False
                break
            more = self._fh.read(_READ_BYTES)
            self._eof = not more
            self._buf = self._buf[self._pos:] + more
            self._pos = 0
        self.line_no += 1
        if self.line_no == 1 and body.startswith(_BOM):
            body = body[len(_BOM):]
        if len(body) > MAX_LINE_BYTES:
            self._too_long(self.line_no)
        try:
            return body.decode("utf-8") + "\n"
        except UnicodeDecodeError:
            raise ControlLogError(
                f"{self._name} line {self.line_no}: not valid UTF-8 text"
            ) from None

    def _too_long(self, line_no: int) -> None:
        raise ControlLogError(
            f"{self._name} line {line_no}: line too long (more than {MAX_LINE_BYTES} bytes)"
        )


def _parse(
    fh: Readable, name: str, time_src: Source, command_srcs: Sequence[Source], *, clip: bool, allow_cut: bool
) -> tuple[array.array[int], array.array[float], str | None]:
    """Parse an open log into flat arrays of times (us) and commands (row by row).

    With ``allow_cut``, a last line without its line end ends the data
    instead of failing a check (its problem is returned), and is read only
    when its last field, where the cut may be, is not among those read (then
    ``""`` is returned); else ``None``.
    """
    sources = (time_src, *command_srcs)
    lines = Lines(fh, name)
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
    times: array.array[int] = array.array("q")
    flat: array.array[float] = array.array("d")
    try:
        header = [h.strip() for h in next(reader)]
        columns = _columns(header, sources, name, skipped + reader.line_num)
        cut: str | None = None  # a last line cut short, left out: why
        bare = False  # a last line without its line end, read (allow_cut)
        blank_line = 0  # first blank line since the last data row
        prev_us = 0
        for row in reader:
            line_no = skipped + reader.line_num
            if not row or (len(row) == 1 and not row[0].strip()):
                blank_line = blank_line or line_no
                continue
            try:
                t_us, row_values = _row(row, header, line_no, blank_line, prev_us if times else None, sources,
                                        columns, name, clip)
                if allow_cut and not lines.terminated and len(header) - 1 in columns:
                    raise ControlLogError(f"{name} line {line_no}: no line end, and its last field "
                                          f"'{show_name(header[-1])}' is read: it may be cut")
            except ControlLogError as exc:
                if not (allow_cut and not lines.terminated):
                    raise
                cut = str(exc)  # the last line, without its line end: the file was cut inside it
                break
            bare = allow_cut and not lines.terminated
            flat.extend(row_values)
            times.append(t_us)
            prev_us = t_us
    except csv.Error as exc:
        where = f"{name} line {skipped + reader.line_num}"
        if "field limit" in str(exc):
            # csv's limit is process-wide; a library must not raise it for everyone.
            raise ControlLogError(
                f"{where}: field longer than {csv.field_size_limit()} characters"
            ) from None
        if not (allow_cut and not lines.terminated):
            raise ControlLogError(f"{where}: malformed CSV ({exc})") from None
        cut = f"{where}: malformed CSV ({exc})"
    if not times:
        raise ControlLogError(f"{name}: no data rows" + (" (the only one is cut short)" if cut else ""))
    if bare and cut is None:
        cut = ""  # read, but the file was cut (or lacks its final line end)
    return times, flat, cut


def _row(row: list[str], header: list[str], line_no: int, blank_line: int, prev_us: int | None,
         sources: Sequence[Source], columns: list[int | None], name: str,
         clip: bool) -> tuple[int, list[float]]:
    """One data row's time (us) and commands, checked."""
    time_src, command_srcs = sources[0], sources[1:]
    time_col, command_cols = columns[0], columns[1:]
    where = f"{name} line {line_no}"
    if blank_line:
        raise ControlLogError(
            f"{name} line {blank_line}: blank line inside the data (allowed only at the end)"
        )
    if row[0].lstrip().startswith("#"):
        raise ControlLogError(f"{where}: comment lines are allowed only before the header")
    if len(row) != len(header):
        raise ControlLogError(f"{where}: expected {len(header)} fields, found {len(row)}")
    time_s = _value(row, header, time_col, time_src, TIME_COLUMN, where)
    if abs(time_s) > MAX_ABS_TIME_S:
        raise ControlLogError(
            f"{where}: {_item(TIME_COLUMN, time_src)} = {time_s} s is out of range "
            f"(|time| must be <= {MAX_ABS_TIME_S:g} s)"
        )
    t_us = round(time_s * _US_PER_S)
    if prev_us is not None and t_us < prev_us:
        raise ControlLogError(
            f"{where}: time goes backwards ({format_s(t_us)} s after {format_s(prev_us)} s)"
        )
    out = []
    for cname, src, col in zip(COMMAND_NAMES, command_srcs, command_cols):
        v = _value(row, header, col, src, cname, where)
        if not clip and abs(v) > 1.0:
            raise ControlLogError(
                f"{where}: {_item(cname, src)} = {v} is outside [-1, 1] (commands are normalised; "
                f"scale the column with --map, e.g. --map '{_scaled_example(cname, src, v)}')")
        out.append(v)
    return t_us, out


def _scaled_example(label: str, src: Source, value: float) -> str:
    """A ``--map`` item that brings ``value`` of ``src`` into [-1, 1]: ``roll=0.01*roll``.

    The factor is a round 1, 2 or 5 times a power of ten at or below ``1/|value|``
    (a stick logged in percent: 0.01); an RC pulse (800-2200 us) gets the
    offset form ``roll=(roll-1500)/500``.
    """
    column = src.field if src.field is not None else label
    if 800.0 <= value <= 2200.0:  # an RC pulse in microseconds: centre and half range
        return f"{label}=({show_name(column)}-1500)/500"
    need = 1.0 / abs(value)
    exponent = math.floor(math.log10(need))
    factor = max(m * 10.0**exponent for m in (1, 2, 5) if m * 10.0**exponent <= need)
    return f"{label}={factor:.{max(0, -exponent)}f}*{show_name(column)}"


def _guess_column(label: str, header: list[str]) -> str | None:
    """A header column that looks like ``label`` (``time_s`` for time, ``Roll_deg`` for roll)."""
    hits = [h for h in header if label in h.lower()]
    return hits[0] if hits else None


def _is_column(label: str, src: Source) -> bool:
    """True when ``src`` takes the column named ``label`` as it is (an identity item)."""
    return src.field == label and src.scale == 1.0 and not src.offset


def _item(label: str, src: Source) -> str:
    """A mapped value in a message: ``column 'roll'`` for an identity item, else ``roll (-Roll)``."""
    return f"column '{label}'" if _is_column(label, src) else f"{label} ({src})"


def _columns(header: list[str], sources: Sequence[Source], name: str, line_no: int) -> list[int | None]:
    """Column index of each source, time first (``None`` for constants)."""
    labels = (TIME_COLUMN, *COMMAND_NAMES)
    missing = [
        f"'{show_name(s.field)}'" + ("" if _is_column(label, s) else f" (for {label}={s})")
        for label, s in zip(labels, sources)
        if s.field is not None and s.field not in header
    ]
    if missing:
        shown = clip_text(", ".join(show_name(h) for h in header), _HEADER_SHOWN_CHARS)
        items = []
        for label, s in zip(labels, sources):
            if s.field is not None and s.field not in header and _is_column(label, s):
                guess = _guess_column(label, header)
                items.append(f"{label}={show_name(guess)}" if guess is not None else f"{label}=COLUMN")
        hint = (f"; name your columns with --map, e.g. --map '{','.join(items[:3])}' (a factor scales: "
                f"yaw=0.01*yaw_deg)") if items else ""
        raise ControlLogError(f"{name}: missing column(s) {', '.join(missing)} (header has: {shown}){hint}")
    out: list[int | None] = []
    for s in sources:
        if s.field is None:
            out.append(None)
            continue
        if header.count(s.field) > 1:
            raise ControlLogError(f"{name} line {line_no}: column '{show_name(s.field)}' appears more than once")
        out.append(header.index(s.field))
    return out


def _value(row: list[str], header: list[str], col: int | None, src: Source, label: str, where: str) -> float:
    """The mapped value of one field: ``src.scale`` times the column's number, or the constant."""
    if col is None:
        return src.scale
    raw = _number(row[col], header[col], where)
    v = src.value(raw)
    if not math.isfinite(v):
        raise ControlLogError(f"{where}: {not_finite(label, src, raw)}")
    return v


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
        raise ControlLogError(f"{where}: column '{column}' is not a number: {clip_text(s)!r}")
    return v
