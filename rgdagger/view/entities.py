"""What a drive becomes in Rerun: entity paths, colours, the scalar series, the blueprint, and
the pure helpers that turn step columns into runs and gaps (no I/O). ``sender`` sends them, for
the replay of a log (``rgdagger.evaluate.replay``) and the live view of a drive
(``rgdagger.view.live``) alike; the entity tree is described in ``sender``'s docstring."""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from rgdagger.algorithms import ALGORITHMS, BASE, TEST_DRIVE, Algorithm, algorithm_of

APPLICATION_ID = "rgdagger"
"""Rerun application id of every replay and live view (blueprints are per application)."""

EXPERT_COLOUR = 0xE69F00FF
"""Orange (Okabe-Ito): the expert, wherever a controller is drawn."""
NOVICE_COLOUR = 0x56B4E9FF
"""Sky blue (Okabe-Ito): the novice."""
APPLIED_COLOUR = 0xF0F0F0FF
FALL_COLOUR = 0xFF3B30FF
QUERIED_COLOUR = 0xCC79A7FF
NOT_QUERIED_COLOUR = 0x555555FF
ROAD_EDGE_COLOUR = 0xDDDDDDFF
ROAD_CENTRE_COLOUR = 0xF0E442FF
CONTROLLER_COLOURS: dict[str, int] = {"expert": EXPERT_COLOUR, "novice": NOVICE_COLOUR}
"""RGBA of each controller (path, car, state lane)."""

EVENT_STYLE: dict[str, tuple[str, int | None]] = {
    "fall": ("WARN", FALL_COLOUR),
    "reset": ("INFO", None),
    "takeover": ("INFO", EXPERT_COLOUR),
    "handback": ("INFO", NOVICE_COLOUR),
    "track_start": ("DEBUG", None),
    "track_end": ("DEBUG", None),
}
"""Event kind -> (TextLog level, colour)."""

_MEDIA_TYPES = {"jpeg": "image/jpeg", "jpg": "image/jpeg", "png": "image/png"}
CAR_ARROW_M = 4.0
"""Length of the car's heading arrow on the map, m."""


def rgba(colours: Sequence[int]) -> np.ndarray:
    """0xRRGGBBAA values as the uint32 array Rerun reads unambiguously."""
    return np.asarray(colours, dtype=np.uint32)


def media_type(frame_format: str) -> str | None:
    """The MIME type of a logged frame format ('jpeg' -> 'image/jpeg'); None if unknown."""
    return _MEDIA_TYPES.get(frame_format.lower())


# =============================================================================================
# pure helpers (no I/O)


def gap_rows(valid: np.ndarray, carry: bool = False) -> tuple[np.ndarray, np.ndarray, bool]:
    """Rows of a gapped series: (rows with a value, rows where a gap starts, carry).

    A gap starts at a missing row whose previous row (``carry`` for the first) had a value; a
    ``Clear`` logged there ends the plotted line, so missing values show as holes, not zeros.
    ``carry`` out is whether the last row had a value (pass it to the next batch).
    """
    valid = np.asarray(valid, dtype=bool)
    if valid.size == 0:
        return np.empty(0, np.int64), np.empty(0, np.int64), carry
    previous = np.empty_like(valid)
    previous[0] = carry
    previous[1:] = valid[:-1]
    starts = ~valid & previous
    return np.flatnonzero(valid), np.flatnonzero(starts), bool(valid[-1])


def change_rows(labels: np.ndarray, previous: object = None) -> np.ndarray:
    """Rows whose label differs from the row before (``previous`` for the first row)."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return np.empty(0, np.int64)
    changed = np.empty(labels.shape, dtype=bool)
    changed[0] = previous is None or labels[0] != previous
    changed[1:] = labels[1:] != labels[:-1]
    return np.flatnonzero(changed)


def controller_runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of equal labels as half-open (start, end) row ranges, in order."""
    starts = change_rows(labels)
    if not len(starts):
        return []
    ends = np.append(starts[1:], len(labels))
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def log_stem(path: Path) -> str:
    """A log's name without .mcap / .mcap.partial (drive.mcap -> drive)."""
    name = path.name
    for suffix in (".partial", ".mcap"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    return name or "log"


def session_root(iteration: int, path: Path, taken: Sequence[str] = ()) -> str:
    """Entity root of a log in a session recording: ``iter_NN/<stem>`` (e.g. ``iter_03/drive``
    and ``iter_03/test``), with ``_2``, ``_3`` ... appended if ``taken`` already holds it."""
    base = f"iter_{iteration:02d}/{rr.escape_entity_path_part(log_stem(path))}"
    root, n = base, 1
    while root in taken:
        n += 1
        root = f"{base}_{n}"
    return root


def _join(root: str, *parts: str) -> str:
    path = "/".join(p.strip("/") for p in (root, *parts) if p.strip("/"))
    return "/" + path


@dataclass(frozen=True)
class Entities:
    """Entity paths of one log's replay under ``root`` ('' or '/' for the recording root)."""

    root: str = ""

    def __getitem__(self, sub: str) -> str:
        return _join(self.root, sub)

    @property
    def base(self) -> str:
        return _join(self.root)

    camera = property(lambda self: self["camera"])
    steering = property(lambda self: self["steering"])
    signals = property(lambda self: self["signals"])
    geometry = property(lambda self: self["geometry"])
    rule = property(lambda self: self["rule"])
    controller = property(lambda self: self["controller"])
    events = property(lambda self: self["events"])
    map = property(lambda self: self["map"])


@dataclass(frozen=True)
class Series:
    """A scalar series: entity (under the root), source column, legend name, colour, scale."""

    entity: str
    column: str
    name: str
    colour: int
    scale: float = 1.0
    width: float = 1.5


SERIES: tuple[Series, ...] = (
    Series("steering/expert", "expert_steer", "expert", EXPERT_COLOUR, width=2.0),
    Series("steering/novice", "novice_mean", "novice", NOVICE_COLOUR, width=2.0),
    Series("steering/applied", "applied_steer", "applied", APPLIED_COLOUR, width=1.0),
    Series("signals/signal_lane", "signal_lane", "signalLane", 0x009E73FF),
    Series("signals/signal_orient", "signal_orient", "signalOrient", 0xD55E00FF),
    Series("geometry/boundary_distance", "boundary_distance", "boundary distance (m)", 0x0072B2FF),
    Series("geometry/heading_error_deg", "heading_error", "heading error (deg)", 0xCC79A7FF,
           scale=180.0 / math.pi),
    Series("rule/z", "rule_z", "z", 0xBBBBBBFF),
    Series("rule/beta", "rule_beta", "beta", 0xE69F00FF),
    Series("rule/p", "rule_p", "p", 0x009E73FF),
    Series("rule/discrepancy", "rule_discrepancy", "discrepancy", 0xD55E00FF),
    Series("rule/doubt", "rule_doubt", "doubt", 0x56B4E9FF),
    Series("rule/safety", "rule_safety", "P(unsafe) (safety)", 0xCC79A7FF),
    Series("rule/novice_var", "novice_var", "novice variance", 0x0072B2FF),
    Series("rule/novice_p_unsafe", "novice_p_unsafe", "novice P(unsafe)", 0xF0E442FF),
)  # fmt: skip
"""Every scalar series of a replay; a column missing from the log is skipped, and so is a
``rule/*`` series the log's rule does not use (:func:`drive_series`)."""

RULE_INPUT_PREFIX = "rule_"
"""A rule input's column: ``rule_<RuleInputs field>`` (``rule_z``, ``rule_p``, ...)."""
NOVICE_OUTPUT_VARIANT: dict[str, str] = {"novice_var": "ensemble", "novice_p_unsafe": "safe"}
"""The novice outputs shown beside the rule inputs, and the novice variant that has each."""


def logged_rule(algorithm: str, kind: str = "train") -> Algorithm | None:
    """The algorithm whose rule decided a log's steps: a test drive's (the novice alone), the
    base drive's (Behavior Cloning: the expert alone), else the log's algorithm or budget
    variant; None for a name rgdagger does not know (an outside log)."""
    if kind == "test":
        return TEST_DRIVE
    if algorithm == BASE:
        return ALGORITHMS["bc"]
    return algorithm_of(algorithm)


def drive_series(
    algorithm: str | None = None, kind: str = "train", columns: Iterable[str] | None = None
) -> tuple[Series, ...]:
    """The series a log's replay shows: those whose column the log has (``columns``; None:
    all), less the ``rule/*`` series its rule never uses. A rule input is shown when the
    rule declares it (``Algorithm.rule_inputs``); a novice output (``novice_var``,
    ``novice_p_unsafe``) when the drive's novice has it (its variant: an ensemble's variance,
    a safety head's P(unsafe)). ``algorithm`` None or unknown: every rule series is kept (what
    an outside log's rule reads is not known)."""
    have = None if columns is None else set(columns)
    rule = logged_rule(algorithm, kind) if algorithm is not None else None
    novice = None if algorithm is None else algorithm_of(algorithm)

    def shown(s: Series) -> bool:
        if have is not None and s.column not in have:
            return False
        if s.column.startswith(RULE_INPUT_PREFIX) and rule is not None:
            return s.column.removeprefix(RULE_INPUT_PREFIX) in rule.rule_inputs
        if s.column in NOVICE_OUTPUT_VARIANT and algorithm == BASE:
            return False  # the expert alone: no novice
        if s.column in NOVICE_OUTPUT_VARIANT and novice is not None:
            return novice.variant == NOVICE_OUTPUT_VARIANT[s.column]
        return True

    keep = [s for s in SERIES if shown(s)]
    return tuple(keep)


# =============================================================================================
# blueprint


def _window(window_s: float | None, dt: float) -> list[rr.VisibleTimeRange] | None:
    if not window_s:
        return None
    back, ahead = window_s, window_s / 4
    steps_back, steps_ahead = max(round(back / dt), 1), max(round(ahead / dt), 1)
    return [
        rr.VisibleTimeRange("sim_time", start=rr.TimeRangeBoundary.cursor_relative(seconds=-back),
                            end=rr.TimeRangeBoundary.cursor_relative(seconds=ahead)),
        rr.VisibleTimeRange("step", start=rr.TimeRangeBoundary.cursor_relative(seq=-steps_back),
                            end=rr.TimeRangeBoundary.cursor_relative(seq=steps_ahead)),
        rr.VisibleTimeRange("wall_time", start=rr.TimeRangeBoundary.cursor_relative(seconds=-back),
                            end=rr.TimeRangeBoundary.cursor_relative(seconds=ahead)),
    ]  # fmt: skip


def _layout(root: str, name: str, window_s: float | None, dt: float) -> rrb.Container:
    e = Entities(root)
    window = _window(window_s, dt)
    plots = rrb.Vertical(
        rrb.TimeSeriesView(
            origin=e.steering, name="steering: expert / novice / applied",
            axis_y=rrb.ScalarAxis(range=(-1.05, 1.05), zoom_lock=True), time_ranges=window,
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(origin=e.signals, name="signals",
                               axis_y=rrb.ScalarAxis(range=(-0.05, 1.05)), time_ranges=window),
            rrb.TimeSeriesView(origin=e.geometry, name="boundary distance / heading error",
                               time_ranges=window),
            rrb.TimeSeriesView(origin=e.rule, name="rule inputs", time_ranges=window),
            active_tab=0,
        ),
        rrb.StateTimelineView(origin=e.controller, name="controller", time_ranges=window),
        rrb.Tabs(
            rrb.TextLogView(origin=e.events, name="events"),
            rrb.TextDocumentView(origin=e["log"], name="log"),
            active_tab=0,
        ),
        row_shares=[3, 2.5, 1.8, 1.6],  # both controller lanes in view, not one cut off
    )  # fmt: skip
    views = rrb.Vertical(
        rrb.Spatial2DView(origin=e.camera, name="camera"),
        rrb.Spatial2DView(origin=e.base, contents=[f"{e.map}/**"], name="map (top-down)",
                          background=[24, 24, 24]),
        row_shares=[1, 1.5],
    )  # fmt: skip
    return rrb.Horizontal(views, plots, column_shares=[2, 3], name=name)


def replay_blueprint(
    roots: Sequence[str] = ("",), *, names: Sequence[str] | None = None,
    window_s: float | None = 30.0, dt: float = 0.2,
) -> rrb.Blueprint:  # fmt: skip
    """The viewer layout: camera and top-down map on the left; steering, signals (tabs with
    geometry and rule inputs), controller lanes and events on the right. One tab per root in a
    session. ``window_s``: the plots follow the time cursor with that much history (None:
    the whole log)."""
    names = list(names) if names is not None else [r or "replay" for r in roots]
    layouts = [_layout(r, n, window_s, dt) for r, n in zip(roots, names, strict=True)]
    top = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts, active_tab=0)
    return rrb.Blueprint(
        top,
        rrb.TimePanel(timeline="sim_time", state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )
