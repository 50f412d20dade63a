"""Replay session logs (MCAP) into Rerun: an .rrd file, a spawned viewer or a served one.

A log's entities, timelines and blueprint are those of ``rgdagger.view`` (the entity tree is in
``rgdagger.view.sender``'s docstring): this module reads a log batch by batch and feeds the one
producer, :class:`~rgdagger.view.sender.EntitySender`, which the live view of a drive
(``--rerun``) feeds step by step. Frames are read from the log batch by batch, so memory does
not grow with the log.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import numpy as np
import polars as pl
import rerun as rr

from rgdagger.atomic import as_output_error
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.log_writer import partial_path
from rgdagger.errors import LogError
from rgdagger.view.entities import (
    log_stem,
    media_type,
    replay_blueprint,
    session_root,
)
from rgdagger.view.sender import STEP_COLUMNS, At, EntitySender, open_recording
from rgdagger.view.viewer import spawn_viewer

# =============================================================================================
# replay of one log


@dataclass(frozen=True)
class ReplayStats:
    """What one log's replay sent."""

    source: str
    root: str
    steps: int
    frames: int
    events: int
    tracks: int
    complete: bool
    """False when the log was damaged or incomplete (what was readable was replayed)."""
    seconds: float
    output: str | None = None
    """The .rrd written (None when only streamed to a viewer)."""

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else math.inf

    def summary(self) -> str:
        state = "" if self.complete else " (damaged: replayed what was readable)"
        return (
            f"{self.source}: {self.steps} steps, {self.frames} frames, {self.events} events, "
            f"{self.tracks} tracks -> {self.output or 'viewer'} ({self.root}) in "
            f"{self.seconds:.2f} s "
            f"({self.steps_per_s:,.0f} steps/s){state}"
        )


class _LogReplay:
    """Feeds one reader's contents to an :class:`EntitySender` (see ``replay_log``)."""

    def __init__(self, reader: LogReader, rec: rr.RecordingStream, root: str, batch: int):
        if batch < 1:
            raise ValueError(f"batch_steps must be >= 1, got {batch}")
        self.reader = reader
        self.batch = batch
        self.steps = reader.steps_frame()
        self.out = EntitySender(rec, root, self.steps.columns, reader.metadata)
        reader.verify_frames()  # frame chunks' CRCs (opening reads none): warned, or refused
        self._frame_steps = np.asarray(reader.frame_steps(), dtype=np.int64)

    def send(self) -> ReplayStats:
        t0 = time.perf_counter()
        reader, out, n = self.reader, self.out, self.steps.height
        out.static()
        out.card(reader.name, reader.metadata, n, reader.report.complete)
        self._maps()
        for start in range(0, n, self.batch):
            df = self.steps.slice(start, self.batch)
            cols = {c: df[c].cast(pl.Float64).to_numpy() for c in self._series_columns()}
            cols |= {c: df[c].to_numpy() for c in STEP_COLUMNS}
            out.steps(cols)
            self._camera(cols["step"], cols["sim_time"], cols["wall_time"])
        events = reader.events()
        ids = {r.track_index: r.track_id for r in reader.tracks()}
        for start in range(0, len(events), self.batch):
            out.events(events[start : start + self.batch], ids)
        return ReplayStats(
            source=reader.name,
            root=out.e.base,
            steps=n,
            frames=out.frames,
            events=len(events),
            tracks=len(reader.tracks()),
            complete=reader.report.complete,
            seconds=time.perf_counter() - t0,
        )

    def _series_columns(self) -> list[str]:
        return [s.column for s in self.out.series]

    # -- per track: road, path, falls ----------------------------------------------------------
    def _maps(self) -> None:
        if self.steps.height == 0:
            return
        roads = {r.track_index: r for r in self.reader.tracks()}
        cols = self.steps.select(
            "track_index", "step", "sim_time", "wall_time", "x", "y", "controller", "fall"
        )
        track = cols["track_index"].to_numpy()
        bounds = np.flatnonzero(np.diff(track)) + 1
        starts = np.concatenate([[0], bounds])
        ends = np.concatenate([bounds, [len(track)]])
        xy = np.stack([cols["x"].to_numpy(), cols["y"].to_numpy()], axis=1)
        controller = cols["controller"].to_numpy()
        fall = cols["fall"].to_numpy()
        step = cols["step"].to_numpy()
        sim = cols["sim_time"].to_numpy()
        wall = cols["wall_time"].to_numpy()
        for a, b in zip(starts, ends, strict=True):
            at = At(int(step[a]), float(sim[a]), float(wall[a]))
            road = roads.get(int(track[a]))
            if road is not None:
                label = f"{road.track_id} ({road.theme})"
                self.out.road(road.left, road.right, road.centre, label, at)
            self.out.path(xy[a:b], controller[a:b], fall[a:b], at)

    # -- camera frames of a batch --------------------------------------------------------------
    def _camera(self, step: np.ndarray, sim: np.ndarray, wall: np.ndarray) -> None:
        rows = np.flatnonzero(np.isin(step, self._frame_steps, assume_unique=True))
        if not len(rows):
            return
        reader = self.reader
        blobs, types, keep = [], [], []
        for i in rows.tolist():
            s = int(step[i])
            mime = media_type(reader.frame_format(s))
            if mime is None:
                warnings.warn(
                    f"{reader.name}: step {s}: unknown frame format "
                    f"{reader.frame_format(s)!r}; frame skipped",
                    LogWarning,
                    stacklevel=2,
                )
                continue
            blobs.append(bytes(reader.frame_bytes(s)))
            types.append(mime)
            keep.append(i)
        if keep:
            k = np.asarray(keep)
            self.out.frames_of(step[k], sim[k], wall[k], blobs, types)


def replay_log(
    reader: LogReader, rec: rr.RecordingStream, *, root: str = "", batch_steps: int = 512
) -> ReplayStats:
    """Send one log to ``rec`` under the entity ``root`` (see the module docstring for the
    entities), ``batch_steps`` steps per ``send_columns`` chunk."""
    return _LogReplay(reader, rec, root, batch_steps).send()


# =============================================================================================
# sinks and the multi-log driver


@dataclass(frozen=True)
class Sinks:
    """Where recordings go: an .rrd (``rrd``: a file, or a folder with several recordings),
    a spawned viewer (``spawn``) and/or a local gRPC server (``grpc_url``)."""

    rrd: Path | None = None
    spawn: bool = False
    viewer_port: int = 9876
    grpc_url: str | None = None


class RrdFile:
    """The .rrd of a recording written by this process, not by Rerun's file sink: Rerun encodes
    into ``rr.binary_stream`` and ``finish`` writes the bytes to ``NAME.partial`` and renames
    it, so a full or read-only disk is an OSError here, named and reported. With Rerun's file
    sink its file-writer thread dies on ENOSPC and a later flush or disconnect can wait forever
    (replay to a full disk hung). The cost: the recording is held in memory until it ends
    (about the size of the .rrd; reading the stream in pieces gives a file Rerun rejects)."""

    def __init__(self, rec: rr.RecordingStream, partial: Path, final: Path) -> None:
        self.partial, self.final = partial, final
        self._stream = rr.binary_stream(recording=rec)
        self.partial.touch()  # a read-only or missing folder fails now, before any work

    def finish(self) -> None:
        """Write the recording, rename it into place; OutputError (naming it) on failure."""
        data = self._stream.read(flush=True) or b""
        try:
            with open(self.partial, "wb") as fh:
                fh.write(data)
            os.replace(self.partial, self.final)
        except OSError as exc:
            self.partial.unlink(missing_ok=True)
            raise as_output_error(exc, self.final) from exc

    def abandon(self) -> None:
        """Drop the recording and remove the .partial."""
        self.partial.unlink(missing_ok=True)


def _finish(rec: rr.RecordingStream, partial: Path | None, final: Path | None) -> None:
    """Flush, close the file sink (writes the footer) and rename the .partial into place."""
    writer = _WRITERS.pop(id(rec), None)
    if writer is not None:
        writer.finish()
        return
    rec.flush()
    rec.disconnect()
    if partial is not None and final is not None:
        os.replace(partial, final)


_WRITERS: dict[int, RrdFile] = {}
"""The RrdFile of each recording that writes a file by itself (by ``id`` of the stream)."""


def _unique(name: str, taken: set[str]) -> str:
    out, n = name, 1
    while out in taken:
        n += 1
        out = f"{name}_{n}"
    taken.add(out)
    return out


def replay_logs(
    logs: Sequence[str | os.PathLike], sinks: Sinks, *, session: bool = False,
    strict: bool = False, window_s: float | None = 30.0, batch_steps: int = 512,
    progress: Callable[[ReplayStats], None] | None = None,
) -> list[ReplayStats]:  # fmt: skip
    """Replay ``logs`` (files) to ``sinks``: one recording per log, or one for all with
    ``session`` (roots ``iter_NN/<stem>``, a tab per log). Damaged logs are replayed as far as
    readable (a LogWarning says how much) unless ``strict``. ``sinks.rrd`` is the file for one
    recording (a folder: ``<stem>.rrd`` / ``session.rrd`` in it), the folder for several
    (``<algorithm>_iterNN_<stem>.rrd``); files are written atomically (``NAME.partial``, then
    renamed). Each log is opened once and streamed batch by batch."""
    paths = [Path(p) for p in logs]
    if not paths:
        raise LogError("no logs to replay")
    if sinks.rrd is None and not sinks.spawn and sinks.grpc_url is None:
        raise ValueError("replay_logs: no sink (rrd, spawn or grpc_url)")
    one_file = session or len(paths) == 1
    if sinks.rrd is not None and not one_file:
        if sinks.rrd.exists() and not sinks.rrd.is_dir():
            raise LogError(f"{sinks.rrd}: is a file; with several logs (and no --session) --rrd "
                           f"names a folder that gets one .rrd per log")  # fmt: skip
        sinks.rrd.mkdir(parents=True, exist_ok=True)
    live: list[Callable[[], object]] = []
    if sinks.spawn:
        spawn_viewer(sinks.viewer_port)
        url = f"rerun+http://127.0.0.1:{sinks.viewer_port}/proxy"
        live.append(lambda: rr.GrpcSink(url))
    if sinks.grpc_url is not None:
        live.append(lambda: rr.GrpcSink(sinks.grpc_url))

    def single_target(default_name: str) -> Path | None:
        if sinks.rrd is None:
            return None
        return sinks.rrd / default_name if sinks.rrd.is_dir() else sinks.rrd

    def start(name: str, target: Path | None) -> tuple[rr.RecordingStream, Path | None]:
        partial = partial_path(target) if target is not None else None
        if partial is None or target is None:
            return open_recording(name, [make() for make in live], None), partial
        try:
            partial.parent.mkdir(parents=True, exist_ok=True)
            if target.is_dir():
                raise IsADirectoryError(errno.EISDIR, "Is a directory", str(target))
            if live:  # a file and a viewer: Rerun's file sink beside the live one
                partial.touch()  # a read-only or full file system fails here, not in Rerun
                return open_recording(
                    name, [rr.FileSink(partial), *(make() for make in live)], None
                ), partial  # fmt: skip
            rec = open_recording(name, [], None)
            _WRITERS[id(rec)] = RrdFile(rec, partial, target)
            rec.send_recording_name(name)  # what was sent before the stream existed is lost
        except OSError as exc:
            raise as_output_error(exc, target) from exc
        return rec, partial

    stats: list[ReplayStats] = []
    if session:
        target = single_target("session.rrd")
        rec, partial = start(f"session ({len(paths)} logs)", target)
        roots: list[str] = []
        names: list[str] = []
        try:
            for path in paths:
                with _open(path, strict) as reader:
                    meta = reader.metadata
                    roots.append(session_root(meta.iteration, path, roots))
                    names.append(f"{meta.algorithm} iter {meta.iteration} ({log_stem(path)})")
                    rec.send_blueprint(
                        replay_blueprint(roots, names=names, window_s=window_s, dt=meta.dt)
                    )
                    stats.append(replay_log(reader, rec, root=roots[-1], batch_steps=batch_steps))
            _finish(rec, partial, target)
        except BaseException:
            _abandon(rec, partial)
            raise
        out = str(target) if target is not None else None
        stats = [replace(st, output=out) for st in stats]
        if progress is not None:
            for st in stats:
                progress(st)
        return stats
    taken: set[str] = set()
    for path in paths:
        with _open(path, strict) as reader:
            meta = reader.metadata
            if one_file:
                target = single_target(f"{log_stem(path)}.rrd")
            elif sinks.rrd is not None:
                base = f"{meta.algorithm}_iter{meta.iteration:02d}_{log_stem(path)}"
                target = sinks.rrd / f"{_unique(base, taken)}.rrd"
            else:
                target = None
            rec, partial = start(f"{meta.algorithm} iter {meta.iteration} ({path.name})", target)
            try:
                rec.send_blueprint(
                    replay_blueprint(("",), names=[f"{meta.algorithm} iter {meta.iteration}"],
                                     window_s=window_s, dt=meta.dt)
                )  # fmt: skip
                stats.append(replay_log(reader, rec, batch_steps=batch_steps))
                _finish(rec, partial, target)
            except BaseException:
                _abandon(rec, partial)
                raise
        stats[-1] = replace(stats[-1], output=str(target) if target is not None else None)
        if progress:
            progress(stats[-1])
    return stats


def _abandon(rec: rr.RecordingStream, partial: Path | None) -> None:
    writer = _WRITERS.pop(id(rec), None)
    if writer is not None:
        writer.abandon()
        return
    try:
        with contextlib.suppress(RuntimeError):  # a sink that already failed
            rec.disconnect()
    finally:
        if partial is not None:
            partial.unlink(missing_ok=True)


def _open(path: Path, strict: bool) -> LogReader:
    return LogReader(path, allow_damaged=not strict)
