"""The session log: one MCAP file per drive, written step by step, read back typed.

Channels (all protobuf, schemas embedded as FileDescriptorSets):

- ``/camera/front`` ``foxglove.CompressedImage`` (JPEG or PNG), one per step
- ``/drive/step`` ``rgdagger.log.v1.StepRecord``, one per step
- ``/drive/event`` ``rgdagger.log.v1.DriveEvent`` (track start/end, fall, reset, takeover,
  handback)
- ``/vehicle/pose`` ``foxglove.PoseInFrame`` in frame ``map``, one per step
- ``/map/road`` ``foxglove.SceneUpdate``, once per track (edges and centreline)

``log_time`` is the simulation clock in ns (monotonic; tracks laid end to end), ``publish_time``
the wall clock; the MCAP ``sequence`` of per-step messages is the global step index. Writing goes
to ``NAME.partial``, renamed to ``NAME`` on a clean close; chunks close every
``LogConfig.chunk_seconds`` of simulation time, so a killed writer loses at most about that much.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import time
import warnings
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError
from mcap_protobuf.schema import build_file_descriptor_set

from rgdagger import __version__
from rgdagger.collect.track import Track
from rgdagger.datasets import mcapio, wire
from rgdagger.datasets.config import LogConfig
from rgdagger.datasets.imagecodec import FrameEncoder, decode_frame
from rgdagger.datasets.mcap_writer import McapFileWriter
from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.records import (
    CONTROLLER_CODES,
    METADATA_NAME,
    SCHEMA_MAJOR,
    SCHEMA_VERSION,
    STEP_FIELDS,
    Attachment,
    Controller,
    DriveEvent,
    EventKind,
    NoviceCheckpoint,
    RoadRecord,
    RunMetadata,
    StepRecord,
    TrackInfo,
    check_schema_version,
    event_from_proto,
    event_to_proto_bytes,
    road_from_proto,
    road_to_proto_bytes,
    step_to_proto_bytes,
    yaw_quaternion,
)
from rgdagger.datasets.step_columns import STEP_WIRE_SCHEMA, StepColumns, steps_from_wire
from rgdagger.errors import LogError

if TYPE_CHECKING:
    import polars as pl

__all__ = [
    "SCHEMA_VERSION",
    "TOPICS",
    "Attachment",
    "ChannelInfo",
    "Controller",
    "DriveEvent",
    "EventKind",
    "LogReader",
    "LogWarning",
    "LogWriter",
    "NoviceCheckpoint",
    "ReadReport",
    "RoadRecord",
    "RunMetadata",
    "StepRecord",
    "TrackInfo",
]

TOPIC_CAMERA = "/camera/front"
TOPIC_STEP = "/drive/step"
TOPIC_EVENT = "/drive/event"
TOPIC_POSE = "/vehicle/pose"
TOPIC_ROAD = "/map/road"
TOPICS: dict[str, Any] = {
    TOPIC_CAMERA: CompressedImage,
    TOPIC_STEP: pb.StepRecord,
    TOPIC_EVENT: pb.DriveEvent,
    TOPIC_POSE: PoseInFrame,
    TOPIC_ROAD: SceneUpdate,
}
"""Topic -> protobuf message class, in channel-id order."""
CHANNEL_SCHEMA_KEY = "rgdagger.schema_version"
CAMERA_FRAME_ID = "camera_front"
MAP_FRAME_ID = "map"
AUTOMATIC_EVENTS = frozenset({"track_start", "track_end", "fall", "takeover", "handback"})
"""Events the writer derives itself (from begin_track/end_track and the step records)."""
_IMAGE_DATA = CompressedImage.DESCRIPTOR.fields_by_name["data"].number
_IMAGE_FORMAT = CompressedImage.DESCRIPTOR.fields_by_name["format"].number
_IMAGE_SCHEMA = wire.schema_of(CompressedImage.DESCRIPTOR)
_CHUNK_SLACK_NS = 1_000  # tolerance for sim clocks accumulated in floating point


class LogWarning(UserWarning):
    """A log was read although it is incomplete or damaged (the message says how much)."""


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


def _partial_path(path: Path) -> Path:
    return path.with_name(path.name + ".partial")


# =============================================================================================
# writer


class LogWriter:
    """Writes one drive to ``path`` (via ``path.partial``, renamed on ``close``).

    Usage: ``begin_track(track, index, sim_time)``, then ``write_step(record, frame)`` for every
    control step, ``end_track()``; ``write_event`` for resets; ``close()`` (or a ``with``
    block; an exception in the block calls ``abort``, which keeps the ``.partial``). The writer
    emits track_start/track_end, fall (from ``record.fall``) and takeover/handback (from
    controller changes inside a track) itself.

    Input is checked at the call (ValueError, and nothing is written). ``clock`` (wall clock,
    s) is injectable: with a fixed clock the same records give the same bytes.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: RunMetadata,
        cfg: LogConfig | None = None,
        *,
        novice: NoviceCheckpoint | str | os.PathLike | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.cfg = cfg or LogConfig()
        self.path = Path(path)
        self.partial_path = _partial_path(self.path)
        self._clock = clock
        if novice is not None and not isinstance(novice, NoviceCheckpoint):
            novice = NoviceCheckpoint.from_path(novice)
        sha = novice.sha256 if novice is not None else ""
        if metadata.novice_sha256 and metadata.novice_sha256 != sha:
            raise ValueError(
                f"metadata.novice_sha256 {metadata.novice_sha256} does not match the "
                f"checkpoint given ({sha or 'none'})"
            )
        created = float(clock())
        self.metadata = replace(
            metadata,
            novice_sha256=sha,
            tool_version=__version__,
            schema_version=SCHEMA_VERSION,
            created_unix=created,
        )
        self._encoder = FrameEncoder(
            self.cfg.image_format, self.cfg.jpeg_quality, self.cfg.png_compression
        )
        self._chunk_ns = max(_ns(self.cfg.chunk_seconds) - _CHUNK_SLACK_NS, 1)
        self._chunk_max_bytes = int(self.cfg.chunk_max_mib * 2**20)
        self.partial_path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = open(self.partial_path, "wb")  # noqa: SIM115
        try:
            self._mcap = McapFileWriter(
                self._fh,
                library=f"rgdagger/{__version__}",
                zstd_level=self.cfg.zstd_level,
                fsync=self.cfg.fsync,
            )
            self._channel: dict[str, int] = {}
            for topic, cls in TOPICS.items():
                schema_id = self._mcap.add_schema(
                    cls.DESCRIPTOR.full_name,
                    "protobuf",
                    build_file_descriptor_set(cls).SerializeToString(),
                )
                self._channel[topic] = self._mcap.add_channel(
                    topic, "protobuf", schema_id, {CHANNEL_SCHEMA_KEY: SCHEMA_VERSION}
                )
            self._mcap.add_metadata(METADATA_NAME, self.metadata.to_mcap())
            if novice is not None:
                created_ns = _ns(created)
                self._mcap.add_attachment(
                    NoviceCheckpoint.WEIGHTS_ATTACHMENT, "application/octet-stream",
                    novice.weights, create_time=created_ns,
                )  # fmt: skip
                self._mcap.add_attachment(
                    NoviceCheckpoint.CARD_ATTACHMENT, "application/json", novice.card,
                    create_time=created_ns,
                )  # fmt: skip
            self._mcap.flush()
        except BaseException:
            self._fh.close()
            self.partial_path.unlink(missing_ok=True)
            raise
        self._cam_id = self._channel[TOPIC_CAMERA]
        self._step_id = self._channel[TOPIC_STEP]
        self._pose_id = self._channel[TOPIC_POSE]
        self._event_id = self._channel[TOPIC_EVENT]
        self._img = CompressedImage(frame_id=CAMERA_FRAME_ID, format=self.cfg.image_format)
        self._pose = PoseInFrame(frame_id=MAP_FRAME_ID)
        self._last_ns = 0
        self._next_step = 0
        self._tracks_begun = 0
        self._track: Track | None = None
        self._track_index = -1
        self._track_steps = 0
        self._prev_controller: str | None = None
        self._last_sim_time = 0.0
        self._events = 0
        self._closed = False

    # -- state ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the log writer is closed")

    def _check_time(self, sim_time: float, what: str) -> int:
        """log_time (ns) of ``sim_time``; ValueError if it would go backwards."""
        t = _ns(sim_time)
        if t < self._last_ns:
            raise ValueError(
                f"{what}: sim_time {sim_time!r} s is before the previous message "
                f"({self._last_ns / 1e9!r} s); log_time must not go backwards"
            )
        return t

    def _publish_ns(self) -> int:
        return int(self._clock() * 1e9)

    def _advance(self, t: int) -> None:
        """Move the clock to ``t`` (already checked) and close the chunk when it is due."""
        self._last_ns = t
        self._tick(t)

    def _tick(self, t: int) -> None:
        """Before the messages of a call at ``t``: close the chunk when it is due. A chunk
        holds less than ``chunk_seconds`` of sim time (or ``chunk_max_mib``) and closes only
        between calls, so a step never straddles two chunks."""
        mcap = self._mcap
        start = mcap.chunk_start_time
        if start is not None and (
            t - start >= self._chunk_ns or mcap.chunk_bytes >= self._chunk_max_bytes
        ):
            mcap.flush_chunk()

    def _emit_step(self, t, step, pub, items, events, image) -> None:
        self._tick(t)
        if image is not None:
            img = self._img
            img.timestamp.seconds, img.timestamp.nanos = divmod(t, 1_000_000_000)
            img.data = image
            items.insert(1, (self._cam_id, img.SerializeToString()))
        mcap = self._mcap
        mcap.add_messages(step, t, pub, items)
        for seq, data in events:
            mcap.add_message(self._event_id, seq, t, pub, data)

    def _event_bytes(self, kind: str, step: int, detail: str, sim_time: float):
        """(sequence, bytes) of the next event."""
        ev = DriveEvent(kind, sim_time, self._track_index, step, detail)  # type: ignore[arg-type]
        self._events += 1
        return self._events - 1, event_to_proto_bytes(ev)

    def _event(self, kind: str, t: int, pub: int, step: int, detail: str, sim_time: float):
        ev = DriveEvent(kind, sim_time, self._track_index, step, detail)  # type: ignore[arg-type]
        self._mcap.add_message(self._event_id, self._events, t, pub, event_to_proto_bytes(ev))
        self._events += 1

    # -- tracks and events ---------------------------------------------------------------------
    def begin_track(self, track: Track, track_index: int, sim_time: float) -> None:
        """Start a track: writes its /map/road scene update and a track_start event. An open
        track is ended first. ``track_index`` counts tracks in this file from 0."""
        self._check_open()
        if track_index != self._tracks_begun:
            raise ValueError(
                f"begin_track: track_index {track_index}, expected {self._tracks_begun} "
                f"(tracks are numbered 0, 1, 2, ... in file order)"
            )
        plan = self.metadata.tracks
        if plan and (track_index >= len(plan) or plan[track_index].track_id != track.track_id):
            planned = plan[track_index].track_id if track_index < len(plan) else "nothing"
            raise ValueError(
                f"begin_track: track {track.track_id} at index {track_index}, but the "
                f"metadata lists {planned} there"
            )
        t = self._check_time(sim_time, f"track {track.track_id}")
        road = road_to_proto_bytes(track, track_index, t)
        if self._track is not None:
            self.end_track(sim_time)
        pub = self._publish_ns()
        self._track = track
        self._track_index = track_index
        self._tracks_begun += 1
        self._track_steps = 0
        self._prev_controller = None
        self._last_sim_time = sim_time
        self._advance(t)
        self._mcap.add_message(self._channel[TOPIC_ROAD], track_index, t, pub, road)
        self._event("track_start", t, pub, self._next_step, track.track_id, sim_time)

    def end_track(self, sim_time: float | None = None) -> None:
        """End the open track (track_end event at ``sim_time``, default its last step's)."""
        self._check_open()
        if self._track is None:
            raise ValueError("end_track: no track is open")
        when = self._last_sim_time if sim_time is None else sim_time
        t = self._check_time(when, f"track {self._track.track_id} end")
        last = max(self._next_step - 1, 0)
        self._advance(t)
        self._event("track_end", t, self._publish_ns(), last, f"{self._track_steps} steps", when)
        self._track = None

    def write_event(self, event: DriveEvent) -> None:
        """Write an event the writer cannot derive (e.g. 'reset'); the automatic kinds
        (track_start/track_end/fall/takeover/handback) are rejected to avoid duplicates."""
        self._check_open()
        if event.kind in AUTOMATIC_EVENTS:
            raise ValueError(
                f"write_event: {event.kind!r} events are written automatically by LogWriter"
            )
        t = self._check_time(event.sim_time, f"event {event.kind}")
        data = event_to_proto_bytes(event)
        self._advance(t)
        self._mcap.add_message(self._event_id, self._events, t, self._publish_ns(), data)
        self._events += 1

    # -- steps ---------------------------------------------------------------------------------
    def write_step(self, rec: StepRecord, frame: np.ndarray | bytes | None = None) -> None:
        """Write one control step: its record, its camera frame (RGB uint8 (H, W, 3) array, or
        bytes already encoded in ``cfg.image_format``; None for no frame) and the vehicle
        pose. The frame is encoded before returning: the caller may reuse its buffer."""
        if self._closed:
            raise ValueError(f"{self.path}: the log writer is closed")
        step = rec.step
        track = self._track
        if (
            track is None
            or rec.track_index != self._track_index
            or rec.track_id != track.track_id
            or step != self._next_step
            or rec.track_step != self._track_steps
            or rec.controller not in CONTROLLER_CODES
            or rec.expert_queried != (rec.expert_steer is not None)
        ):
            self._refuse(rec)
        t = round(rec.sim_time * 1e9)
        if t < self._last_ns:
            self._check_time(rec.sim_time, f"step {step}")
        record = step_to_proto_bytes(rec)
        image = None
        if frame is not None:
            if isinstance(frame, np.ndarray):
                image = self._encoder.encode(frame)
            else:
                image = self._encoder.check_encoded(frame)
        # everything above only checks and prepares: a refused step leaves no trace
        self._last_ns = t
        pub = int(self._clock() * 1e9)
        pose = self._pose
        pose.timestamp.seconds, pose.timestamp.nanos = divmod(t, 1_000_000_000)
        p = pose.pose
        p.position.x = rec.x
        p.position.y = rec.y
        p.orientation.z, p.orientation.w = yaw_quaternion(rec.yaw)
        items = [(self._step_id, record), (self._pose_id, pose.SerializeToString())]
        events = []
        controller = rec.controller
        prev = self._prev_controller
        if prev is not None and controller != prev:
            kind = "takeover" if controller == "expert" else "handback"
            events.append(self._event_bytes(kind, step, "", rec.sim_time))
        if rec.fall:
            detail = f"boundary_distance={rec.boundary_distance:.3f}"
            events.append(self._event_bytes("fall", step, detail, rec.sim_time))
        self._prev_controller = controller
        self._track_steps += 1
        self._next_step = step + 1
        self._last_sim_time = rec.sim_time
        self._emit_step(t, step, pub, items, events, image)

    def _refuse(self, rec: StepRecord) -> None:
        """Raise the ValueError that says why ``write_step`` cannot take ``rec``."""
        track = self._track
        if track is None or rec.track_index != self._track_index:
            raise ValueError(
                f"step {rec.step}: track_index {rec.track_index} is not the open track "
                f"({'none' if track is None else self._track_index}); call begin_track"
            )
        if rec.track_id != track.track_id:
            raise ValueError(
                f"step {rec.step}: track_id {rec.track_id!r} != open track {track.track_id!r}"
            )
        if rec.step != self._next_step or rec.track_step != self._track_steps:
            raise ValueError(
                f"step {rec.step} (track_step {rec.track_step}): expected step "
                f"{self._next_step}, track_step {self._track_steps} (consecutive from 0)"
            )
        if rec.controller not in CONTROLLER_CODES:
            raise ValueError(
                f"step {rec.step}: controller must be 'expert' or 'novice', got {rec.controller!r}"
            )
        raise ValueError(
            f"step {rec.step}: expert_steer must be given exactly when expert_queried "
            f"(expert_queried={rec.expert_queried}, expert_steer={rec.expert_steer})"
        )

    # -- closing -------------------------------------------------------------------------------
    def close(self) -> Path:
        """End the open track, write the index and summary, rename to the final name."""
        if self._closed:
            return self.path
        if self._track is not None:
            self.end_track()
        self._mcap.finish()
        assert self._fh is not None
        with contextlib.suppress(OSError):
            os.fsync(self._fh.fileno())
        self._fh.close()
        self._closed = True
        os.replace(self.partial_path, self.path)
        return self.path

    def abort(self) -> Path:
        """Stop without finishing: what was written stays in ``NAME.partial`` (readable,
        recoverable), as after a crash. Returns the partial path."""
        if self._closed:
            return self.partial_path
        self._closed = True
        assert self._fh is not None
        try:
            self._mcap.flush_chunk()
        finally:
            self._fh.close()
        return self.partial_path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# =============================================================================================
# reader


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


@dataclass(frozen=True)
class _Frame:
    chunk: int
    start: int
    end: int
    format: str


_DECODE_BATCH_BYTES = 32 << 20
"""Chunks are decoded together until their data reaches this size (bounds the extra memory)."""
_FRAME_COLUMNS = 5  # step, chunk, start, end, format code


def decode_images(joined, starts, ends):
    """Decode ``foxglove.CompressedImage`` messages column-wise, without touching the image
    bytes: (wire columns, the ``data`` field, the formats as (code per message, -1 where
    absent; the distinct format strings)). A field of the wrong wire type, or a format that is
    not UTF-8, marks its message malformed."""
    image = wire.decode_columns(joined, starts, ends, _IMAGE_SCHEMA)
    codes, texts = np.full(len(image.ok), -1, dtype=np.int64), []
    format_field = image.get(_IMAGE_FORMAT)
    if format_field is not None:
        codes, payloads = wire.unique_payloads(joined, format_field)
        for code, raw in enumerate(payloads):
            try:
                texts.append(raw.decode("utf-8"))
            except UnicodeDecodeError:
                texts.append("")
                rows = np.flatnonzero((codes == code) & image.ok)
                image.ok[rows] = False
                image.problem[rows] = "image format is not UTF-8"
    return image, image.get(_IMAGE_DATA), (codes, texts)


def _frame_table(parts: list[np.ndarray]) -> np.ndarray:
    """The frame locations sorted by step, one row per step (the last frame of a step wins)."""
    table = np.concatenate(parts) if parts else np.zeros((0, _FRAME_COLUMNS), dtype=np.int64)
    table = table[np.argsort(table[:, 0], kind="stable")]
    if len(table) > 1:
        table = table[np.r_[table[1:, 0] != table[:-1, 0], True]]
    return table


class LogReader:
    """Reads a session log from a path or a binary stream.

    Steps, events, tracks and metadata are decoded on opening (images are not: frames are
    decoded on request, by step). A complete file must be undamaged; a damaged or incomplete
    one (a ``.partial`` left by a crash, a truncated or corrupted file) raises LogError saying
    what is wrong and what could still be read, unless ``allow_damaged`` (default: True for
    names ending in ``.partial``), in which case the readable chunks are used and a LogWarning
    says how much was read.
    """

    def __init__(
        self, source: str | os.PathLike | BinaryIO, *, allow_damaged: bool | None = None
    ) -> None:
        self._mmap: mmap.mmap | None = None
        self._file: BinaryIO | None = None
        if isinstance(source, (str, os.PathLike)):
            path = Path(source)
            self.name = str(path)
            if not path.is_file():
                raise LogError(f"{path}: no such log file")
            self._file = open(path, "rb")  # noqa: SIM115
            size = os.fstat(self._file.fileno()).st_size
            if size:
                self._mmap = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
                self._buf: Any = self._mmap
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
        if not records:
            self._raise_not_ours(sc)
        self.metadata: RunMetadata = RunMetadata.from_mcap(records[0].metadata, name)
        self._check_channels(sc.channels)
        problems: list[str] = []
        if sc.problem:
            problems.append(sc.problem)
        self._counts: dict[int, int] = {}
        self._events: list[DriveEvent] = []
        self._roads: list[RoadRecord] = []
        self._frame_parts: list[np.ndarray] = []
        self._formats: list[str] = [""]
        self._good_chunks: list[int] = []
        self._bad_chunks = 0
        step_parts: list[StepColumns] = []
        batch: list[tuple[int, bytes]] = []
        batch_bytes = 0
        for ref in sc.chunks:
            try:
                data = mcapio.read_chunk(self._buf, ref)
            except mcapio.ChunkCorrupt as exc:
                problems.append(f"chunk {ref.number} at byte {ref.offset} is corrupted: {exc}")
                self._bad_chunks += 1
                continue
            batch.append((ref.number, data))
            batch_bytes += len(data)
            if batch_bytes >= _DECODE_BATCH_BYTES:
                step_parts.append(self._decode_batch(batch, problems))
                batch, batch_bytes = [], 0
        if batch:
            step_parts.append(self._decode_batch(batch, problems))
        self._step_columns = StepColumns.concat(step_parts)
        self._step_records: list[StepRecord] | None = None
        self._frame_table = _frame_table(self._frame_parts)
        del self._frame_parts
        for att in sc.attachments:
            if not att.crc_ok:
                problems.append(f"attachment {att.name!r} at byte {att.offset} fails its CRC")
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

    def _decode_batch(self, batch: list[tuple[int, bytes]], problems: list[str]) -> StepColumns:
        """Decode the records, step records and frame locations of several chunks at once
        (numpy, column-wise: see ``mcapio.chunk_record_table`` and ``wire``). A chunk holding
        anything that does not decode is dropped whole and reported in ``problems``."""
        sc = self._scan
        bounds = np.cumsum([0] + [len(data) for _, data in batch])
        joined = b"".join(data for _, data in batch)
        recs = mcapio.chunk_record_table(joined, bounds)
        bad = dict(recs.bad)  # batch index of a chunk -> why it is dropped
        topic = self._topics(joined, recs, bad)
        is_msg = recs.opcode == mcapio.Opcode.MESSAGE

        def decode_each(what: str, parse, fn) -> list[tuple[int, Any]]:
            out = []
            for row in np.flatnonzero(topic == what).tolist():
                try:
                    out.append(
                        (int(recs.chunk[row]), fn(parse(joined[recs.start[row] : recs.end[row]])))
                    )
                except (DecodeError, ValueError, KeyError, IndexError) as exc:
                    bad.setdefault(
                        int(recs.chunk[row]), f"a {what} message does not decode ({exc})"
                    )
            return out

        events = decode_each(TOPIC_EVENT, pb.DriveEvent.FromString, event_from_proto)
        roads = decode_each(TOPIC_ROAD, SceneUpdate.FromString, road_from_proto)
        s_rows = np.flatnonzero(topic == TOPIC_STEP)
        step_wire = wire.decode_columns(
            joined, recs.start[s_rows], recs.end[s_rows], STEP_WIRE_SCHEMA
        )
        steps, s_ok, s_why = steps_from_wire(step_wire, joined)
        f_rows = np.flatnonzero(topic == TOPIC_CAMERA)
        image, data_field, formats = decode_images(joined, recs.start[f_rows], recs.end[f_rows])
        f_ok = image.ok
        for rows, ok, why, what in ((s_rows, s_ok, s_why, "step record"),
                                    (f_rows, f_ok, image.problem, "camera frame")):  # fmt: skip
            for r in np.flatnonzero(~ok).tolist():
                bad.setdefault(
                    int(recs.chunk[rows[r]]), f"a {what} does not decode ({why[r] or 'bad'})"
                )
        for i, (number, _) in enumerate(batch):
            if i in bad:
                ref = sc.chunks[number]
                problems.append(f"chunk {number} at byte {ref.offset} is corrupted: {bad[i]}")
                self._bad_chunks += 1
            else:
                self._good_chunks.append(number)
        bad_list = list(bad)
        good_msg = is_msg & ~np.isin(recs.chunk, bad_list) & (topic != "")
        for cid, count in zip(*np.unique(recs.channel[good_msg], return_counts=True), strict=True):
            self._counts[int(cid)] = self._counts.get(int(cid), 0) + int(count)
        self._events += [ev for i, ev in events if i not in bad]
        self._roads += [road for i, road in roads if i not in bad]
        if data_field is not None:
            numbers = np.array([number for number, _ in batch], dtype=np.int64)
            owner = recs.chunk[f_rows]
            good = data_field.present & f_ok & ~np.isin(owner, bad_list)
            self._frame_parts.append(
                self._frame_locations(recs.sequence[f_rows], numbers[owner], bounds[owner],
                                      data_field, formats)[good]
            )  # fmt: skip
        if not bad:
            return steps
        return steps.take(~np.isin(recs.chunk[s_rows], bad_list))

    def _topics(self, joined, recs: mcapio.ChunkRecords, bad: dict[int, str]) -> np.ndarray:
        """The topic of every record ('' for non-messages); channels and schemas defined inside
        chunks (other writers do this) are added first, in file order; a chunk with a message
        on an undefined channel is marked bad."""
        sc = self._scan
        for i, why in mcapio.add_definitions(joined, recs, sc.schemas, sc.channels).items():
            bad.setdefault(i, why)
        is_msg = recs.opcode == mcapio.Opcode.MESSAGE
        topic = np.full(len(recs.chunk), "", dtype=object)
        for cid in np.unique(recs.channel[is_msg]).tolist():
            rows = is_msg & (recs.channel == cid)
            channel = sc.channels.get(cid)
            if channel is None:
                for i in np.unique(recs.chunk[rows]).tolist():
                    bad.setdefault(i, f"message on undefined channel {cid}")
                continue
            self._check_channels({cid: channel})
            topic[rows] = channel.topic
        return topic

    def _frame_locations(self, seq, chunk, base, data_field, formats) -> np.ndarray:
        """Rows (step, chunk number, data start, data end, format code) of image messages;
        offsets made relative to their chunk's data (``base``)."""
        codes, texts = formats
        known = np.array([*(self._format_code(t) for t in texts), 0])
        fmt = known[codes]  # code -1 (no format field) -> the last entry, ""
        start = data_field.value.astype(np.int64) - base
        return np.stack([seq, chunk, start, data_field.end - base, fmt], axis=1)

    def _format_code(self, text: str) -> int:
        if text not in self._formats:
            self._formats.append(text)
        return self._formats.index(text)

    def _what_was_read(self) -> str:
        times = self._step_columns.values["sim_time"]
        r = self.report
        span = f" ({times[0]:.1f}-{times[-1]:.1f} s)" if len(times) else ""
        return (
            f"{len(times)} steps{span} in {r.chunks - r.chunks_bad} of {r.chunks} chunks "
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
        if sc.problem and (not library or library.startswith("rgdagger/") or TOPIC_STEP in topics):
            raise LogError(
                f"{self.name}: incomplete log ({sc.problem}), cut before its "
                f"'{METADATA_NAME}' metadata record was written: nothing to read"
            )
        if TOPIC_STEP in topics:
            raise LogError(
                f"{self.name}: has a {TOPIC_STEP} channel but no '{METADATA_NAME}' metadata "
                f"record, so it cannot be read as an rgdagger log"
            )
        raise LogError(
            f"{self.name}: not an rgdagger log (written by {library!r}): no '{METADATA_NAME}' "
            f"metadata record and no {TOPIC_STEP} channel "
            f"(channels: {', '.join(topics) if topics else 'none'})"
        )

    def _check_channels(self, channels: dict) -> None:
        schemas = self._scan.schemas
        for channel in channels.values():
            expected = TOPICS.get(channel.topic)
            if expected is None:
                continue
            version = channel.metadata.get(CHANNEL_SCHEMA_KEY)
            if version is not None:
                check_schema_version(version, f"{self.name}: channel {channel.topic}")
            schema = schemas.get(channel.schema_id)
            want = expected.DESCRIPTOR.full_name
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

    def events(self) -> list[DriveEvent]:
        """All events, in order."""
        return list(self._events)

    def tracks(self) -> list[RoadRecord]:
        """The tracks as logged on /map/road (edges and centreline), in order."""
        return list(self._roads)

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
        """Attachments by name."""
        return {
            a.name: Attachment(a.name, a.media_type, a.data, a.log_time, a.create_time)
            for a in self._scan.attachments
        }

    def novice_checkpoint(self) -> NoviceCheckpoint | None:
        """The novice that drove (None at iteration 0); its hash is checked against the
        metadata. ``.save(dir / "novice")`` writes files ``rgdagger.train`` loads."""
        atts = self.attachments()
        weights = atts.get(NoviceCheckpoint.WEIGHTS_ATTACHMENT)
        card = atts.get(NoviceCheckpoint.CARD_ATTACHMENT)
        if weights is None:
            if self.metadata.novice_sha256:
                raise LogError(
                    f"{self.name}: metadata names novice {self.metadata.novice_sha256[:12]} "
                    f"but the file has no {NoviceCheckpoint.WEIGHTS_ATTACHMENT} attachment"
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
        return self._frame_table[:, 0].tolist()

    def _chunk_data(self, number: int) -> bytes:
        data = self._cache.get(number)
        if data is None:
            if self._buf is None:
                raise LogError(f"{self.name}: the reader is closed")
            data = mcapio.read_chunk(self._buf, self._scan.chunks[number])
            self._cache[number] = data
            if len(self._cache) > 2:
                self._cache.popitem(last=False)
        else:
            self._cache.move_to_end(number)
        return data

    def _locate(self, step: int) -> _Frame:
        table = self._frame_table
        row = int(np.searchsorted(table[:, 0], step))
        if row == len(table) or table[row, 0] != step:
            raise LogError(f"{self.name}: no camera frame for step {step}")
        _, chunk, start, end, fmt = table[row].tolist()
        return _Frame(chunk, start, end, self._formats[fmt])

    def frame_bytes(self, step: int) -> memoryview:
        """The encoded frame of ``step`` as stored (JPEG/PNG), without a copy."""
        loc = self._locate(step)
        return memoryview(self._chunk_data(loc.chunk))[loc.start : loc.end]

    def frame_format(self, step: int) -> str:
        """'jpeg' or 'png'."""
        return self._locate(step).format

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

    # -- lifetime ------------------------------------------------------------------------------
    def raw_good_chunks(self) -> Iterator[tuple[mcapio.ChunkRef, bytes]]:
        """(chunk, decompressed data) of every chunk that read cleanly (for ``recover``)."""
        for number in self._good_chunks:
            ref = self._scan.chunks[number]
            yield ref, mcapio.read_chunk(self._buf, ref)

    @property
    def scan(self) -> mcapio.Scan:
        """The file's top-level structure (header, schemas, channels, metadata records)."""
        return self._scan

    def close(self) -> None:
        self._cache.clear()
        if self._mmap is not None:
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
    import polars as pl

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


def read_metadata(source: str | os.PathLike | BinaryIO) -> RunMetadata:
    """Just the metadata of a log (damage tolerated)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with LogReader(source, allow_damaged=True) as reader:
            return reader.metadata
