"""MCAP logs: the seeking reader, the front-to-back scan and the bounded decoding of chunks.

:func:`read_mcap` reads an ``.mcap`` file through its summary (the chunk
index tells which chunks may hold the topic) or, without one, front to back;
:func:`read_mcap_stream` scans one given as a stream (a pipe, read once).
Both feed the messages of the topic to a
:class:`~stabcli.io.logs.roscollect.Collector`. A channel is decoded by its
message encoding: ``cdr`` (with ``mcap-ros2-support`` for a ``ros2msg``
schema, else with ``rosbags``), ``json`` or ``ros1`` (with ``rosbags``).
:func:`stabcli.io.logs.ros.read_ros_log` is the entry point.

Limits
------
MCAP chunks are decompressed one at a time, and only when their size (the
chunk's ``uncompressed_size`` and, for zstd, the frame header's content size)
is within :func:`chunk_limit`: ``max(64 MiB, 200 x the file size)``, at most
1 GiB. A chunk beyond it (a decompression bomb) is refused before anything is
allocated for it: ``log.mcap: chunk at offset 29 would expand to 3.0 GiB
(limit 64 MiB): refused``. An MCAP can be read from a pipe (scanned front to
back; the limit then grows with the bytes read so far); a bag cannot.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import struct
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any, cast

from stabcli.errors import ControlLogError, StabcliError
from stabcli.io.logs.messages import read_error, show_name
from stabcli.io.logs.roscollect import Collector, describe, missing_package, no_topic, ros2_name, typestore
from stabcli.io.logs.stream import Readable

__all__ = [
    "CHUNK_RATIO",
    "MAX_CHUNK_BYTES",
    "MCAP_MAGIC",
    "MIN_CHUNK_LIMIT",
    "chunk_limit",
    "read_mcap",
    "read_mcap_stream",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first (and last) bytes of an MCAP file."""

MIN_CHUNK_LIMIT = 64 << 20
"""An MCAP chunk may always expand to this many bytes (see :func:`chunk_limit`)."""

CHUNK_RATIO = 200
"""An MCAP chunk may expand to this many times the file's size (see :func:`chunk_limit`)."""

MAX_CHUNK_BYTES = 1 << 30
"""No MCAP chunk may expand beyond this (1 GiB), nor a record read from a stream be longer."""


def _decode_json(data: bytes) -> Any:
    return json.loads(data)


def read_mcap(path: Path, topic: str, col: Collector) -> None:
    """Feed the messages of ``topic`` in an MCAP file to ``col``."""
    try:
        from mcap.reader import SeekingReader
        from mcap.records import Message
    except ImportError as exc:
        raise missing_package("MCAP files", "mcap, mcap-ros2-support") from exc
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
                    raise no_topic(name, topic, topics)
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
        raise ControlLogError(f"{name}: corrupt MCAP file ({describe(exc)})") from exc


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
        raise missing_package("zstd-compressed MCAP files", "zstandard") from exc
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
        raise missing_package("lz4-compressed MCAP files", "lz4") from exc
    framed = int(lz4_frame.get_frame_info(data).get("content_size") or 0)  # 0: not in the frame header
    if framed and framed != declared:
        raise refuse(framed) if framed > declared else ControlLogError(
            f"{where}: corrupt MCAP file (its lz4 frame holds {framed} bytes, the chunk says {declared})"
        )
    out = bytes(lz4_frame.LZ4FrameDecompressor().decompress(data, max_length=declared + 1))
    if len(out) > declared:  # bounded: never more than one byte beyond the declared size
        raise ControlLogError(f"{where}: corrupt MCAP file (it expands to more than the {declared} bytes it declares)")
    return out


def read_mcap_stream(stream: Readable, topic: str, col: Collector) -> None:
    """Feed the messages of ``topic`` in an MCAP stream (a pipe, read once) to ``col``."""
    try:
        from mcap.exceptions import EndOfFile, InvalidMagic
    except ImportError as exc:
        raise missing_package("MCAP files", "mcap, mcap-ros2-support") from exc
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
        raise ControlLogError(f"{name}: corrupt MCAP stream ({describe(exc)})") from exc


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
    col: Collector,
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
        raise no_topic(name, topic, seen)


def _mcap_decoder(col: Collector, channel: Any, schema: Any) -> tuple[str, Callable[[bytes], Any]]:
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
                raise missing_package("ROS 2 MCAP files", "mcap-ros2-support") from exc
            try:
                decoder = DecoderFactory().decoder_for(encoding, schema)
            except Exception as exc:  # bad schema text
                raise ControlLogError(f"{col.where}: cannot parse the schema of {tname} ({describe(exc)})") from exc
            if decoder is None:  # pragma: no cover - ruled out by the checks above
                raise ControlLogError(f"{col.where}: no decoder for {tname}")
            return tname, decoder
        store = typestore(False)
        full = ros2_name(tname)
        return tname, lambda data: store.deserialize_cdr(data, full)
    if encoding == "ros1":
        store1 = typestore(True)
        full1 = ros2_name(tname)
        return tname, lambda data: store1.deserialize_ros1(data, full1)
    raise ControlLogError(
        f"{col.where}: message encoding {show_name(encoding)!r} is not supported (supported: cdr, json, ros1)"
    )
