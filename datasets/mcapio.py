"""MCAP at the byte level, reading: a damage-tolerant scanner and column-wise chunk walks.

Why not ``mcap.reader``: a reader must take a file that a crash cut at any byte and say exactly
what it could still read, and opening a log walks the records of many chunks at once with numpy
(:func:`chunk_record_table`). The writer (``mcap_writer``) shares the constants defined here.
"""

from __future__ import annotations

import io
import json
import struct
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

MAGIC = b"\x89MCAP0\r\n"
METADATA_CRC_KEY = "crc32"
"""Key of the CRC32 our writer adds to each metadata record (MCAP has no CRC over metadata)."""
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel, sequence, log_time, publish_time
_MESSAGE_FIXED = MESSAGE_FIELDS.size


class ChunkCorrupt(Exception):
    """A chunk's data does not decompress or does not match its CRC."""


class ChunkRef(NamedTuple):
    """Where one Chunk record's data lies in the file (a named tuple: a log has one per
    second of driving and kind, and a frozen dataclass costs microseconds to make)."""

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
class Summary:
    """The summary section a file's footer points at, as far as it parses, CRC checked."""

    start: int
    footer: int
    """Offset of the Footer record."""
    crc_ok: bool
    """The footer's summary CRC matches (or is 0: not computed, as the spec allows)."""
    verified: bool = False
    """A CRC was stored and matches: the summary's records are as they were written."""
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    statistics: Statistics | None = None
    chunk_table: ChunkIndexTable | None = None
    """The ChunkIndex records as columns, in summary order (parsed with numpy)."""
    record_offsets: list[int] = field(default_factory=list)
    """Offsets of the data-section records the indexes name (chunks, metadata, attachments)."""
    attachment_indexes: list[AttachmentIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)
    problem: str | None = None

    @property
    def chunk_indexes(self) -> list[ChunkIndexEntry]:
        """The ChunkIndex records, one entry each, in summary order."""
        return self.chunk_table.entries() if self.chunk_table is not None else []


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
    bad_metadata: list[str] = field(default_factory=list)
    """Names of metadata records left out because they fail their CRC."""
    mi_table: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))
    """(chunk number, channel id, start, end) of each MessageIndex record's entries in the
    file, in file order: (log_time, offset) pairs, u64 each (an array: a long log has
    thousands; see ``message_indexes`` and ``message_index_spans`` for the Python forms)."""
    _spans: list[tuple[int, int, int, int]] = field(default_factory=list, repr=False)
    _span_blocks: list[np.ndarray] = field(default_factory=list, repr=False)
    summary: Summary | None = None
    """The summary section, when the file ends with a footer and closing magic."""
    index_checked: bool = False
    """Every chunk was found where the verified summary's chunk index says, agreeing with it
    on its length, times, sizes and compression, with its MessageIndex records where the index
    says and nothing else: the walk took them in bulk (see :func:`_indexed_groups`)."""
    data_end: bool = False
    footer: bool = False
    end: int = 0
    """Offset just past the last complete record read."""
    problems: list[str] = field(default_factory=list)
    """Why the file is not complete (truncation, damage skipped over, trailing garbage)."""

    @property
    def problem(self) -> str | None:
        """The problems in one line, or None."""
        return "; ".join(self.problems) if self.problems else None

    @cached_property
    def message_indexes(self) -> dict[int, dict[int, int]]:
        """Chunk number -> {channel id: entries} of the MessageIndex records that follow it."""
        out: dict[int, dict[int, int]] = {}
        for chunk, channel, start, end in self.mi_table.tolist():
            counts = out.setdefault(chunk, {})
            counts[channel] = counts.get(channel, 0) + (end - start) // 16
        return out

    @property
    def message_index_spans(self) -> list[tuple[int, int, int, int]]:
        """``mi_table`` as tuples."""
        return [(a, b, c, d) for a, b, c, d in self.mi_table.tolist()]

    @cached_property
    def chunk_columns(self) -> dict[str, np.ndarray]:
        """Columns of ``chunks`` (by ChunkRef field; ``uncompressed``: compression ''), for
        numpy."""
        names = ("offset", "uncompressed_size", "crc", "data_start", "data_end")
        if not self.chunks:
            out = {n: np.zeros(0, dtype=np.int64) for n in names}
            out["uncompressed"] = np.zeros(0, dtype=bool)
            return out
        cols = list(zip(*self.chunks, strict=True))
        fields = ChunkRef._fields
        out = {n: np.asarray(cols[fields.index(n)], dtype=np.int64) for n in names}
        out["uncompressed"] = np.asarray(
            [c == "" for c in cols[fields.index("compression")]], dtype=bool
        )
        return out

    def index_entries(self, buf, rows: np.ndarray) -> np.ndarray:
        """(chunk, channel, log_time, offset) of every entry of the MessageIndex records
        ``mi_table[rows]``, read from ``buf`` at once."""
        span = self.mi_table[rows]
        n = (span[:, 3] - span[:, 2]) // 16
        if not n.sum():
            return np.zeros((0, 4), dtype=np.int64)
        first = np.cumsum(n) - n
        at = np.repeat(span[:, 2], n) + 16 * (np.arange(int(n.sum())) - np.repeat(first, n))
        data = np.frombuffer(buf, dtype=np.uint8)
        pairs = data[at[:, None] + np.arange(16)].view("<u8").view(np.int64)
        return np.stack(
            [np.repeat(span[:, 0], n), np.repeat(span[:, 1], n), pairs[:, 0], pairs[:, 1]],
            axis=1,
        )

    def _finish_spans(self) -> None:
        parts = [*self._span_blocks]
        if self._spans:
            parts.append(np.asarray(self._spans, dtype=np.int64).reshape(-1, 4))
        if parts:
            table = np.concatenate(parts) if len(parts) > 1 else parts[0]
            self.mi_table = table[np.argsort(table[:, 2], kind="stable")]
        self._spans, self._span_blocks = [], []


def metadata_crc(data: dict[str, str]) -> str:
    """The CRC32 (8 hex digits) of a metadata map's other keys and values, in key order."""
    items = sorted((k, v) for k, v in data.items() if k != METADATA_CRC_KEY)
    return f"{zlib.crc32(json.dumps(items, separators=(',', ':')).encode()):08x}"


def metadata_crc_ok(data: dict[str, str]) -> bool:
    """True unless the map carries a CRC that does not match (other writers add none)."""
    stored = data.get(METADATA_CRC_KEY)
    return stored is None or stored == metadata_crc(data)


_OPCODE_NAMES = {op.value: op.name.title().replace("_", "") for op in Opcode}
_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)
_MI_HEAD = struct.Struct("<HI")  # channel, length of the entries
_KNOWN_OPCODES = frozenset(op.value for op in Opcode)
_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, offsets start, crc
_DATA_END_SIZE = 9 + 4
_COMPRESSIONS = ("zstd", "lz4", "")


def _record_name(opcode: int) -> str:
    return _OPCODE_NAMES.get(opcode, f"unknown (opcode 0x{opcode:02x})")


def _parse(cls, buf, start: int, end: int):
    return cls.read(ReadDataStream(io.BytesIO(buf[start:end])))


def _parse_chunk(number: int, buf, offset: int, start: int, end: int) -> ChunkRef:
    t0, t1, usize, crc, clen = struct.unpack_from("<QQQII", buf, start)
    pos = start + 32
    if pos + clen + 8 > end:
        raise ValueError("compression name overruns the chunk")
    compression = bytes(buf[pos : pos + clen]).decode("utf-8")
    pos += clen
    (rlen,) = struct.unpack_from("<Q", buf, pos)
    pos += 8
    if pos + rlen != end:  # the records fill the rest of the chunk record, exactly
        raise ValueError(
            f"its records are {rlen} bytes long, the record leaves {end - pos} for them"
        )
    if t1 < t0:
        raise ValueError(f"its end time {t1} is before its start time {t0}")
    return ChunkRef(number, offset, t0, t1, compression, usize, crc, pos, pos + rlen)


def _read_summary(buf, size: int) -> Summary | None:
    """The footer at the end of ``buf`` and the summary section it points at (None when the
    file does not end with a footer and the closing magic)."""
    at = size - len(MAGIC) - _FOOTER.size
    if at < len(MAGIC) or bytes(buf[size - len(MAGIC) :]) != MAGIC:
        return None
    opcode, length, start, offsets_start, crc = _FOOTER.unpack_from(buf, at)
    if opcode != Opcode.FOOTER or length != _FOOTER.size - 9:
        return None
    if start == 0:  # no summary section
        return Summary(start=at, footer=at, crc_ok=True)
    if not len(MAGIC) <= start <= at or not (offsets_start == 0 or start <= offsets_start <= at):
        return Summary(
            start=at, footer=at, crc_ok=False,
            problem=f"the footer points at a summary section outside the file (byte {start})",
        )  # fmt: skip
    actual = zlib.crc32(buf[start : at + _FOOTER.size - 4])
    if crc and actual != crc:
        return Summary(
            start=at, footer=at, crc_ok=False,
            problem=f"the summary section fails its CRC (stored 0x{crc:08x}, computed "
            f"0x{actual:08x}): its schemas, channels and indexes are not used",
        )  # fmt: skip
    summary = Summary(start=start, footer=at, crc_ok=True, verified=bool(crc))
    pos = start
    ci_bodies: list[int] = []
    ci_ends: list[int] = []
    try:
        while pos < at:
            opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
            body, end = pos + 9, pos + 9 + length
            if end > at:
                raise ValueError(f"a record at byte {pos} overruns the summary")
            if opcode == Opcode.SCHEMA:
                schema = _parse(Schema, buf, body, end)
                summary.schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = _parse(Channel, buf, body, end)
                summary.channels[channel.id] = channel
            elif opcode == Opcode.STATISTICS:
                summary.statistics = _parse(Statistics, buf, body, end)
            elif opcode == Opcode.CHUNK_INDEX:
                ci_bodies.append(body)
                ci_ends.append(end)
            elif opcode == Opcode.ATTACHMENT_INDEX:
                summary.attachment_indexes.append(_parse(AttachmentIndex, buf, body, end))
                summary.record_offsets.append(summary.attachment_indexes[-1].offset)
            elif opcode == Opcode.METADATA_INDEX:
                summary.metadata_indexes.append(_parse(MetadataIndex, buf, body, end))
                summary.record_offsets.append(summary.metadata_indexes[-1].offset)
            pos = end
        if ci_bodies:
            table = summary.chunk_table = chunk_index_table(buf, ci_bodies, ci_ends)
            summary.record_offsets += table.offset.tolist()
    except Exception as exc:
        summary.problem = f"the summary section does not parse ({exc})"
    summary.record_offsets.sort()
    return summary


_CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")
_CHANNEL_OFFSET = struct.Struct("<HQ")


class ChunkIndexEntry(NamedTuple):
    """A ChunkIndex record as read (the fields of ``mcap.records.ChunkIndex``, as a named
    tuple: a log has one per second of driving and kind, and the library's dataclass costs
    microseconds to make)."""

    message_start_time: int
    message_end_time: int
    chunk_start_offset: int
    chunk_length: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


def _chunk_index(buf, start: int, end: int) -> ChunkIndexEntry:
    """A ChunkIndex record body, parsed with struct (the library's reader costs ~50 us each:
    most of opening a long log)."""
    t0, t1, offset, length, map_len = _CHUNK_INDEX_HEAD.unpack_from(buf, start)
    pos = start + _CHUNK_INDEX_HEAD.size
    if map_len % 10 or pos + map_len + 12 > end:
        raise ValueError("malformed chunk index")
    offsets = dict(_CHANNEL_OFFSET.iter_unpack(buf[pos : pos + map_len])) if map_len else {}
    pos += map_len
    index_length, clen = struct.unpack_from("<QI", buf, pos)
    pos += 12
    if pos + clen + 16 != end:
        raise ValueError("malformed chunk index")
    compression = bytes(buf[pos : pos + clen]).decode("utf-8")
    compressed, uncompressed = struct.unpack_from("<QQ", buf, pos + clen)
    return ChunkIndexEntry(
        t0, t1, offset, length, offsets, index_length, compression, compressed, uncompressed
    )


def _u64(data: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Little-endian u64 at each of ``pos`` (in bounds) as int64."""
    return data[pos[:, None] + np.arange(8)].view("<u8").ravel().view(np.int64)


def _u32(data: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return data[pos[:, None] + np.arange(4)].view("<u4").ravel().astype(np.int64)


def _u16(data: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return data[pos[:, None] + np.arange(2)].view("<u2").ravel().astype(np.int64)


@dataclass
class ChunkIndexTable:
    """The summary's ChunkIndex records as columns (one row each, in summary order) and their
    message-index offsets as rows of their own (``mi_row`` names the record). Parsed with numpy
    at once: a long log has thousands, and a Python parse of each is most of opening it."""

    start_time: np.ndarray
    end_time: np.ndarray
    offset: np.ndarray
    length: np.ndarray
    mi_length: np.ndarray
    compression_code: np.ndarray
    """Index into ``compressions`` of each record's compression."""
    compressions: list[str]
    compressed: np.ndarray
    uncompressed: np.ndarray
    mi_row: np.ndarray
    mi_channel: np.ndarray
    mi_offset: np.ndarray

    def __len__(self) -> int:
        return len(self.offset)

    @property
    def compression(self) -> list[str]:
        names = self.compressions
        return [names[c] for c in self.compression_code.tolist()]

    def entries(self) -> list[ChunkIndexEntry]:
        maps: list[dict[int, int]] = [{} for _ in range(len(self))]
        for row, channel, offset in zip(
            self.mi_row.tolist(), self.mi_channel.tolist(), self.mi_offset.tolist(), strict=True
        ):
            maps[row][channel] = offset
        return list(map(ChunkIndexEntry, self.start_time.tolist(), self.end_time.tolist(),
                        self.offset.tolist(), self.length.tolist(), maps,
                        self.mi_length.tolist(), self.compression, self.compressed.tolist(),
                        self.uncompressed.tolist()))  # fmt: skip


def chunk_index_table(buf, bodies: list[int], ends: list[int]) -> ChunkIndexTable:
    """Parse the ChunkIndex record bodies ``buf[bodies[i]:ends[i]]`` at once (the fields of
    ``_chunk_index``, the same checks); ValueError when one is malformed."""
    data = np.frombuffer(buf, dtype=np.uint8)
    body = np.asarray(bodies, dtype=np.int64)
    end = np.asarray(ends, dtype=np.int64)
    if ((end - body) < _CHUNK_INDEX_HEAD.size + 12 + 16).any():
        raise ValueError("malformed chunk index")
    map_len = _u32(data, body + 32)
    tail = body + _CHUNK_INDEX_HEAD.size + map_len  # message_index_length, then compression
    if (map_len % 10).any() or (tail + 12 > end).any():
        raise ValueError("malformed chunk index")
    clen = _u32(data, tail + 8)
    if (tail + 12 + clen + 16 != end).any():
        raise ValueError("malformed chunk index")
    # the names are short ('', 'zstd', 'lz4'): grouped by (length, first 8 bytes) with numpy
    width = np.minimum(clen, 8)
    window = data[np.minimum((tail + 12)[:, None] + np.arange(8), data.size - 1)]
    window = np.where(np.arange(8) < width[:, None], window, 0)
    key = np.concatenate([window, clen[:, None].astype("<u8").view(np.uint8)], axis=1)
    key = np.ascontiguousarray(key).view(np.dtype((np.void, 16))).ravel()
    _, first, codes = np.unique(key, return_index=True, return_inverse=True)
    names = []
    for row in first.tolist():
        a = int(tail[row]) + 12
        names.append(bytes(buf[a : a + int(clen[row])]).decode("utf-8"))
    if (clen > 8).any():  # longer (unknown) names: compared in full
        seen: dict[str, int] = {}
        full = [bytes(buf[a : a + n]).decode("utf-8")
                for a, n in zip((tail + 12).tolist(), clen.tolist(), strict=True)]  # fmt: skip
        codes = np.array([seen.setdefault(t, len(seen)) for t in full], dtype=np.int64)
        names = list(seen)
    count = map_len // 10
    mi_row = np.repeat(np.arange(len(body)), count)
    first = np.cumsum(count) - count
    k = np.arange(len(mi_row)) - np.repeat(first, count)
    at = np.repeat(body + _CHUNK_INDEX_HEAD.size, count) + 10 * k
    return ChunkIndexTable(
        _u64(data, body), _u64(data, body + 8), _u64(data, body + 16), _u64(data, body + 24),
        _u64(data, tail), codes.ravel().astype(np.int64), names, _u64(data, end - 16),
        _u64(data, end - 8),
        mi_row, _u16(data, at), _u64(data, at + 2),
    )  # fmt: skip


class _Run(NamedTuple):
    """Consecutive chunk groups (a chunk record and its MessageIndex records) that the verified
    chunk index vouches for, back to back in the file: columns for the walk to take at once."""

    end: int
    offset: list[int]
    start_time: list[int]
    end_time: list[int]
    compression: list[str]
    uncompressed: list[int]
    crc: list[int]
    data_start: list[int]
    data_end: list[int]
    mi_chunk: np.ndarray
    """Per MessageIndex record (in file order): the run's chunk (0, 1, ...) it follows."""
    mi_channel: np.ndarray
    mi_start: np.ndarray
    mi_end: np.ndarray


def _indexed_groups(buf, table: ChunkIndexTable, limit: int) -> dict[int, _Run]:
    """The runs of chunk groups the walk may take in bulk, by their first chunk's offset. A
    chunk's group qualifies when its record is where the index says and reads as the walk
    would read it (opcode, length, the header's fields, its records filling it exactly) with
    the index's times, sizes and compression, and its MessageIndex records, well formed and
    on the indexed channels, fill the index's message_index_length right after it: then the
    record-by-record walk would meet exactly these records and find exactly this."""
    data = np.frombuffer(buf, dtype=np.uint8)
    order = np.argsort(table.offset, kind="stable")
    off, length = table.offset[order], table.length[order]
    mi_len = table.mi_length[order]
    n = len(off)
    group_end = off + length + mi_len
    ok = (off >= len(MAGIC)) & (length >= 9 + 40) & (mi_len >= 0) & (group_end <= limit)
    ok &= np.r_[off[1:] > off[:-1], True] & np.r_[True, off[1:] > off[:-1]]
    safe = np.where(ok, off, len(MAGIC))
    ok &= data[safe] == Opcode.CHUNK
    ok &= _u64(data, safe + 1) == length - 9
    body = safe + 9
    t0, t1, usize = _u64(data, body), _u64(data, body + 8), _u64(data, body + 16)
    crc, clen = _u32(data, body + 24), _u32(data, body + 28)
    code = table.compression_code[order]
    encoded = [c.encode() for c in table.compressions]
    want_len = np.array([len(c) for c in encoded], dtype=np.int64)[code]
    ok &= (clen == want_len) & (body + 40 + clen <= safe + length)
    rlen_at = np.where(ok, body + 32 + clen, body)
    rlen = _u64(data, rlen_at)
    data_start = body + 40 + clen
    ok &= (data_start + rlen == off + length) & (t1 >= t0)
    ok &= (t0 == table.start_time[order]) & (t1 == table.end_time[order])
    ok &= (usize == table.uncompressed[order]) & (rlen == table.compressed[order])
    for c, name in enumerate(encoded):  # the name's bytes, compared with numpy
        rows = np.flatnonzero(ok & (code == c))
        if name and rows.size:
            got = data[(body[rows] + 32)[:, None] + np.arange(len(name))]
            ok[rows[(got != np.frombuffer(name, dtype=np.uint8)).any(axis=1)]] = False
    # the MessageIndex records: sorted by (chunk, offset), back to back after the chunk
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n)
    mrow = rank[table.mi_row]
    mo = table.mi_offset
    mi_order = np.lexsort((mo, mrow))
    mrow, mo, mch = mrow[mi_order], mo[mi_order], table.mi_channel[mi_order]
    inside = (mo >= 0) & (mo + 15 <= limit)
    mo_safe = np.where(inside, mo, len(MAGIC))
    ml = _u64(data, mo_safe + 1)
    rl = _u32(data, mo_safe + 11)
    mi_end = mo + 9 + ml
    good = inside & (data[mo_safe] == Opcode.MESSAGE_INDEX) & (ml >= 6) & (rl == ml - 6)
    good &= (rl % 16 == 0) & (_u16(data, mo_safe + 9) == mch)
    first = np.r_[True, mrow[1:] != mrow[:-1]] if len(mrow) else np.zeros(0, dtype=bool)
    prev_end = np.r_[0, mi_end[:-1]] if len(mrow) else mi_end
    good &= np.where(first, mo == (off + length)[mrow], mo == prev_end)
    last = np.r_[mrow[1:] != mrow[:-1], True] if len(mrow) else first
    good &= ~last | (mi_end == group_end[mrow])
    np.logical_and.at(ok, mrow, good)
    has_mi = np.zeros(n, dtype=bool)
    has_mi[mrow] = True
    ok &= has_mi | (mi_len == 0)
    # runs of good groups, each starting where the one before ends
    joined = ok[:-1] & ok[1:] & (group_end[:-1] == off[1:])
    starts = np.flatnonzero(ok & ~np.r_[False, joined])
    stops = np.flatnonzero(ok & ~np.r_[joined, False]) + 1
    runs: dict[int, _Run] = {}
    first_mi = np.searchsorted(mrow, starts).tolist()
    stop_mi = np.searchsorted(mrow, stops).tolist()
    for k, (a, b) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
        ma, mb = first_mi[k], stop_mi[k]
        runs[int(off[a])] = _Run(
            int(group_end[b - 1]), off[a:b].tolist(), t0[a:b].tolist(), t1[a:b].tolist(),
            [table.compressions[c] for c in code[a:b].tolist()], usize[a:b].tolist(),
            crc[a:b].tolist(), data_start[a:b].tolist(),
            (off[a:b] + length[a:b]).tolist(), mrow[ma:mb] - a, mch[ma:mb], mo[ma:mb] + 15,
            mi_end[ma:mb],
        )  # fmt: skip
    return runs


def _take_run(result: Scan, run: _Run) -> int:
    """Add a run's chunks and message indexes to ``result`` as the walk would; returns the
    number of its last chunk."""
    base = len(result.chunks)
    count = len(run.offset)
    result.chunks.extend(
        map(ChunkRef, range(base, base + count), run.offset, run.start_time, run.end_time,
            run.compression, run.uncompressed, run.crc, run.data_start, run.data_end)
    )  # fmt: skip
    result._span_blocks.append(
        np.stack([run.mi_chunk + base, run.mi_channel, run.mi_start, run.mi_end], axis=1)
    )
    return base + count - 1


def _plausible_chunk(buf, pos: int, limit: int) -> ChunkRef | None:
    """The chunk record at ``pos`` if its header is self-consistent and its data decompresses
    to records matching its CRC (a non-zero one), else None: how a reader finds its way back
    into a file after a damaged range."""
    if pos + 9 + 40 > limit or buf[pos] != Opcode.CHUNK:
        return None
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    if pos + 9 + length > limit:
        return None
    try:
        ref = _parse_chunk(-1, buf, pos, pos + 9, pos + 9 + length)
    except (ValueError, UnicodeDecodeError, struct.error):
        return None
    if ref.compression not in _COMPRESSIONS or ref.crc == 0:
        return None
    try:
        read_chunk(buf, ref)
    except ChunkCorrupt:
        return None
    return ref


def _resync(buf, pos: int, limit: int, hints: list[int]) -> int | None:
    """Where reading can go on after a damaged record at ``pos``: the next record an intact
    summary indexes, else the next chunk record found by scanning forward and verified by its
    CRC; None when there is none before ``limit``."""
    for hint in hints:
        if hint > pos and hint + 9 <= limit:
            (length,) = struct.unpack_from("<Q", buf, hint + 1)
            if hint + 9 + length <= limit:
                return hint
    at = pos + 1
    while True:
        at = buf.find(b"\x06", at, limit)
        if at < 0:
            return None
        if _plausible_chunk(buf, at, limit) is not None:
            return at
        at += 1


def scan(buf) -> Scan:
    """Walk the top-level records of ``buf`` (bytes or mmap).

    A file ending in a footer has its summary section read first (CRC checked: see
    ``Scan.summary``), and the data section is walked up to it. A record that does not fit, is
    unknown to the spec (or, in an rgdagger file, to rgdagger) or does not parse is damage: it
    is reported in ``problems`` and the walk goes on at the next record the summary indexes, or
    (no usable summary) at the next chunk record whose CRC verifies. Data-section schemas and
    channels win over the summary's unless the summary's CRC verifies them. Raises ValueError if
    ``buf`` is not MCAP."""
    size = len(buf)
    if size == 0:
        raise ValueError("empty file, not an MCAP log")
    if size < len(MAGIC) or bytes(buf[: len(MAGIC)]) != MAGIC:
        head = bytes(buf[:8])
        raise ValueError(f"not an MCAP file (starts with {head!r}, expected {MAGIC!r})")
    result = Scan(size=size, end=len(MAGIC))
    summary = result.summary = _read_summary(buf, size)
    if summary is not None and summary.problem:
        result.problems.append(summary.problem)
    usable = summary is not None and summary.crc_ok and summary.problem is None
    limit = summary.start if summary is not None and usable else size
    if summary is not None and not usable:
        limit = summary.footer
    hints = summary.record_offsets if usable and summary is not None else []
    if usable and summary is not None and summary.start >= len(MAGIC) + _DATA_END_SIZE:
        hints = sorted([*hints, summary.start - _DATA_END_SIZE])
    pos = len(MAGIC)
    last_chunk: int | None = None
    spans = result._spans
    table = summary.chunk_table if usable and summary is not None and summary.verified else None
    runs = _indexed_groups(buf, table, limit) if table is not None and size > 256 else {}
    taken = 0
    while True:
        if pos >= limit:
            if summary is None:
                result.problems.append(f"file ends after {size} bytes with no footer")
            else:
                result.footer = True
                result.end = size
            break
        run = runs.get(pos) if runs else None
        if run is not None and not result.data_end and result.header is not None:
            last_chunk = _take_run(result, run)
            taken += len(run.offset)
            result.end = pos = run.end
            continue
        why = None
        opcode = -1
        if pos + _RECORD_HEAD.size > limit:
            if summary is None:
                result.problems.append(f"file ends inside a record header at byte {pos} of {size}")
                break
            why = f"a record header at byte {pos} overruns the data section"
        else:
            opcode, length = _RECORD_HEAD.unpack_from(buf, pos)
            body = pos + _RECORD_HEAD.size
            end = body + length
            ours = result.header is not None and result.header.library.startswith("rgdagger/")
            if end > limit:
                if summary is None and _resync(buf, pos, limit, []) is None:
                    result.problems.append(
                        f"file ends inside a {_record_name(opcode)} record "
                        f"(byte {pos}, {length} bytes long) at byte {size}"
                    )
                    break
                why = (
                    f"{_record_name(opcode)} record at byte {pos} ({length} bytes long) "
                    f"overruns the {'file' if summary is None else 'data section'}"
                )
            elif opcode == 0 or (ours and opcode not in _KNOWN_OPCODES):
                why = f"{_record_name(opcode)} record at byte {pos}"
            elif opcode == _MESSAGE_INDEX and last_chunk is not None and length >= 6:
                # the hot path (one per channel per chunk), as _walk_record does it
                channel, rlen = _MI_HEAD.unpack_from(buf, body)
                if rlen == length - 6 and not rlen % 16:
                    spans.append((last_chunk, channel, body + 6, end))
                    result.end = pos = end
                    continue
                why = (f"{_record_name(opcode)} record at byte {pos} is malformed (its entries "
                       f"are {rlen} bytes, the record has {length - 6})")  # fmt: skip
            else:
                try:
                    last_chunk = _walk_record(result, buf, opcode, pos, body, end, last_chunk)
                except _EndOfFile:
                    break
                except Exception as exc:  # a record whose body does not parse: damage
                    why = f"{_record_name(opcode)} record at byte {pos} is malformed ({exc})"
                else:
                    result.end = pos = end
                    continue
        last_chunk = None
        if result.data_end:  # past the data section: the summary's records (unverified here)
            if summary is None or summary.crc_ok:
                result.problems.append(f"{why} (in the summary section)")
            break
        nxt = _resync(buf, pos, limit, hints)
        if nxt is None:
            result.problems.append(f"{why}; nothing readable after it")
            break
        result.problems.append(f"{why}; skipped bytes {pos}-{nxt}")
        pos = nxt
    if summary is not None:  # it ends in a footer, whatever was damaged before it
        result.footer = True
    if summary is not None and usable:
        _merge_summary(result, summary)
    result._finish_spans()
    result.index_checked = (
        table is not None and taken == len(table) == len(result.chunks) and not result.problems
    )
    return result


def _attachment(buf, pos: int, body: int, end: int) -> AttachmentRef:
    att = _parse(Attachment, buf, body, end)
    (stored,) = struct.unpack_from("<I", buf, end - 4)
    crc_ok = stored == 0 or stored == zlib.crc32(buf[body : end - 4])
    return AttachmentRef(
        pos, att.name, att.media_type, att.log_time, att.create_time, bytes(att.data), crc_ok
    )


def _indexed_body(buf, summary: Summary, opcode: Opcode, offset: int, length: int):
    """(body, end) of the ``opcode`` record a summary index puts at ``offset``; ValueError
    when the bytes there are not that record or it overruns the data section."""
    if not len(MAGIC) <= offset or offset + length > summary.start or length < 9:
        raise ValueError(f"the index puts a {_record_name(opcode)} outside the data section")
    got, body_len = _RECORD_HEAD.unpack_from(buf, offset)
    if got != opcode or 9 + body_len != length:
        raise ValueError(f"no {_record_name(opcode)} of {length} bytes at byte {offset}")
    return offset + 9, offset + length


def indexed_attachment(buf, summary: Summary, index: AttachmentIndex) -> AttachmentRef:
    """The attachment a summary's AttachmentIndex points at (read from there alone)."""
    body, end = _indexed_body(buf, summary, Opcode.ATTACHMENT, index.offset, index.length)
    att = _attachment(buf, index.offset, body, end)
    if att.name != index.name:
        raise ValueError(f"the attachment at byte {index.offset} is not {index.name!r}")
    return att


def indexed_metadata(buf, summary: Summary, index: MetadataIndex) -> Metadata:
    """The metadata record a summary's MetadataIndex points at (read from there alone)."""
    body, end = _indexed_body(buf, summary, Opcode.METADATA, index.offset, index.length)
    record = _parse(Metadata, buf, body, end)
    if record.name != index.name:
        raise ValueError(f"the metadata record at byte {index.offset} is not {index.name!r}")
    return record


def data_section_crc_ok(buf, summary: Summary) -> bool:
    """The DataEnd record just before ``summary`` stores a CRC (not 0) and the data section
    (every byte before the record, from the magic on) matches it."""
    at = summary.start - _DATA_END_SIZE
    if at < len(MAGIC) or summary.start == summary.footer:
        return False
    opcode, length, crc = struct.unpack_from("<BQI", buf, at)
    if opcode != Opcode.DATA_END or length != 4 or crc == 0:
        return False
    with memoryview(buf) as whole, whole[:at] as data:  # no copy of a mapped file's bytes
        return crc == zlib.crc32(data)


def read_summary(buf) -> Summary | None:
    """The footer's summary section alone (None when the file does not end in a footer)."""
    return _read_summary(buf, len(buf))


def read_header(buf) -> Header | None:
    """The Header record after the magic, or None when the file does not start with one."""
    if len(buf) < len(MAGIC) + 9 or bytes(buf[: len(MAGIC)]) != MAGIC:
        return None
    opcode, length = _RECORD_HEAD.unpack_from(buf, len(MAGIC))
    body = len(MAGIC) + 9
    if opcode != Opcode.HEADER or body + length > len(buf):
        return None
    try:
        return _parse(Header, buf, body, body + length)
    except Exception:  # the library raises what the bytes make it raise
        return None


class _EndOfFile(Exception):
    """A footer met in the walk (a file without one at its very end): stop."""


def _walk_record(result: Scan, buf, opcode: int, pos: int, body: int, end: int, last_chunk):
    """Read one data-section record into ``result``; returns the chunk number that the next
    MessageIndex records belong to (None after any other record)."""
    if opcode == Opcode.MESSAGE_INDEX:
        if last_chunk is None:
            return None  # an index not after its chunk: nothing to check it against
        channel, rlen = struct.unpack_from("<HI", buf, body)
        if rlen != end - body - 6 or rlen % 16:
            raise ValueError(f"its entries are {rlen} bytes, the record has {end - body - 6}")
        result._spans.append((last_chunk, channel, body + 6, end))
        return last_chunk
    if opcode == Opcode.HEADER:
        result.header = _parse(Header, buf, body, end)
    elif opcode == Opcode.SCHEMA:
        schema = _parse(Schema, buf, body, end)
        if not result.data_end:
            result.schemas.setdefault(schema.id, schema)
    elif opcode == Opcode.CHANNEL:
        channel = _parse(Channel, buf, body, end)
        if not result.data_end:
            result.channels.setdefault(channel.id, channel)
    elif opcode == Opcode.CHUNK and not result.data_end:
        result.chunks.append(_parse_chunk(len(result.chunks), buf, pos, body, end))
        return len(result.chunks) - 1
    elif opcode == Opcode.METADATA and not result.data_end:
        record = _parse(Metadata, buf, body, end)
        if metadata_crc_ok(record.metadata):
            result.metadata.append(record)
        else:
            result.bad_metadata.append(record.name)
            result.problems.append(f"metadata record {record.name!r} at byte {pos} fails its CRC")
    elif opcode == Opcode.ATTACHMENT and not result.data_end:
        result.attachments.append(_attachment(buf, pos, body, end))
    elif opcode == Opcode.DATA_END:
        result.data_end = True
    elif opcode == Opcode.FOOTER:  # only met when the file does not end with it
        result.footer = True
        size = result.size
        if end + len(MAGIC) > size or bytes(buf[end : end + len(MAGIC)]) != MAGIC:
            result.problems.append(f"no closing magic after the footer at byte {pos}")
        else:
            result.problems.append(f"{size - end - len(MAGIC)} stray bytes after the end")
        result.end = end
        raise _EndOfFile
    return None


def _merge_summary(result: Scan, summary: Summary) -> None:
    """Take the verified summary's schemas and channels: a data-section copy that differs is
    damaged (the data section has no CRC over them) and is replaced, with a problem noted."""
    for key, schema in summary.schemas.items():
        if result.schemas.get(key, schema) != schema:
            result.problems.append(_differs("schema", key))
        result.schemas[key] = schema
    for key, channel in summary.channels.items():
        if result.channels.get(key, channel) != channel:
            result.problems.append(_differs("channel", key))
        result.channels[key] = channel


def _differs(what: str, key: int) -> str:
    return f"{what} {key} in the data section differs from the summary's copy, which is used"


_local = threading.local()


def _zstd() -> zstandard.ZstdDecompressor:
    """This thread's decompressor (making one per chunk costs as much as decompressing it;
    one must not be shared between threads)."""
    dctx = getattr(_local, "zstd", None)
    if dctx is None:
        dctx = _local.zstd = zstandard.ZstdDecompressor()
    return dctx


def read_chunk(buf, ref: ChunkRef, *, require_crc: bool = False) -> bytes:
    """Decompress one chunk and check its CRC; raises ChunkCorrupt with the reason. A CRC of 0
    means "not computed" to the spec; with ``require_crc`` (files of a writer that always
    stores one) it must then be the CRC of the records (an all-zero header is damage)."""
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
    if require_crc and not data:
        raise ChunkCorrupt("holds no records (a writer that stores CRCs writes no empty chunk)")
    if ref.crc or require_crc:
        actual = zlib.crc32(data)
        if actual != ref.crc:
            if not ref.crc:
                raise ChunkCorrupt(f"no CRC stored (its records' CRC is 0x{actual:08x})")
            raise ChunkCorrupt(f"CRC mismatch (stored 0x{ref.crc:08x}, computed 0x{actual:08x})")
    return data


def iter_chunk_records(data: bytes | memoryview) -> Iterator[tuple[int, int, int]]:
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


def parse_chunk_records(data: bytes | memoryview, schemas: dict, channels: dict) -> list[tuple]:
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


# --- frame chunks (schema 1.1): read in place, not decompressed --------------------------------
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish


@dataclass
class InPlaceMessages:
    """The messages of uncompressed chunks located from their message indexes, without reading
    the chunks' data: one row per message, in (chunk, offset) order. Offsets are into the
    file (``data_start`` of a row's chunk + the offset in its records)."""

    chunk: np.ndarray
    """Number (in the file) of each message's chunk."""
    channel: np.ndarray
    sequence: np.ndarray
    log_time: np.ndarray
    offset: np.ndarray
    """Offset of the message record in its chunk's records (as its message index says)."""
    start: np.ndarray
    """File offset of the message data."""
    end: np.ndarray
    chunks: list[int]
    """The chunks these are (each checked: see :func:`in_place_messages`)."""

    def __len__(self) -> int:
        return len(self.chunk)


def in_place_chunks(scan: Scan, channel_ids, *, require_crc: bool = False) -> list[int]:
    """The chunks that can be read in place: uncompressed, holding messages of ``channel_ids``
    only by their message indexes (schema 1.1's frame chunks), with a CRC when
    ``require_crc``."""
    cols = scan.chunk_columns
    n = len(scan.chunks)
    mi = scan.mi_table
    has_mi = np.bincount(mi[:, 0], minlength=n)[:n] > 0
    other = ~np.isin(mi[:, 1], np.asarray(list(channel_ids), dtype=np.int64))
    has_other = np.bincount(mi[other, 0], minlength=n)[:n] > 0
    ok = cols["uncompressed"] & has_mi & ~has_other
    ok &= cols["uncompressed_size"] == cols["data_end"] - cols["data_start"]
    if require_crc:
        ok &= cols["crc"] != 0
    return np.flatnonzero(ok).tolist()


def in_place_messages(buf, scan: Scan, numbers: list[int]) -> tuple[InPlaceMessages, list[int]]:
    """Locate the messages of the uncompressed chunks ``numbers`` from their message indexes,
    reading only each message's record header (not its data, and no CRC): (the messages of the
    chunks that check out, the chunks that do not). A chunk checks out when the headers at its
    index's offsets are message records on the indexed channel at the indexed log_time, and
    those records fill the chunk exactly, back to back: then it holds those messages and
    nothing else (its data's integrity is its CRC's, which the reader of a frame checks)."""
    wanted = set(numbers)
    empty = np.zeros(0, dtype=np.int64)
    rows = np.flatnonzero(np.isin(scan.mi_table[:, 0], np.asarray(sorted(wanted), dtype=np.int64)))
    if not rows.size:
        return InPlaceMessages(empty, empty, empty, empty, empty, empty, empty, []), sorted(wanted)
    chunk, channel, log_time, offset = scan.index_entries(buf, rows).T
    order = np.lexsort((offset, chunk))
    chunk, channel, log_time, offset = chunk[order], channel[order], log_time[order], offset[order]
    numbers_all = np.asarray(sorted(wanted), dtype=np.int64)
    data_start = scan.chunk_columns["data_start"][numbers_all]
    data_end = scan.chunk_columns["data_end"][numbers_all]
    row = np.searchsorted(numbers_all, chunk)
    at = data_start[row] + offset
    bad = np.zeros(len(numbers_all), dtype=bool)
    fits = (offset >= 0) & (at + _MESSAGE_HEAD.size <= data_end[row])
    bad[row[~fits]] = True
    data = np.frombuffer(buf, dtype=np.uint8)
    head = data[np.where(fits, at, 0)[:, None] + np.arange(_MESSAGE_HEAD.size)]
    opcode = head[:, 0]
    length = head[:, 1:9].copy().view("<u8").ravel().view(np.int64)
    h_channel = head[:, 9:11].copy().view("<u2").ravel().astype(np.int64)
    sequence = head[:, 11:15].copy().view("<u4").ravel().astype(np.int64)
    h_time = head[:, 15:23].copy().view("<u8").ravel().view(np.int64)
    end = at + 9 + length
    ok = (
        fits & (opcode == Opcode.MESSAGE) & (length >= _MESSAGE_FIXED) & (length >= 0)
        & (h_channel == channel) & (h_time == log_time) & (end <= data_end[row])
    )  # fmt: skip
    bad[row[~ok]] = True
    # back to back from the chunk's first byte to its last
    first = np.r_[True, chunk[1:] != chunk[:-1]]
    last = np.r_[chunk[1:] != chunk[:-1], True]
    prev_end = np.r_[0, end[:-1]]
    tiles = np.where(first, at == data_start[row], at == prev_end)
    bad[row[~tiles]] = True
    bad[row[last & (end != data_end[row])]] = True
    present = np.zeros(len(numbers_all), dtype=bool)
    present[row] = True
    bad |= ~present
    keep = ~bad[row]
    good_chunks = numbers_all[~bad].tolist()
    msgs = InPlaceMessages(
        chunk[keep], channel[keep], sequence[keep], log_time[keep], offset[keep],
        at[keep] + _MESSAGE_HEAD.size, end[keep], good_chunks,
    )  # fmt: skip
    return msgs, numbers_all[bad].tolist()


def check_chunk_crc(buf, ref: ChunkRef, *, require_crc: bool = False) -> None:
    """Check an uncompressed chunk's CRC where it lies (no copy; zlib releases the GIL);
    raises ChunkCorrupt."""
    if ref.compression != "":
        read_chunk(buf, ref, require_crc=require_crc)
        return
    if not ref.crc and not require_crc:
        return
    view = memoryview(buf)[ref.data_start : ref.data_end]
    try:
        actual = zlib.crc32(view)
    finally:
        view.release()
    if actual != ref.crc:
        if not ref.crc:
            raise ChunkCorrupt(f"no CRC stored (its records' CRC is 0x{actual:08x})")
        raise ChunkCorrupt(f"CRC mismatch (stored 0x{ref.crc:08x}, computed 0x{actual:08x})")
