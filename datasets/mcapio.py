"""MCAP at the byte level, reading: a damage-tolerant scanner and column-wise chunk walks.

Why not ``mcap.reader``: a reader must take a file that a crash cut at any byte and say exactly
what it could still read, and opening a log walks the records of many chunks at once with numpy
(:func:`chunk_record_table`). The writer (``mcap_writer``) shares the constants defined here.
"""

from __future__ import annotations

import io
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Header, Metadata, Schema

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel, sequence, log_time, publish_time
_MESSAGE_FIXED = MESSAGE_FIELDS.size


class ChunkCorrupt(Exception):
    """A chunk's data does not decompress or does not match its CRC."""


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
