"""The channels of a session log, each declared once: what it carries and how it is coded.

A :class:`Channel` holds everything the code knows about one channel: its topic, its protobuf
message (whose FileDescriptorSet is the schema embedded in the file), when the writer writes a
message on it and how it encodes one, how the reader decodes its messages, and the reader
method that gives them. :data:`CHANNELS` drives:

- the writer (``log_writer.LogWriter``): schemas and channels registered in this order (so the
  channel ids are 1, 2, ...), a step's messages encoded by the step channels' encoders;
- the reader (``log_reader.LogReader``): the schema check of every channel, the decoding of
  each declared channel's messages (``LogReader.channel_data``), the message counts;
- ``info`` and ``recover`` through the reader: ``info`` lists the channels a file has with
  their counts; ``recover`` copies every channel a file defines, declared or not.

Adding a channel is one declaration here plus its record type (``records``). The file format
is versioned (``records.SCHEMA_VERSION``): a new channel is a minor bump, since readers skip
channels they do not declare and find a declared one missing from an older file empty.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal, Protocol

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError
from mcap_protobuf.schema import build_file_descriptor_set

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets import wire
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.records import (
    EVENT_NAMES,
    DriveEvent,
    StepRecord,
    event_to_proto_bytes,
    road_from_proto,
    road_to_proto_bytes,
    step_to_proto_bytes,
    yaw_quaternion,
)
from rgdagger.datasets.step_columns import STEP_WIRE_SCHEMA, StepColumns, steps_from_wire

TOPIC_CAMERA = "/camera/front"
TOPIC_STEP = "/drive/step"
TOPIC_EVENT = "/drive/event"
TOPIC_POSE = "/vehicle/pose"
TOPIC_ROAD = "/map/road"
CHANNEL_SCHEMA_KEY = "rgdagger.schema_version"
"""Channel metadata key holding the schema version (written on every channel)."""
CAMERA_FRAME_ID = "camera_front"
MAP_FRAME_ID = "map"

Per = Literal["step", "event", "track"]
Encoder = Callable[..., bytes | None]


class FrameChannelEncoder(Protocol):
    """The encoder of a channel declared ``frame_chunks``: it runs on the file side (record
    None), and offers the check the log writer makes at the call."""

    def __call__(self, rec: Any, frame: Any, t: int) -> bytes | None: ...

    def check(self, frame: Any) -> None: ...


# =============================================================================================
# reading: a channel's decoder


@dataclass(frozen=True)
class Messages:
    """One channel's messages in a batch of decompressed chunks laid end to end (``buf``)."""

    buf: bytes
    start: np.ndarray
    """Offset of each message's data in ``buf``."""
    end: np.ndarray
    sequence: np.ndarray
    """The MCAP sequence of each message."""
    chunk: np.ndarray
    """Number (in the file) of the chunk each message is in."""
    chunk_start: np.ndarray
    """Offset in ``buf`` of that chunk's data."""

    def __len__(self) -> int:
        return len(self.start)


class ChannelDecoder(Protocol):
    """Decodes one channel's messages for a reader (made once per file), a batch of chunks at
    a time: ``decode`` the batch, then ``keep`` the messages of the chunks that read cleanly
    (a chunk with any message that does not decode, on any channel, is dropped whole)."""

    def decode(self, msgs: Messages) -> tuple[np.ndarray, np.ndarray]:
        """(ok, problem) per message: whether it decodes, and why not ('' when it does)."""
        ...

    def keep(self, good: np.ndarray) -> None:
        """Keep the messages of the last batch where ``good``."""
        ...

    def result(self) -> Any:
        """All that was kept: what ``LogReader.channel_data`` gives."""
        ...


class RecordList:
    """Decodes messages one by one with ``parse`` (bytes -> record): a list of records, for
    channels with few messages (events, roads)."""

    def __init__(self, parse: Callable[[bytes], Any]) -> None:
        self._parse = parse
        self._pending: list[Any] = []
        self._kept: list[Any] = []

    def decode(self, msgs: Messages) -> tuple[np.ndarray, np.ndarray]:
        ok = np.ones(len(msgs), dtype=bool)
        problem = np.full(len(msgs), "", dtype=object)
        pending: list[Any] = []
        for i, (a, b) in enumerate(zip(msgs.start.tolist(), msgs.end.tolist(), strict=True)):
            try:
                pending.append(self._parse(msgs.buf[a:b]))
            except (DecodeError, ValueError, KeyError, IndexError) as exc:
                pending.append(None)
                ok[i], problem[i] = False, str(exc)
        self._pending = pending
        return ok, problem

    def keep(self, good: np.ndarray) -> None:
        self._kept += [r for r, g in zip(self._pending, good.tolist(), strict=True) if g]

    def result(self) -> list[Any]:
        return self._kept


class StepColumnsDecoder:
    """Decodes ``StepRecord`` messages column-wise (``wire``) into :class:`StepColumns`."""

    def __init__(self) -> None:
        self._pending = StepColumns.empty()
        self._parts: list[StepColumns] = []

    def decode(self, msgs: Messages) -> tuple[np.ndarray, np.ndarray]:
        cols = wire.decode_columns(msgs.buf, msgs.start, msgs.end, STEP_WIRE_SCHEMA)
        self._pending, ok, problem = steps_from_wire(cols, msgs.buf)
        return ok, problem

    def keep(self, good: np.ndarray) -> None:
        self._parts.append(self._pending if good.all() else self._pending.take(good))

    def result(self) -> StepColumns:
        return StepColumns.concat(self._parts)


_EVENT_FIELDS = pb.DriveEvent.DESCRIPTOR.fields_by_name
_EVENT_SCHEMA = wire.schema_of(pb.DriveEvent.DESCRIPTOR)


class EventColumnsDecoder:
    """Decodes ``DriveEvent`` messages column-wise (``wire``) into a list of records, as
    ``pb.DriveEvent.FromString`` and ``event_from_proto`` would (proto3 defaults, the enum and
    uint32 truncated to 32 bits, the last of a repeated field wins), and stricter where the
    column decoder is: a known field of another wire type marks the message malformed. A long
    drive has thousands of events; one protobuf parse and one call each was most of their
    cost."""

    def __init__(self) -> None:
        self._pending: dict[str, np.ndarray] = {}
        self._parts: list[dict[str, np.ndarray]] = []

    def decode(self, msgs: Messages) -> tuple[np.ndarray, np.ndarray]:
        cols = wire.decode_columns(msgs.buf, msgs.start, msgs.end, _EVENT_SCHEMA)
        ok, problem = cols.ok.copy(), cols.problem.copy()
        n = ok.size

        def raw(name: str) -> np.ndarray:
            col = cols.get(_EVENT_FIELDS[name].number)
            if col is None:
                return np.zeros(n, dtype=np.uint64)
            return np.where(col.present, col.value, np.uint64(0))

        kind = (raw("kind") & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32)
        known = np.isin(kind, list(EVENT_NAMES))
        for bad in np.unique(kind[~known & ok]).tolist():
            rows = np.flatnonzero((kind == bad) & ok)
            ok[rows], problem[rows] = False, f"unknown event kind code {bad}"
        names = np.array([EVENT_NAMES.get(c, "") for c in range(max(EVENT_NAMES) + 1)], object)
        detail = np.full(n, "", dtype=object)
        col = cols.get(_EVENT_FIELDS["detail"].number)
        if col is not None:
            codes, payloads = wire.unique_payloads(msgs.buf, col)
            texts = []
            for code, payload in enumerate(payloads):
                try:
                    texts.append(payload.decode("utf-8"))
                except UnicodeDecodeError:
                    rows = np.flatnonzero((codes == code) & ok)
                    ok[rows], problem[rows] = False, "field detail is not UTF-8"
                    texts.append("")
            detail = np.array([*texts, ""], dtype=object)[codes]
        self._pending = {
            "kind": names[np.where(known, kind, 0)],
            "sim_time": raw("sim_time").view(np.float64),
            "track_index": (raw("track_index") & np.uint64(0xFFFFFFFF)).astype(np.int64),
            "step": raw("step"),
            "detail": detail,
        }
        return ok, problem

    def keep(self, good: np.ndarray) -> None:
        self._parts.append({k: v[good] for k, v in self._pending.items()})

    def result(self) -> list[DriveEvent]:
        out: list[DriveEvent] = []
        for part in self._parts:
            out += map(DriveEvent, part["kind"].tolist(), part["sim_time"].tolist(),
                       part["track_index"].tolist(), part["step"].tolist(),
                       part["detail"].tolist())  # fmt: skip
        return out


_IMAGE_DATA = CompressedImage.DESCRIPTOR.fields_by_name["data"].number
_IMAGE_FORMAT = CompressedImage.DESCRIPTOR.fields_by_name["format"].number
_IMAGE_SCHEMA = wire.schema_of(CompressedImage.DESCRIPTOR)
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


@dataclass(frozen=True)
class FrameIndex:
    """Where each step's camera frame lies, without the frames: one row per step with a frame,
    sorted by step (the last frame of a step wins): (step, chunk number, start, end, format
    code), the offsets into the chunk's decompressed data, the code into ``formats``."""

    table: np.ndarray
    formats: list[str]

    def steps(self) -> list[int]:
        return self.table[:, 0].tolist()

    def locate(self, step: int) -> tuple[int, int, int, str] | None:
        """(chunk number, start, end, format) of the frame of ``step``; None without one."""
        table = self.table
        row = int(np.searchsorted(table[:, 0], step))
        if row == len(table) or table[row, 0] != step:
            return None
        _, chunk, start, end, fmt = table[row].tolist()
        return chunk, start, end, self.formats[fmt]


class FrameIndexDecoder:
    """Decodes ``CompressedImage`` messages column-wise into a :class:`FrameIndex` (the image
    bytes stay where they are; frames are decoded on request, by step)."""

    def __init__(self) -> None:
        self._formats = [""]
        self._parts: list[np.ndarray] = []
        self._pending: tuple | None = None

    def decode(self, msgs: Messages) -> tuple[np.ndarray, np.ndarray]:
        image, data_field, formats = decode_images(msgs.buf, msgs.start, msgs.end)
        self._pending = (msgs, image.ok, data_field, formats)
        return image.ok, image.problem

    def keep(self, good: np.ndarray) -> None:
        assert self._pending is not None
        msgs, ok, data_field, (codes, texts) = self._pending
        if data_field is None:
            return
        known = np.array([*(self._format_code(t) for t in texts), 0])
        fmt = known[codes]  # code -1 (no format field) -> the last entry, ""
        base = msgs.chunk_start
        start = data_field.value.astype(np.int64) - base
        rows = np.stack([msgs.sequence, msgs.chunk, start, data_field.end - base, fmt], axis=1)
        self._parts.append(rows[data_field.present & ok & good])

    def _format_code(self, text: str) -> int:
        if text not in self._formats:
            self._formats.append(text)
        return self._formats.index(text)

    def result(self) -> FrameIndex:
        parts = self._parts
        table = np.concatenate(parts) if parts else np.zeros((0, _FRAME_COLUMNS), dtype=np.int64)
        # by step, then chunk: of a step logged twice the copy later in the file is kept
        table = table[np.lexsort((table[:, 1], table[:, 0]))]
        if len(table) > 1:
            table = table[np.r_[table[1:, 0] != table[:-1, 0], True]]
        return FrameIndex(table, self._formats)


# =============================================================================================
# writing: the per-step encoders that keep a message to refill


class _FrameMessages:
    """The camera channel's encoder: the step's frame (an RGB uint8 array, or bytes already
    encoded in ``cfg.image_format``) as a ``foxglove.CompressedImage``; no message without a
    frame. The frame is encoded at once: the caller may reuse its buffer."""

    def __init__(self, cfg: LogConfig) -> None:
        self._encoder = FrameEncoder(cfg.image_format, cfg.jpeg_quality, cfg.png_compression)
        self._msg = CompressedImage(frame_id=CAMERA_FRAME_ID, format=cfg.image_format)

    def check(self, frame: np.ndarray | bytes | None) -> None:
        """ValueError unless ``frame`` is what this encoder takes (cheap: nothing is encoded);
        the log writer checks at the call what the file side encodes later."""
        if isinstance(frame, np.ndarray):
            self._encoder.check_pixels(frame)
        elif frame is not None:
            self._encoder.check_format(frame)

    def __call__(
        self, rec: StepRecord | None, frame: np.ndarray | bytes | None, t: int
    ) -> bytes | None:
        if frame is None:
            return None
        if isinstance(frame, np.ndarray):
            data = self._encoder.encode(frame)
        else:
            data = self._encoder.check_encoded(frame)
        msg = self._msg
        msg.timestamp.seconds, msg.timestamp.nanos = divmod(t, 1_000_000_000)
        msg.data = data
        return msg.SerializeToString()


class _PoseMessages:
    """The pose channel's encoder: the car's position and heading in the map frame."""

    def __init__(self, cfg: LogConfig) -> None:
        self._msg = PoseInFrame(frame_id=MAP_FRAME_ID)

    def __call__(self, rec: StepRecord, frame: Any, t: int) -> bytes:
        msg = self._msg
        msg.timestamp.seconds, msg.timestamp.nanos = divmod(t, 1_000_000_000)
        p = msg.pose
        p.position.x = rec.x
        p.position.y = rec.y
        p.orientation.z, p.orientation.w = yaw_quaternion(rec.yaw)
        return msg.SerializeToString()


def _step_messages(cfg: LogConfig) -> Encoder:
    return lambda rec, frame, t: step_to_proto_bytes(rec)


def _event_messages(cfg: LogConfig) -> Encoder:
    return event_to_proto_bytes


def _road_messages(cfg: LogConfig) -> Encoder:
    return road_to_proto_bytes


# =============================================================================================
# the declarations


@dataclass(frozen=True)
class Channel:
    """One channel of the log."""

    topic: str
    message: Any
    """The protobuf message class: the schema's name, and its FileDescriptorSet in the file."""
    per: Per
    """When the writer writes one, and what its MCAP sequence counts: ``step`` (one with every
    step, or none; sequence = the step), ``event`` (sequence = the event's number in the file),
    ``track`` (one when a track begins; sequence = the track index)."""
    encoder: Callable[[LogConfig], Encoder]
    """Makes the writer's encoder (once per file). It is called, per step, with (record,
    frame, log_time ns) and returns the message bytes or None for no message; per event with
    the DriveEvent; per track with (track, track index, log_time ns). It may raise ValueError
    for bad input: the writer encodes before it writes, so nothing of that call is written."""
    decoder: Callable[[], ChannelDecoder] | None = None
    """Makes the reader's decoder (once per file); None: the reader only counts the messages."""
    accessor: str = ""
    """The LogReader method that gives what was decoded (``channel_data(topic)`` for any)."""
    noun: str = ""
    """What a reader's error calls one message ("a NOUN does not decode"); default
    ``TOPIC message``."""
    frame_chunks: bool = False
    """Its messages go into chunks of their own, uncompressed (schema 1.1: the camera), which
    a reader that wants no frames skips without reading them. Its encoder is a
    ``FrameChannelEncoder``: the file side (``log_file``) encodes, the writer checks."""

    @property
    def what(self) -> str:
        return self.noun or f"{self.topic} message"

    @property
    def schema_name(self) -> str:
        return self.message.DESCRIPTOR.full_name

    def schema_data(self) -> bytes:
        """The serialized FileDescriptorSet embedded as the channel's schema."""
        return _descriptor_set(self.message)


@cache
def _descriptor_set(message: Any) -> bytes:
    return build_file_descriptor_set(message).SerializeToString()


def _road(data: bytes):
    return road_from_proto(SceneUpdate.FromString(data))


CAMERA = Channel(
    TOPIC_CAMERA, CompressedImage, per="step", encoder=_FrameMessages,
    decoder=FrameIndexDecoder, accessor="frame", noun="camera frame", frame_chunks=True,
)  # fmt: skip
"""The camera frame (JPEG or PNG) of every step that has one."""
STEPS = Channel(
    TOPIC_STEP, pb.StepRecord, per="step", encoder=_step_messages,
    decoder=StepColumnsDecoder, accessor="steps", noun="step record",
)  # fmt: skip
"""The step record of every step."""
EVENTS = Channel(
    TOPIC_EVENT, pb.DriveEvent, per="event", encoder=_event_messages,
    decoder=EventColumnsDecoder, accessor="events",
)  # fmt: skip
"""Track start/end, fall, reset, takeover, handback."""
POSE = Channel(TOPIC_POSE, PoseInFrame, per="step", encoder=_PoseMessages)
"""The car's pose in frame ``map`` at every step, for viewers (the step record has x, y, yaw,
so the reader does not decode it)."""
ROAD = Channel(
    TOPIC_ROAD, SceneUpdate, per="track", encoder=_road_messages,
    decoder=lambda: RecordList(_road), accessor="tracks",
)  # fmt: skip
"""The road's edges and centreline, once per track."""

CHANNELS: tuple[Channel, ...] = (CAMERA, STEPS, EVENTS, POSE, ROAD)
"""Every channel, in channel-id order (the order the writer registers them)."""
TOPICS: dict[str, Any] = {c.topic: c.message for c in CHANNELS}
"""Topic -> protobuf message class, in channel-id order."""


def step_write_order(channels: tuple[Channel, ...]) -> list[Channel]:
    """The per-step channels in the order a step's messages are written: the step record
    first (a step is its record; the rest belong to it), then the others in channel order."""
    per_step = [c for c in channels if c.per == "step"]
    return sorted(per_step, key=lambda c: c.topic != STEPS.topic)
