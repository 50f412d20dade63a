"""Metrics over the step index: expert time, falls, control switches, novice error.

Pure functions, polars in and polars out, no I/O. The input is the step index (one row per
control step, the columns of the log reader's ``steps_frame()`` plus the per-file columns
``file``, ``file_sha256``, ``algorithm``, ``iteration``, ``seed`` and ``kind``).

Definitions (thesis section 3.7):

- ``t_full`` (the thesis's t_fullControl): seconds the expert had control, the sum of ``dt``
  over steps with ``controller == "expert"``.
- ``t_limited`` (t_limitedControl): seconds the expert was queried, with or without control,
  the sum of ``dt`` over steps with ``expert_queried`` or expert control.
- control switches: ``takeovers`` (novice -> expert) plus ``handbacks`` (expert -> novice),
  counted between consecutive steps (step numbers one apart) of the same track of the same
  file. The first step of a track is never a switch, whoever drives it, and neither is a
  change across a gap in the step numbers.

- ``mean_takeover_s``: the mean length in seconds of the expert-control runs that began with
  a takeover (``takeover_s / takeovers``); a run is cut at the end of its track. An
  expert run that opens a track (e.g. Behavior Cloning) or follows a step gap is not a
  takeover and not counted. Null when there was no takeover.
- distance: ``sum(speed * dt)`` in metres (speed in m/s). A fall puts the car back on the
  road, so the path through x/y would include the jump; speed times time does not.

Expert time and switches follow ``rgdagger.datasets.control`` (the one definition the writer's
events, the collection summary and the re-scoring use too); here the flags are derived from
the controller sequence.
- falls per km: ``falls / (distance_m / 1000)``.
- novice MSE: mean of ``(novice_mean - expert_steer)**2`` over the steps where both are
  present (the expert's label is null where it was not queried — never 0).

Aggregation over seeds (`aggregate_seeds`, the one over-seed aggregation every table uses)
gives the mean, the interquartile mean, the sample standard deviation over seeds (ddof = 1) and
95% percentile-bootstrap intervals of mean and IQM (seeded, stratified by model where a table
pools models; `rgdagger.evaluate.stats`), or with ``method="student-t"`` the Student-t interval
of the mean; intervals stay inside the quantity's range (non-negative by default). With one seed
the standard deviation and the intervals are absent (null). `improvement_matrix` gives the
probability of improvement (falls per model) for every pair of algorithms.

Totals over iterations (Table 4.1, Figures 4.2 and 4.4, Table 4.3) leave out iteration 0 by
default (``exclude_iterations=BASE_ITERATIONS``): the base track is driven by the expert alone
and shared by every algorithm, as in the thesis.
"""

from __future__ import annotations

import itertools
from collections.abc import Collection, Mapping, Sequence
from typing import Final

import numpy as np
import polars as pl

from rgdagger.algorithms import ALGORITHMS, algorithm_of, split_variant
from rgdagger.datasets.control import control_switches, expert_time
from rgdagger.errors import DataError
from rgdagger.evaluate import stats

BASE_ITERATIONS: tuple[int, ...] = (0,)
"""Iterations left out of totals by default: the expert-only base track shared by all."""

GROUP_KEYS: tuple[str, ...] = ("algorithm", "seed", "iteration")
"""One row of the per-drive metrics per these keys."""

TRAIN_KIND = "train"
TEST_KIND = "test"

_DRIVE_COLUMNS = ("dt", "speed", "fall", *GROUP_KEYS)
TRAIN_COLUMNS: tuple[str, ...] = (
    *_DRIVE_COLUMNS,
    "file",
    "track_index",
    "step",
    "controller",
    "expert_queried",
)
"""Columns `train_metrics` needs."""
TEST_COLUMNS: tuple[str, ...] = (*_DRIVE_COLUMNS, "novice_mean", "expert_steer")
"""Columns `eval_metrics` needs."""

TRAIN_VALUES: tuple[str, ...] = (
    "steps",
    "drive_s",
    "distance_m",
    "t_full",
    "t_limited",
    "falls",
    "takeovers",
    "handbacks",
    "switches",
    "takeover_s",
    "mean_takeover_s",
)
"""Value columns of `train_metrics` (besides the group keys)."""

TEST_VALUES: tuple[str, ...] = (
    "steps",
    "drive_s",
    "distance_m",
    "falls",
    "falls_per_km",
    "labelled_steps",
    "novice_mse",
)
"""Value columns of `eval_metrics` (besides the group keys)."""


def display_name(algorithm: str) -> str:
    """The thesis's name of an algorithm key (``rg`` -> ``RG-DAgger``, a budget variant
    ``rg@10`` -> ``RG-DAgger @10%``); unknown keys as is."""
    spec = algorithm_of(algorithm)
    return spec.title if spec is not None else algorithm


def algorithm_order(algorithms: Collection[str]) -> list[str]:
    """Algorithms in report order: the known ones as in ``rgdagger.algorithms.ALGORITHMS``
    (each budget variant after its algorithm, by budget), then the others sorted."""
    known = list(ALGORITHMS)

    def key(name: str) -> tuple[int, int, float, str]:
        base, budget = split_variant(name)
        if base not in ALGORITHMS:
            return (1, 0, 0.0, name)
        return (0, known.index(base), -1.0 if budget is None else budget, name)

    return sorted(set(algorithms), key=key)


# --- per-drive metrics -----------------------------------------------------------------------


def _require(frame: pl.DataFrame, columns: Sequence[str], what: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise DataError(
            f"{what}: the step index lacks column(s) {', '.join(missing)} "
            f"(it has {', '.join(frame.columns) or 'none'})"
        )


def _of_kind(index: pl.DataFrame, kind: str, columns: Sequence[str]) -> pl.DataFrame:
    """Rows of one drive kind (all rows when there is no ``kind`` column)."""
    _require(index, columns, f"{kind} metrics")
    return index.filter(pl.col("kind") == kind) if "kind" in index.columns else index


def _check_controller(steps: pl.DataFrame, what: str) -> None:
    bad = steps.filter(~pl.col("controller").is_in(["expert", "novice"]).fill_null(False))
    if bad.height:
        found = sorted({str(c) for c in bad.get_column("controller").unique().to_list()})
        raise DataError(f"{what}: controller must be 'expert' or 'novice', found {found}")


def _in_step_order(steps: pl.DataFrame) -> pl.DataFrame:
    """The steps with ``_block`` (an integer id per contiguous run of one drive: a file under
    one algorithm), in step order within each drive: as the reader writes them (then no sort
    is needed), else sorted.

    A drive is the file *and* the algorithm: the shared base drive is one file that the
    report gives to every algorithm (`logs.split_index`), and its copies must not merge into
    one run of steps (they did, and the sort then interleaved them: iteration 0's switches
    depended on the order the logs came in).
    """
    drive = pl.struct("file", "algorithm") if "algorithm" in steps.columns else pl.col("file")
    block = drive.rle_id().alias("_block")
    steps = steps.with_columns(block)
    check = steps.select(
        ordered=((pl.col("step").diff() > 0) | (pl.col("_block").diff() != 0))
        .fill_null(True)
        .all(),
        blocks=pl.col("_block").max(),
        files=drive.n_unique(),
    ).row(0, named=True)
    if check["ordered"] and (check["blocks"] is None or check["blocks"] + 1 == check["files"]):
        return steps
    keys = ["file", "algorithm", "step"] if "algorithm" in steps.columns else ["file", "step"]
    return steps.sort(keys).with_columns(block)


def _control_columns(steps: pl.DataFrame) -> pl.DataFrame:
    """The steps (in step order within contiguous files, ``_block``) with per-step flags.

    Expert time and switches by ``rgdagger.datasets.control``'s definitions, a track being a
    run of one file and one track index with consecutive step numbers. A run is a maximal
    stretch of one controller within a track; expert steps outside a track's opening run
    follow a takeover (``_after_takeover``).
    """
    expert = (steps.get_column("controller") == "expert").to_numpy()
    queried = steps.get_column("expert_queried").fill_null(False).to_numpy()
    track = steps.select(pl.struct("_block", "track_index").rle_id()).to_series().to_numpy()
    switches = control_switches(expert, track, steps.get_column("step").to_numpy())
    time = expert_time(expert, queried)
    steps = steps.with_columns(
        pl.Series("_expert", time.full),
        pl.Series("_queried", time.limited),
        pl.Series("_start", switches.starts),
        pl.Series("_takeover", switches.takeover),
        pl.Series("_handback", switches.handback),
    )
    is_expert = pl.col("_expert")
    run_start = pl.col("_start") | (is_expert != is_expert.shift(1)).fill_null(True)
    opening = pl.when(run_start).then(pl.col("_start")).otherwise(None).forward_fill()
    return steps.with_columns(_after_takeover=is_expert & ~opening)


_DT = pl.col("dt").cast(pl.Float64)

DETERMINISTIC_ENGINE: Final = "in-memory"
"""The polars engine of the per-drive sums: the default (streaming) engine adds a group's
floats in an order that changes from run to run (the last bits of a sum of seconds or metres),
and the report must be the same bytes for the same logs."""


def _seconds(mask: pl.Expr | None = None) -> pl.Expr:
    """Seconds of the group's steps (where ``mask``): their count times dt, exact whatever the
    rows' order or chunking (a float sum of 0.2 s steps gives 39.99999999999999 or
    40.000000000000085 by order, so the same logs gave other CSVs); a group mixing control
    periods falls back to the sum of dt. Rounded to the ns (the log's clock): 142 x 0.2 is
    28.400000000000002 in binary, 28.4 here."""
    n = pl.len() if mask is None else mask.cast(pl.Int64).sum()
    summed = _DT.sum() if mask is None else _DT.filter(mask).sum()
    single = n.cast(pl.Float64) * _DT.first()
    return pl.when(_DT.n_unique() <= 1).then(single).otherwise(summed).round(9)


def _drive_aggregates() -> dict[str, pl.Expr]:
    """What every drive's row has: its steps, seconds driven, distance and falls."""
    return {
        "steps": pl.len().cast(pl.Int64),
        "drive_s": _seconds(),
        "distance_m": (pl.col("speed").cast(pl.Float64) * _DT).sum(),
        "falls": pl.col("fall").cast(pl.Int64).sum(),
    }


def train_metrics(index: pl.DataFrame) -> pl.DataFrame:
    """Expert burden per training drive: one row per (algorithm, seed, iteration).

    Columns: the group keys and `TRAIN_VALUES` (seconds for the ``*_s`` and ``t_*`` columns).
    Rows whose ``kind`` is not ``"train"`` are ignored (when the column is present). Rows may
    come in any order; they are sorted by (file, step) only when not already in that order.
    """
    what = f"{TRAIN_KIND} metrics"
    steps = _of_kind(index, TRAIN_KIND, TRAIN_COLUMNS)
    _check_controller(steps, what)
    steps = _control_columns(_in_step_order(steps))
    out = (
        steps.lazy()
        .group_by(list(GROUP_KEYS))
        .agg(
            **_drive_aggregates(),
            t_full=_seconds(pl.col("_expert")),
            t_limited=_seconds(pl.col("_queried")),
            takeovers=pl.col("_takeover").cast(pl.Int64).sum(),
            handbacks=pl.col("_handback").cast(pl.Int64).sum(),
            takeover_s=_seconds(pl.col("_after_takeover")),
        )
        .with_columns(switches=pl.col("takeovers") + pl.col("handbacks"))
        .with_columns(
            mean_takeover_s=pl.when(pl.col("takeovers") > 0)
            .then(pl.col("takeover_s") / pl.col("takeovers"))
            .otherwise(None)
        )
        .select(*GROUP_KEYS, *TRAIN_VALUES)
        .collect(engine=DETERMINISTIC_ENGINE)
    )
    return _sort_groups(out)


def eval_metrics(index: pl.DataFrame) -> pl.DataFrame:
    """Performance per test drive: one row per (algorithm, seed, iteration of the model).

    Columns: the group keys and `TEST_VALUES`. ``novice_mse`` is null when no step of the
    drive has both an expert label and a novice prediction; ``falls_per_km`` when the drive
    covered no distance. Rows whose ``kind`` is not ``"test"`` are ignored.
    """
    steps = _of_kind(index, TEST_KIND, TEST_COLUMNS)
    error = pl.col("novice_mean").cast(pl.Float64) - pl.col("expert_steer").cast(pl.Float64)
    labelled = pl.col("novice_mean").is_not_null() & pl.col("expert_steer").is_not_null()
    out = (
        steps.lazy()
        .group_by(list(GROUP_KEYS))
        .agg(
            **_drive_aggregates(),
            labelled_steps=labelled.cast(pl.Int64).sum(),
            novice_mse=(error * error).filter(labelled).mean(),
        )
        .with_columns(
            falls_per_km=pl.when(pl.col("distance_m") > 0)
            .then(pl.col("falls") / (pl.col("distance_m") / 1000.0))
            .otherwise(None)
        )
        .select(*GROUP_KEYS, *TEST_VALUES)
        .collect(engine=DETERMINISTIC_ENGINE)
    )
    return _sort_groups(out)


def _sort_groups(frame: pl.DataFrame, keys: Sequence[str] = GROUP_KEYS) -> pl.DataFrame:
    """Rows in report order: algorithms as in `algorithm_order`, then by the other keys."""
    if frame.is_empty():
        return frame
    if "algorithm" not in keys:
        return frame.sort(list(keys))
    algorithms = frame.get_column("algorithm").unique().to_list()
    order = {a: i for i, a in enumerate(algorithm_order(algorithms))}
    rank = pl.col("algorithm").replace_strict(order, return_dtype=pl.Int64)
    return frame.sort([rank, *[pl.col(k) for k in keys if k != "algorithm"]])


# --- aggregation -----------------------------------------------------------------------------

STAT_SUFFIXES: tuple[str, ...] = (
    "mean",
    "std",
    "iqm",
    "mean_low",
    "mean_high",
    "iqm_low",
    "iqm_high",
)
"""The columns `aggregate_seeds` gives each value ``v``: ``v_mean``, ``v_std``, ..."""


def stat_columns(value: str) -> list[str]:
    """The aggregate columns of one value, in order (``v_mean``, ``v_std``, ``v_iqm``, ...)."""
    return [f"{value}_{s}" for s in STAT_SUFFIXES]


Bounds = tuple[float, float] | Mapping[str, tuple[float, float]]


def _bounds_of(bounds: Bounds, value: str) -> tuple[float, float]:
    if isinstance(bounds, Mapping):
        return bounds.get(value, stats.UNBOUNDED)
    return bounds


def _missing(x: np.ndarray) -> np.ndarray:
    return np.isnan(x)


def aggregate_seeds(
    per_seed: pl.DataFrame,
    values: Sequence[str],
    by: Sequence[str] = ("algorithm", "iteration"),
    confidence: float = stats.CONFIDENCE,
    *,
    strata: str | None = None,
    method: str = stats.BOOTSTRAP,
    resamples: int = stats.RESAMPLES,
    seed: int = stats.SEED,
    bounds: Bounds = stats.NONNEGATIVE,
) -> pl.DataFrame:
    """Aggregate values over seeds per group: the report's one over-seed aggregation.

    `per_seed` has a row per seed and group (a ``seed`` column; without one each row is a
    seed), or with `strata` (e.g. ``"iteration"``: the models) a row per seed, stratum and
    group. Output: the `by` columns, ``n_seeds`` (distinct seeds in the group), ``resamples``
    (0 where there is no bootstrap interval) and for each value ``v`` (`stat_columns`):

    - ``v_mean``, ``v_iqm``: over the seeds' values (several rows of one seed without strata:
      their mean), with `strata` over all of the group's values, pooled over the strata;
    - ``v_std``: sample std (ddof = 1) over seeds of each seed's mean (null with one seed);
    - ``v_mean_low/high``, ``v_iqm_low/high``: the `confidence` interval, by `method`:
      ``"bootstrap"`` (default) a percentile bootstrap of `resamples` resamples of the seeds,
      within each stratum on their own (seeded by `seed`: the same numbers whatever the row
      order and whatever other groups there are); ``"student-t"`` the Student-t interval of
      the mean (``v_iqm_low/high`` null). Null with fewer than two seeds.

    `bounds` is the values' range (one for all, or per value; default non-negative): an
    interval never leaves it. Nulls and NaN in a value are left out of that value.
    """
    stats.check_method(method)
    stats.check_confidence(confidence)
    stats.check_resamples(resamples)
    keys = list(by)
    unit = "seed" if "seed" in per_seed.columns and "seed" not in keys else None
    if strata is not None and unit is None:
        raise DataError("aggregate over seeds: strata need a seed column")
    _require(per_seed, [*keys, *values, *([strata] if strata else [])], "aggregate over seeds")
    order = [*keys, *([strata] if strata else []), *([unit] if unit else [])]
    frame = per_seed.select(*dict.fromkeys([*order, *values])).sort(order, nulls_last=True)
    rows: list[dict[str, object]] = []
    pending: list[tuple[int, str, np.ndarray, tuple[float, float]]] = []
    # groups as slices of numpy columns (the frame is sorted by the keys): one pass, no
    # per-group polars frames
    starts = _group_starts(frame, keys)
    all_units = frame.get_column(unit).to_numpy() if unit else np.arange(frame.height)
    all_layers = frame.get_column(strata).to_numpy() if strata else None
    columns = {
        v: frame.get_column(v).cast(pl.Float64).fill_null(float("nan")).to_numpy() for v in values
    }
    key_rows = frame.select(keys).rows()
    for start, stop in itertools.pairwise([*starts, frame.height]):
        row: dict[str, object] = dict(zip(keys, key_rows[start], strict=True))
        units = all_units[start:stop]
        layers = all_layers[start:stop] if all_layers is not None else None
        row["n_seeds"] = int(np.unique(units).size)
        row["resamples"] = 0
        for v in values:
            x = columns[v][start:stop]
            limits = _bounds_of(bounds, v)
            est, sample = _point_and_t(x, units, layers, method, confidence, limits)
            row |= {f"{v}_{s}": est[s] for s in STAT_SUFFIXES}
            if sample is None:
                continue
            if layers is None:
                pending.append((len(rows), v, sample, limits))
                continue
            ok = ~np.isnan(x)
            names = np.unique(layers[ok])
            strat = stats.bootstrap_estimates(
                [x[ok & (layers == s)] for s in names], seed=seed, key=("strata",),
                stratum_keys=[str(s) for s in names], resamples=resamples,
                confidence=confidence, bounds=limits,
            )  # fmt: skip
            if strat["mean"].has_interval:
                row |= _interval_columns(v, strat)
                row["resamples"] = resamples
        rows.append(row)
    many = stats.bootstrap_many(
        [p[2] for p in pending], [p[3] for p in pending], seed=seed, key=("units",),
        resamples=resamples, confidence=confidence,
    )  # fmt: skip
    for (i, v, _, _), interval in zip(pending, many, strict=True):
        rows[i] |= _interval_columns(v, interval) | {"resamples": resamples}
    schema: dict[str, pl.DataType | type[pl.DataType]] = {k: per_seed.schema[k] for k in keys}
    schema |= {"n_seeds": pl.Int64, "resamples": pl.Int64}
    schema |= {c: pl.Float64 for v in values for c in stat_columns(v)}
    return _sort_groups(pl.DataFrame(rows, schema=schema, orient="row"), keys)


def _group_starts(frame: pl.DataFrame, keys: Sequence[str]) -> list[int]:
    """First row of each run of equal `keys` in a frame sorted by them."""
    if frame.is_empty():
        return []
    run = frame.select(pl.struct(keys).rle_id()).to_series().to_numpy()
    return [0, *(np.flatnonzero(np.diff(run)) + 1).tolist()]


def _interval_columns(value: str, est: dict[str, stats.Estimate]) -> dict[str, object]:
    return {
        f"{value}_mean_low": est["mean"].low,
        f"{value}_mean_high": est["mean"].high,
        f"{value}_iqm_low": est["iqm"].low,
        f"{value}_iqm_high": est["iqm"].high,
    }


def _point_and_t(
    x: np.ndarray,
    units: np.ndarray,
    layers: np.ndarray | None,
    method: str,
    confidence: float,
    bounds: tuple[float, float],
) -> tuple[dict[str, float | None], np.ndarray | None]:
    """One value of one group: mean, IQM, std (and with Student t its interval), and the
    sample to bootstrap (None when there is no bootstrap interval to make)."""
    out: dict[str, float | None] = dict.fromkeys(STAT_SUFFIXES)
    ok = ~np.isnan(x)
    if not ok.any():
        return out, None
    xs, us = x[ok], units[ok]
    if layers is None and (us.size < 2 or bool((us[1:] > us[:-1]).all())):
        seed_ids, per_unit = us, xs  # a row per seed (sorted): the usual case, no grouping
    else:
        seed_ids, inverse = np.unique(us, return_inverse=True)
        per_unit = np.bincount(inverse, weights=xs) / np.bincount(inverse)
    sample = xs if layers is not None else per_unit
    lo, hi = bounds
    out["mean"] = min(max(float(sample.mean()), lo), hi)
    out["iqm"] = min(max(stats.iqm(sample), lo), hi)
    out["std"] = float(per_unit.std(ddof=1)) if per_unit.size > 1 else None
    if seed_ids.size < 2:
        return out, None
    if method == stats.STUDENT_T:
        half = stats.ci_half_width(out["std"], per_unit.size, confidence)
        if half is not None:
            centre = float(sample.mean())
            out["mean_low"] = min(max(centre - half, lo), hi)
            out["mean_high"] = min(max(centre + half, lo), hi)
        return out, None
    return out, sample


IMPROVEMENT_COLUMNS: tuple[str, ...] = (
    "x",
    "y",
    "p",
    "p_low",
    "p_high",
    "models",
    "seeds_x",
    "seeds_y",
    "resamples",
)
"""Columns of `improvement_matrix`: P(x's value < y's value) for an ordered pair."""


def improvement_matrix(
    per_model: pl.DataFrame,
    value: str = "falls",
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    confidence: float = stats.CONFIDENCE,
    *,
    resamples: int = stats.RESAMPLES,
    seed: int = stats.SEED,
) -> pl.DataFrame:
    """The probability of improvement for every ordered pair of algorithms (x, y), x != y:
    ``p`` = P(x's `value` < y's) on a model (lower is better: falls), the Mann-Whitney
    statistic per model (ties half) averaged over the models both have, with its
    percentile-bootstrap interval (each algorithm's seeds resampled per model on their own,
    seeded by `seed`, the side and the model). ``p`` of (y, x) is ``1 - p`` of (x, y).

    `per_model` is `eval_metrics` output (a row per algorithm, seed, model iteration); the
    base model is left out by default. No interval (null) unless each common model has at
    least two seeds of each algorithm; ``p`` is null when the two share no model.
    """
    stats.check_confidence(confidence)
    stats.check_resamples(resamples)
    _require(per_model, ["algorithm", "seed", "iteration", value], "probability of improvement")
    frame = without_iterations(per_model, exclude_iterations).filter(
        pl.col(value).is_not_null() & ~pl.col(value).cast(pl.Float64).is_nan()
    )
    frame = frame.sort("algorithm", "iteration", "seed")
    samples: dict[str, dict[int, tuple[np.ndarray, tuple[int, ...]]]] = {}
    for (alg, it), part in frame.partition_by(
        ["algorithm", "iteration"], maintain_order=True, as_dict=True
    ).items():
        samples.setdefault(str(alg), {})[int(it)] = (
            part.get_column(value).cast(pl.Float64).to_numpy(),
            tuple(int(s) for s in part.get_column("seed").to_list()),
        )
    algs = algorithm_order(samples)
    rows: list[dict[str, object]] = []
    for i, a in enumerate(algs):
        for b in algs[i + 1 :]:
            models = sorted(set(samples[a]) & set(samples[b]))
            p = low = high = None
            drawn = 0
            if models:
                xs = [samples[a][m][0] for m in models]
                ys = [samples[b][m][0] for m in models]
                est = stats.probability_of_improvement(
                    xs, ys, seed=seed, key=("improvement", value), stratum_keys=models,
                    resamples=resamples, confidence=confidence,
                )  # fmt: skip
                p, low, high = est.value, est.low, est.high
                drawn = resamples if est.has_interval else 0
            seeds_a = len({s for m in models for s in samples[a][m][1]})
            seeds_b = len({s for m in models for s in samples[b][m][1]})
            rows.append(
                {"x": a, "y": b, "p": p, "p_low": low, "p_high": high, "models": len(models),
                 "seeds_x": seeds_a, "seeds_y": seeds_b, "resamples": drawn}
            )  # fmt: skip
            rows.append(
                {"x": b, "y": a, "p": None if p is None else 1.0 - p,
                 "p_low": None if high is None else 1.0 - high,
                 "p_high": None if low is None else 1.0 - low, "models": len(models),
                 "seeds_x": seeds_b, "seeds_y": seeds_a, "resamples": drawn}
            )  # fmt: skip
    schema = {
        "x": pl.String, "y": pl.String, "p": pl.Float64, "p_low": pl.Float64,
        "p_high": pl.Float64, "models": pl.Int64, "seeds_x": pl.Int64, "seeds_y": pl.Int64,
        "resamples": pl.Int64,
    }  # fmt: skip
    out = pl.DataFrame(rows, schema=schema, orient="row")
    rank = {a: k for k, a in enumerate(algs)}
    if out.is_empty():
        return out
    return out.sort(
        pl.col("x").replace_strict(rank, return_dtype=pl.Int64),
        pl.col("y").replace_strict(rank, return_dtype=pl.Int64),
    )


def without_iterations(frame: pl.DataFrame, exclude_iterations: Collection[int]) -> pl.DataFrame:
    """``frame`` without the rows of ``exclude_iterations`` (the base iteration, by default)."""
    if not exclude_iterations:
        return frame
    return frame.filter(~pl.col("iteration").is_in(list(exclude_iterations)))


def expert_time_totals(
    train: pl.DataFrame, exclude_iterations: Collection[int] = BASE_ITERATIONS
) -> pl.DataFrame:
    """Per (algorithm, seed): training metrics summed over iterations (Table 4.1, Fig. 4.2).

    `train` is the output of `train_metrics`. Iterations in `exclude_iterations` (by default
    the base iteration 0, shared by all algorithms) are left out. ``mean_takeover_s`` is
    recomputed from the sums (``takeover_s / takeovers``), not averaged over iterations.
    """
    summed = [v for v in TRAIN_VALUES if v != "mean_takeover_s"]
    _require(train, ["algorithm", "seed", "iteration", *summed], "expert time totals")
    out = (
        without_iterations(train, exclude_iterations)
        .group_by(["algorithm", "seed"])
        .agg(pl.len().cast(pl.Int64).alias("iterations"), *[pl.col(v).sum() for v in summed])
        .with_columns(
            mean_takeover_s=pl.when(pl.col("takeovers") > 0)
            .then(pl.col("takeover_s") / pl.col("takeovers"))
            .otherwise(None)
        )
    )
    return _sort_groups(out, ("algorithm", "seed"))


FALLS_VALUES: tuple[str, ...] = ("models", "mean_falls", "std_falls", "total_falls")
"""Value columns of `falls_per_seed`."""


def falls_per_seed(
    test: pl.DataFrame, exclude_iterations: Collection[int] = BASE_ITERATIONS
) -> pl.DataFrame:
    """Per (algorithm, seed): falls of the models over iterations (Table 4.3, Fig. 4.4).

    `test` is the output of `eval_metrics`. ``mean_falls`` and ``std_falls`` (ddof = 1, null
    for one model) are taken over the models, as in the thesis's Table 4.3;
    ``total_falls`` is their sum (Fig. 4.4); ``models`` counts them. The base model
    (iteration 0) is left out by default.
    """
    _require(test, ["algorithm", "seed", "iteration", "falls"], "falls per seed")
    out = (
        without_iterations(test, exclude_iterations)
        .group_by(["algorithm", "seed"])
        .agg(
            models=pl.len().cast(pl.Int64),
            mean_falls=pl.col("falls").cast(pl.Float64).mean(),
            std_falls=pl.col("falls").cast(pl.Float64).std(ddof=1),
            total_falls=pl.col("falls").sum().cast(pl.Int64),
        )
    )
    return _sort_groups(out, ("algorithm", "seed"))
