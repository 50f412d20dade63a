"""Replay session logs (MCAP) into Rerun: an .rrd file, a spawned viewer or a served one.

One log becomes, under an entity root (``/`` for one recording per log; ``iter_NN/<stem>``,
e.g. ``iter_03/drive``, in a session recording of several logs):

- ``camera``: the driver view as ``rr.EncodedImage``, the JPEG/PNG bytes exactly as logged;
- ``steering/{expert,novice,applied}`` scalar series (expert and novice only where they exist:
  a ``Clear`` ends a line where the value goes missing, so gaps show as gaps, never as 0),
  ``steering/falls`` markers;
- ``signals/{signal_lane,signal_orient}``, ``geometry/{boundary_distance,heading_error_deg}``,
  ``rule/*`` (the decision rule's inputs, where it used them);
- ``controller/in_control`` and ``controller/expert_queried`` as coloured state lanes;
- ``events``: falls, resets, takeovers, handbacks, track starts/ends as ``rr.TextLog``;
- ``log``: a Markdown card of the file's metadata;
- ``map``: per track (logged at its first step) the road edges and centreline, the path
  coloured by controller and the falls; per step the car (an arrow). ``map`` carries a mirror
  transform (y up), so the top-down view is not flipped by the 2D view's y-down convention.

Timelines: ``step`` (sequence), ``sim_time`` (duration) and ``wall_time`` (timestamp).
Steps are sent in batches with ``send_columns`` (columnar, one chunk per entity and batch):
frames are read from the log batch by batch, so memory does not grow with the log.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import time
import uuid
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import numpy as np
import polars as pl
import rerun as rr
import rerun.blueprint as rrb

from rgdagger.atomic import as_output_error
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.log_writer import partial_path
from rgdagger.datasets.records import DriveEvent, RoadRecord
from rgdagger.errors import LogError
from rgdagger.evaluate.entities import (
    APPLICATION_ID,
    APPLIED_COLOUR,
    CAR_ARROW_M,
    CONTROLLER_COLOURS,
    EVENT_STYLE,
    EXPERT_COLOUR,
    FALL_COLOUR,
    NOT_QUERIED_COLOUR,
    NOVICE_COLOUR,
    QUERIED_COLOUR,
    ROAD_CENTRE_COLOUR,
    ROAD_EDGE_COLOUR,
    SERIES,
    Entities,
    change_rows,
    controller_runs,
    gap_rows,
    log_stem,
    media_type,
    replay_blueprint,
    rgba,
    session_root,
)
from rgdagger.evaluate.viewer import spawn_viewer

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


def _indexes(step: np.ndarray, sim: np.ndarray, wall: np.ndarray) -> list[rr.TimeColumn]:
    """The three timelines of per-step data: step (sequence), sim_time, wall_time."""
    return [
        rr.TimeColumn("step", sequence=step),
        rr.TimeColumn("sim_time", duration=sim),
        rr.TimeColumn("wall_time", timestamp=wall),
    ]


class _LogReplay:
    """Sends one reader's contents to one recording stream (see ``replay_log``)."""

    def __init__(self, reader: LogReader, rec: rr.RecordingStream, root: str, batch: int):
        if batch < 1:
            raise ValueError(f"batch_steps must be >= 1, got {batch}")
        self.reader = reader
        self.rec = rec
        self.e = Entities(root)
        self.batch = batch
        self.steps = reader.steps_frame()
        self.series = [s for s in SERIES if s.column in self.steps.columns]
        self._carry = {s.entity: False for s in self.series}
        self._prev_controller: str | None = None
        self._prev_queried: str | None = None
        self._frame_steps = np.asarray(reader.frame_steps(), dtype=np.int64)
        self._media: str | None = None
        self.frames = 0

    def send(self) -> ReplayStats:
        t0 = time.perf_counter()
        self._static()
        self._maps()
        n = self.steps.height
        for start in range(0, n, self.batch):
            self._batch(self.steps.slice(start, self.batch))
        events = self.reader.events()
        self._events(events)
        return ReplayStats(
            source=self.reader.name,
            root=self.e.base,
            steps=n,
            frames=self.frames,
            events=len(events),
            tracks=len(self.reader.tracks()),
            complete=self.reader.report.complete,
            seconds=time.perf_counter() - t0,
        )

    # -- static styling and metadata -----------------------------------------------------------
    def _static(self) -> None:
        rec, e = self.rec, self.e
        for s in self.series:
            rec.log(e[s.entity], rr.SeriesLines(colors=s.colour, names=s.name, widths=s.width),
                    static=True)  # fmt: skip
        rec.log(
            e["steering/falls"],
            rr.SeriesPoints(colors=FALL_COLOUR, names="fall", markers="cross", marker_sizes=6.0),
            static=True,
        )
        rec.log(
            e["controller/in_control"],
            rr.StateConfiguration(values=["expert", "novice"], labels=["expert", "novice"],
                                  colors=rgba([EXPERT_COLOUR, NOVICE_COLOUR])),
            static=True,
        )  # fmt: skip
        rec.log(
            e["controller/expert_queried"],
            rr.StateConfiguration(values=["queried", "not queried"],
                                  labels=["expert queried", "not queried"],
                                  colors=rgba([QUERIED_COLOUR, NOT_QUERIED_COLOUR])),
            static=True,
        )  # fmt: skip
        # The map is y-up; the 2D view is y-down: mirror it once, here.
        rec.log(e.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        meta = self.reader.metadata
        rec.log(
            e["log"],
            rr.TextDocument(_describe(self.reader), media_type="text/markdown"),
            static=True,
        )
        rec.send_property(
            "log" if e.base == "/" else "log_" + e.base.strip("/").replace("/", "_"),
            rr.AnyValues(
                source=self.reader.name, algorithm=meta.algorithm, iteration=meta.iteration,
                seed=meta.seed, dt=meta.dt, schema_version=meta.schema_version,
                tool_version=meta.tool_version, novice_sha256=meta.novice_sha256 or "none",
                steps=self.steps.height, complete=self.reader.report.complete,
            ),
        )  # fmt: skip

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
        xy = np.stack([cols["x"].to_numpy(), cols["y"].to_numpy()], axis=1).astype(np.float32)
        controller = cols["controller"].to_numpy()
        fall = cols["fall"].to_numpy()
        step = cols["step"].to_numpy()
        sim = cols["sim_time"].to_numpy()
        wall = cols["wall_time"].to_numpy()
        for a, b in zip(starts, ends, strict=True):
            index = _indexes(step[a : a + 1], sim[a : a + 1], wall[a : a + 1])
            road = roads.get(int(track[a]))
            if road is not None:
                self._road(road, index)
            self._path(xy[a:b], controller[a:b], fall[a:b], index)

    def _road(self, road: RoadRecord, index: list) -> None:
        strips = [road.left.astype(np.float32), road.right.astype(np.float32),
                  road.centre.astype(np.float32)]  # fmt: skip
        self.rec.send_columns(
            self.e["map/road"],
            indexes=index,
            columns=rr.LineStrips2D.columns(
                strips=strips,
                colors=rgba([ROAD_EDGE_COLOUR, ROAD_EDGE_COLOUR, ROAD_CENTRE_COLOUR]),
                radii=[0.15, 0.15, 0.06],
                labels=["", "", f"{road.track_id} ({road.theme})"],
            ).partition([3]),
        )

    def _path(self, xy: np.ndarray, controller: np.ndarray, fall: np.ndarray, index: list) -> None:
        strips, colours = [], []
        for a, b in controller_runs(controller):
            strips.append(xy[a : min(b + 1, len(xy))])  # join the next run's first point
            colours.append(CONTROLLER_COLOURS.get(str(controller[a]), APPLIED_COLOUR))
        if strips:
            self.rec.send_columns(
                self.e["map/path"],
                indexes=index,
                columns=rr.LineStrips2D.columns(
                    strips=strips, colors=rgba(colours), radii=np.full(len(strips), 0.35)
                ).partition([len(strips)]),
            )
        falls = xy[fall.astype(bool)]
        self.rec.send_columns(
            self.e["map/falls"],
            indexes=index,
            columns=rr.Points2D.columns(
                positions=falls, colors=rgba([FALL_COLOUR] * len(falls)),
                radii=np.full(len(falls), 1.0),
            ).partition([len(falls)]),
        )  # fmt: skip

    # -- per batch of steps --------------------------------------------------------------------
    def _batch(self, df: pl.DataFrame) -> None:
        rec, e = self.rec, self.e
        step = df["step"].to_numpy()
        sim = df["sim_time"].to_numpy()
        wall = df["wall_time"].to_numpy()
        full = _indexes(step, sim, wall)
        for s in self.series:
            values = df[s.column].cast(pl.Float64).to_numpy()
            rows, clears, self._carry[s.entity] = gap_rows(~np.isnan(values),
                                                           self._carry[s.entity])  # fmt: skip
            if len(rows) == len(values):
                rec.send_columns(e[s.entity], indexes=full,
                                 columns=rr.Scalars.columns(scalars=values * s.scale))  # fmt: skip
                continue
            if len(rows):
                rec.send_columns(
                    e[s.entity], indexes=_indexes(step[rows], sim[rows], wall[rows]),
                    columns=rr.Scalars.columns(scalars=values[rows] * s.scale),
                )  # fmt: skip
            if len(clears):
                rec.send_columns(
                    e[s.entity], indexes=_indexes(step[clears], sim[clears], wall[clears]),
                    columns=rr.Clear.columns(is_recursive=[False] * len(clears)),
                )  # fmt: skip
        fall = np.flatnonzero(df["fall"].to_numpy())
        if len(fall):
            applied = df["applied_steer"].to_numpy()
            rec.send_columns(
                e["steering/falls"], indexes=_indexes(step[fall], sim[fall], wall[fall]),
                columns=rr.Scalars.columns(scalars=applied[fall]),
            )  # fmt: skip
        controller = df["controller"].to_numpy()
        self._prev_controller = self._states(
            "controller/in_control", controller, self._prev_controller, step, sim, wall
        )
        queried = np.where(df["expert_queried"].to_numpy(), "queried", "not queried")
        self._prev_queried = self._states(
            "controller/expert_queried", queried, self._prev_queried, step, sim, wall
        )
        self._car(df, controller, full)
        self._camera(step, sim, wall)

    def _states(self, entity, labels, previous, step, sim, wall) -> str | None:
        rows = change_rows(labels, previous)
        if len(rows):
            self.rec.send_columns(
                self.e[entity], indexes=_indexes(step[rows], sim[rows], wall[rows]),
                columns=rr.StateChange.columns(state=[str(v) for v in labels[rows]]),
            )  # fmt: skip
        return str(labels[-1]) if len(labels) else previous

    def _car(self, df: pl.DataFrame, controller: np.ndarray, index: list) -> None:
        x, y, yaw = df["x"].to_numpy(), df["y"].to_numpy(), df["yaw"].to_numpy()
        origins = np.stack([x, y], axis=1).astype(np.float32)
        vectors = (CAR_ARROW_M * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)).astype(np.float32)
        colours = np.where(controller == "expert", EXPERT_COLOUR, NOVICE_COLOUR).astype(np.uint32)
        self.rec.send_columns(
            self.e["map/car"], indexes=index,
            columns=rr.Arrows2D.columns(origins=origins, vectors=vectors, colors=colours,
                                        radii=np.full(len(x), 0.4, np.float32)),
        )  # fmt: skip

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
        if not keep:
            return
        keep_a = np.asarray(keep)
        uniform = all(t == types[0] for t in types)
        if uniform and self._media in (None, types[0]):
            if self._media is None:
                self._media = types[0]
                self.rec.log(self.e.camera, rr.EncodedImage.from_fields(media_type=self._media),
                             static=True)  # fmt: skip
            columns = rr.EncodedImage.columns(blob=blobs)
        else:  # mixed formats (not written by LogWriter, but readable): a type per frame
            columns = rr.EncodedImage.columns(blob=blobs, media_type=types)
        self.rec.send_columns(
            self.e.camera,
            indexes=_indexes(step[keep_a], sim[keep_a], wall[keep_a]),
            columns=columns,
        )
        self.frames += len(keep)

    # -- events --------------------------------------------------------------------------------
    def _events(self, events: list[DriveEvent]) -> None:
        if not events:
            return
        ids = {r.track_index: r.track_id for r in self.reader.tracks()}
        for start in range(0, len(events), self.batch):
            chunk = events[start : start + self.batch]
            texts, levels, colours = [], [], []
            for ev in chunk:
                level, colour = EVENT_STYLE.get(ev.kind, ("INFO", None))
                track = ids.get(ev.track_index, str(ev.track_index))
                detail = f": {ev.detail}" if ev.detail else ""
                texts.append(f"{ev.kind} (track {ev.track_index} {track}, step {ev.step}){detail}")
                levels.append(level)
                colours.append(colour if colour is not None else APPLIED_COLOUR)
            self.rec.send_columns(
                self.e.events,
                indexes=[
                    rr.TimeColumn("step", sequence=[ev.step for ev in chunk]),
                    rr.TimeColumn("sim_time", duration=np.array([ev.sim_time for ev in chunk])),
                ],
                columns=rr.TextLog.columns(text=texts, level=levels, color=rgba(colours)),
            )


def _describe(reader: LogReader) -> str:
    """A Markdown card of the log (shown in the viewer's log view)."""
    meta = reader.metadata
    rows = [
        ("file", reader.name),
        ("algorithm", meta.algorithm),
        ("iteration", meta.iteration),
        ("seed", meta.seed),
        ("control period", f"{meta.dt} s"),
        ("steps", len(reader)),
        ("tracks", ", ".join(t.track_id for t in meta.tracks) or "-"),
        ("novice", meta.novice_sha256[:12] or "none"),
        ("schema / tool", f"{meta.schema_version} / {meta.tool_version}"),
        ("complete", reader.report.complete),
    ]
    lines = ["| | |", "| --- | --- |", *(f"| {k} | {v} |" for k, v in rows)]
    return "\n".join(lines)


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


def open_recording(
    name: str, sinks: list, blueprint: rrb.Blueprint | None, recording_id: str | None = None
) -> rr.RecordingStream:
    """A new recording stream (own id, application ``rgdagger``) sending to ``sinks``."""
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or uuid.uuid4().hex)
    rec.set_sinks(*sinks, default_blueprint=blueprint)
    if blueprint is not None:
        rec.send_blueprint(blueprint, make_active=True, make_default=True)
    rec.send_recording_name(name)
    return rec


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
