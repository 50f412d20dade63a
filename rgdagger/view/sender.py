"""The one producer of a drive's Rerun entities: the replay of a log and the live view of a
drive both send through :class:`EntitySender`, so a live view and a later replay look the same.

One drive becomes, under an entity root (``/`` for one recording per log; ``iter_NN/<stem>``,
e.g. ``iter_03/drive``, in a session recording of several logs):

- ``camera``: the driver view as ``rr.EncodedImage``, the JPEG/PNG bytes exactly as logged;
- ``steering/{expert,novice,applied}`` scalar series (expert and novice only where they exist:
  a ``Clear`` ends a line where the value goes missing, so gaps show as gaps, never as 0),
  ``steering/falls`` markers;
- ``signals/{signal_lane,signal_orient}``, ``geometry/{boundary_distance,heading_error_deg}``,
  ``rule/*`` (the decision rule's inputs, where it used them);
- ``controller/in_control`` and ``controller/expert_queried`` as coloured state lanes;
- ``events``: falls, resets, takeovers, handbacks, track starts/ends as ``rr.TextLog``
  (a live human session adds its TAKE OVER alerts, see ``rgdagger.view.live``);
- ``log``: a Markdown card of the drive's metadata;
- ``map``: per track (logged at its first step) the road edges and centreline, the path
  coloured by controller and the falls; per step the car (an arrow). ``map`` carries a mirror
  transform (y up), so the top-down view is not flipped by the 2D view's y-down convention.

Timelines: ``step`` (sequence), ``sim_time`` (duration) and ``wall_time`` (timestamp).
Steps are sent in batches with ``send_columns`` (columnar, one chunk per entity and batch).
A batch may be any length: the sender carries what joins batches (the last value of each
series, the last controller), so one batch of N steps and N batches of one send the same rows.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from rgdagger.datasets.records import DriveEvent, RunMetadata
from rgdagger.view.entities import (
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
    Entities,
    change_rows,
    controller_runs,
    drive_series,
    gap_rows,
    rgba,
)

STEP_COLUMNS = ("step", "sim_time", "wall_time", "controller", "expert_queried", "fall",
                "applied_steer", "x", "y", "yaw")  # fmt: skip
"""The columns every batch of :meth:`EntitySender.steps` needs, besides the series'."""


@dataclass(frozen=True)
class At:
    """One instant on the three timelines (a track's first step: where its map is logged)."""

    step: int
    sim_time: float
    wall_time: float

    def index(self) -> list[rr.TimeColumn]:
        return indexes(np.array([self.step]), np.array([self.sim_time]),
                       np.array([self.wall_time]))  # fmt: skip


def indexes(step: np.ndarray, sim: np.ndarray, wall: np.ndarray) -> list[rr.TimeColumn]:
    """The three timelines of per-step data: step (sequence), sim_time, wall_time."""
    return [
        rr.TimeColumn("step", sequence=step),
        rr.TimeColumn("sim_time", duration=sim),
        rr.TimeColumn("wall_time", timestamp=wall),
    ]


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


def describe(name: str, meta: RunMetadata, steps: int, complete: bool) -> str:
    """A Markdown card of the drive (shown in the viewer's log view)."""
    rows = [
        ("file", name),
        ("algorithm", meta.algorithm),
        ("iteration", meta.iteration),
        ("seed", meta.seed),
        ("control period", f"{meta.dt} s"),
        ("steps", steps),
        ("tracks", ", ".join(t.track_id for t in meta.tracks) or "-"),
        ("novice", meta.novice_sha256[:12] or "none"),
        ("schema / tool", f"{meta.schema_version} / {meta.tool_version}"),
        ("complete", complete),
    ]
    lines = ["| | |", "| --- | --- |", *(f"| {k} | {v} |" for k, v in rows)]
    return "\n".join(lines)


def event_text(ev: DriveEvent, track_id: str) -> str:
    """An event's line in the viewer's event log."""
    detail = f": {ev.detail}" if ev.detail else ""
    return f"{ev.kind} (track {ev.track_index} {track_id}, step {ev.step}){detail}"


class EntitySender:
    """Sends one drive's entities to ``rec`` under ``root``: the static styling and card, per
    track its road and path, per batch of steps the series, lanes, car and camera, and events.

    ``columns``: the step columns the drive has (a series whose column is missing is skipped;
    None: all of them); ``meta``: the drive's metadata, whose algorithm and kind say which
    rule decided, so only the rule inputs that rule uses are sent (``drive_series``; None:
    every rule series).
    """

    def __init__(
        self,
        rec: rr.RecordingStream,
        root: str = "",
        columns: Iterable[str] | None = None,
        meta: RunMetadata | None = None,
    ) -> None:
        self.rec = rec
        self.e = Entities(root)
        algorithm, kind = (None, "train") if meta is None else (meta.algorithm, meta.kind)
        self.series = list(drive_series(algorithm, kind, columns))
        self._carry = {s.entity: False for s in self.series}
        self._prev_controller: str | None = None
        self._prev_queried: str | None = None
        self._media: str | None = None
        self.frames = 0
        """Camera frames sent so far."""

    # -- static styling and metadata -----------------------------------------------------------
    def static(self) -> None:
        """The series' styles, the state lanes' colours and the map's mirror transform."""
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
            # Short labels: a lane's segment of a step or two is narrower than "not queried";
            # the lane's name says what "yes" and "no" answer.
            rr.StateConfiguration(values=["queried", "not queried"], labels=["yes", "no"],
                                  colors=rgba([QUERIED_COLOUR, NOT_QUERIED_COLOUR])),
            static=True,
        )  # fmt: skip
        # The map is y-up; the 2D view is y-down: mirror it once, here.
        rec.log(e.map, rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)

    def card(self, name: str, meta: RunMetadata, steps: int, complete: bool) -> None:
        """The drive's Markdown card and recording property (sent again when they change: the
        last one is what the viewer shows)."""
        e = self.e
        self.rec.log(
            e["log"],
            rr.TextDocument(describe(name, meta, steps, complete), media_type="text/markdown"),
            static=True,
        )
        self.rec.send_property(
            "log" if e.base == "/" else "log_" + e.base.strip("/").replace("/", "_"),
            rr.AnyValues(
                source=name, algorithm=meta.algorithm, iteration=meta.iteration,
                seed=meta.seed, dt=meta.dt, schema_version=meta.schema_version,
                tool_version=meta.tool_version, novice_sha256=meta.novice_sha256 or "none",
                steps=steps, complete=complete,
            ),
        )  # fmt: skip

    # -- per track: road, path, falls ----------------------------------------------------------
    def road(self, left: np.ndarray, right: np.ndarray, centre: np.ndarray, label: str,
             at: At) -> None:  # fmt: skip
        """A track's road (edges and centreline), at its first step."""
        strips = [np.asarray(p, np.float32) for p in (left, right, centre)]
        self.rec.send_columns(
            self.e["map/road"],
            indexes=at.index(),
            columns=rr.LineStrips2D.columns(
                strips=strips,
                colors=rgba([ROAD_EDGE_COLOUR, ROAD_EDGE_COLOUR, ROAD_CENTRE_COLOUR]),
                radii=[0.15, 0.15, 0.06],
                labels=["", "", label],
            ).partition([3]),
        )

    def path(self, xy: np.ndarray, controller: np.ndarray, fall: np.ndarray, at: At) -> None:
        """A track's path coloured by controller and its falls, at its first step (the live
        view sends the path so far again as it grows; the last one sent is the whole track)."""
        xy = np.asarray(xy, np.float32)
        strips, colours = [], []
        for a, b in controller_runs(controller):
            strips.append(xy[a : min(b + 1, len(xy))])  # join the next run's first point
            colours.append(CONTROLLER_COLOURS.get(str(controller[a]), APPLIED_COLOUR))
        index = at.index()
        if strips:
            self.rec.send_columns(
                self.e["map/path"],
                indexes=index,
                columns=rr.LineStrips2D.columns(
                    strips=strips, colors=rgba(colours), radii=np.full(len(strips), 0.35)
                ).partition([len(strips)]),
            )
        falls = xy[np.asarray(fall, bool)]
        self.rec.send_columns(
            self.e["map/falls"],
            indexes=index,
            columns=rr.Points2D.columns(
                positions=falls, colors=rgba([FALL_COLOUR] * len(falls)),
                radii=np.full(len(falls), 1.0),
            ).partition([len(falls)]),
        )  # fmt: skip

    # -- per batch of steps --------------------------------------------------------------------
    def steps(self, cols: Mapping[str, np.ndarray]) -> None:
        """One batch of consecutive steps: ``cols`` holds :data:`STEP_COLUMNS` and the series'
        columns (float, NaN where a value does not exist)."""
        rec, e = self.rec, self.e
        step, sim, wall = cols["step"], cols["sim_time"], cols["wall_time"]
        if not len(step):
            return
        full = indexes(step, sim, wall)
        for s in self.series:
            values = np.asarray(cols[s.column], dtype=np.float64)
            rows, clears, self._carry[s.entity] = gap_rows(~np.isnan(values),
                                                           self._carry[s.entity])  # fmt: skip
            if len(rows) == len(values):
                rec.send_columns(e[s.entity], indexes=full,
                                 columns=rr.Scalars.columns(scalars=values * s.scale))  # fmt: skip
                continue
            if len(rows):
                rec.send_columns(
                    e[s.entity], indexes=indexes(step[rows], sim[rows], wall[rows]),
                    columns=rr.Scalars.columns(scalars=values[rows] * s.scale),
                )  # fmt: skip
            if len(clears):
                rec.send_columns(
                    e[s.entity], indexes=indexes(step[clears], sim[clears], wall[clears]),
                    columns=rr.Clear.columns(is_recursive=[False] * len(clears)),
                )  # fmt: skip
        fall = np.flatnonzero(cols["fall"])
        if len(fall):
            applied = np.asarray(cols["applied_steer"])
            rec.send_columns(
                e["steering/falls"], indexes=indexes(step[fall], sim[fall], wall[fall]),
                columns=rr.Scalars.columns(scalars=applied[fall]),
            )  # fmt: skip
        controller = np.asarray(cols["controller"])
        self._prev_controller = self._states(
            "controller/in_control", controller, self._prev_controller, step, sim, wall
        )
        queried = np.where(np.asarray(cols["expert_queried"], bool), "queried", "not queried")
        self._prev_queried = self._states(
            "controller/expert_queried", queried, self._prev_queried, step, sim, wall
        )
        self._car(cols, controller, full)

    def _states(self, entity, labels, previous, step, sim, wall) -> str | None:
        rows = change_rows(labels, previous)
        if len(rows):
            self.rec.send_columns(
                self.e[entity], indexes=indexes(step[rows], sim[rows], wall[rows]),
                columns=rr.StateChange.columns(state=[str(v) for v in labels[rows]]),
            )  # fmt: skip
        return str(labels[-1]) if len(labels) else previous

    def _car(self, cols: Mapping[str, np.ndarray], controller: np.ndarray, index: list) -> None:
        x, y, yaw = (np.asarray(cols[k], np.float64) for k in ("x", "y", "yaw"))
        origins = np.stack([x, y], axis=1).astype(np.float32)
        vectors = (CAR_ARROW_M * np.stack([np.cos(yaw), np.sin(yaw)], axis=1)).astype(np.float32)
        colours = np.where(controller == "expert", EXPERT_COLOUR, NOVICE_COLOUR).astype(np.uint32)
        self.rec.send_columns(
            self.e["map/car"], indexes=index,
            columns=rr.Arrows2D.columns(origins=origins, vectors=vectors, colors=colours,
                                        radii=np.full(len(x), 0.4, np.float32)),
        )  # fmt: skip

    def frames_of(self, step: np.ndarray, sim: np.ndarray, wall: np.ndarray,
                  blobs: Sequence[bytes], types: Sequence[str]) -> None:  # fmt: skip
        """Camera frames (encoded bytes as logged, one MIME type each) at those steps."""
        if not len(blobs):
            return
        uniform = all(t == types[0] for t in types)
        if uniform and self._media in (None, types[0]):
            if self._media is None:
                self._media = types[0]
                self.rec.log(self.e.camera, rr.EncodedImage.from_fields(media_type=self._media),
                             static=True)  # fmt: skip
            columns = rr.EncodedImage.columns(blob=list(blobs))
        else:  # mixed formats (not written by LogWriter, but readable): a type per frame
            columns = rr.EncodedImage.columns(blob=list(blobs), media_type=list(types))
        self.rec.send_columns(self.e.camera, indexes=indexes(step, sim, wall), columns=columns)
        self.frames += len(blobs)

    # -- events --------------------------------------------------------------------------------
    def events(self, events: Sequence[DriveEvent], track_ids: Mapping[int, str]) -> None:
        """Drive events as text lines (on the step and sim_time timelines)."""
        if not events:
            return
        self.texts(
            [ev.step for ev in events],
            [ev.sim_time for ev in events],
            [event_text(ev, track_ids.get(ev.track_index, str(ev.track_index))) for ev in events],
            [EVENT_STYLE.get(ev.kind, ("INFO", None)) for ev in events],
        )

    def texts(self, steps: Sequence[int], sim_times: Sequence[float], texts: Sequence[str],
              styles: Sequence[tuple[str, int | None]]) -> None:  # fmt: skip
        """Lines in the event log: each at a step and sim time, with a (level, colour)."""
        self.rec.send_columns(
            self.e.events,
            indexes=[
                rr.TimeColumn("step", sequence=list(steps)),
                rr.TimeColumn("sim_time", duration=np.asarray(sim_times, np.float64)),
            ],
            columns=rr.TextLog.columns(
                text=list(texts),
                level=[level for level, _ in styles],
                color=rgba([c if c is not None else APPLIED_COLOUR for _, c in styles]),
            ),
        )
