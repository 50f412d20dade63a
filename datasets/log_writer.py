"""The session log's writer: one drive, step by step, into ``NAME.partial``, renamed on close.

What goes on which channel is declared in ``log_channels`` (every declared channel is
registered; each step's messages are encoded with the step channels' encoders); the writer
checks every call, keeps the clock and derives the events (track start/end, fall, takeover,
handback), and hands what is to be written to the file side (``log_file``: the metadata
record, the novice's attachments, the camera frames' encoding, the chunks and their crash-loss
rule, the step table, the summary). ``log_time`` is the simulation clock in ns,
``publish_time`` the wall clock.

Schema 1.1: the camera frames go into chunks of their own, uncompressed, written just before
the step chunk of the same steps in the same ``write`` (``mcap_writer``); ``frame_chunks=False``
writes the 1.0 layout (frames inside the step chunks), which every reader still reads.

Schema 1.2: ``close`` adds the step table (``step_table``): the steps' ``/drive/step`` bytes,
kept as they were written, decoded by the reader's column decoder into one attachment, so the
index reads one record where it decoded every step chunk; ``step_table=False`` writes 1.1.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import BinaryIO, cast

import numpy as np

from rgdagger import __version__
from rgdagger.atomic import as_output_error, output_problem
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets import log_channels
from rgdagger.datasets.control import switch_between
from rgdagger.datasets.log_channels import EVENTS, STEPS, FrameChannelEncoder, step_write_order
from rgdagger.datasets.log_file import (
    LogFile,
    LogSpec,
    StepWrite,
    channel_ids,
    frame_channels,
    ns,
)
from rgdagger.datasets.log_process import ProcessLogFile
from rgdagger.datasets.records import (
    CONTROLLER_CODES,
    FIRST_LAYOUT_VERSION,
    FRAME_CHUNKS_VERSION,
    SCHEMA_VERSION,
    DriveEvent,
    NoviceCheckpoint,
    RunMetadata,
    StepRecord,
)
from rgdagger.datasets.track import Track
from rgdagger.errors import OutputError

AUTOMATIC_EVENTS = frozenset({"track_start", "track_end", "fall", "takeover", "handback"})
"""Events the writer derives itself (from begin_track/end_track and the step records)."""


def partial_path(path: Path) -> Path:
    """``NAME.partial``: where a log (or a replay) is written until it is complete."""
    return path.with_name(path.name + ".partial")


class LogWriter:
    """Writes one drive to ``path`` (via ``path.partial``, renamed on ``close``).

    Usage: ``begin_track(track, index, sim_time)``, then ``write_step(record, frame)`` for every
    control step, ``end_track()``; ``write_event`` for resets; ``close()`` (or a ``with``
    block; an exception in the block calls ``abort``, which keeps the ``.partial``). The writer
    emits track_start/track_end, fall (from ``record.fall``) and takeover/handback (from
    controller changes inside a track) itself.

    Input is checked at the call (ValueError, and nothing is written). ``clock`` (wall clock,
    s) is injectable: with a fixed clock the same records give the same bytes. ``on_event``
    is called with every event written, derived or given (a live view shows them).
    ``frame_chunks=False`` writes the schema-1.0 layout (frames in the zstd step chunks) and
    ``step_table=False`` the 1.1 layout (no step table), for tests of older files. What is
    written goes to a ``LogFile`` (``log_file``): in this process, or with ``cfg.writer =
    "process"`` in a writer process of its own (``log_process``); the bytes are the same.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: RunMetadata,
        cfg: LogConfig | None = None,
        *,
        novice: NoviceCheckpoint | str | os.PathLike | None = None,
        clock: Callable[[], float] = time.time,
        on_event: Callable[[DriveEvent], None] | None = None,
        frame_chunks: bool = True,
        step_table: bool = True,
    ) -> None:
        self.cfg = cfg or LogConfig()
        with_table = step_table and frame_chunks  # 1.0 files have none
        version = (SCHEMA_VERSION if with_table else FRAME_CHUNKS_VERSION) if frame_chunks \
            else FIRST_LAYOUT_VERSION  # fmt: skip
        self._on_event = on_event
        self.path = Path(path)
        self.partial_path = partial_path(self.path)
        self._clock = clock
        if novice is None or isinstance(novice, NoviceCheckpoint):
            ckpt = novice
        else:
            ckpt = NoviceCheckpoint.from_path(Path(novice))
        sha = ckpt.sha256 if ckpt is not None else ""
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
            schema_version=version,
            created_unix=created,
        )
        channels = log_channels.CHANNELS
        # encoders first: a bad config (e.g. an unknown image format) opens no file
        encoders = {c.topic: c.encoder(self.cfg) for c in channels}
        self._channel = channel_ids()  # topic -> channel id
        on_file_side = {c.topic for c in frame_channels(frame_chunks)}
        # a step's messages this side encodes (its record first, by step_write_order); the
        # frame channels' (schema 1.1: the camera) are checked here and encoded by the file
        self._step_encoders = [(self._channel[c.topic], encoders[c.topic])
                               for c in step_write_order(channels)
                               if c.topic not in on_file_side]  # fmt: skip
        self._frame_checks = [cast(FrameChannelEncoder, encoders[t]).check for t in on_file_side]
        self._frames_to_file = bool(on_file_side)
        self._track_encoders = [(self._channel[c.topic], encoders[c.topic])
                                for c in channels if c.per == "track"]  # fmt: skip
        self._event_id = self._channel[EVENTS.topic]
        # an event always encodes (only a step's optional channels may have nothing to write)
        self._encode_event = cast(Callable[[DriveEvent], bytes], encoders[EVENTS.topic])
        assert self._step_encoders[0][0] == self._channel[STEPS.topic]  # step_write_order
        spec = LogSpec(
            library=f"rgdagger/{__version__}", version=version, metadata=self.metadata.to_mcap(),
            cfg=self.cfg, dt_ns=ns(metadata.dt), created_ns=ns(created),
            frame_chunks=frame_chunks, step_table=step_table,
        )  # fmt: skip
        try:
            self.partial_path.parent.mkdir(parents=True, exist_ok=True)
            fh: BinaryIO = open(self.partial_path, "wb")  # noqa: SIM115
        except OSError as exc:
            raise as_output_error(exc, self.partial_path) from exc
        try:
            if self.cfg.writer == "process":
                self._file: LogFile | ProcessLogFile = ProcessLogFile(fh, spec, ckpt)
            else:
                self._file = LogFile(fh, spec, ckpt)
        except BaseException as exc:
            with contextlib.suppress(OSError):
                fh.close()
            self.partial_path.unlink(missing_ok=True)  # nothing driven yet: nothing to keep
            if isinstance(exc, OSError):
                raise as_output_error(exc, self.partial_path) from exc
            raise
        self._last_ns = 0
        self._next_step = 0
        self._tracks_begun = 0
        self._track: Track | None = None
        self._track_index = -1
        self._track_steps = 0
        self._prev_control: tuple[bool, int, int] | None = None  # expert, track, step
        self._last_sim_time = 0.0
        self._events = 0
        self._closed = False

    # -- state ---------------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: the log writer is closed")

    def _check_time(self, sim_time: float, what: str) -> int:
        """log_time (ns) of ``sim_time``; ValueError if it would go backwards."""
        t = ns(sim_time)
        if t < self._last_ns:
            raise ValueError(
                f"{what}: sim_time {sim_time!r} s is before the previous message "
                f"({self._last_ns / 1e9!r} s); log_time must not go backwards"
            )
        return t

    def _publish_ns(self) -> int:
        return int(self._clock() * 1e9)

    def _write(self, write: Callable[..., None], *args) -> None:
        """Hand a call's messages to the file side; a failed write is reported as such."""
        try:
            write(*args)
        except OSError as exc:
            raise self._write_failed(exc) from exc

    def _write_failed(self, exc: OSError) -> OSError:
        """The error of a failed write: an OutputError that names the ``.partial`` and says
        that the steps already in it are kept (it is data) and how to make it whole."""
        problem = output_problem(exc, self.partial_path, whole=False)
        if problem is None:
            return exc
        return OutputError(
            f"{problem}; the steps written before it are kept in {self.partial_path}: make "
            f"room, then `rgdagger-datasets recover {self.partial_path}`"
        )

    def _new_event(self, kind: str, step: int, detail: str, sim_time: float) -> DriveEvent:
        return DriveEvent(kind, sim_time, self._track_index, step, detail)  # type: ignore[arg-type]  # str kind

    def _encoded(self, events: list[DriveEvent]) -> list[tuple[int, bytes]]:
        """(sequence, bytes) of the next events, not yet counted (see ``_written``)."""
        return [(self._events + i, self._encode_event(ev)) for i, ev in enumerate(events)]

    def _written(self, events: list[DriveEvent]) -> None:
        """Count events handed to the file side and tell ``on_event``."""
        self._events += len(events)
        if self._on_event is not None:
            for ev in events:
                self._on_event(ev)

    def _hand_over(
        self, t: int, pub: int, events: list[DriveEvent],
        messages: list[tuple[int, int, bytes]] | None = None,
    ) -> None:  # fmt: skip
        """A call that is not a step: its ``messages`` (channel id, sequence, bytes), then its
        events, to the file side at log time ``t``; the events count once handed over."""
        encoded = [(self._event_id, seq, data) for seq, data in self._encoded(events)]
        self._write(self._file.messages, t, pub, (messages or []) + encoded)
        self._written(events)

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
        messages = [(cid, encode(track, track_index, t)) for cid, encode in self._track_encoders]
        if self._track is not None:
            self.end_track(sim_time)
        pub = self._publish_ns()
        self._track = track
        self._track_index = track_index
        self._tracks_begun += 1
        self._track_steps = 0
        self._last_sim_time = sim_time
        self._last_ns = t
        # (a per-track channel may have nothing for this track)
        writes = [(cid, track_index, data) for cid, data in messages if data is not None]
        start = self._new_event("track_start", self._next_step, track.track_id, sim_time)
        self._hand_over(t, pub, [start], writes)

    def end_track(self, sim_time: float | None = None) -> None:
        """End the open track (track_end event at ``sim_time``, default its last step's)."""
        self._check_open()
        if self._track is None:
            raise ValueError("end_track: no track is open")
        when = self._last_sim_time if sim_time is None else sim_time
        t = self._check_time(when, f"track {self._track.track_id} end")
        last = max(self._next_step - 1, 0)
        self._last_ns = t
        pub = self._publish_ns()
        end = self._new_event("track_end", last, f"{self._track_steps} steps", when)
        self._track = None
        self._hand_over(t, pub, [end])

    def write_event(self, event: DriveEvent) -> None:
        """Write an event the writer cannot derive (e.g. 'reset'); the automatic kinds
        (track_start/track_end/fall/takeover/handback) are rejected to avoid duplicates."""
        self._check_open()
        if event.kind in AUTOMATIC_EVENTS:
            raise ValueError(
                f"write_event: {event.kind!r} events are written automatically by LogWriter"
            )
        t = self._check_time(event.sim_time, f"event {event.kind}")
        self._last_ns = t
        self._hand_over(t, self._publish_ns(), [event])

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
        items = [
            (cid, data) for cid, encode in self._step_encoders
            if (data := encode(rec, frame, t)) is not None
        ]  # fmt: skip
        for check in self._frame_checks:
            check(frame)
        pub = int(self._clock() * 1e9)
        events = []
        expert = rec.controller == "expert"
        prev = self._prev_control
        if prev is not None and expert != prev[0]:  # a change of controller: is it a switch?
            kind = switch_between(prev, (expert, rec.track_index, step))
            if kind is not None:
                events.append(self._new_event(kind, step, "", rec.sim_time))
        if rec.fall:
            detail = f"boundary_distance={rec.boundary_distance:.3f}"
            events.append(self._new_event("fall", step, detail, rec.sim_time))
        to_file = frame if self._frames_to_file else None  # 1.0: encoded among the items
        self._write(self._file.step, StepWrite(t, step, pub, items, to_file, self._encoded(events)))
        # everything above only checks, prepares and writes (the file side refuses a frame it
        # cannot encode before it writes): a refused step leaves no trace
        self._last_ns = t
        self._prev_control = (expert, rec.track_index, step)
        self._track_steps += 1
        self._next_step = step + 1
        self._last_sim_time = rec.sim_time
        self._written(events)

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
        """End the open track, write the step table, index and summary, rename to the final
        name."""
        if self._closed:
            return self.path
        if self._track is not None:
            self.end_track()
        self._write(self._file.close, self._publish_ns())
        self._closed = True
        try:
            os.replace(self.partial_path, self.path)
        except OSError as exc:
            raise self._write_failed(exc) from exc
        return self.path

    def abort(self) -> Path:
        """Stop without finishing: what was written stays in ``NAME.partial`` (readable,
        recoverable), as after a crash. Returns the partial path."""
        if self._closed:
            return self.partial_path
        self._closed = True
        self._file.abort()
        return self.partial_path

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
