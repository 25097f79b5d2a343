"""Padding after a log's last record: found from the end of the file, cheaply, so that no decoder reads it.

A flight controller writes its log into a file that the SD card (or the
firmware) may have sized in advance: after the last record come megabytes of
zeros, of ``0xFF`` (erased flash), or the leftovers of an older file. The
decoding libraries read such padding byte by byte, seconds per megabyte, and
pymavlink prints a line per byte. Here the end of the records is found
without decoding, in time proportional to the padding at the speed of a
memory scan, and the libraries are given only the records:

* :func:`fill_start`: where the trailing run of ``0x00``/``0xFF`` bytes
  begins, scanned back from the end in blocks; :func:`noise_start`, where a
  tail of uniformly random bytes begins (to a block);
* :func:`ulog_extent`, :func:`dataflash_extent`: where the last whole record
  of a ULog or binary dataflash log ends. Both formats frame their records
  (a ULog message starts with its size and type, a dataflash message with the
  bytes ``A3 95`` and a type whose length an ``FMT`` message gives), so from
  the end of the file backwards the last stretch of consecutive valid records
  (a *chain* of :data:`CHAIN` records: random bytes form one with a
  probability below 1e-20) is looked for, and from there the records are
  walked to the last one. Whatever follows, zeros, ``0xFF`` or random bytes,
  is padding;
* :class:`Window`: a file read only up to an offset (what pyulog reads);
  :func:`records_copy`: a file's first bytes copied to a temporary file, for
  the libraries that open a path (pymavlink).

An :class:`Extent` says where the records end and whether the last record is
cut (the file ends inside it: a log cut short).
"""

from __future__ import annotations

import contextlib
import io
import os
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "CHAIN",
    "Extent",
    "Window",
    "dataflash_extent",
    "fill_start",
    "noise_start",
    "records_copy",
    "ulog_extent",
]

FILL = b"\x00\xff"
"""The bytes of an erased or zeroed card: a trailing run of them is padding."""

CHAIN = 16
"""Consecutive valid records that mark a place inside a log's records (not padding)."""

_BLOCK = 1 << 20  # bytes read at a time when scanning back from the end
_WINDOW = 1 << 20  # bytes of candidate record starts examined at once
_ULOG_HEADER = 16  # the ULog file header; its messages start after it
_ULOG_TYPES = b"BFIMPQARDLCSO"  # the ULog message types (a 3-byte header: uint16 size, uint8 type)
_ULOG_MAX = 3 + 0xFFFF
_DF_HEAD = b"\xa3\x95"
_DF_FMT = 0x80
_DF_FMT_LEN = 89
_DF_NAME_CHARS = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_")


@dataclass(frozen=True)
class Extent:
    """Where a log's records end in its file.

    Parameters
    ----------
    end : int
        Offset just past the last whole record.
    size : int
        The file size.
    cut : bool
        True when the file ends inside a record (the log was cut short): the
        bytes after ``end`` are that record's beginning, not padding.
    filled : bool
        True when the bytes after ``end`` are all ``0x00``/``0xFF`` (or there are none).
    """

    end: int
    size: int
    cut: bool
    filled: bool = True

    @property
    def padding(self) -> int:
        """Bytes after the last record that are not a record (0 when the log is cut short)."""
        return 0 if self.cut else self.size - self.end


def fill_start(fh: Any, size: int, floor: int = 0) -> int:
    """Where the trailing run of ``0x00``/``0xFF`` bytes of an open file begins (``size`` when there is none).

    Scanned back from the end a block at a time, so the cost is that of
    reading the run once (and no more memory than a block).

    Parameters
    ----------
    fh : binary file
        Open for reading, seekable.
    size : int
        Its size in bytes.
    floor : int, optional
        Never return less than this (the end of a header that must be kept).
    """
    end = size
    while end > floor:
        start = max(floor, end - _BLOCK)
        fh.seek(start)
        chunk = fh.read(end - start)
        kept = chunk.rstrip(FILL)
        if kept:
            return start + len(kept)
        end = start
    return floor


def noise_start(fh: Any, size: int, floor: int = 0) -> int:
    """Where the file's tail of uniformly random bytes begins, to a block (``size`` when it does not end so).

    Blocks of :data:`_NOISE_BLOCK` bytes are taken back from the end while
    their byte counts pass a chi-square test of uniformity (255 degrees of
    freedom: random bytes give 255 +- 23; a log's records, far from uniform,
    tens of thousands). For a format whose records cannot be found without
    decoding them (blackbox), so that its decoder is not handed megabytes of
    such bytes; what is left of them, inside the last block, the reader's
    own check finds.
    """
    end = size
    expected = _NOISE_BLOCK / 256
    while end - _NOISE_BLOCK >= floor:
        fh.seek(end - _NOISE_BLOCK)
        counts = np.bincount(np.frombuffer(fh.read(_NOISE_BLOCK), dtype=np.uint8), minlength=256)
        if float(((counts - expected) ** 2).sum() / expected) > _NOISE_CHI2:
            break
        end -= _NOISE_BLOCK
    return end


_NOISE_BLOCK = 256 << 10
_NOISE_CHI2 = 400.0  # 255 degrees of freedom: 6 standard deviations above the mean


class _Bytes:
    """Random access to a file's bytes through one cached block (a walk reads forward, mostly)."""

    def __init__(self, fh: Any, size: int) -> None:
        self._fh = fh
        self.size = size
        self._lo = 0
        self._buf = b""

    def get(self, pos: int, n: int) -> bytes:
        if not (self._lo <= pos and pos + n <= self._lo + len(self._buf)):
            self._fh.seek(pos)
            self._buf = self._fh.read(max(n, _BLOCK))
            self._lo = pos
        return self._buf[pos - self._lo:pos - self._lo + n]

    def read(self, lo: int, hi: int) -> bytes:
        self._fh.seek(lo)
        data: bytes = self._fh.read(hi - lo)
        return data


# The length of the record at each of many positions of a buffer (0 where no valid record starts).
_Lengths = Callable[[npt.NDArray[np.uint8], npt.NDArray[np.int64]], npt.NDArray[np.int64]]


@dataclass(frozen=True)
class _Framing:
    """How a format frames its records."""

    header: int  # bytes that give a record's length
    longest: int  # the longest record
    first: int  # offset of the first record
    lengths: _Lengths
    length_of: Callable[[bytes], int]  # the length of the record whose header these bytes are (0: not valid)
    candidates: Callable[[npt.NDArray[np.uint8], int, int], npt.NDArray[np.int64]]  # where records may start


def _chain_starts(framing: _Framing, data: _Bytes, lo: int, hi: int) -> npt.NDArray[np.int64]:
    """The offsets in ``[lo, hi)`` where :data:`CHAIN` valid records follow one another (all inside the file)."""
    buf_end = min(data.size, hi + CHAIN * framing.longest)
    raw = data.read(lo, buf_end)
    u8 = np.frombuffer(raw, dtype=np.uint8)
    limit = len(raw)  # positions relative to lo
    start = framing.candidates(u8, 0, min(hi, data.size - framing.header + 1) - lo)
    pos = start
    for _ in range(CHAIN):
        if not pos.size:
            break
        inside = pos + framing.header <= limit
        pos, start = pos[inside], start[inside]
        ln = framing.lengths(u8, pos)
        ok = (ln > 0) & (pos + ln <= limit)
        pos, start = (pos + ln)[ok], start[ok]
    del u8
    return start + lo


def _extent(fh: Any, size: int, framing: _Framing) -> Extent:
    data = _Bytes(fh, size)
    stop = max(framing.first, fill_start(fh, size, framing.first))
    starts = np.zeros(0, dtype=np.int64)
    hi = stop
    while hi > framing.first:  # the rightmost window with a chain start
        lo = max(framing.first, hi - _WINDOW)
        starts = _chain_starts(framing, data, lo, hi)
        if starts.size:
            break
        hi = lo
    pos = int(starts[0]) if starts.size else framing.first
    cut = False
    while True:
        if pos + framing.header > size:
            cut = pos < size and bool(data.get(pos, size - pos).strip(FILL))
            break
        ln = framing.length_of(data.get(pos, framing.header))
        if ln > 0 and pos + ln > size:
            cut = True
            break
        if ln > 0:
            pos += ln
            continue
        later = int(np.searchsorted(starts, pos, side="right"))
        if later >= starts.size:
            break
        pos = int(starts[later])  # damaged bytes inside the records: go on at the next chain
    return Extent(pos, size, cut, filled=pos >= stop)


def _ulog_candidates(u8: npt.NDArray[np.uint8], lo: int, hi: int) -> npt.NDArray[np.int64]:
    if hi <= lo:
        return np.zeros(0, dtype=np.int64)
    typed = _ULOG_KNOWN[u8[lo + 2:hi + 2]]
    return np.flatnonzero(typed).astype(np.int64) + lo


def _ulog_lengths(u8: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    size = u8[pos].astype(np.int64) | (u8[pos + 1].astype(np.int64) << 8)
    ok = _ULOG_KNOWN[u8[pos + 2]] & (size > 0)
    return np.where(ok, size + 3, 0)


def _ulog_length(head: bytes) -> int:
    size = head[0] | head[1] << 8
    return size + 3 if size and head[2] in _ULOG_TYPES else 0


_ULOG_KNOWN = np.zeros(256, dtype=bool)
_ULOG_KNOWN[list(_ULOG_TYPES)] = True
_ULOG_FRAMING = _Framing(3, _ULOG_MAX, _ULOG_HEADER, _ulog_lengths, _ulog_length, _ulog_candidates)


def ulog_extent(fh: Any, size: int) -> Extent:
    """Where the last whole message of an open ULog file ends.

    Parameters
    ----------
    fh : binary file
        Open for reading, seekable, of ``size`` bytes (at least the 16-byte header).
    size : int

    Returns
    -------
    Extent
    """
    return _extent(fh, size, _ULOG_FRAMING)


def _dataflash_lengths(fh: Any, size: int) -> npt.NDArray[np.int64]:
    """The record length of each message type, from the ``FMT`` messages anywhere in the file (0: undefined).

    An ``FMT`` message counts when its name and format are well formed and
    the format's field sizes add up to its length (bytes that only look like
    one, inside other records or padding, almost never do).
    """
    lengths = np.zeros(256, dtype=np.int64)
    lengths[_DF_FMT] = _DF_FMT_LEN
    marker = _DF_HEAD + bytes([_DF_FMT])
    base = 0
    while base < size:
        fh.seek(base)
        chunk = fh.read(_BLOCK + _DF_FMT_LEN)
        pos = chunk.find(marker)
        while 0 <= pos < _BLOCK and pos + _DF_FMT_LEN <= len(chunk):
            body = chunk[pos + 3:pos + _DF_FMT_LEN]
            mtype, length = body[0], body[1]
            name = body[2:6].rstrip(b"\x00")
            fmt = body[6:22].rstrip(b"\x00")
            if (name and set(name) <= _DF_NAME_CHARS and fmt and all(c in _DF_FIELD_BYTES for c in fmt)
                    and 3 + sum(_DF_FIELD_BYTES[c] for c in fmt) == length):
                lengths[mtype] = length
            pos = chunk.find(marker, pos + 1)
        base += _BLOCK
    return lengths


# the bytes of each dataflash field type (pymavlink's FORMAT_TO_STRUCT)
_DF_FIELD_BYTES = {ord(c): n for c, n in {
    "a": 64, "b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "d": 8, "n": 4, "N": 16, "Z": 64,
    "c": 2, "C": 2, "e": 4, "E": 4, "L": 4, "M": 1, "q": 8, "Q": 8}.items()}


def dataflash_extent(fh: Any, size: int) -> Extent:
    """Where the last whole message of an open binary dataflash log ends.

    Parameters
    ----------
    fh : binary file
        Open for reading, seekable, of ``size`` bytes (more than 0).
    size : int

    Returns
    -------
    Extent
    """
    known = _dataflash_lengths(fh, size)

    by_type = [int(n) for n in known]

    def lengths(u8: npt.NDArray[np.uint8], pos: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
        ok = (u8[pos] == _DF_HEAD[0]) & (u8[pos + 1] == _DF_HEAD[1])
        return np.where(ok, known[u8[pos + 2]], 0)

    def length_of(head: bytes) -> int:
        return by_type[head[2]] if head[:2] == _DF_HEAD else 0

    def candidates(u8: npt.NDArray[np.uint8], lo: int, hi: int) -> npt.NDArray[np.int64]:
        if hi <= lo:
            return np.zeros(0, dtype=np.int64)
        first = np.flatnonzero(u8[lo:hi] == _DF_HEAD[0]).astype(np.int64) + lo
        out: npt.NDArray[np.int64] = first[u8[first + 1] == _DF_HEAD[1]]
        return out

    return _extent(fh, size, _Framing(3, 255, 0, lengths, length_of, candidates))


class Window(io.RawIOBase):
    """A file read only up to ``limit``: to its reader, the file ends there.

    Parameters
    ----------
    path : str
        The file.
    limit : int
        Bytes of it that can be read.
    """

    def __init__(self, path: str, limit: int) -> None:
        super().__init__()
        self._fh = open(path, "rb", buffering=0)  # closed by close()
        self._limit = limit
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        n = min(len(buffer), self._limit - self._pos)
        if n <= 0:
            return 0
        self._fh.seek(self._pos)
        got = self._fh.readinto(memoryview(buffer)[:n]) or 0
        self._pos += got
        return got

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._limit}[whence]
        if base + offset < 0:
            raise OSError(22, "Invalid argument")
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def close(self) -> None:
        if not self.closed:
            self._fh.close()
        super().close()


@contextlib.contextmanager
def records_copy(path: str, end: int) -> Iterator[str]:
    """A temporary copy of the first ``end`` bytes of ``path`` (deleted on exit), for a library that opens a path."""
    with tempfile.TemporaryDirectory(prefix="stabcli-log-") as tmp:
        copy = str(Path(tmp) / Path(path).name)
        with open(path, "rb") as src, open(copy, "wb") as dst:
            left = end
            copy_range = getattr(os, "copy_file_range", None)
            while left > 0 and copy_range is not None:
                try:
                    n = copy_range(src.fileno(), dst.fileno(), left)
                except OSError:
                    break  # not supported between these file systems: copy through memory
                if n <= 0:
                    break
                left -= n
            src.seek(end - left)
            dst.seek(end - left)
            while left > 0:
                chunk = src.read(min(left, _BLOCK))
                if not chunk:
                    break
                dst.write(chunk)
                left -= len(chunk)
        yield copy
