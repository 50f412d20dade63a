"""MCAP at the byte level, writing: a lean chunked writer (the reading side is ``mcapio``).

Why not ``mcap.writer.Writer``: the log is written at every control step, so the per-message
cost matters (a message here is one ``struct.pack`` into a ``bytearray``), and chunks must close
on simulation time rather than on size. The rare records (header, schema, channel, metadata,
attachment, indexes, summary, footer) are serialised by the ``mcap`` package's own record
classes, so the layout follows the spec; the tests read our files back with the ``mcap``
package's readers, CRCs validated.

Layout written: magic, Header, Schema and Channel records (outside chunks, so a file cut short
still knows its channels), Metadata and Attachment records, then Chunks each followed by its
MessageIndex records, DataEnd, the summary (schemas, channels, statistics,
chunk/attachment/metadata indexes, summary offsets), Footer, magic.

Two kinds of chunk can be open at once (``STEPS`` and ``FRAMES``): a message goes into the one
its caller names, and ``flush_chunk`` writes every open chunk, frames first, in one ``write``.
Step chunks are zstd-compressed; frame chunks (camera JPEGs, which zstd cannot shrink) are
stored uncompressed, so a reader finds each JPEG at a fixed offset in the file and a reader
that wants no frames skips the chunk by its index without reading it (log schema 1.1).
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
import zlib
from typing import BinaryIO

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from rgdagger.datasets.mcapio import MAGIC, MESSAGE_FIELDS, METADATA_CRC_KEY, metadata_crc

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MESSAGE_FIXED = MESSAGE_FIELDS.size
_U32_MAX = 2**32 - 1
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, usize, crc, len(compression)
STEPS = 0
"""The step chunk: everything but the frames (zstd)."""
FRAMES = 1
"""The frame chunk: camera frames only, stored uncompressed."""
_COMPRESSION = ("zstd", "")


class _OpenChunk:
    """The records of a chunk not yet written, its message indexes and time bounds."""

    __slots__ = ("data", "end", "index", "start")

    def __init__(self) -> None:
        self.data = bytearray()
        self.index: dict[int, list[int]] = {}  # channel -> flat (log_time, offset)
        self.start = 0
        self.end = 0


class McapFileWriter:
    """Writes one MCAP file; the caller decides when a chunk ends (``flush_chunk``).

    Every ``flush_chunk`` writes the chunk and its message indexes in one ``write`` and flushes
    the file object, so a process killed afterwards (SIGKILL) leaves that chunk on disk.
    ``data_crc=False`` stores no data-section CRC (0, as files before schema 1.2 did).
    """

    def __init__(
        self,
        fh: BinaryIO,
        *,
        library: str,
        profile: str = "",
        zstd_level: int = 3,
        fsync: bool = False,
        data_crc: bool = True,
    ) -> None:
        self._fh = fh
        self._with_data_crc = data_crc
        self._fsync = fsync
        self._compressor = zstandard.ZstdCompressor(level=zstd_level)
        self._pos = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        self._open = (_OpenChunk(), _OpenChunk())  # STEPS, FRAMES
        self._pending = 0  # bytes of this flush's records before the one being built
        self._data_crc = 0  # CRC32 of every byte written so far (the data section, at the end)
        self._finished = False
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    # -- plumbing ----------------------------------------------------------------------------
    def _write(self, data: bytes | bytearray) -> None:
        self._fh.write(data)
        self._pos += len(data)
        self._data_crc = zlib.crc32(data, self._data_crc)

    def _write_record(self, record) -> int:
        """Serialise a library record at the current position; returns its start offset."""
        builder = RecordBuilder()
        record.write(builder)
        start = self._pos
        self._write(builder.end())
        return start

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the chunks being built (both kinds)."""
        return len(self._open[0].data) + len(self._open[1].data)

    @property
    def chunk_start_time(self) -> int | None:
        """log_time of the first message not yet written, or None when nothing is open."""
        starts = [c.start for c in self._open if c.data]
        return min(starts) if starts else None

    # -- records -----------------------------------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes, *, id: int | None = None) -> int:
        """Write a Schema record (ids count from 1 unless given, e.g. when copying a file)."""
        schema_id = len(self._schemas) + 1 if id is None else id
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._write_record(schema)
        return schema.id

    def add_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str],
        *,
        id: int | None = None,
    ) -> int:
        """Write a Channel record (ids count from 1 unless given)."""
        channel = Channel(
            id=len(self._channels) + 1 if id is None else id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels.append(channel)
        self._write_record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a Metadata record with a CRC32 of its map under ``METADATA_CRC_KEY`` (the
        format has none over metadata; readers of other tools see one more key)."""
        data = {k: v for k, v in data.items() if k != METADATA_CRC_KEY}
        data[METADATA_CRC_KEY] = metadata_crc(data)
        builder = RecordBuilder()
        Metadata(name=name, metadata=data).write(builder)
        raw = builder.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(raw), name=name))
        self._write(raw)

    def add_attachment(
        self, name: str, media_type: str, data: bytes, *, log_time: int = 0, create_time: int = 0
    ) -> None:
        builder = RecordBuilder()
        Attachment(
            create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data
        ).write(builder)
        raw = builder.end()
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=self._pos,
                length=len(raw),
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )
        self._write(raw)

    def add_message(
        self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes,
        kind: int = STEPS,
    ) -> None:  # fmt: skip
        """Append a message to the open chunk of ``kind`` (nothing reaches the file until a
        flush)."""
        self.add_messages(sequence, log_time, publish_time, [(channel_id, data)], kind)

    def add_messages(
        self, sequence: int, log_time: int, publish_time: int, items: list[tuple[int, bytes]],
        kind: int = STEPS,
    ) -> None:  # fmt: skip
        """Append several messages sharing sequence and times, as (channel_id, data) pairs,
        to the open chunk of ``kind``; its time bounds and message indexes follow."""
        open_chunk = self._open[kind]
        chunk = open_chunk.data
        if not chunk:
            open_chunk.start = open_chunk.end = log_time
        elif log_time > open_chunk.end:
            open_chunk.end = log_time
        elif log_time < open_chunk.start:
            open_chunk.start = log_time
        indexes = open_chunk.index
        pack = _MESSAGE_HEAD.pack
        seq = sequence & _U32_MAX
        for channel_id, data in items:
            index = indexes.get(channel_id)
            if index is None:
                index = indexes[channel_id] = []
            index += (log_time, len(chunk))
            chunk += pack(
                Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, seq, log_time, publish_time
            )
            chunk += data

    def flush_chunk(self) -> None:
        """Write the open chunks (frames first, so a step on disk has its frame on disk) and
        their message indexes in one ``write``; flush the file."""
        self._pending = 0
        parts = [self._chunk_record(kind) for kind in (FRAMES, STEPS) if self._open[kind].data]
        if not parts:
            return
        self._write(parts[0] if len(parts) == 1 else b"".join(parts))  # all or nothing
        self._open = (_OpenChunk(), _OpenChunk())
        self.flush()

    def _chunk_record(self, kind: int) -> bytes:
        """The chunk record of the open chunk ``kind`` and its message indexes, to be written
        after the ``_pending`` bytes already prepared in this flush."""
        open_chunk = self._open[kind]
        chunk = open_chunk.data
        compression = _COMPRESSION[kind]
        name = compression.encode()
        usize = len(chunk)
        stored = self._compressor.compress(chunk) if compression else chunk
        chunk_start = self._pos + self._pending
        # Chunk record: start, end, uncompressed size, crc, compression, records
        body_len = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(stored)
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK, body_len, open_chunk.start, open_chunk.end, usize,
            zlib.crc32(chunk), len(name),
        ) + name + struct.pack("<Q", len(stored))  # fmt: skip
        chunk_length = 9 + body_len
        index_parts = []
        offsets: dict[int, int] = {}
        pos = chunk_start + chunk_length
        for channel_id, entries in open_chunk.index.items():
            offsets[channel_id] = pos
            n = len(entries) // 2  # flat (log_time, offset) pairs
            part = struct.pack(
                f"<BQHI{2 * n}Q", Opcode.MESSAGE_INDEX, 6 + 16 * n, channel_id, 16 * n, *entries
            )
            index_parts.append(part)
            pos += len(part)
            self._channel_counts[channel_id] = self._channel_counts.get(channel_id, 0) + n
            self._message_count += n
        indexes = b"".join(index_parts)
        if self._chunk_indexes:
            self._start_time = min(self._start_time, open_chunk.start)
            self._end_time = max(self._end_time, open_chunk.end)
        else:
            self._start_time, self._end_time = open_chunk.start, open_chunk.end
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=open_chunk.start,
                message_end_time=open_chunk.end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(indexes),
                compression=compression,
                compressed_size=len(stored),
                uncompressed_size=usize,
            )
        )
        record = b"".join((head, stored, indexes))
        self._pending += len(record)
        return record

    def flush(self) -> None:
        """Hand everything written so far to the OS (and to the disk with ``fsync``)."""
        self._fh.flush()
        if self._fsync:
            with contextlib.suppress(AttributeError, OSError, io.UnsupportedOperation):
                os.fsync(self._fh.fileno())

    def finish(self) -> None:
        """Close the data section and write the summary, footer and closing magic."""
        if self._finished:
            return
        self.flush_chunk()
        # the data section's CRC (from the magic on, as the mcap library checks it): a reader
        # that takes a closed file's step table instead of its chunks checks every byte with it
        self._write_record(DataEnd(data_section_crc=self._data_crc if self._with_data_crc else 0))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            start = builder.count
            for record in records:
                record.write(builder)
            if builder.count > start:
                offsets.append(
                    SummaryOffset(
                        group_opcode=opcode,
                        group_start=summary_start + start,
                        group_length=builder.count - start,
                    )
                )

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            channel_message_counts=dict(sorted(self._channel_counts.items())),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            crc,
        )
        self._write(summary)
        self._write_record(
            Footer(
                summary_start=summary_start,
                summary_offset_start=summary_offset_start,
                summary_crc=crc,
            )
        )
        self._write(MAGIC)
        self.flush()
        self._finished = True
