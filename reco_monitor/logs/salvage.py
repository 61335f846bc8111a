"""Damaged logs: a record-by-record MCAP scanner for files whose summary (index) is missing or unreadable.

:class:`LinearScan` reads the records in file order without the index, decompressing one chunk at a time
(CRC-checked), and stops at the first damaged record (:class:`Damage`); :func:`salvage_chunk` keeps the
complete messages at the start of a chunk cut short by truncation. A chunk that declares more than
``max_chunk_uncompressed_bytes`` uncompressed (in its record or in its compressed frame's header) is damage
before anything of that size is allocated (:func:`chunk_problem`, also used on the chunks a summary indexes).
"""

from __future__ import annotations

import heapq
import io
import struct
from dataclasses import dataclass
from typing import Any, BinaryIO, Iterator

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk

from reco_monitor.logs.types import short_error

__all__ = ["MAGIC", "DAMAGE_ERRORS", "Damage", "LinearScan", "salvage_chunk", "chunk_problem", "read_chunk_problem"]

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
# What a damaged chunk or record can raise inside mcap (and its decompressors): not only McapError.
DAMAGE_ERRORS = (McapError, zstandard.ZstdError, ValueError, struct.error, EOFError, KeyError, IndexError,
                 RuntimeError, OverflowError, MemoryError, UnicodeDecodeError)
# Compressed bytes fed to the decompressor at a time when salvaging: a zstd block expands to at most
# 128 KiB, so one step cannot produce much more than 128 MiB beyond the bound before it is checked.
_SALVAGE_STEP_BYTES = 4096


def _compressed_content_size(compression: str, data: bytes) -> int | None:
    """The uncompressed size the first compressed frame's header declares, or None when it declares none."""
    if compression == "zstd":
        size = zstandard.frame_content_size(data[:18])  # a zstd frame header is at most 18 bytes
        return None if size < 0 else int(size)
    if compression == "lz4":
        import lz4.frame

        size = lz4.frame.get_frame_info(data[:19]).get("content_size", 0)  # lz4: at most 19 bytes
        return int(size) or None
    return None


def chunk_problem(uncompressed_size: int, compression: str, data_head: bytes, max_uncompressed: int) -> str | None:
    """Why a chunk must not be decompressed (it declares more than ``max_uncompressed`` bytes), or None.

    Args:
        uncompressed_size: the chunk record's (or its index's) declared uncompressed size, bytes.
        compression: "zstd", "lz4" or "".  data_head: the first bytes of its compressed data (a few dozen do).
    """
    sizes = [uncompressed_size]
    try:
        content = _compressed_content_size(compression, data_head)
    except Exception:  # a header that does not parse is left to the decompressor (and its error)
        content = None
    if content is not None:
        sizes.append(content)
    largest = max(sizes)
    if largest > max_uncompressed:
        return f"a chunk declares {largest:,} bytes uncompressed, above the limit of {max_uncompressed:,}"
    return None


def read_chunk_problem(f: BinaryIO, offset: int, max_uncompressed: int) -> str | None:
    """:func:`chunk_problem` of the chunk record at byte ``offset`` of ``f``, reading only its first bytes."""
    f.seek(offset)
    head = f.read(9 + 8 + 8 + 8 + 4 + 4)
    if len(head) < 41 or head[0] != Opcode.CHUNK:
        return None  # not a chunk record: the reader's own checks report it
    (uncompressed_size,) = struct.unpack_from("<Q", head, 9 + 16)
    (name_length,) = struct.unpack_from("<I", head, 37)
    if name_length > 16:
        return None
    rest = f.read(name_length + 8 + 19)
    compression = rest[:name_length].decode("ascii", "replace")
    return chunk_problem(uncompressed_size, compression, rest[name_length + 8:], max_uncompressed)


@dataclass
class Damage:
    """Where a linear scan stopped and why."""

    offset: int  # byte offset of the first record that could not be used (= end of the last complete one)
    reason: str
    clean_end: bool = False  # ended exactly at a record boundary (only the summary is missing)
    salvaged: int = 0  # complete messages recovered from a chunk cut short at the damage


def salvage_chunk(body: bytes, max_uncompressed: int) -> list[Any]:
    """Schemas, channels and the complete messages at the start of a chunk record cut short by truncation.

    The compressed data is a prefix of a valid stream: zstd and lz4 decode it incrementally up to the
    last complete block; the records whose bytes are all there are kept (no CRC can be checked). Nothing is
    kept from a chunk above ``max_uncompressed`` bytes (declared, or once decompressed).
    """
    import lz4.frame

    stream = ReadDataStream(io.BytesIO(body))
    try:
        stream.read(8 + 8)  # start, end
        uncompressed_size = stream.read8()
        stream.read4()  # crc
        compression = stream.read_prefixed_string()
        stream.read8()  # declared data length (longer than what is left)
    except (McapError, struct.error, UnicodeDecodeError):
        return []
    data = body[stream.count:]
    if chunk_problem(uncompressed_size, compression, data[:64], max_uncompressed) is not None:
        return []
    try:
        if compression == "zstd":
            decompressor = zstandard.ZstdDecompressor().decompressobj()
            pieces, produced = [], 0
            for start in range(0, len(data), _SALVAGE_STEP_BYTES):
                piece = decompressor.decompress(data[start:start + _SALVAGE_STEP_BYTES])
                produced += len(piece)
                if produced > max_uncompressed:
                    return []
                pieces.append(piece)
            raw = b"".join(pieces)
        elif compression == "lz4":
            raw = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=max_uncompressed + 1)
            if len(raw) > max_uncompressed:
                return []
        elif compression == "":
            raw = data
        else:
            return []
    except (zstandard.ZstdError, RuntimeError):
        return []
    records: list[Any] = []
    pos = 0
    while pos + 9 <= len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        if pos + 9 + length > len(raw):
            break
        rec = ReadDataStream(io.BytesIO(raw[pos + 9: pos + 9 + length]))
        try:
            if opcode == Opcode.SCHEMA:
                records.append(Schema.read(rec))
            elif opcode == Opcode.CHANNEL:
                records.append(Channel.read(rec))
            elif opcode == Opcode.MESSAGE:
                records.append(Message.read(rec, length))
        except DAMAGE_ERRORS:
            break
        pos += 9 + length
    return records


class LinearScan:
    """Reads an MCAP record by record without its index, yielding ``(schema, channel, message)`` in log-time order.

    Chunks are decompressed one at a time (CRC-checked); messages are released in log-time order
    through a small buffer (what is left of the previous chunk). Reading stops at the first damaged
    record, which is reported in ``damage``; everything before it has been yielded.
    """

    def __init__(self, f: io.BufferedReader, file_size: int, max_chunk_uncompressed_bytes: int):
        self._f = f
        self.file_size = file_size
        self.max_chunk_uncompressed_bytes = max_chunk_uncompressed_bytes
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.damage: Damage | None = None
        self.last_good_offset = len(MAGIC)
        self.finished = False  # reached DataEnd / Footer

    def messages(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        heap: list[tuple[int, int, Message]] = []
        seq = 0
        for kind, payload in self._records():
            if kind == "chunk":
                start_ns, records = payload
                while heap and heap[0][0] <= start_ns:
                    yield self._resolve(heapq.heappop(heap)[2])
                for record in records:
                    if isinstance(record, Message):
                        heapq.heappush(heap, (record.log_time, seq, record))
                        seq += 1
            elif kind == "message":
                heapq.heappush(heap, (payload.log_time, seq, payload))
                seq += 1
                while len(heap) > 64:  # unchunked files: a small reorder window
                    yield self._resolve(heapq.heappop(heap)[2])
        while heap:
            yield self._resolve(heapq.heappop(heap)[2])

    def _resolve(self, message: Message) -> tuple[Schema | None, Channel, Message]:
        channel = self.channels[message.channel_id]
        return self.schemas.get(channel.schema_id), channel, message

    def _records(self) -> Iterator[tuple[str, Any]]:
        f = self._f
        f.seek(len(MAGIC))
        offset = len(MAGIC)
        while True:
            head = f.read(9)
            if len(head) == 0:
                self.damage = Damage(offset, "the file ends without its summary", clean_end=True)
                return
            if len(head) < 9:
                self.damage = Damage(offset, "the last record is cut short")
                return
            opcode, length = struct.unpack("<BQ", head)
            if offset + 9 + length > self.file_size:
                self.damage = Damage(offset, "the last record is cut short")
                if opcode == Opcode.CHUNK and length < 4 * 2**30:
                    # A chunk cut by truncation: keep the messages that are entirely there.
                    records = salvage_chunk(f.read(self.file_size - offset - 9), self.max_chunk_uncompressed_bytes)
                    for record in records:
                        if isinstance(record, Schema):
                            self.schemas[record.id] = record
                        elif isinstance(record, Channel):
                            self.channels[record.id] = record
                    messages = [r for r in records if isinstance(r, Message) and r.channel_id in self.channels]
                    if messages:
                        self.damage.salvaged = len(messages)
                        yield "chunk", (min(m.log_time for m in messages), messages)
                return
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.finished = True
                self.last_good_offset = offset
                return
            if opcode in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
                body = f.read(length)
                try:
                    item = self._parse(opcode, body, length)
                except DAMAGE_ERRORS as exc:
                    self.damage = Damage(offset, short_error(exc))
                    return
                offset += 9 + length
                self.last_good_offset = offset
                if item is not None:
                    yield item
            else:  # indexes, attachments, unknown records: skipped without reading them
                f.seek(length, io.SEEK_CUR)
                offset += 9 + length
                self.last_good_offset = offset

    def _parse(self, opcode: int, body: bytes, length: int) -> tuple[str, Any] | None:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(stream)
            self.channels[channel.id] = channel
        elif opcode == Opcode.METADATA:
            self.metadata.append(Metadata.read(stream))
        elif opcode == Opcode.MESSAGE:
            message = Message.read(stream, length)
            if message.channel_id not in self.channels:
                raise McapError(f"message on unknown channel {message.channel_id}")
            return "message", message
        elif opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            problem = chunk_problem(chunk.uncompressed_size, chunk.compression, chunk.data[:64],
                                    self.max_chunk_uncompressed_bytes)
            if problem is not None:
                raise McapError(problem)
            records = breakup_chunk(chunk, validate_crc=True)
            for record in records:
                if isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id not in self.channels:
                    raise McapError(f"message on unknown channel {record.channel_id}")
            return "chunk", (chunk.message_start_time, records)
        return None