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

Aggregation over seeds gives the mean, the sample standard deviation (ddof = 1) and the
half-width of a Student-t confidence interval (``t_{(1+c)/2, n-1} * std / sqrt(n)``). With one
seed the standard deviation and the interval are absent (null).

Totals over iterations (Table 4.1, Figures 4.2 and 4.4, Table 4.3) leave out iteration 0 by
default (``exclude_iterations=BASE_ITERATIONS``): the base track is driven by the expert alone
and shared by every algorithm, as in the thesis.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from functools import lru_cache

import polars as pl

from rgdagger.algorithms import ALGORITHMS, algorithm_of, split_variant
from rgdagger.datasets.control import control_switches, expert_time
from rgdagger.errors import DataError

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


# --- Student t -------------------------------------------------------------------------------


def _betacf(a: float, b: float, x: float) -> float:
    """Continued fraction of the regularized incomplete beta function (modified Lentz)."""
    tiny = 1e-300
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 400):
        m2 = 2 * m
        for aa in (
            m * (b - m) * x / ((qam + m2) * (a + m2)),
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
        ):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def _betainc(a: float, b: float, x: float) -> float:
    """Regularized incomplete beta I_x(a, b) for 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (
        math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    )
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _betacf(a, b, x) / a
    return 1.0 - math.exp(log_front) * _betacf(b, a, 1.0 - x) / b


def student_t_cdf(t: float, df: float) -> float:
    """P(T <= t) for Student's t with `df` degrees of freedom."""
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df!r}")
    tail = 0.5 * _betainc(df / 2.0, 0.5, df / (df + t * t))
    return 1.0 - tail if t >= 0 else tail


@lru_cache(maxsize=256)
def student_t_ppf(p: float, df: float) -> float:
    """The p-quantile of Student's t with `df` degrees of freedom (bisection on the CDF).

    No SciPy needed; accurate to about 1e-12 (df = 2, p = 0.975: 4.30265272975).
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"quantile level must be in (0, 1), got {p!r}")
    if df <= 0:
        raise ValueError(f"degrees of freedom must be positive, got {df!r}")
    if p < 0.5:
        return -student_t_ppf(1.0 - p, df)
    if p == 0.5:
        return 0.0
    hi = 1.0
    while student_t_cdf(hi, df) < p:
        hi *= 2.0
    lo = 0.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if student_t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-13 * hi:
            break
    return 0.5 * (lo + hi)


def ci_half_width(std: float | None, n: int, confidence: float = 0.95) -> float | None:
    """Half-width of the Student-t confidence interval of a mean of `n` samples.

    None when there is no interval: fewer than two samples or no standard deviation.
    """
    if n < 2 or std is None or not math.isfinite(std):
        return None
    return student_t_ppf(0.5 + confidence / 2.0, n - 1) * std / math.sqrt(n)


def ci_suffix(confidence: float) -> str:
    """Column suffix of a confidence interval: ``ci95`` for 0.95."""
    _check_confidence(confidence)
    return f"ci{round(confidence * 100):d}"


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")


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
    """The steps with ``_block`` (an integer id per contiguous run of one file), in step
    order within each file: as the reader writes them (then no sort is needed), else sorted.
    """
    block = pl.col("file").rle_id().alias("_block")
    steps = steps.with_columns(block)
    check = steps.select(
        ordered=((pl.col("step").diff() > 0) | (pl.col("_block").diff() != 0))
        .fill_null(True)
        .all(),
        blocks=pl.col("_block").max(),
        files=pl.col("file").n_unique(),
    ).row(0, named=True)
    if check["ordered"] and (check["blocks"] is None or check["blocks"] + 1 == check["files"]):
        return steps
    return steps.sort(["file", "step"]).with_columns(block)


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
        .collect()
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
        .collect()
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


def aggregate_seeds(
    per_seed: pl.DataFrame,
    values: Sequence[str],
    by: Sequence[str] = ("algorithm", "iteration"),
    confidence: float = 0.95,
) -> pl.DataFrame:
    """Mean, std and confidence interval over seeds of per-seed rows.

    Output: the `by` columns, ``n_seeds`` (rows in the group) and for each value ``v``:
    ``v_mean``, ``v_std`` (sample std, ddof = 1) and ``v_ci95`` (the half-width of the
    Student-t interval; the suffix follows `confidence`). Std and interval are null with fewer
    than two non-null samples (one seed: no interval). Nulls in a value are skipped.
    """
    suffix = ci_suffix(confidence)
    _require(per_seed, [*by, *values], "aggregate over seeds")
    stats = per_seed.group_by(list(by)).agg(
        pl.len().cast(pl.Int64).alias("n_seeds"),
        *[pl.col(v).cast(pl.Float64).mean().alias(f"{v}_mean") for v in values],
        *[pl.col(v).cast(pl.Float64).std(ddof=1).alias(f"{v}_std") for v in values],
        *[pl.col(v).count().cast(pl.Int64).alias(f"_n_{v}") for v in values],
    )
    counts = {
        int(n) for v in values for n in stats.get_column(f"_n_{v}").unique().drop_nulls().to_list()
    }
    quantile = {
        n: (student_t_ppf(0.5 + confidence / 2.0, n - 1) / math.sqrt(n) if n >= 2 else None)
        for n in counts
    }
    ci = [
        (
            pl.col(f"_n_{v}").replace_strict(quantile, default=None, return_dtype=pl.Float64)
            * pl.col(f"{v}_std")
        ).alias(f"{v}_{suffix}")
        for v in values
    ]
    columns = [c for v in values for c in (f"{v}_mean", f"{v}_std", f"{v}_{suffix}")]
    out = stats.with_columns(ci).select(*by, "n_seeds", *columns)
    return _sort_groups(out, by)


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
