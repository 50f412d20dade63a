"""The file side of a session log: what goes into the ``.partial`` and when a chunk is written.

``LogWriter`` (the caller's side) checks every call, keeps the clock and derives the events;
it hands a ``LogFile`` only what is to be written, in file order: a call's messages with its
log time (``messages``), or a step's (``step``). The file side encodes the camera frames
(the channels declared ``frame_chunks``; the frame was checked by the caller), decides when a
chunk is written, keeps the steps' ``/drive/step`` bytes for the step table and writes the
summary on ``close``. Nothing here knows tracks or controllers, so the same object runs in
the caller's process (``log.writer = "inline"``) or in a writer process of its own
(``"process"``, :mod:`rgdagger.datasets.log_process`), and both write the same bytes.

The chunk rules, by construction: a chunk holds less than ``chunk_seconds`` of sim time (or
``chunk_max_mib``) and closes only between calls, so a step never straddles two chunks; and it
is written as soon as one more step would leave more than ``chunk_seconds`` of driving
unwritten, so a killed writer loses at most that much (the open chunk's steps and the step in
flight; at dt 0.2 s and 1 s: 4 + 1 steps).
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import BinaryIO, NamedTuple

import numpy as np

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets import log_channels, wire
from rgdagger.datasets.log_channels import CAMERA, CHANNEL_SCHEMA_KEY, EVENTS, Encoder
from rgdagger.datasets.mcap_writer import FRAMES, McapFileWriter
from rgdagger.datasets.records import METADATA_NAME, NoviceCheckpoint
from rgdagger.datasets.step_columns import STEP_WIRE_SCHEMA, StepColumns, steps_from_wire
from rgdagger.datasets.step_table import (
    STEP_TABLE_ATTACHMENT,
    STEP_TABLE_MEDIA_TYPE,
    encode_step_table,
)

_CHUNK_SLACK_NS = 1_000  # tolerance for sim clocks accumulated in floating point

Frame = np.ndarray | bytes | memoryview | None
"""A step's camera frame as the file side takes it: RGB pixels, bytes already encoded, none."""


def ns(seconds: float) -> int:
    """Seconds as integer nanoseconds (MCAP's log and publish times)."""
    return round(seconds * 1e9)


def channel_ids() -> dict[str, int]:
    """Topic -> channel id: every declared channel in declaration order, from 1 (the order a
    ``LogFile`` registers them, so the caller's side knows the ids without asking)."""
    return {c.topic: i for i, c in enumerate(log_channels.CHANNELS, start=1)}


class StepWrite(NamedTuple):
    """What one step hands the file side: its log and publish times (ns), its step number
    (the messages' sequence), its step-chunk messages as (channel id, bytes), its record's
    first, its frame, and the events it raised as (sequence, bytes)."""

    t: int
    step: int
    pub: int
    items: list[tuple[int, bytes]]
    frame: Frame
    events: list[tuple[int, bytes]]


def frame_channels(frame_chunks: bool) -> list[log_channels.Channel]:
    """The step channels whose messages the file side encodes: those with chunks of their own
    (schema 1.1 on); none in the 1.0 layout, where every step message is the caller's."""
    return [c for c in log_channels.CHANNELS if c.per == "step" and c.frame_chunks and frame_chunks]


@dataclass(frozen=True)
class LogSpec:
    """Everything a ``LogFile`` needs to start a file: plain data, so it can be sent to a
    writer process as JSON (the novice's bytes beside it)."""

    library: str
    version: str
    """The log schema version, in every channel's metadata."""
    metadata: dict[str, str]
    """The ``rgdagger`` metadata record (``RunMetadata.to_mcap()``)."""
    cfg: LogConfig
    dt_ns: int
    """The drive's control period: the crash-loss rule counts the step in flight."""
    created_ns: int
    """The attachments' create time (the metadata's ``created_unix``)."""
    frame_chunks: bool = True
    step_table: bool = True


class LogFile:
    """Writes one log's records to an open binary file ``fh`` (the caller's ``.partial``).

    Every method takes what a ``LogWriter`` call writes and raises ``OSError`` as the file
    gives it; ``step`` raises ValueError for a frame it cannot encode (the caller checks
    first, with the encoder's own check), before anything of the step is written. After an
    ``OSError`` the file is ``broken``: ``abort`` keeps what is on disk without writing more.
    """

    def __init__(self, fh: BinaryIO, spec: LogSpec, novice: NoviceCheckpoint | None) -> None:
        cfg = spec.cfg
        self._fh = fh
        self.broken = False
        self._step_table = spec.step_table and spec.frame_chunks  # 1.0 files have none
        channels = log_channels.CHANNELS
        ids = channel_ids()
        self._chunk_ns = max(ns(cfg.chunk_seconds) - _CHUNK_SLACK_NS, 1)
        self._loss_ns = 2 * spec.dt_ns  # the last buffered step and the one in flight
        self._loss_limit_ns = ns(cfg.chunk_seconds) + _CHUNK_SLACK_NS
        self._chunk_max_bytes = int(cfg.chunk_max_mib * 2**20)
        # the frame channels' encoders (schema 1.1: the camera, in chunks of its own) run here;
        # in the 1.0 layout the caller's side encodes the frame with the step's other messages
        self._frame_encoders: list[tuple[int, Encoder]] = [
            (ids[c.topic], c.encoder(cfg)) for c in frame_channels(spec.frame_chunks)
        ]
        self._event_id = ids[EVENTS.topic]
        self._camera_id = ids[CAMERA.topic]
        self._step_bytes = bytearray()
        self._step_ends: list[int] = []
        self._frame_steps: list[int] = []
        self._mcap = McapFileWriter(
            fh, library=spec.library, zstd_level=cfg.zstd_level, fsync=cfg.fsync,
            data_crc=self._step_table,  # 1.2 with its table; older layouts byte for byte
        )  # fmt: skip
        for channel in channels:
            schema_id = self._mcap.add_schema(
                channel.schema_name, "protobuf", channel.schema_data()
            )
            cid = self._mcap.add_channel(
                channel.topic, "protobuf", schema_id, {CHANNEL_SCHEMA_KEY: spec.version}
            )
            assert cid == ids[channel.topic]  # channel_ids() is the caller's copy
        self._mcap.add_metadata(METADATA_NAME, spec.metadata)
        if novice is not None:
            self._mcap.add_attachment(
                NoviceCheckpoint.WEIGHTS_ATTACHMENT, "application/octet-stream",
                novice.weights, create_time=spec.created_ns,
            )  # fmt: skip
            self._mcap.add_attachment(
                NoviceCheckpoint.CARD_ATTACHMENT, "application/json", novice.card,
                create_time=spec.created_ns,
            )  # fmt: skip
        self._mcap.flush()

    # -- what a call writes ----------------------------------------------------------------
    def _tick(self, t: int) -> None:
        """Before the messages of a call at ``t``: write the chunk when it is due."""
        mcap = self._mcap
        start = mcap.chunk_start_time
        if start is not None and (
            t - start >= self._chunk_ns or mcap.chunk_bytes >= self._chunk_max_bytes
        ):
            self._flush()

    def _flush(self) -> None:
        try:
            self._mcap.flush_chunk()
        except OSError:
            self.broken = True
            raise

    def messages(self, t: int, pub: int, messages: list[tuple[int, int, bytes]]) -> None:
        """A call's messages at log time ``t``: (channel id, sequence, bytes) each (a track's
        road and its track_start event, a track_end, an event given)."""
        self._tick(t)
        for cid, seq, data in messages:
            self._mcap.add_message(cid, seq, t, pub, data)

    def step(self, write: StepWrite) -> None:
        """One step: its step-chunk messages (its record first), its frame (encoded here),
        the events it raised."""
        t, step, pub, items, frame, events = write
        frames = [
            (cid, data) for cid, encode in self._frame_encoders
            if (data := encode(None, frame, t)) is not None
        ]  # fmt: skip
        self._tick(t)
        mcap = self._mcap
        mcap.add_messages(step, t, pub, items)
        if frames:
            mcap.add_messages(step, t, pub, frames, FRAMES)
        event_id = self._event_id
        for seq, data in events:
            mcap.add_message(event_id, seq, t, pub, data)
        # the crash-loss bound: a kill now loses the open chunk's steps and the step in flight,
        # (t - start) + 2 dt of driving; write the chunk now if the next step would take that
        # past chunk_seconds (not when that step comes: 1.2 s were lost)
        start = mcap.chunk_start_time
        if start is not None and t - start + self._loss_ns > self._loss_limit_ns:
            self._flush()
        if self._step_table:
            self._step_bytes += items[0][1]  # the step record is written first
            self._step_ends.append(len(self._step_bytes))
            if any(cid == self._camera_id for cid, _ in frames):
                self._frame_steps.append(step)

    # -- closing ---------------------------------------------------------------------------
    def close(self, create_ns: int) -> None:
        """The step table (schema 1.2), the summary and footer; fsync and close the file."""
        if self._step_table:
            self._mcap.add_attachment(
                STEP_TABLE_ATTACHMENT, STEP_TABLE_MEDIA_TYPE, self._table_bytes(),
                create_time=create_ns,
            )  # fmt: skip
        self._mcap.finish()
        with contextlib.suppress(OSError):
            os.fsync(self._fh.fileno())
        self._fh.close()

    def _table_bytes(self) -> bytes:
        """The step table of the steps written: their /drive/step bytes decoded as a reader
        decodes them (``steps_from_wire``), so the table holds what the chunks hold."""
        frames = np.array(self._frame_steps, dtype=np.int64)
        if not self._step_ends:
            return encode_step_table(StepColumns.empty(), frames)
        buf = bytes(self._step_bytes)
        ends = np.array(self._step_ends, dtype=np.int64)
        starts = np.concatenate(([0], ends[:-1])).astype(np.int64)
        columns, ok, problem = steps_from_wire(
            wire.decode_columns(buf, starts, ends, STEP_WIRE_SCHEMA), buf
        )
        if not ok.all():  # the writer's own encoding: a bug, not bad input
            raise RuntimeError(f"a step written does not decode ({problem[~ok][0]})")
        return encode_step_table(columns, frames)

    def abort(self) -> None:
        """Stop without finishing: the open chunk is written (unless a write failed: the disk
        is full, keep what is there) and the file closed; it reads as a cut-short log."""
        try:
            if not self.broken:
                self._mcap.flush_chunk()
        except OSError:
            pass  # the error that stopped the drive is the one to report
        finally:
            with contextlib.suppress(OSError):
                self._fh.close()
