"""MCAP at the byte level: a lean chunked writer and a damage-tolerant scanner.

Why not ``mcap.writer.Writer`` / ``mcap.reader``: the log is written at every control step, so
the per-message cost matters (a message here is one ``struct.pack`` into a ``bytearray``), chunks
must close on simulation time rather than on size, and a reader must take a file that a crash cut
at any byte and say exactly what it could still read. The rare records (header, schema, channel,
metadata, attachment, indexes, summary, footer) are serialised by the ``mcap`` package's own
record classes, so the layout follows the spec; the tests read our files back with the ``mcap``
package's readers, CRCs validated.

Layout written: magic, Header, Schema and Channel records (outside chunks, so a file cut short
still knows its channels), Metadata and Attachment records, then zstd Chunks each followed by
its MessageIndex records, DataEnd (with the data-section CRC), the summary (schemas, channels,
statistics, chunk/attachment/metadata indexes, summary offsets), Footer, magic.
"""

from __future__ import annotations

import contextlib
import io
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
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

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish
_MESSAGE_FIXED = 2 + 4 + 8 + 8
_U32_MAX = 2**32 - 1
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, usize, crc, len("zstd")
_ZSTD = b"zstd"


class ChunkCorrupt(Exception):
    """A chunk's data does not decompress or does not match its CRC."""


# ---------------------------------------------------------------------------------------------
# writer


class McapFileWriter:
    """Writes one MCAP file; the caller decides when a chunk ends (``flush_chunk``).

    Every ``flush_chunk`` writes the chunk and its message indexes in one ``write`` and flushes
    the file object, so a process killed afterwards (SIGKILL) leaves that chunk on disk.
    """

    def __init__(
        self,
        fh: BinaryIO,
        *,
        library: str,
        profile: str = "",
        zstd_level: int = 3,
        fsync: bool = False,
    ) -> None:
        self._fh = fh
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
        self._chunk = bytearray()
        self._chunk_index: dict[int, list[int]] = {}  # channel -> flat (log_time, offset)
        self._chunk_start = 0
        self._chunk_end = 0
        self._finished = False
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    # -- plumbing ----------------------------------------------------------------------------
    def _write(self, data: bytes | bytearray) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def _write_record(self, record) -> int:
        """Serialise a library record at the current position; returns its start offset."""
        builder = RecordBuilder()
        record.write(builder)
        start = self._pos
        self._write(builder.end())
        return start

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the chunk being built."""
        return len(self._chunk)

    @property
    def chunk_start_time(self) -> int | None:
        """log_time of the chunk's first message, or None when the chunk is empty."""
        return self._chunk_start if self._chunk else None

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
        builder = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(builder)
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
        self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes
    ) -> None:
        """Append a message to the current chunk (nothing reaches the file until a flush)."""
        self.add_messages(sequence, log_time, publish_time, [(channel_id, data)])

    def add_messages(
        self, sequence: int, log_time: int, publish_time: int, items: list[tuple[int, bytes]]
    ) -> None:
        """Append several messages sharing sequence and times, as (channel_id, data) pairs,
        to the current chunk; the chunk's time bounds and message indexes follow."""
        chunk = self._chunk
        if not chunk:
            self._chunk_start = self._chunk_end = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        indexes = self._chunk_index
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
        """Compress and write the current chunk and its message indexes; flush the file."""
        chunk = self._chunk
        if not chunk:
            return
        usize = len(chunk)
        compressed = self._compressor.compress(chunk)
        chunk_start = self._pos
        # Chunk record: start, end, uncompressed size, crc, compression, records
        body_len = 8 + 8 + 8 + 4 + 4 + len(_ZSTD) + 8 + len(compressed)
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK, body_len, self._chunk_start, self._chunk_end, usize,
            zlib.crc32(chunk), len(_ZSTD),
        ) + _ZSTD + struct.pack("<Q", len(compressed))  # fmt: skip
        chunk_length = 9 + body_len
        index_parts = []
        offsets: dict[int, int] = {}
        pos = chunk_start + chunk_length
        for channel_id, entries in self._chunk_index.items():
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
            self._start_time = min(self._start_time, self._chunk_start)
            self._end_time = max(self._end_time, self._chunk_end)
        else:
            self._start_time, self._end_time = self._chunk_start, self._chunk_end
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(indexes),
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=usize,
            )
        )
        self._write(b"".join((head, compressed, indexes)))  # one write: all or nothing
        self._chunk = bytearray()
        self._chunk_index = {}
        self.flush()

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
        # no data-section CRC (0 = not computed, as the spec allows): every chunk carries the
        # CRC of its records and every attachment its own, which is what a reader checks
        self._write_record(DataEnd(data_section_crc=0))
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


# ---------------------------------------------------------------------------------------------
# scanner


@dataclass(frozen=True)
class ChunkRef:
    """Where one Chunk record's data lies in the file."""

    number: int
    offset: int
    start_time: int
    end_time: int
    compression: str
    uncompressed_size: int
    crc: int
    data_start: int
    data_end: int


@dataclass(frozen=True)
class AttachmentRef:
    """One Attachment record, its data copied out, and whether its CRC matched."""

    offset: int
    name: str
    media_type: str
    log_time: int
    create_time: int
    data: bytes
    crc_ok: bool


@dataclass
class Scan:
    """The top-level structure of an MCAP file, as far as it could be read."""

    size: int
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[AttachmentRef] = field(default_factory=list)
    chunks: list[ChunkRef] = field(default_factory=list)
    data_end: bool = False
    footer: bool = False
    end: int = 0
    """Offset just past the last complete record read."""
    problem: str | None = None
    """Why the file is not complete (truncation, trailing garbage), or None."""


_OPCODE_NAMES = {op.value: op.name.title().replace("_", "") for op in Opcode}


def _record_name(opcode: int) -> str:
    return _OPCODE_NAMES.get(opcode, f"unknown (opcode 0x{opcode:02x})")


def _parse(cls, buf, start: int, end: int):
    return cls.read(ReadDataStream(io.BytesIO(buf[start:end])))


def _parse_chunk(number: int, buf, offset: int, start: int, end: int) -> ChunkRef:
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", buf, start)
    pos = start + 32
    compression = bytes(buf[pos : pos + clen]).decode("utf-8")
    pos += clen
    (rlen,) = struct.unpack_from("<Q", buf, pos)
    pos += 8
    if pos + rlen > end:
        raise ValueError("chunk records overrun the chunk")
    return ChunkRef(number, offset, t0, t1, compression, usize, crc, pos, pos + rlen)


def scan(buf) -> Scan:
    """Walk the top-level records of ``buf`` (bytes or mmap), stopping at the footer or at the
    first record that does not fit in the file. Raises ValueError if ``buf`` is not MCAP."""
    size = len(buf)
    if size == 0:
        raise ValueError("empty file, not an MCAP log")
    if size < len(MAGIC) or bytes(buf[: len(MAGIC)]) != MAGIC:
        head = bytes(buf[:8])
        raise ValueError(f"not an MCAP file (starts with {head!r}, expected {MAGIC!r})")
    result = Scan(size=size, end=len(MAGIC))
    pos = len(MAGIC)
    while True:
        if pos + _RECORD_HEAD.size > size:
            if pos == size:
                result.problem = f"file ends after {size} bytes with no footer"
            else:
                result.problem = f"file ends inside a record header at byte {pos} of {size}"
            return result
        opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
        body = pos + _RECORD_HEAD.size
        end = body + length
        if opcode in _SKIPPED and end <= size:  # message indexes: most records, none needed
            result.end = pos = end
            continue
        if end > size:
            result.problem = (
                f"file ends inside a {_record_name(opcode)} record "
                f"(byte {pos}, {length} bytes long) at byte {size}"
            )
            return result
        try:
            if opcode == Opcode.HEADER:
                result.header = _parse(Header, buf, body, end)
            elif opcode == Opcode.SCHEMA:
                schema = _parse(Schema, buf, body, end)
                result.schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = _parse(Channel, buf, body, end)
                result.channels.setdefault(channel.id, channel)
            elif opcode == Opcode.CHUNK and not result.data_end:
                result.chunks.append(_parse_chunk(len(result.chunks), buf, pos, body, end))
            elif opcode == Opcode.METADATA and not result.data_end:
                result.metadata.append(_parse(Metadata, buf, body, end))
            elif opcode == Opcode.ATTACHMENT and not result.data_end:
                att = _parse(Attachment, buf, body, end)
                (stored,) = struct.unpack_from("<I", buf, end - 4)
                crc_ok = stored == 0 or stored == zlib.crc32(buf[body : end - 4])
                result.attachments.append(
                    AttachmentRef(
                        pos, att.name, att.media_type, att.log_time, att.create_time,
                        bytes(att.data), crc_ok,
                    )
                )  # fmt: skip
            elif opcode == Opcode.DATA_END:
                result.data_end = True
            elif opcode == Opcode.FOOTER:
                result.footer = True
                result.end = end
                if end + len(MAGIC) > size or bytes(buf[end : end + len(MAGIC)]) != MAGIC:
                    result.problem = f"no closing magic after the footer at byte {pos}"
                elif end + len(MAGIC) != size:
                    result.problem = f"{size - end - len(MAGIC)} stray bytes after the end"
                else:
                    result.end = size
                return result
        except Exception as exc:  # a record whose body does not parse: the file is damaged
            result.problem = f"{_record_name(opcode)} record at byte {pos} is malformed ({exc})"
            return result
        result.end = end
        pos = end


_SKIPPED = frozenset({int(Opcode.MESSAGE_INDEX)})
_local = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's decompressor (making one per chunk costs as much as decompressing it;
    one must not be shared between threads)."""
    dctx = getattr(_local, "zstd", None)
    if dctx is None:
        dctx = _local.zstd = zstandard.ZstdDecompressor()
    return dctx


def read_chunk(buf, ref: ChunkRef) -> bytes:
    """Decompress one chunk and check its CRC; raises ChunkCorrupt with the reason."""
    raw = bytes(buf[ref.data_start : ref.data_end])
    try:
        if ref.compression == "zstd":
            data = _zstd().decompress(raw, max_output_size=ref.uncompressed_size)
        elif ref.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(raw)
        elif ref.compression == "":
            data = raw
        else:
            raise ChunkCorrupt(f"unsupported compression {ref.compression!r}")
    except ChunkCorrupt:
        raise
    except Exception as exc:
        raise ChunkCorrupt(f"does not decompress ({type(exc).__name__}: {exc})") from None
    if len(data) != ref.uncompressed_size:
        raise ChunkCorrupt(
            f"decompresses to {len(data)} bytes, the record says {ref.uncompressed_size}"
        )
    if ref.crc:
        actual = zlib.crc32(data)
        if actual != ref.crc:
            raise ChunkCorrupt(f"CRC mismatch (stored 0x{ref.crc:08x}, computed 0x{actual:08x})")
    return data


def iter_chunk_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(opcode, body start, body end) of each record inside decompressed chunk data."""
    pos = 0
    size = len(data)
    unpack = _RECORD_HEAD.unpack_from
    while pos < size:
        if pos + 9 > size:
            raise ChunkCorrupt(f"record header overruns the chunk at byte {pos}")
        opcode, length = unpack(data, pos)
        end = pos + 9 + length
        if end > size:
            raise ChunkCorrupt(f"record at byte {pos} overruns the chunk")
        yield opcode, pos + 9, end
        pos = end


MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel, sequence, log_time, publish_time


def parse_chunk_records(data: bytes, schemas: dict, channels: dict) -> list[tuple]:
    """Messages of a decompressed chunk as (channel_id, sequence, log_time, publish_time,
    data start, data end); schema/channel records inside the chunk are added to the dicts."""
    out = []
    unpack = MESSAGE_FIELDS.unpack_from
    for opcode, start, end in iter_chunk_records(data):
        if opcode == Opcode.MESSAGE:
            if end - start < _MESSAGE_FIXED:
                raise ChunkCorrupt(f"message record at byte {start - 9} is too short")
            cid, seq, log_time, publish_time = unpack(data, start)
            out.append((cid, seq, log_time, publish_time, start + _MESSAGE_FIXED, end))
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            add_definition(data, opcode, start, end, schemas, channels)
    return out


def add_definitions(joined, recs: ChunkRecords, schemas: dict, channels: dict) -> dict[int, str]:
    """Add the channel and schema records found inside chunks (other writers put them there)
    to ``schemas``/``channels``, in file order; chunk index -> why a definition did not parse."""
    bad: dict[int, str] = {}
    defs = (recs.opcode == Opcode.CHANNEL) | (recs.opcode == Opcode.SCHEMA)
    for row in np.flatnonzero(defs).tolist():
        try:
            add_definition(joined, int(recs.opcode[row]), int(recs.start[row]),
                           int(recs.end[row]), schemas, channels)  # fmt: skip
        except Exception as exc:
            bad.setdefault(int(recs.chunk[row]), f"malformed definition record ({exc})")
    return bad


def add_definition(data, opcode: int, start: int, end: int, schemas: dict, channels: dict) -> None:
    """Parse the channel or schema record body ``data[start:end]`` into ``channels`` or
    ``schemas`` (a definition seen before is kept, as the first one wins)."""
    if opcode == Opcode.CHANNEL:
        channel = _parse(Channel, data, start, end)
        channels.setdefault(channel.id, channel)
    else:
        schema = _parse(Schema, data, start, end)
        schemas.setdefault(schema.id, schema)


@dataclass
class ChunkRecords:
    """The records of several decompressed chunks laid end to end (see
    :func:`chunk_record_table`), in file order; message fields decoded for message records."""

    chunk: np.ndarray
    """Index (into the chunk list given) of the chunk each record is in."""
    opcode: np.ndarray
    start: np.ndarray
    """Offset of the record body (for messages: of the message data) in the joined buffer."""
    end: np.ndarray
    channel: np.ndarray
    """Channel id (messages only; 0 elsewhere)."""
    sequence: np.ndarray
    log_time: np.ndarray
    bad: dict[int, str]
    """Chunk index -> why its records do not parse (its rows are left out)."""


def chunk_record_table(joined, bounds) -> ChunkRecords:
    """Walk the records of every chunk in ``joined`` at once (``bounds``: the n+1 offsets where
    the chunks start and the last ends), one record of each chunk per numpy round, instead of
    one Python iteration per record. A chunk whose records overrun it is reported in ``bad``."""
    data = np.frombuffer(joined, dtype=np.uint8)
    bounds = np.asarray(bounds, dtype=np.int64)
    ends = bounds[1:]
    pos = bounds[:-1].copy()
    bad: dict[int, str] = {}
    rows: list[tuple[np.ndarray, ...]] = []
    active = np.flatnonzero(pos < ends)
    while active.size:
        p, e = pos[active], ends[active]
        head_ok = p + 9 <= e
        for i in active[~head_ok].tolist():
            bad.setdefault(i, f"record header overruns the chunk at byte {int(pos[i] - bounds[i])}")
        p, e, active = p[head_ok], e[head_ok], active[head_ok]
        window = data[p[:, None] + np.arange(9)]
        opcode = window[:, 0]
        length = window[:, 1:9].copy().view("<u8").ravel()
        body_ok = length <= (e - p - 9).astype(np.uint64)
        for i in active[~body_ok].tolist():
            bad.setdefault(i, f"record at byte {int(pos[i] - bounds[i])} overruns the chunk")
        p, opcode, length, active = p[body_ok], opcode[body_ok], length[body_ok], active[body_ok]
        body = p + 9
        end = body + length.astype(np.int64)
        rows.append((active, opcode, body, end))
        pos[active] = end
        active = active[end < ends[active]]
    if rows:
        chunk, opcode, start, end = (np.concatenate(c) for c in zip(*rows, strict=True))
    else:
        chunk = opcode = start = end = np.zeros(0, dtype=np.int64)
    order = np.argsort(start, kind="stable")
    chunk, opcode, start, end = (
        chunk[order],
        opcode[order].astype(np.int64),
        start[order],
        end[order],
    )
    is_msg = opcode == Opcode.MESSAGE
    short = is_msg & (end - start < _MESSAGE_FIXED)
    for i, at in zip(chunk[short].tolist(), start[short].tolist(), strict=True):
        bad.setdefault(i, f"message record at byte {at - 9 - int(bounds[i])} is too short")
    if bad:
        keep = ~np.isin(chunk, list(bad))
        chunk, opcode, start, end, is_msg = (a[keep] for a in (chunk, opcode, start, end, is_msg))
    n = len(chunk)
    channel = np.zeros(n, dtype=np.int64)
    sequence = np.zeros(n, dtype=np.int64)
    log_time = np.zeros(n, dtype=np.int64)
    m = np.flatnonzero(is_msg)
    if m.size:
        head = data[start[m, None] + np.arange(14)]
        channel[m] = head[:, 0:2].copy().view("<u2").ravel()
        sequence[m] = head[:, 2:6].copy().view("<u4").ravel()
        log_time[m] = head[:, 6:14].copy().view("<u8").ravel().view(np.int64)
        start[m] += _MESSAGE_FIXED
    return ChunkRecords(chunk, opcode, start, end, channel, sequence, log_time, bad)
