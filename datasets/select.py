"""Select: which indexed steps become training rows (pure: polars frames in, frames out).

A selection is a named rule per algorithm (:data:`SELECTIONS`, mirroring the decision rules'
``label_steps``: bc and vanilla keep every step with an expert label, the others only the
expert-controlled ones) over all iterations up to N (D <- D ∪ D_i; the base data, iteration 0,
always comes with it), followed by the user's filters (:class:`SelectConfig`, from TOML or the
command line). Every step of the pipeline is a :class:`Stage` holding a polars expression;
:func:`apply_selection` evaluates them in order, counts the rows each one removed (or added),
and names the stage that left nothing when nothing is left. The stages' text is what
``dataset.json`` records.

Stage order: source (train drives, iterations 0..N, a camera frame), label rule, "add the n
steps before each takeover" (from the source rows, expert-queried ones only), then the user
filters (AND), then de-duplication. All masks except de-duplication are evaluated on the whole
log, so "the k steps after a takeover" means the log's steps, whatever other filters removed;
de-duplication compares each row with the previous *selected* row.

A null in a filtered column (e.g. ``rule_p`` of a step whose rule used none) fails a range or a
``where``: the row is removed.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import polars as pl

from rgdagger import configlib
from rgdagger.algorithms import ALGORITHMS, LabelSteps
from rgdagger.config.datasets import SelectConfig
from rgdagger.datasets.control import control_switches
from rgdagger.errors import DataError

Mode = Literal["keep", "add"]
Scope = Literal["log", "selected"]

SEGMENT = "segment"
"""Context column: id of a run of consecutive steps of one track of one file."""
SINCE_TAKEOVER = "steps_since_takeover"
"""Context column: steps since the last takeover in the segment (0 at the takeover), or null."""
TO_TAKEOVER = "steps_to_takeover"
"""Context column: steps until the next takeover in the segment (0 at the takeover), or null."""
CONTEXT_COLUMNS = (SEGMENT, SINCE_TAKEOVER, TO_TAKEOVER)


# --- named selections ----------------------------------------------------------------------
@dataclass(frozen=True)
class NamedSelection:
    """Which labelled steps an algorithm trains on (mirrors its rule's ``label_steps``)."""

    name: str
    label_steps: LabelSteps

    @property
    def description(self) -> str:
        if self.label_steps == "queried":
            return "every step with an expert label (the expert was queried)"
        return "the expert-controlled steps (with their expert labels)"

    def label_expr(self) -> pl.Expr:
        """Rows this algorithm keeps as labels: a non-null ``expert_steer`` is required."""
        labelled = pl.col("expert_steer").is_not_null()
        if self.label_steps == "queried":
            return labelled
        return labelled & (pl.col("controller") == "expert")


SELECTIONS: dict[str, NamedSelection] = {
    name: NamedSelection(name, algo.label_steps) for name, algo in ALGORITHMS.items()
}
"""Selection name (the algorithm) -> NamedSelection, from ``rgdagger.algorithms.ALGORITHMS``."""


def get_selection(name: str) -> NamedSelection:
    try:
        return SELECTIONS[name]
    except KeyError:
        raise DataError(f"unknown selection {name!r}; known: {', '.join(SELECTIONS)}") from None


# --- stages --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    """One step of a selection: a boolean polars expression over the index frame."""

    name: str
    """Short name shown in counts and errors, e.g. 'controller=expert'."""
    expr: pl.Expr
    mode: Mode = "keep"
    """keep: rows must satisfy it; add: rows of the source pool satisfying it are added."""
    scope: Scope = "log"
    """log: evaluated on the whole index; selected: on the rows selected so far."""
    source: bool = False
    """Part of the source pool that 'add' stages draw from (train drives, iterations, frame)."""

    def text(self) -> str:
        return str(self.expr)

    def as_dict(self) -> dict[str, str]:
        return {"name": self.name, "mode": self.mode, "scope": self.scope, "expr": self.text()}


@dataclass(frozen=True)
class Selection:
    """A resolved selection: the named rule, the user's filters and the stages they make."""

    name: str
    config: SelectConfig
    upto: int
    stages: tuple[Stage, ...]

    def columns_used(self) -> tuple[str, ...]:
        """Every column a stage reads (for the manifest), in first-use order."""
        seen: dict[str, None] = {}
        for stage in self.stages:
            for col in stage.expr.meta.root_names():
                seen.setdefault(col, None)
        return tuple(seen)

    def describe(self) -> dict[str, Any]:
        """The JSON form recorded in dataset.json."""
        return {
            "name": self.name,
            "label_steps": SELECTIONS[self.name].label_steps,
            "upto": self.upto,
            "filters": configlib.to_dict(self.config),
            "stages": [s.as_dict() for s in self.stages],
        }


@dataclass(frozen=True)
class StageCount:
    """Rows before and after one stage."""

    name: str
    mode: Mode
    before: int
    after: int

    @property
    def removed(self) -> int:
        """Rows the stage removed (negative: rows it added)."""
        return self.before - self.after


@dataclass(frozen=True)
class SelectionResult:
    """The selected rows (index columns plus ``label`` and the context columns)."""

    frame: pl.DataFrame
    selection: Selection
    counts: tuple[StageCount, ...]
    total: int
    """Rows of the index the selection started from."""

    def report(self) -> str:
        lines = [f"{self.total:>8} steps indexed"]
        for c in self.counts:
            what = f"+{-c.removed}" if c.mode == "add" else f"-{c.removed}"
            lines.append(f"{c.after:>8} after {c.name} ({what})")
        return "\n".join(lines)


def _windows(col: str, windows: Sequence[tuple[float, float]]) -> pl.Expr:
    out = None
    for lo, hi in windows:
        e = (pl.col(col) >= float(lo)) & (pl.col(col) < float(hi))
        out = e if out is None else out | e
    assert out is not None
    return out


def _range(col: str, lo: float, hi: float) -> pl.Expr:
    e = None
    if lo != -math.inf:
        e = pl.col(col) >= float(lo)
    if hi != math.inf:
        h = pl.col(col) <= float(hi)
        e = h if e is None else e & h
    return pl.col(col).is_not_null() if e is None else e


def parse_where(text: str) -> pl.Expr:
    """A polars SQL expression -> Expr; parsed by polars' SQL parser, never eval'd."""
    try:
        return pl.sql_expr(text)
    except Exception as exc:  # polars raises SQLSyntaxError, SQLInterfaceError, ...
        raise DataError(f"--where {text!r} is not a valid SQL expression: {exc}") from None


def dedup_expr(cfg: SelectConfig) -> pl.Expr:
    """True for a row that is not in the same (x, y, yaw, label) cells as the previous row of
    the same file and track."""

    def cell(col: str, size: float) -> pl.Expr:
        return (pl.col(col) / size).floor()

    same = (pl.col("file_sha256") == pl.col("file_sha256").shift(1)) & (
        pl.col("track_index") == pl.col("track_index").shift(1)
    )
    for col, size in (
        ("x", cfg.dedup_position_m),
        ("y", cfg.dedup_position_m),
        ("yaw", cfg.dedup_yaw_rad),
        ("expert_steer", cfg.dedup_steer),
    ):
        c = cell(col, size)
        same = same & (c == c.shift(1))
    return ~same.fill_null(False)


def plan_selection(
    name: str,
    cfg: SelectConfig | None = None,
    *,
    newest_iteration: int,
    extra: Sequence[tuple[str, pl.Expr]] = (),
) -> Selection:
    """The stages of selection ``name`` with filters ``cfg`` (``newest_iteration``: the
    default N). ``extra``: more (name, boolean Expr) keep stages, for Python callers."""
    named = get_selection(name)
    cfg = cfg or SelectConfig()
    upto = newest_iteration if cfg.upto is None else cfg.upto
    stages: list[Stage] = [
        Stage("train drives", pl.col("kind") == "train", source=True),
        Stage(f"iterations 0..{upto}", pl.col("iteration") <= upto, source=True),
        Stage("has camera frame", pl.col("has_frame"), source=True),
        Stage(f"labels of {name} ({named.label_steps})", named.label_expr()),
    ]
    if cfg.add_before_takeover:
        n = cfg.add_before_takeover
        stages.append(
            Stage(
                f"add {n} queried steps before takeover",
                pl.col(TO_TAKEOVER).is_between(1, n) & pl.col("expert_steer").is_not_null(),
                mode="add",
            )
        )
    if cfg.iterations:
        stages.append(
            Stage(
                "iterations " + ",".join(map(str, cfg.iterations)),
                pl.col("iteration").is_in(list(cfg.iterations)),
            )
        )
    if cfg.tracks:
        stages.append(
            Stage("tracks " + ",".join(cfg.tracks), pl.col("track_id").is_in(list(cfg.tracks)))
        )
    if cfg.controller != "any":
        stages.append(Stage(f"controller={cfg.controller}", pl.col("controller") == cfg.controller))
    if cfg.time:
        text = ",".join(f"[{lo:g},{hi:g})" for lo, hi in cfg.time)
        stages.append(Stage(f"sim_time in {text}", _windows("sim_time", cfg.time)))
    if cfg.track_time:
        text = ",".join(f"[{lo:g},{hi:g})" for lo, hi in cfg.track_time)
        stages.append(Stage(f"track_time in {text}", _windows("track_time", cfg.track_time)))
    for col, (lo, hi) in cfg.ranges.items():
        stages.append(Stage(f"{col} in [{lo:g},{hi:g}]", _range(col, lo, hi)))
    if cfg.falls == "exclude":
        stages.append(Stage("falls excluded", ~pl.col("fall")))
    elif cfg.falls == "only":
        stages.append(Stage("falls only", pl.col("fall")))
    if cfg.drop_after_takeover:
        k = cfg.drop_after_takeover
        lag = (pl.col("controller") == "expert") & (pl.col(SINCE_TAKEOVER) < k)
        stages.append(Stage(f"drop {k} steps after takeover", ~lag.fill_null(False)))
    if cfg.where:
        stages.append(Stage(f"where {cfg.where}", parse_where(cfg.where)))
    for label, expr in extra:
        stages.append(Stage(label, expr))
    if cfg.dedup:
        stages.append(Stage("dedup", dedup_expr(cfg), scope="selected"))
    return Selection(name, cfg, upto, tuple(stages))


def with_context(frame: pl.DataFrame) -> pl.DataFrame:
    """Add the context columns (segment, steps since / to a takeover) over the whole log.

    A segment is a track of one file as ``rgdagger.datasets.control`` defines it (a gap in the
    step numbers starts a new one), and so is a takeover; the rows are in the index's order.
    """
    track = frame.select(pl.struct("file_sha256", "track_index").rle_id()).to_series()
    switches = control_switches(
        (frame.get_column("controller") == "expert").to_numpy(),
        track.to_numpy(),
        frame.get_column("step").to_numpy(),
    )
    segment = pl.Series(SEGMENT, np.cumsum(switches.starts, dtype=np.int64))
    at = pl.when(pl.col("_takeover")).then(pl.col("step"))
    return (
        frame.with_columns(segment, pl.Series("_takeover", switches.takeover))
        .with_columns(
            (pl.col("step") - at.forward_fill().over(SEGMENT)).alias(SINCE_TAKEOVER),
            (at.backward_fill().over(SEGMENT) - pl.col("step")).alias(TO_TAKEOVER),
        )
        .drop("_takeover")
    )


def _mask(frame: pl.DataFrame, stage: Stage) -> np.ndarray:
    missing = [c for c in stage.expr.meta.root_names() if c not in frame.columns]
    if missing:
        raise DataError(
            f"filter {stage.name!r} names {', '.join(map(repr, missing))}, not a column of the "
            f"index; columns: {', '.join(frame.columns)}"
        )
    try:
        series = frame.select(stage.expr.fill_null(False).alias("m")).to_series()
    except pl.exceptions.PolarsError as exc:
        raise DataError(f"filter {stage.name!r} cannot be evaluated: {exc}") from None
    if series.dtype != pl.Boolean:
        raise DataError(f"filter {stage.name!r} gives {series.dtype} values, not true/false")
    return series.to_numpy()


def apply_selection(index: pl.DataFrame, selection: Selection) -> SelectionResult:
    """Evaluate the stages on an index frame; DataError naming the stage that removed the
    last rows when none remain."""
    total = index.height
    if total == 0:
        raise DataError("no step matches: the logs hold no steps")
    frame = with_context(index)
    mask = np.ones(total, dtype=bool)
    pool: np.ndarray | None = None
    counts: list[StageCount] = []
    for stage in selection.stages:
        before = int(mask.sum())
        if stage.scope == "selected":
            rows = np.flatnonzero(mask)
            keep = _mask(frame.filter(pl.Series(mask)), stage) if rows.size else np.zeros(0, bool)
            mask = np.zeros(total, dtype=bool)
            mask[rows[keep]] = True
        else:
            m = _mask(frame, stage)
            if stage.mode == "add":
                mask = mask | (m & (pool if pool is not None else True))
            else:
                mask = mask & m
        if stage.source:
            pool = mask.copy()
        counts.append(StageCount(stage.name, stage.mode, before, int(mask.sum())))
    if not mask.any():
        raise DataError(_empty_message(counts, total))
    out = frame.filter(pl.Series(mask)).with_columns(
        pl.col("expert_steer").cast(pl.Float32).alias("label")
    )
    return SelectionResult(out, selection, tuple(counts), total)


def _empty_message(counts: Sequence[StageCount], total: int) -> str:
    trail = ", ".join(f"{c.name}: {c.after}" for c in counts)
    culprit = next((c for c in counts if c.after == 0 and c.before > 0), None)
    if culprit is None:
        culprit = next(c for c in counts if c.after == 0)
        return f"no step matches: no rows reached {culprit.name!r} (rows left: {trail})"
    return (
        f"no step matches: filter {culprit.name!r} removed the last {culprit.before} of "
        f"{total} rows (rows left after each filter: {trail})"
    )


def select(
    index: pl.DataFrame,
    name: str,
    cfg: SelectConfig | None = None,
    *,
    extra: Sequence[tuple[str, pl.Expr]] = (),
) -> SelectionResult:
    """Plan and apply selection ``name`` with filters ``cfg`` on an index frame."""
    if index.height == 0:
        raise DataError("no step matches: the logs hold no steps")
    newest = int(index["iteration"].max())  # type: ignore[arg-type]  # an int column's max
    return apply_selection(index, plan_selection(name, cfg, newest_iteration=newest, extra=extra))


# --- parsing helpers for the command line --------------------------------------------------
def parse_int_list(text: str) -> tuple[int, ...]:
    """'0,2-4' -> (0, 2, 3, 4)."""
    out: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise DataError(f"iterations {text!r}: {part!r} is not N or N-M")
        lo, hi = int(m[1]), int(m[2] or m[1])
        if hi < lo:
            raise DataError(f"iterations {text!r}: {part!r} is an empty range")
        out.extend(range(lo, hi + 1))
    return tuple(sorted(set(out)))


def _number(text: str, default: float, where: str) -> float:
    if not text.strip():
        return default
    try:
        return float(text)
    except ValueError:
        raise DataError(f"{where}: {text!r} is not a number") from None


def parse_window(text: str) -> tuple[float, float]:
    """'10:60' -> (10.0, 60.0); an empty side is open (0 / inf)."""
    if ":" not in text:
        raise DataError(f"time window {text!r}: expected START:END (seconds)")
    lo, hi = text.split(":", 1)
    return _number(lo, 0.0, f"time window {text!r}"), _number(hi, math.inf, f"time window {text!r}")


def parse_range(text: str) -> tuple[str, tuple[float, float]]:
    """'signal_lane=0.3:1' -> ('signal_lane', (0.3, 1.0)); an empty side is open."""
    m = re.fullmatch(r"\s*([A-Za-z_][A-Za-z0-9_]*)\s*=\s*([^:]*):(.*)", text)
    if not m:
        raise DataError(f"range {text!r}: expected COLUMN=LOW:HIGH (either side may be empty)")
    where = f"range {text!r}"
    return m[1], (_number(m[2], -math.inf, where), _number(m[3], math.inf, where))


def config_from_mapping(data: Mapping[str, Any], where: str = "select") -> SelectConfig:
    """A SelectConfig from a TOML table (strict: unknown keys and wrong types are errors)."""
    return configlib.from_dict(SelectConfig, data, where)
