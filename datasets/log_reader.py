"""The session log's reader: a drive's steps, events, roads, metadata and frames, read back typed.

Opening a log scans its top-level records (``mcapio``), then decodes every declared channel's
messages (``log_channels``: each channel's decoder) a batch of chunks at a time; frames stay
encoded until asked for. A damaged or incomplete file is read as far as it goes, chunk by
chunk, and says what it lost.

Frame chunks (schema 1.1: uncompressed, camera messages only) are not read on opening: their
messages are located from their message indexes and record headers alone
(``mcapio.in_place_messages``), so opening costs nothing per frame byte; a frame chunk's CRC
is checked when a frame of it is first asked for, or for all of them by ``verify_frames``.
Frames of such chunks are handed out as views of the mapped file (no copy).
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import warnings
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import polars as pl

from rgdagger.datasets import log_channels, mcapio
from rgdagger.datasets.imagecodec import decode_frame
from rgdagger.datasets.log_channels import (
    CAMERA,
    CHANNEL_SCHEMA_KEY,
    EVENTS,
    ROAD,
    STEPS,
    FrameIndex,
)
from rgdagger.datasets.records import (
    METADATA_NAME,
    SCHEMA_MAJOR,
    STEP_FIELDS,
    Attachment,
    DriveEvent,
    NoviceCheckpoint,
    RoadRecord,
    RunMetadata,
    StepRecord,
    check_schema_version,
)
from rgdagger.datasets.step_columns import StepColumns
from rgdagger.datasets.step_table import (
    STEP_TABLE_ATTACHMENT,
    StepTable,
    UnknownTableLayout,
    decode_step_table,
    table_size_bound,
)
from rgdagger.errors import LogError

BASE_TOPICS = frozenset(
    {"/camera/front", "/drive/step", "/drive/event", "/vehicle/pose", "/map/road"}
)
"""The channels of schema 1.0, which every 1.x rgdagger log has (a minor version may add
channels, so a declared channel missing from an older file is no damage; one of these is)."""


class LogWarning(UserWarning):
    """A log was read although it is incomplete or damaged (the message says how much)."""


@dataclass(frozen=True)
class ChannelInfo:
    """A channel of the file and how many of its messages were read."""

    topic: str
    schema: str
    encoding: str
    count: int


@dataclass(frozen=True)
class ReadReport:
    """How completely a file was read."""

    file_size: int
    bytes_read: int
    """Offset just past the last complete top-level record."""
    complete: bool
    """Footer present, no damage: the file was closed cleanly."""
    chunks: int
    chunks_bad: int
    problems: tuple[str, ...]

    @property
    def damaged(self) -> bool:
        return bool(self.problems)


_DECODE_BATCH_BYTES = 32 << 20
"""Chunks are decoded together until their data reaches this size (bounds the extra memory)."""


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """The cyclic garbage collector held off while a log is opened: opening allocates
    thousands of small containers (chunk references, index entries) that make no cycles, yet
    trigger collections that walk every tracked object of the process (6 ms of a 60 ms open of
    a 6,000-step log, measured); it runs as usual afterwards."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


class LogReader:
    """Reads a session log from a path, a binary stream, or a buffer (bytes, an mmap: read
    where it lies, no copy; ``name`` names it in messages, and the caller keeps it open).

    Steps, events, tracks and metadata are decoded on opening (images are not: frames are
    decoded on request, by step). A complete file must be undamaged; a damaged or incomplete
    one (a ``.partial`` left by a crash, a truncated or corrupted file) raises LogError saying
    what is wrong and what could still be read, unless ``allow_damaged`` (default: True for
    names ending in ``.partial``), in which case the readable chunks are used and a LogWarning
    says how much was read.
    """

    def __init__(
        self,
        source: str | os.PathLike | BinaryIO | bytes | mmap.mmap,
        *,
        allow_damaged: bool | None = None,
        name: str | None = None,
    ) -> None:
        self._mmap: mmap.mmap | None = None
        self._file: BinaryIO | None = None
        self._buf: Any
        if isinstance(source, (bytes, bytearray, memoryview, mmap.mmap)):
            self.name = name or "<buffer>"  # read where it lies: the caller keeps it open
            self._buf = source
        elif isinstance(source, (str, os.PathLike)):
            path = Path(source)
            self.name = str(path)
            if not path.is_file():
                raise LogError(f"{path}: no such log file")
            self._file = open(path, "rb")  # noqa: SIM115
            size = os.fstat(self._file.fileno()).st_size
            if size:
                self._mmap = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
                self._buf = self._mmap
            else:
                self._buf = b""
        else:
            self.name = str(getattr(source, "name", "<stream>"))
            data = source.read()
            if not isinstance(data, (bytes, bytearray, memoryview)):
                raise LogError(f"{self.name}: expected a binary stream, got {type(data).__name__}")
            self._buf = bytes(data)
        if allow_damaged is None:
            allow_damaged = self.name.endswith(".partial")
        self.allow_damaged = allow_damaged
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        try:
            with _gc_paused():
                self._load()
        except BaseException:
            self.close()
            raise

    # -- loading -------------------------------------------------------------------------------
    def _load(self) -> None:
        name = self.name
        try:
            sc = mcapio.scan(self._buf)
        except ValueError as exc:
            raise LogError(f"{name}: {exc}") from None
        self._scan = sc
        records = [m for m in sc.metadata if m.name == METADATA_NAME]
        if not records and METADATA_NAME in sc.bad_metadata:
            raise LogError(
                f"{name}: damaged log: its '{METADATA_NAME}' metadata record fails its CRC, so "
                f"what run it is (algorithm, seed, dt, tracks) cannot be trusted"
            )
        if not records:
            self._raise_not_ours(sc)
        self.metadata: RunMetadata = RunMetadata.from_mcap(records[0].metadata, name)
        self._declared = {c.topic: c for c in log_channels.CHANNELS}
        self._check_channels(sc.channels)
        problems: list[str] = list(sc.problems)
        self._counts: dict[int, int] = {}
        self._chunk_counts: dict[int, dict[int, int]] = {}  # chunk -> channel -> messages
        self._index_rows: list[np.ndarray] = []  # (chunk, channel, log_time, offset) read
        self._decoders = {c.topic: c.decoder() for c in self._declared.values() if c.decoder}
        self._good_chunks: list[int] = []
        self._bad_chunks = 0
        library = sc.header.library if sc.header else ""
        self._require_crc = library.startswith("rgdagger/")  # our writer always stores one
        unindexed = self._check_chunk_index(problems)
        camera = [cid for cid, c in sc.channels.items() if c.topic == CAMERA.topic]
        candidates = [n for n in mcapio.in_place_chunks(sc, camera, require_crc=self._require_crc)
                      if n not in unindexed]  # fmt: skip
        in_place, _ = mcapio.in_place_messages(self._buf, sc, candidates)
        self._in_place = set(in_place.chunks)  # frame chunks: not read now
        self._crc_checked: set[int] = set()
        batch: list[tuple[int, bytes]] = []
        batch_bytes = 0
        for ref in sc.chunks:
            if ref.number in self._in_place:
                continue
            why = unindexed.get(ref.number)
            if why is None:
                try:
                    data = mcapio.read_chunk(self._buf, ref, require_crc=self._require_crc)
                except mcapio.ChunkCorrupt as exc:
                    why = str(exc)
            if why is not None:
                problems.append(f"chunk {ref.number} at byte {ref.offset} is corrupted: {why}")
                self._bad_chunks += 1
                continue
            batch.append((ref.number, data))
            batch_bytes += len(data)
            if batch_bytes >= _DECODE_BATCH_BYTES:
                self._decode_batch(batch, problems)
                batch, batch_bytes = [], 0
        if batch:
            self._decode_batch(batch, problems)
        if len(in_place):
            self._decode_in_place(in_place, problems)
        self._good_chunks.sort()
        self._data = {topic: decoder.result() for topic, decoder in self._decoders.items()}
        del self._decoders
        self._step_columns: StepColumns = self._data[STEPS.topic]
        self._step_records: list[StepRecord] | None = None
        self._frames: FrameIndex = self._data[CAMERA.topic]
        for att in sc.attachments:
            if not att.crc_ok:
                problems.append(f"attachment {att.name!r} at byte {att.offset} fails its CRC")
        self._check_counts(problems)
        if self._require_crc:
            have = {c.topic for c in sc.channels.values()}
            for topic in sorted(BASE_TOPICS - have):
                problems.append(f"channel {topic} is missing (every rgdagger log has it)")
        self._check_step_numbers(problems)
        self._check_step_table(problems)
        complete = sc.footer and not problems
        self.report = ReadReport(
            file_size=sc.size,
            bytes_read=sc.end,
            complete=complete,
            chunks=len(sc.chunks),
            chunks_bad=self._bad_chunks,
            problems=tuple(problems),
        )
        if problems:
            self._damaged(problems)

    def _decode_batch(self, batch: list[tuple[int, bytes]], problems: list[str]) -> None:
        """Decode the records and the declared channels' messages of several chunks at once
        (numpy, column-wise: see ``mcapio.chunk_record_table`` and the channels' decoders). A
        chunk holding anything that does not decode is dropped whole and reported in
        ``problems``, naming the first message (in file order) that does not."""
        sc = self._scan
        bounds = np.cumsum([0] + [len(data) for _, data in batch])
        joined = b"".join(data for _, data in batch)
        recs = mcapio.chunk_record_table(joined, bounds)
        bad = dict(recs.bad)  # batch index of a chunk -> why it is dropped
        topic, topics = self._topics(joined, recs, bad)
        is_msg = recs.opcode == mcapio.Opcode.MESSAGE
        numbers = np.array([number for number, _ in batch], dtype=np.int64)
        owners = []
        failures = []  # (record row, batch index of its chunk, why)
        for name, decoder in self._decoders.items():
            rows = np.flatnonzero(topic == (topics.index(name) if name in topics else -2))
            owner = recs.chunk[rows]
            msgs = log_channels.Messages(
                joined, recs.start[rows], recs.end[rows], recs.sequence[rows], numbers[owner],
                bounds[owner],
            )  # fmt: skip
            ok, why = decoder.decode(msgs)
            what = self._declared[name].what
            for r in np.flatnonzero(~ok).tolist():
                reason = f"a {what} does not decode ({why[r] or 'bad'})"
                failures.append((int(rows[r]), int(owner[r]), reason))
            owners.append((decoder, owner))
        for _row, i, reason in sorted(failures):
            bad.setdefault(i, reason)
        for i, (number, _) in enumerate(batch):
            if i in bad:
                ref = sc.chunks[number]
                problems.append(f"chunk {number} at byte {ref.offset} is corrupted: {bad[i]}")
                self._bad_chunks += 1
            else:
                self._good_chunks.append(number)
        bad_list = list(bad)
        for decoder, owner in owners:
            decoder.keep(~np.isin(owner, bad_list))
        good_rows = is_msg & ~np.isin(recs.chunk, list(bad))
        owner = recs.chunk[good_rows]
        self._index_rows.append(
            np.stack([
                numbers[owner], recs.channel[good_rows], recs.log_time[good_rows],
                recs.start[good_rows] - 9 - mcapio.MESSAGE_FIELDS.size - bounds[owner],
            ], axis=1)
        )  # fmt: skip
        key = recs.chunk[is_msg] * 65536 + recs.channel[is_msg]  # channel ids are u16
        keys, n = np.unique(key, return_counts=True)
        for i in range(len(batch)):
            if i not in bad:
                self._chunk_counts[int(numbers[i])] = {}
        for k, count in zip(keys.tolist(), n.tolist(), strict=True):
            counts = self._chunk_counts.get(int(numbers[k // 65536]))
            if counts is not None and k // 65536 not in bad:
                counts[k % 65536] = count
        good_msg = is_msg & ~np.isin(recs.chunk, bad_list) & (topic >= 0)
        for cid, count in zip(*np.unique(recs.channel[good_msg], return_counts=True), strict=True):
            self._counts[int(cid)] = self._counts.get(int(cid), 0) + int(count)

    def _decode_in_place(self, msgs: mcapio.InPlaceMessages, problems: list[str]) -> None:
        """Decode the camera messages of the frame chunks where they lie in the file (each
        message's fields but not its image bytes); a chunk with a message that does not
        decode is dropped whole, as in ``_decode_batch``."""
        sc = self._scan
        starts = sc.chunk_columns["data_start"]
        decoder = self._decoders[CAMERA.topic]
        where = log_channels.Messages(
            self._buf, msgs.start, msgs.end, msgs.sequence, msgs.chunk, starts[msgs.chunk]
        )
        ok, why = decoder.decode(where)
        bad: dict[int, str] = {}
        for r in np.flatnonzero(~ok).tolist():
            reason = f"a {CAMERA.what} does not decode ({why[r] or 'bad'})"
            bad.setdefault(int(msgs.chunk[r]), reason)
        for number, reason in sorted(bad.items()):
            ref = sc.chunks[number]
            problems.append(f"chunk {number} at byte {ref.offset} is corrupted: {reason}")
            self._bad_chunks += 1
            self._in_place.discard(number)
        good = ~np.isin(msgs.chunk, list(bad))
        decoder.keep(good)
        chunk, channel = msgs.chunk[good], msgs.channel[good]
        # no (chunk, channel, log_time, offset) rows for _index_mismatches: these messages
        # were located from the index itself, each header checked against it
        for number in msgs.chunks:
            if number not in bad:
                self._good_chunks.append(number)
                self._chunk_counts[number] = {}
        keys, n = np.unique(chunk * 65536 + channel, return_counts=True)
        for k, count in zip(keys.tolist(), n.tolist(), strict=True):
            self._chunk_counts[k // 65536][k % 65536] = count
            self._counts[k % 65536] = self._counts.get(k % 65536, 0) + count

    def _check_chunk_index(self, problems: list[str]) -> dict[int, str]:
        """Chunk number -> why it is not read, for the chunks that a CRC-verified summary's
        chunk index does not vouch for (absent from it, or disagreeing with it on where the
        chunk ends, its times, sizes or compression): a chunk whose bytes changed yet still
        pass their CRC (e.g. a zeroed CRC) is caught here. Indexed chunks the walk did not
        find are added to ``problems``."""
        summary = self._scan.summary
        if self._scan.index_checked:  # the scan took every chunk as the index says
            return {}
        if summary is None or not summary.crc_ok or summary.problem or not summary.chunk_indexes:
            return {}
        index = {ci.chunk_start_offset: ci for ci in summary.chunk_indexes}
        out: dict[int, str] = {}
        for ref in self._scan.chunks:
            ci = index.pop(ref.offset, None)
            if ci is None:
                out[ref.number] = "not in the summary's chunk index"
                continue
            fields = (
                ("length", ci.chunk_length, ref.data_end - ref.offset),
                ("start time", ci.message_start_time, ref.start_time),
                ("end time", ci.message_end_time, ref.end_time),
                ("uncompressed size", ci.uncompressed_size, ref.uncompressed_size),
                ("compressed size", ci.compressed_size, ref.data_end - ref.data_start),
                ("compression", ci.compression, ref.compression),
            )
            wrong = [f"{name} {mine!r}, the index says {want!r}" for name, want, mine in fields
                     if want != mine]  # fmt: skip
            if wrong:
                out[ref.number] = "disagrees with the summary's chunk index (" + ", ".join(
                    wrong) + ")"  # fmt: skip
        for offset in sorted(index):
            problems.append(
                f"the chunk index lists a chunk at byte {offset} that could not be read"
            )
        return out

    def _check_counts(self, problems: list[str]) -> None:
        """Each chunk's messages against its message indexes, and every message read against
        the summary's statistics: a disagreement is damage (the chunk's records, verified by
        its CRC, are kept; the count says what is missing)."""
        sc = self._scan
        for number in self._index_mismatches():
            ref = sc.chunks[number]
            index = sc.message_indexes.get(number, {})
            counts = self._chunk_counts.get(number, {})
            problems.append(
                f"chunk {ref.number} at byte {ref.offset}: its message indexes ("
                f"{sum(index.values())} entries) disagree with its {sum(counts.values())} "
                f"messages"
            )
        summary = sc.summary
        stats = summary.statistics if summary is not None and summary.crc_ok else None
        if stats is None or summary is None or summary.problem:
            return
        if stats.chunk_count != len(sc.chunks):
            problems.append(
                f"the summary counts {stats.chunk_count} chunks, the file holds {len(sc.chunks)}"
            )
        read = sum(self._counts.values())
        listed = {k: v for k, v in stats.channel_message_counts.items() if v}
        if stats.message_count != read or listed != {k: v for k, v in self._counts.items() if v}:
            lost = []
            for cid, want in sorted(listed.items()):
                got = self._counts.get(cid, 0)
                if got != want:
                    channel = sc.channels.get(cid)
                    lost.append(f"{channel.topic if channel else cid} {got} of {want}")
            problems.append(
                f"the summary counts {stats.message_count} messages, {read} were read"
                + (f" ({', '.join(lost)})" if lost else "")
            )

    def _index_mismatches(self) -> list[int]:
        """Good chunks whose MessageIndex entries are not exactly their messages' (channel,
        log_time, offset) triples (chunks without indexes are not checked: other writers may
        leave them out). Both sides are sorted by (chunk, offset) and compared as arrays."""
        sc = self._scan
        read_chunks = [c for c in self._chunk_counts if c not in self._in_place]
        rows = np.flatnonzero(np.isin(sc.mi_table[:, 0], read_chunks))
        if not rows.size:
            return []
        indexed = sc.index_entries(self._buf, rows)
        read = np.concatenate(self._index_rows) if self._index_rows else np.zeros((0, 4), int)
        read = read[np.isin(read[:, 0], np.unique(sc.mi_table[rows, 0]))]
        a, b = (x[np.argsort((x[:, 0] << 32) + x[:, 3], kind="stable")] for x in (indexed, read))
        if len(a) == len(b) and np.array_equal(a, b):
            return []
        chunks = int(max(a[:, 0].max(initial=0), b[:, 0].max(initial=0))) + 1
        wrong = np.bincount(a[:, 0], minlength=chunks) != np.bincount(b[:, 0], minlength=chunks)
        same = ~wrong[a[:, 0]], ~wrong[b[:, 0]]
        a, b = a[same[0]], b[same[1]]  # equal counts: compare row by row
        differ = np.flatnonzero((a != b).any(axis=1))
        return sorted(set(np.flatnonzero(wrong).tolist()) | set(a[differ, 0].tolist()))

    def _check_step_numbers(self, problems: list[str]) -> None:
        """Steps are numbered 0, 1, 2, ... in file order: a gap is lost steps, said as such,
        unless ``recover`` wrote this file and recorded exactly those gaps."""
        gaps = step_gaps(self._step_columns.values["step"])
        if not gaps:
            return
        recovery = [m for m in self._scan.metadata if m.name == RECOVERY_METADATA]
        if recovery and recovery[-1].metadata.get("missing_steps") == gaps:
            return
        problems.append(f"steps missing: {gaps}")

    def _check_step_table(self, problems: list[str]) -> None:
        """A step table (schema 1.2) must hold exactly the steps and frames read from the
        chunks: the index trusts it, so a disagreement is damage to one of them."""
        tables = [a for a in self._scan.attachments if a.name == STEP_TABLE_ATTACHMENT]
        if problems or not tables or not tables[-1].crc_ok:  # damage already said
            return
        try:
            table = decode_step_table(tables[-1].data, table_size_bound(len(self._step_columns)))
        except UnknownTableLayout:  # a newer minor version's table: not damage, not checked
            return
        except ValueError as exc:
            problems.append(f"the step table attachment is unreadable: {exc}")
            return
        why = step_table_mismatch(table, self._step_columns, self._frames.steps())
        if why:
            problems.append(f"the step table attachment disagrees with the chunks: {why}")

    def _topics(
        self, joined, recs: mcapio.ChunkRecords, bad: dict[int, str]
    ) -> tuple[np.ndarray, list[str]]:
        """The topic of every record, as (a code per record, -1 for non-messages and undefined
        channels; the topics the codes name): integers, as comparing an object array of names
        costs a Python comparison per record. Channels and schemas defined inside chunks (other
        writers do this) are added first, in file order; a chunk with a message on an
        undefined channel is marked bad."""
        sc = self._scan
        for i, why in mcapio.add_definitions(joined, recs, sc.schemas, sc.channels).items():
            bad.setdefault(i, why)
        is_msg = recs.opcode == mcapio.Opcode.MESSAGE
        code = np.full(len(recs.chunk), -1, dtype=np.int64)
        names: list[str] = []
        for cid in np.unique(recs.channel[is_msg]).tolist():
            rows = is_msg & (recs.channel == cid)
            channel = sc.channels.get(cid)
            if channel is None:
                for i in np.unique(recs.chunk[rows]).tolist():
                    bad.setdefault(i, f"message on undefined channel {cid}")
                continue
            self._check_channels({cid: channel})
            if channel.topic not in names:
                names.append(channel.topic)
            code[rows] = names.index(channel.topic)
        return code, names

    def _what_was_read(self) -> str:
        times = self._step_columns.values["sim_time"]
        r = self.report
        span = f" ({times[0]:.1f}-{times[-1]:.1f} s)" if len(times) else ""
        summary = self._scan.summary
        stats = summary.statistics if summary is not None and summary.verified else None
        chunks = max(r.chunks, stats.chunk_count) if stats is not None else r.chunks
        return (
            f"{len(times)} steps{span} in {r.chunks - r.chunks_bad} of {chunks} chunks "
            f"(bytes 0-{r.bytes_read} of {r.file_size})"
        )

    def _damaged(self, problems: list[str]) -> None:
        kind = "incomplete" if not self._scan.footer else "damaged"
        what = "; ".join(problems)
        if self.allow_damaged:
            warnings.warn(
                f"{self.name}: {kind} log ({what}); read {self._what_was_read()}",
                LogWarning,
                stacklevel=3,
            )
            return
        raise LogError(
            f"{self.name}: {kind} log ({what}); could still read {self._what_was_read()}: "
            f"open it with allow_damaged=True, or run "
            f"`python -m rgdagger.datasets recover {self.name}`"
        )

    def _raise_not_ours(self, sc: mcapio.Scan) -> None:
        channels = dict(sc.channels)
        for ref in sc.chunks[:1]:  # another tool may define its channels inside chunks
            with contextlib.suppress(mcapio.ChunkCorrupt):
                mcapio.parse_chunk_records(mcapio.read_chunk(self._buf, ref), {}, channels)
        topics = sorted({c.topic for c in channels.values()})
        library = sc.header.library if sc.header else ""
        if sc.problem and (not library or library.startswith("rgdagger/") or STEPS.topic in topics):
            raise LogError(
                f"{self.name}: incomplete log ({sc.problem}), cut before its "
                f"'{METADATA_NAME}' metadata record was written: nothing to read"
            )
        if STEPS.topic in topics:
            raise LogError(
                f"{self.name}: has a {STEPS.topic} channel but no '{METADATA_NAME}' metadata "
                f"record, so it cannot be read as an rgdagger log"
            )
        raise LogError(
            f"{self.name}: not an rgdagger log (written by {library!r}): no '{METADATA_NAME}' "
            f"metadata record and no {STEPS.topic} channel "
            f"(channels: {', '.join(topics) if topics else 'none'})"
        )

    def _check_channels(self, channels: dict) -> None:
        schemas = self._scan.schemas
        for channel in channels.values():
            declared = self._declared.get(channel.topic)
            if declared is None:
                continue
            version = channel.metadata.get(CHANNEL_SCHEMA_KEY)
            if version is not None:
                check_schema_version(version, f"{self.name}: channel {channel.topic}")
            schema = schemas.get(channel.schema_id)
            want = declared.schema_name
            if schema is not None and (schema.name != want or schema.encoding != "protobuf"):
                raise LogError(
                    f"{self.name}: channel {channel.topic} has schema {schema.name!r} "
                    f"({schema.encoding}), expected {want!r} (protobuf) for schema "
                    f"{SCHEMA_MAJOR}.x"
                )

    # -- access --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._step_columns)

    def __iter__(self) -> Iterator[StepRecord]:
        return iter(self._records())

    def _records(self) -> list[StepRecord]:
        if self._step_records is None:
            self._step_records = self._step_columns.records()
        return self._step_records

    def steps(self) -> list[StepRecord]:
        """All step records, in order (built on first use: tables need only the columns)."""
        return list(self._records())

    def channel_data(self, topic: str) -> Any:
        """What was decoded of the declared channel ``topic`` (see its decoder in
        ``log_channels``): StepColumns for the steps, the FrameIndex of the camera, lists of
        records for events and roads (the accessors below give them in their usual forms);
        empty for a declared channel the file does not have."""
        if topic not in self._data:
            declared = ", ".join(sorted(self._data))
            raise LogError(f"{self.name}: no decoded channel {topic!r} (decoded: {declared})")
        return self._data[topic]

    def events(self) -> list[DriveEvent]:
        """All events, in order."""
        return list(self._data[EVENTS.topic])

    def tracks(self) -> list[RoadRecord]:
        """The tracks as logged on /map/road (edges and centreline), in order."""
        return list(self._data[ROAD.topic])

    def channels(self) -> list[ChannelInfo]:
        """Channels with the number of messages read on each."""
        out = []
        for cid, channel in sorted(self._scan.channels.items()):
            schema = self._scan.schemas.get(channel.schema_id)
            out.append(
                ChannelInfo(
                    channel.topic,
                    schema.name if schema else "",
                    channel.message_encoding,
                    self._counts.get(cid, 0),
                )
            )
        return out

    def attachments(self) -> dict[str, Attachment]:
        """Attachments by name; one that fails its CRC is left out (the report names it), as
        its bytes are not the ones written."""
        return {
            a.name: Attachment(a.name, a.media_type, a.data, a.log_time, a.create_time)
            for a in self._scan.attachments
            if a.crc_ok
        }

    def novice_checkpoint(self) -> NoviceCheckpoint | None:
        """The novice that drove (None at iteration 0); its hash is checked against the
        metadata. ``.save(dir / "novice")`` writes files ``rgdagger.train`` loads."""
        atts = self.attachments()
        weights = atts.get(NoviceCheckpoint.WEIGHTS_ATTACHMENT)
        card = atts.get(NoviceCheckpoint.CARD_ATTACHMENT)
        if weights is None:
            if self.metadata.novice_sha256:
                damaged = any(a.name == NoviceCheckpoint.WEIGHTS_ATTACHMENT
                              for a in self._scan.attachments)  # fmt: skip
                what = "attachment fails its CRC" if damaged else "attachment is missing"
                raise LogError(
                    f"{self.name}: metadata names novice {self.metadata.novice_sha256[:12]} "
                    f"but its {NoviceCheckpoint.WEIGHTS_ATTACHMENT} {what}"
                )
            return None
        ckpt = NoviceCheckpoint(weights.data, card.data if card else b"{}")
        if ckpt.sha256 != self.metadata.novice_sha256:
            raise LogError(
                f"{self.name}: attached novice has sha256 {ckpt.sha256[:12]}..., the metadata "
                f"says {self.metadata.novice_sha256[:12] or 'none'}"
            )
        return ckpt

    # -- frames --------------------------------------------------------------------------------
    def frame_steps(self) -> list[int]:
        """Steps that have a camera frame, ascending."""
        return self._frames.steps()

    def _chunk_data(self, number: int) -> bytes | memoryview:
        """A chunk's records: a frame chunk's where they lie in the file (its CRC checked the
        first time), any other's decompressed (the last two kept)."""
        if self._buf is None:
            raise LogError(f"{self.name}: the reader is closed")
        if number in self._in_place:
            ref = self._scan.chunks[number]
            if number not in self._crc_checked:
                try:
                    mcapio.check_chunk_crc(self._buf, ref, require_crc=self._require_crc)
                except mcapio.ChunkCorrupt as exc:
                    raise LogError(
                        f"{self.name}: damaged log: chunk {number} at byte {ref.offset} "
                        f"(camera frames) is corrupted: {exc}"
                    ) from None
                self._crc_checked.add(number)
            return memoryview(self._buf)[ref.data_start : ref.data_end]
        data = self._cache.get(number)
        if data is None:
            ref = self._scan.chunks[number]
            data = mcapio.read_chunk(self._buf, ref, require_crc=self._require_crc)
            self._cache[number] = data
            if len(self._cache) > 2:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(number)
        return data

    def _locate(self, step: int) -> tuple[int, int, int, str]:
        """(chunk number, start, end, format) of the frame of ``step``."""
        where = self._frames.locate(step)
        if where is None:
            raise LogError(f"{self.name}: no camera frame for step {step}")
        return where

    def frame_bytes(self, step: int) -> memoryview:
        """The encoded frame of ``step`` as stored (JPEG/PNG), without a copy (of a frame
        chunk: a view of the mapped file, valid while the reader is open). LogError when its
        chunk fails its CRC (see ``verify_frames``)."""
        chunk, start, end, _ = self._locate(step)
        return memoryview(self._chunk_data(chunk))[start:end]

    def frame_format(self, step: int) -> str:
        """'jpeg' or 'png'."""
        return self._locate(step)[3]

    def frame(self, step: int, out: np.ndarray | None = None) -> np.ndarray:
        """The RGB uint8 (H, W, 3) frame of ``step``, decoded now."""
        try:
            return decode_frame(self.frame_bytes(step), out)
        except ValueError as exc:
            raise LogError(f"{self.name}: frame of step {step}: {exc}") from None

    def iter_frames(self, steps: Iterable[int] | None = None) -> Iterator[tuple[int, np.ndarray]]:
        """(step, RGB frame) for ``steps`` (default: every frame), decoding one at a time."""
        for step in self.frame_steps() if steps is None else steps:
            yield step, self.frame(step)

    # -- tables --------------------------------------------------------------------------------
    def steps_frame(self) -> pl.DataFrame:
        """One row per step (no image decoded): the StepRecord fields, then ``takeover`` and
        ``handback`` (the controller changed to expert / novice at this step, not at a
        track's first step) and ``dt`` (control period, s). Missing values are null."""
        return steps_to_frame(self._step_columns, self.metadata.dt)

    def frame_chunks(self) -> list[int]:
        """Numbers of the frame chunks (schema 1.1) that opening located but did not read."""
        return sorted(self._in_place)

    def frames_of_chunk(self, number: int) -> set[int]:
        """The steps whose frames chunk ``number`` holds (as read)."""
        table = self._frames.table
        return set(table[table[:, 1] == number, 0].tolist())

    def verify_frames(self) -> list[str]:
        """Check the CRC of every frame chunk not checked yet (opening reads none of them). A
        chunk that fails is damage under the reader's policy (a LogWarning, or LogError
        unless ``allow_damaged``): its frames are dropped (``frame_steps`` no longer lists
        them) and ``report`` says so. Returns the new problems."""
        if self._buf is None:
            raise LogError(f"{self.name}: the reader is closed")
        sc = self._scan
        failed: list[int] = []
        problems: list[str] = []
        for number in sorted(self._in_place - self._crc_checked):
            ref = sc.chunks[number]
            try:
                mcapio.check_chunk_crc(self._buf, ref, require_crc=self._require_crc)
            except mcapio.ChunkCorrupt as exc:
                failed.append(number)
                problems.append(f"chunk {number} at byte {ref.offset} is corrupted: {exc}")
                continue
            self._crc_checked.add(number)
        if not failed:
            return []
        table = self._frames.table
        lost = np.isin(table[:, 1], failed)
        self._frames = FrameIndex(table[~lost], self._frames.formats)
        self._data[CAMERA.topic] = self._frames
        for number in failed:
            self._in_place.discard(number)
            self._good_chunks.remove(number)
            for cid, count in self._chunk_counts.pop(number, {}).items():
                self._counts[cid] -= count
        r = self.report
        self.report = replace(
            r, complete=False, chunks_bad=r.chunks_bad + len(failed),
            problems=(*r.problems, *problems),
        )  # fmt: skip
        self._bad_chunks += len(failed)
        self._damaged(problems)
        return problems

    # -- lifetime ------------------------------------------------------------------------------
    def raw_good_chunks(self) -> Iterator[tuple[mcapio.ChunkRef, bytes | memoryview]]:
        """(chunk, its records) of every chunk that read cleanly (for ``recover``): a frame
        chunk's as a view of the file, checked by ``verify_frames`` first."""
        self.verify_frames()
        for number in list(self._good_chunks):
            ref = self._scan.chunks[number]
            if number in self._in_place:
                yield ref, self._chunk_data(number)
            else:
                yield ref, mcapio.read_chunk(self._buf, ref, require_crc=self._require_crc)

    @property
    def scan(self) -> mcapio.Scan:
        """The file's top-level structure (header, schemas, channels, metadata records)."""
        return self._scan

    def close(self) -> None:
        self._cache.clear()
        if self._mmap is not None:
            # frames handed out still view the map: it is unmapped when the last one goes
            with contextlib.suppress(BufferError):
                self._mmap.close()
            self._mmap = None
        if self._file is not None:
            self._file.close()
            self._file = None
        self._buf = None

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


STEPS_SCHEMA: dict[str, str] = {
    **{name: "Float64" for name in STEP_FIELDS},
    "track_index": "Int32",
    "track_id": "String",
    "step": "Int64",
    "track_step": "Int32",
    "controller": "String",
    "expert_queried": "Boolean",
    "fall": "Boolean",
}
"""Column -> polars dtype name of ``steps_frame`` (before takeover/handback/dt)."""


def steps_to_frame(steps: StepColumns | list[StepRecord], dt: float) -> pl.DataFrame:
    """The steps table of ``LogReader.steps_frame`` (from columns, or from records)."""
    cols = steps if isinstance(steps, StepColumns) else StepColumns.from_records(steps)
    series = []
    for name in STEP_FIELDS:
        dtype = getattr(pl, STEPS_SCHEMA[name])
        values = cols.values[name]
        col = pl.Series(name, values.tolist() if values.dtype == object else values, dtype)
        mask = cols.present.get(name)
        if mask is not None and not mask.all():
            col = col.scatter(np.flatnonzero(~mask), None)
        series.append(col)
    df = pl.DataFrame(series)
    same_track = pl.col("track_index").shift(1) == pl.col("track_index")
    consecutive = (pl.col("step") - pl.col("step").shift(1)) == 1
    prev = pl.col("controller").shift(1)
    changed = same_track & consecutive & (prev != pl.col("controller"))
    return df.with_columns(
        takeover=(changed & (pl.col("controller") == "expert")).fill_null(False),
        handback=(changed & (pl.col("controller") == "novice")).fill_null(False),
        dt=pl.lit(float(dt), dtype=pl.Float64),
    )


def step_table_mismatch(table: StepTable, columns: StepColumns, frame_steps: list[int]) -> str:
    """How ``table`` differs from the steps and frame steps read from the chunks ('' when
    it holds exactly them; floats compared bit for bit)."""
    if len(table.columns) != len(columns):
        return f"it holds {len(table.columns)} steps, the chunks {len(columns)}"
    pairs = (("", table.columns.values, columns.values),
             ("presence of ", table.columns.present, columns.present))  # fmt: skip
    for kind, mine, theirs in pairs:
        for name, col in mine.items():
            other = theirs[name]
            if col.dtype == np.float64:
                col, other = col.view(np.int64), other.view(np.int64)
            rows = np.flatnonzero(col != other)
            if len(rows):
                step = int(columns.values["step"][rows[0]])
                return f"{kind}{name} differs at step {step} ({len(rows)} rows)"
    if not np.array_equal(table.frame_steps, np.asarray(frame_steps, dtype=np.int64)):
        return f"it lists {len(table.frame_steps)} frames, the chunks {len(frame_steps)}"
    return ""


@dataclass(frozen=True)
class LogSteps:
    """A closed log's metadata and steps, read from its summary and step table alone."""

    metadata: RunMetadata
    table: StepTable


def read_step_table(buf: Any, name: str) -> LogSteps | None:
    """The metadata and step table of a log closed by rgdagger (schema 1.2) in ``buf`` (bytes,
    an mmap), from the footer, the summary and the two records it indexes, without a chunk
    read; None when the file does not qualify: not our writer's, not closed, a summary
    without a matching CRC, no step table, a record or count that does not check. The caller
    then reads the chunks (``LogReader``), which says what is wrong. ``name`` is for
    messages."""
    header = mcapio.read_header(buf)
    if header is None or not header.library.startswith("rgdagger/"):
        return None
    summary = mcapio.read_summary(buf)
    if summary is None or not summary.verified or summary.problem or summary.statistics is None:
        return None
    meta = [m for m in summary.metadata_indexes if m.name == METADATA_NAME]
    att = [a for a in summary.attachment_indexes if a.name == STEP_TABLE_ATTACHMENT]
    if len(meta) != 1 or len(att) != 1:
        return None
    if not mcapio.data_section_crc_ok(buf, summary):  # a changed byte: read the chunks
        return None
    counts = summary.statistics.channel_message_counts
    topics = {c.topic: counts.get(cid, 0) for cid, c in summary.channels.items()}
    try:
        record = mcapio.indexed_metadata(buf, summary, meta[0])
        attachment = mcapio.indexed_attachment(buf, summary, att[0])
        if not mcapio.metadata_crc_ok(record.metadata) or not attachment.crc_ok:
            return None
        metadata = RunMetadata.from_mcap(record.metadata, name)
        table = decode_step_table(attachment.data, table_size_bound(topics.get(STEPS.topic, 0)))
    except Exception:  # any bytes that do not parse (the mcap library's errors,
        return None  # deep JSON, a huge declared length): the chunk reader says what is wrong
    steps = table.columns.values["step"]
    frames = len(table.frame_steps)
    if topics.get(STEPS.topic) != len(steps) or topics.get(CAMERA.topic, 0) != frames:
        return None
    if step_gaps(steps):
        return None
    return LogSteps(metadata, table)


def update_sha256(h: Any, buf: Any, block: int = 64 << 20) -> None:
    """Feed ``buf`` (bytes, an mmap) to the hash ``h`` as views of ``block`` bytes (hashlib
    releases the GIL over each; nothing is copied)."""
    view = memoryview(buf)
    try:
        for start in range(0, len(view), block):
            with view[start : start + block] as part:
                h.update(part)
    finally:
        view.release()


RECOVERY_METADATA = "rgdagger.recovery"
"""The metadata record ``recover`` adds: what it kept, and the step gaps it left."""


def step_gaps(steps) -> str:
    """The gaps in step numbers 0, 1, 2, ... as text ("0-4, 10, step 9 follows step 12"),
    '' when there is none; the end of a cut file is no gap (nothing says where it ended)."""
    steps = np.asarray(steps, dtype=np.int64)
    if not len(steps):
        return ""
    prev = np.concatenate(([-1], steps[:-1]))
    parts = []
    for i in np.flatnonzero(steps - prev != 1).tolist():
        lo, hi = int(prev[i]) + 1, int(steps[i]) - 1
        if hi < lo:
            parts.append(f"step {int(steps[i])} follows step {int(prev[i])}")
        else:
            parts.append(f"{lo}-{hi}" if hi > lo else f"{lo}")
    return ", ".join(parts)


def read_metadata(source: str | os.PathLike | BinaryIO) -> RunMetadata:
    """Just the metadata of a log (damage tolerated)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with LogReader(source, allow_damaged=True) as reader:
            return reader.metadata
