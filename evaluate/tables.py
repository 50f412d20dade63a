"""The evaluation report: tables in the shapes of the thesis (Markdown + CSV), plots, report.md.

Tables (thesis chapter 4), each written as ``tables/<name>.md`` and ``tables/<name>.csv``:

- ``table_4_1_total_expert_time``: rows t_limited, t_full; a column per algorithm; seconds
  summed over the iterations (base iteration 0 left out by default).
- ``table_4_2_expert_time_per_iteration``: a row per iteration (0 included); columns
  algorithm x {t_full, t_limited}.
- ``table_4_3_falls``: a row per algorithm: mean and standard deviation of the falls of its
  models (base model left out by default), as in the thesis; with several seeds also the
  mean and IQM of falls per model with intervals stratified by model, and the seed count.
- ``falls_per_model``: a row per model iteration, a column per algorithm (Fig. 4.3's data).
- ``control_switches``: takeovers, handbacks, switches and mean takeover length per algorithm.
- ``test_drives``: per algorithm and model: distance, falls, falls per km, novice MSE.
- ``probability_of_improvement``: P(X has fewer falls than Y) per model for every pair of
  algorithms, with its interval (the CSV: every ordered pair, the matrix of the figure).
- ``sources``: the logs the report was made from, with their SHA-256.

Numbers over seeds come from `metrics.aggregate_seeds`: with several seeds Tables 4.1, 4.3 and
the test drives show mean and interquartile mean (IQM) with 95% percentile-bootstrap intervals
(`stats.IntervalSpec`: the method, Student t as the named alternative, the resample count and
the seed), the number of seeds and the resample count; Table 4.2, falls per model and control
switches show ``mean ± std`` and have the intervals in their CSV (``<col>_std``,
``<col>_iqm``, ``<col>_mean_low`` ...). With one seed there is no interval, and the captions
say so. CSV column names use the algorithm keys (``bc``, ``rg`` ...), Markdown the thesis's
names.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from rgdagger.atomic import atomic_write, write_text_atomic
from rgdagger.errors import DataError
from rgdagger.evaluate import plots, stats
from rgdagger.evaluate.metrics import (
    BASE_ITERATIONS,
    STAT_SUFFIXES,
    aggregate_seeds,
    algorithm_order,
    display_name,
    eval_metrics,
    expert_time_totals,
    falls_per_seed,
    improvement_matrix,
    train_metrics,
    without_iterations,
)
from rgdagger.evaluate.stats import DEFAULT_INTERVALS, IntervalSpec

MISSING = "–"
"""How an absent number (null, NaN) is shown in Markdown."""

# --- formatting ------------------------------------------------------------------------------


def format_number(value: float | int | None, decimals: int = 2) -> str:
    """A number for a Markdown cell: integers without decimals, else `decimals` places.

    Tiny non-zero values (below 10**-decimals) use scientific notation so they do not show
    as 0; null and NaN show as `MISSING`.
    """
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return MISSING
    v = float(value)
    if abs(v - round(v)) <= 1e-9 * max(1.0, abs(v)):
        return str(round(v))
    if abs(v) < 10.0**-decimals:
        return f"{v:.{max(decimals - 1, 1)}e}"
    return f"{v:.{decimals}f}"


def format_mean(mean: float | None, std: float | None, decimals: int = 2) -> str:
    """``mean ± std`` when there is a spread (several seeds), else just the mean.

    Both parts get the same decimals unless both are whole numbers ("3000 ± 0").
    """
    if std is None or (isinstance(std, float) and not math.isfinite(std)):
        return format_number(mean, decimals)
    text = f"{format_number(mean, decimals)} ± {format_number(std, decimals)}"
    if mean is None or "." not in text or "e" in text:
        return text
    return f"{float(mean):.{decimals}f} ± {format_number(std, decimals)}"


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)


def _format_together(values: Sequence[float | None], decimals: int) -> list[str]:
    """Numbers shown side by side: all with `decimals` places unless all are whole numbers
    (tiny and missing ones as `format_number` shows them)."""
    texts = [format_number(v, decimals) for v in values]
    if all("." not in t and "e" not in t for t in texts):
        return texts
    return [
        t if v is None or "e" in t or t == MISSING else f"{float(v):.{decimals}f}"
        for v, t in zip(values, texts, strict=True)
    ]


def format_interval(low: float | None, high: float | None, decimals: int = 2) -> str:
    """``[low, high]`` of an interval, or `MISSING` when there is none."""
    if not (_finite(low) and _finite(high)):
        return MISSING
    lo, hi = _format_together([low, high], decimals)
    return f"[{lo}, {hi}]"


def format_estimate(
    value: float | None, low: float | None, high: float | None, decimals: int = 2
) -> str:
    """``value [low, high]``, or the value alone when there is no interval."""
    if not (_finite(low) and _finite(high)):
        return format_number(value, decimals)
    v, lo, hi = _format_together([value, low, high], decimals)
    return f"{v} [{lo}, {hi}]"


def _escape(cell: str) -> str:
    return cell.replace("|", "\\|").replace("\n", " ")


def markdown_table(
    headers: Sequence[str], rows: Sequence[Sequence[str]], align: Sequence[str] | None = None
) -> str:
    """A GitHub Markdown table from header and cell strings; `align` is "l"/"r" per column."""
    width = len(headers)
    if any(len(r) != width for r in rows):
        raise ValueError(f"every row needs {width} cells, got {[len(r) for r in rows]}")
    align = align or ["l", *["r"] * (width - 1)]
    rule = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = [
        "| " + " | ".join(_escape(h) for h in headers) + " |",
        "| " + " | ".join(rule[a] for a in align) + " |",
        *("| " + " | ".join(_escape(c) for c in r) + " |" for r in rows),
    ]
    return "\n".join(lines) + "\n"


def frame_markdown(frame: pl.DataFrame, decimals: int = 3) -> str:
    """A polars frame as a Markdown table: text left, numbers right, floats with ``decimals``
    decimals, nulls empty (the re-scoring tables)."""
    numeric = [dtype.is_numeric() for dtype in frame.dtypes]
    rows = [
        ["" if v is None else f"{v:.{decimals}f}" if isinstance(v, float) else str(v) for v in row]
        for row in frame.iter_rows()
    ]
    return markdown_table(frame.columns, rows, ["r" if n else "l" for n in numeric])


# --- tables ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    """One report table: the CSV frame and its Markdown rendering."""

    name: str
    """File stem under tables/ (``<name>.csv``, ``<name>.md``)."""
    title: str
    """Heading, e.g. "Table 4.1: Total expert time"."""
    caption: str
    """What the numbers are (units, seeds, which iterations)."""
    frame: pl.DataFrame
    """The numbers, as written to CSV."""
    markdown: str
    """The Markdown table (without title and caption)."""


def _seed_note(n_seeds: int, spec: IntervalSpec, *, stratified: bool = False) -> str:
    """What a table's intervals are, or that there are none (one seed)."""
    if n_seeds <= 1:
        return "one seed: intervals over seeds are unavailable"
    if spec.method == stats.STUDENT_T:
        text = f"{n_seeds} seeds; mean with {spec.describe()} over seeds (IQM without one)"
    else:
        strata = ", stratified by model" if stratified else ""
        text = f"{n_seeds} seeds; mean and IQM with {spec.describe()}{strata}"
    if n_seeds < stats.FEW_SEEDS:
        text += f"; fewer than {stats.FEW_SEEDS} seeds: rough intervals"
    return text


def _spread_note(n_seeds: int, spec: IntervalSpec) -> str:
    """The note of a table that shows mean ± std in Markdown and the intervals in its CSV."""
    if n_seeds <= 1:
        return "one seed: no spread; intervals over seeds are unavailable"
    return f"mean ± std over {n_seeds} seeds; the CSV has the IQM and {spec.describe()}" + (
        f" (fewer than {stats.FEW_SEEDS} seeds: rough)" if n_seeds < stats.FEW_SEEDS else ""
    )


def _excluded_note(exclude_iterations: Collection[int]) -> str:
    if not exclude_iterations:
        return "all iterations included"
    its = ", ".join(str(i) for i in sorted(exclude_iterations))
    return f"iteration(s) {its} left out (the base track, shared by all algorithms)"


def _max_seeds(frame: pl.DataFrame) -> int:
    most = frame.get_column("n_seeds").max() if not frame.is_empty() else None
    return int(most) if isinstance(most, int | float) else 0


def _resamples(frame: pl.DataFrame) -> int:
    most = frame.get_column("resamples").max() if not frame.is_empty() else None
    return int(most) if isinstance(most, int | float) else 0


def _aggregate(
    per_seed: pl.DataFrame,
    values: Sequence[str],
    by: Sequence[str],
    spec: IntervalSpec,
    strata: str | None = None,
) -> pl.DataFrame:
    return aggregate_seeds(
        per_seed, values, by, spec.confidence, strata=strata, method=spec.method,
        resamples=spec.resamples, seed=spec.seed,
    )  # fmt: skip


def _stat_renames(value: str, name: str) -> dict[str, str]:
    """``v_mean`` -> ``name``, ``v_<stat>`` -> ``name_<stat>`` for the other statistics."""
    return {f"{value}_{s}": (name if s == "mean" else f"{name}_{s}") for s in STAT_SUFFIXES}


def _wide(
    agg: pl.DataFrame, index: str, values: Sequence[str], column: Callable[[str, str], str]
) -> pl.DataFrame:
    """Long aggregate (algorithm, index, v_<stat>) -> a row per index value and columns
    `column(alg, v)` (the mean) and `column(alg, v)_<stat>` per algorithm and statistic."""
    keys = agg.select(index).unique().sort(index)
    for alg in algorithm_order(agg.get_column("algorithm").unique().to_list()):
        part = agg.filter(pl.col("algorithm") == alg)
        renames: dict[str, str] = {}
        for v in values:
            renames |= _stat_renames(v, column(alg, v))
        keys = keys.join(part.select(index, *renames).rename(renames), on=index, how="left")
    return keys


def _interval_rows(
    label: str, cells: Sequence[dict[str, float | None]], spec: IntervalSpec
) -> list[list[str]]:
    """The two Markdown rows of a value's intervals: the mean's and the IQM's."""
    pct = spec.percent
    return [
        [
            f"{label}: mean, {pct}% CI",
            *[format_interval(c["mean_low"], c["mean_high"]) for c in cells],
        ],
        [
            f"{label}: IQM [{pct}% CI]",
            *[format_estimate(c["iqm"], c["iqm_low"], c["iqm_high"]) for c in cells],
        ],
    ]  # fmt: skip


def total_expert_time_table(
    train: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Table:
    """Table 4.1: total t_limited and t_full per algorithm (seconds, summed over iterations),
    with mean and IQM intervals over seeds when there are several."""
    modes = ("t_limited", "t_full")
    agg = _aggregate(expert_time_totals(train, exclude_iterations), modes, ("algorithm",), spec)
    algs = agg.get_column("algorithm").to_list()
    data: dict[str, list] = {"mode": list(modes)}
    for row in agg.iter_rows(named=True):
        a = row["algorithm"]
        for s in STAT_SUFFIXES:
            data[a if s == "mean" else f"{a}_{s}"] = [row[f"{m}_{s}"] for m in modes]
        data[f"{a}_n_seeds"] = [row["n_seeds"]] * len(modes)
    data["resamples"] = [_resamples(agg)] * len(modes)
    schema = {
        k: pl.String if k == "mode" else pl.Int64 if k.endswith(("n_seeds", "resamples"))
        else pl.Float64
        for k in data
    }  # fmt: skip
    frame = pl.DataFrame(data, schema=schema)
    n_seeds = _max_seeds(agg)
    by_alg = {r["algorithm"]: r for r in agg.iter_rows(named=True)}
    rows = [
        [m, *[format_mean(by_alg[a][f"{m}_mean"], by_alg[a][f"{m}_std"]) for a in algs]]
        for m in modes
    ]
    if n_seeds > 1:
        for m in modes:
            cells = [{s: by_alg[a][f"{m}_{s}"] for s in STAT_SUFFIXES} for a in algs]
            rows += _interval_rows(m, cells, spec)
        rows.append(["Seeds", *[str(by_alg[a]["n_seeds"]) for a in algs]])
    markdown = markdown_table(["Mode", *[display_name(a) for a in algs]], rows)
    caption = (
        f"Total expert time in seconds, summed over the training iterations; "
        f"{_excluded_note(exclude_iterations)}; {_seed_note(n_seeds, spec)}."
    )
    return Table(
        "table_4_1_total_expert_time", "Table 4.1: Total expert time", caption, frame, markdown
    )


def expert_time_per_iteration_table(
    train: pl.DataFrame, spec: IntervalSpec = DEFAULT_INTERVALS
) -> Table:
    """Table 4.2: t_full and t_limited per iteration (rows) and algorithm (columns)."""
    values = ["t_full", "t_limited"]
    agg = _aggregate(train, values, ("algorithm", "iteration"), spec)
    frame = _wide(agg, "iteration", values, lambda a, v: f"{a}_{v}")
    algs = algorithm_order(agg.get_column("algorithm").unique().to_list())
    headers = ["Iteration"] + [f"{display_name(a)} {v}" for a in algs for v in values]
    rows = [
        [str(r["iteration"])]
        + [format_mean(r[f"{a}_{v}"], r[f"{a}_{v}_std"]) for a in algs for v in values]
        for r in frame.iter_rows(named=True)
    ]
    caption = (
        "Expert time in seconds per DAgger iteration (iteration 0: the base track); "
        f"{_spread_note(_max_seeds(agg), spec)}."
    )
    return Table(
        "table_4_2_expert_time_per_iteration",
        "Table 4.2: Expert time per iteration",
        caption,
        frame,
        markdown_table(headers, rows),
    )


def falls_summary_table(
    test: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Table:
    """Table 4.3: mean and standard deviation of the falls of each algorithm's models, and
    with several seeds the mean and IQM of falls per model with intervals stratified by model
    (each model's seeds resampled on their own)."""
    per_seed = falls_per_seed(test, exclude_iterations)
    thesis = _aggregate(per_seed, ["models", "std_falls", "total_falls"], ("algorithm",), spec)
    pooled = _aggregate(
        without_iterations(test, exclude_iterations), ["falls"], ("algorithm",), spec,
        strata="iteration",
    )  # fmt: skip
    agg = thesis.join(pooled.drop("n_seeds", "resamples"), on="algorithm", how="left")
    frame = agg.select(
        "algorithm",
        pl.col("algorithm").map_elements(display_name, return_dtype=pl.String).alias("name"),
        "n_seeds",
        pl.col("models_mean").alias("models"),
        pl.col("falls_mean").alias("mean_falls"),
        pl.col("std_falls_mean").alias("std_falls"),
        pl.col("falls_std").alias("mean_falls_std_over_seeds"),
        pl.col("falls_mean_low").alias("mean_falls_low"),
        pl.col("falls_mean_high").alias("mean_falls_high"),
        pl.col("falls_iqm").alias("iqm_falls"),
        pl.col("falls_iqm_low").alias("iqm_falls_low"),
        pl.col("falls_iqm_high").alias("iqm_falls_high"),
        pl.col("total_falls_mean").alias("total_falls"),
        pl.col("total_falls_std").alias("total_falls_std_over_seeds"),
        pl.col("total_falls_mean_low").alias("total_falls_low"),
        pl.col("total_falls_mean_high").alias("total_falls_high"),
        pl.col("total_falls_iqm").alias("total_falls_iqm"),
        pl.col("total_falls_iqm_low").alias("total_falls_iqm_low"),
        pl.col("total_falls_iqm_high").alias("total_falls_iqm_high"),
        pl.lit(_resamples(pooled), pl.Int64).alias("resamples"),
    )
    n_seeds = _max_seeds(agg)
    headers = ["DAgger variant", "Mean (Average)", "Standard deviation"]
    if n_seeds > 1:
        pct = spec.percent
        headers += [f"Mean: {pct}% CI", f"IQM [{pct}% CI]", "Seeds"]
    rows = []
    for r in frame.iter_rows(named=True):
        row = [r["name"], format_number(r["mean_falls"]), format_number(r["std_falls"])]
        if n_seeds > 1:
            row += [
                format_interval(r["mean_falls_low"], r["mean_falls_high"]),
                format_estimate(r["iqm_falls"], r["iqm_falls_low"], r["iqm_falls_high"]),
                str(r["n_seeds"]),
            ]
        rows.append(row)
    caption = (
        "Falls per model on the test track: mean over the models and seeds, and the standard "
        "deviation (ddof = 1) over the models of each seed averaged over seeds, as in the "
        f"thesis; {_excluded_note(exclude_iterations)}; "
        f"{_seed_note(n_seeds, spec, stratified=True)}."
    )
    return Table(
        "table_4_3_falls",
        "Table 4.3: Falls per model",
        caption,
        frame,
        markdown_table(headers, rows),
    )


def falls_per_model_table(test: pl.DataFrame, spec: IntervalSpec = DEFAULT_INTERVALS) -> Table:
    """Falls of each model (rows: model iteration) per algorithm (columns): Fig. 4.3's data."""
    agg = _aggregate(test, ["falls"], ("algorithm", "iteration"), spec)
    frame = _wide(agg, "iteration", ["falls"], lambda a, v: a)
    algs = algorithm_order(agg.get_column("algorithm").unique().to_list())
    rows = [
        [str(r["iteration"]), *[format_mean(r[a], r[f"{a}_std"]) for a in algs]]
        for r in frame.iter_rows(named=True)
    ]
    caption = (
        "Falls on the test track of the model trained after each iteration; "
        f"{_spread_note(_max_seeds(agg), spec)}."
    )
    return Table(
        "falls_per_model",
        "Falls per model",
        caption,
        frame,
        markdown_table(["Model", *[display_name(a) for a in algs]], rows),
    )


def _long_table(
    agg: pl.DataFrame,
    keys: Sequence[str],
    columns: Sequence[tuple[str, str, int]],
    name: str,
    title: str,
    caption: str,
    spec: IntervalSpec | None = None,
) -> Table:
    """A table with a row per `keys` and a cell per (value, header, decimals) of `columns`:
    ``mean ± std``, or with `spec` and several seeds the mean and the IQM with intervals."""
    frame = agg.with_columns(
        pl.col("algorithm").map_elements(display_name, return_dtype=pl.String).alias("name")
    ).select(*keys, "name", pl.exclude(*keys, "name"))
    intervals = spec is not None and _max_seeds(agg) > 1
    headers = ["Algorithm", *[k.capitalize() for k in keys if k != "algorithm"]]
    if intervals:
        pct = spec.percent if spec is not None else 0
        for _, h, _ in columns:
            headers += [f"{h}: mean [{pct}% CI]", f"{h}: IQM [{pct}% CI]"]
        headers.append("Seeds")
    else:
        headers += [h for _, h, _ in columns]
    rows = []
    for r in frame.iter_rows(named=True):
        row = [r["name"], *[str(r[k]) for k in keys if k != "algorithm"]]
        for v, _, d in columns:
            if intervals:
                row += [
                    format_estimate(r[f"{v}_mean"], r[f"{v}_mean_low"], r[f"{v}_mean_high"], d),
                    format_estimate(r[f"{v}_iqm"], r[f"{v}_iqm_low"], r[f"{v}_iqm_high"], d),
                ]
            else:
                row.append(format_mean(r[f"{v}_mean"], r[f"{v}_std"], d))
        rows.append(row + ([str(r["n_seeds"])] if intervals else []))
    return Table(name, title, caption, frame, markdown_table(headers, rows))


def control_switches_table(
    train: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Table:
    """A human expert's burden per algorithm: takeovers, handbacks, switches, takeover length."""
    columns = [
        ("takeovers", "Takeovers", 2),
        ("handbacks", "Handbacks", 2),
        ("switches", "Switches", 2),
        ("mean_takeover_s", "Mean takeover (s)", 2),
        ("t_full", "t_full (s)", 2),
    ]
    agg = _aggregate(
        expert_time_totals(train, exclude_iterations), [c for c, _, _ in columns],
        ("algorithm",), spec,
    )  # fmt: skip
    caption = (
        "Control switches in the training drives, summed over iterations: a takeover hands "
        "control to the expert, a handback returns it (never at a track's first step); the "
        "mean takeover is the expert time after takeovers per takeover; "
        f"{_excluded_note(exclude_iterations)}; {_spread_note(_max_seeds(agg), spec)}."
    )
    return _long_table(agg, ["algorithm"], columns, "control_switches", "Control switches", caption)


def eval_drives_table(test: pl.DataFrame, spec: IntervalSpec = DEFAULT_INTERVALS) -> Table:
    """Per algorithm and model: distance, falls, falls per km and novice MSE on the test drive,
    with mean and IQM intervals over seeds when there are several."""
    columns = [
        ("distance_m", "Distance (m)", 1),
        ("falls", "Falls", 2),
        ("falls_per_km", "Falls per km", 3),
        ("novice_mse", "Novice MSE", 4),
    ]
    agg = _aggregate(test, [c for c, _, _ in columns], ("algorithm", "iteration"), spec)
    caption = (
        "Test drives per model: the novice drives; the MSE is of the novice's steering "
        "against the expert's labels where the expert was queried; "
        f"{_seed_note(_max_seeds(agg), spec)}."
    )
    return _long_table(
        agg, ["algorithm", "iteration"], columns, "test_drives", "Test drives", caption, spec
    )


def improvement_table(
    test: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Table:
    """The probability of improvement on falls per model for every pair of algorithms.

    The CSV has every ordered pair (the matrix of the figure); the Markdown each pair once,
    the one with fewer falls first ("X has fewer falls than Y with probability p").
    """
    matrix = improvement_matrix(
        test, "falls", exclude_iterations, spec.confidence, resamples=spec.resamples,
        seed=spec.seed,
    )  # fmt: skip
    frame = matrix.with_columns(
        pl.col("x").map_elements(display_name, return_dtype=pl.String).alias("x_name"),
        pl.col("y").map_elements(display_name, return_dtype=pl.String).alias("y_name"),
    )
    algs = algorithm_order(set(matrix.get_column("x").to_list()))
    rank = {a: i for i, a in enumerate(algs)}
    rows = []
    for r in frame.iter_rows(named=True):
        p = r["p"]
        first = p is not None and (p > 0.5 or (p == 0.5 and rank[r["x"]] < rank[r["y"]]))
        if not first:
            continue
        rows.append(
            [
                r["x_name"], r["y_name"], format_number(p),
                format_interval(r["p_low"], r["p_high"]), str(r["models"]),
                f"{r['seeds_x']}, {r['seeds_y']}",
            ]
        )  # fmt: skip
    pct = spec.percent
    headers = ["X", "Y", "P(X has fewer falls than Y)", f"{pct}% CI", "Models", "Seeds (X, Y)"]
    align = ["l", "l", "r", "r", "r", "r"]
    seeds = int(max([0, *matrix.get_column("seeds_x").to_list()]))
    if seeds <= 1:  # no interval to show: leave its column out
        headers, align = headers[:3] + headers[4:], align[:3] + align[4:]
        rows = [row[:3] + row[4:] for row in rows]
    if seeds <= 1:
        note = "one seed: intervals over seeds are unavailable"
    else:
        note = (
            f"{pct}% percentile-bootstrap intervals ({spec.resamples:,} resamples of each "
            "algorithm's seeds, per model)"
        )
        if seeds < stats.FEW_SEEDS:
            note += f"; fewer than {stats.FEW_SEEDS} seeds: rough intervals"
    caption = (
        "Probability of improvement on falls: the chance that X's model has fewer falls than "
        "Y's model of the same iteration, over the seeds of each (the Mann-Whitney statistic "
        "U / (n_X n_Y), ties counted half), averaged over the models both have; 0.5 is no "
        "difference, and P(Y < X) = 1 - P(X < Y). Each pair once, the one with fewer "
        f"falls first (the CSV has every ordered pair); {_excluded_note(exclude_iterations)}; "
        f"{note}."
    )
    return Table(
        "probability_of_improvement",
        "Probability of improvement: falls per model",
        caption,
        frame,
        markdown_table(headers, rows, align),
    )


SOURCE_COLUMNS = ("file", "file_sha256", "algorithm", "seed", "iteration", "kind")


def sources_order(frame: pl.DataFrame) -> pl.DataFrame:
    """The sources' rows in the run's order, whatever the order of the logs given: seed (as a
    number: seed 2 before seed 10), algorithm (report order), iteration, kind (train before
    test), then the file and every other column, so no two rows tie (the shared base drive
    is one file under every algorithm)."""
    extra = []
    if "algorithm" in frame.columns:
        order = {a: i for i, a in enumerate(algorithm_order(frame["algorithm"].to_list()))}
        extra.append(pl.col("algorithm").replace_strict(order, return_dtype=pl.Int64).alias("_a"))
    if "kind" in frame.columns:
        extra.append((pl.col("kind") != "train").alias("_k"))
    present = {*frame.columns, *(e.meta.output_name() for e in extra)}
    keys = [c for c in ("seed", "_a", "iteration", "_k") if c in present]
    by = keys + [c for c in frame.columns if c not in keys]
    return frame.with_columns(extra).sort(by).drop(["_a", "_k"], strict=False)


def sources_table(*indexes: pl.DataFrame) -> Table:
    """The logs behind the report: one row per file with its hash, keys and step count."""
    parts = [
        ix.group_by([c for c in SOURCE_COLUMNS if c in ix.columns]).agg(steps=pl.len())
        for ix in indexes
        if not ix.is_empty()
    ]
    frame = pl.concat(parts, how="diagonal_relaxed").unique() if parts else None
    frame = (
        sources_order(frame)
        if frame is not None
        else (pl.DataFrame(schema={c: pl.String for c in SOURCE_COLUMNS}))
    )
    headers = list(frame.columns)
    rows = [
        [format_number(v) if isinstance(v, float) else str(v) for v in r] for r in frame.iter_rows()
    ]
    return Table(
        "sources",
        "Sources",
        "The MCAP logs this report was computed from.",
        frame,
        markdown_table(headers, rows, ["l"] * len(headers)),
    )


# --- writing ---------------------------------------------------------------------------------

CSV_SECONDS_DECIMALS = 3
"""Seconds in a CSV are rounded to the millisecond: a drive's times are step counts x dt
(dt a multiple of 1 ms), so sums and means over seeds stay exact at that resolution."""
CSV_METRES_DECIMALS = 3
"""Distances (``*_m``) to the millimetre."""
CSV_SIGNIFICANT = 7
"""Every other float (falls, rates, falls per km, probabilities, errors): seven significant
digits, which drops float noise (5.999999999999999 -> 6.0) and keeps a small MSE (0.02845216);
the rounding error stays below 5e-7 of the value, so a reader comparing with a relative
tolerance of 1e-6 (pytest.approx, numpy.isclose) sees the value it computed."""

_STAT_ENDINGS = ("_mean_low", "_mean_high", "_iqm_low", "_iqm_high", "_low", "_high",
                 "_mean", "_std", "_iqm", "_std_over_seeds")  # fmt: skip


def csv_rounding(column: str) -> tuple[str, int]:
    """How a float column is rounded in the report's CSVs, by the quantity it holds:
    ("decimals", 3) for seconds (``t_full``, ``t_limited``, ``*_s``) and metres (``*_m``),
    ("significant", 7) for the rest. A statistic's suffix (``_mean_low`` ...) is ignored."""
    base = column
    for ending in _STAT_ENDINGS:
        if base.endswith(ending):
            base = base[: -len(ending)]
            break
    if base.endswith(("t_full", "t_limited", "_s")) or base in ("t_full", "t_limited"):
        return "decimals", CSV_SECONDS_DECIMALS
    if base.endswith("_m"):
        return "decimals", CSV_METRES_DECIMALS
    return "significant", CSV_SIGNIFICANT


def round_significant(values, digits: int):
    """numpy array ``values`` rounded to ``digits`` significant digits (NaN, inf and 0 kept)."""
    import numpy as np  # polars brings it; only the writers need it

    a = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(a) & (a != 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(finite, np.floor(np.log10(np.abs(np.where(finite, a, 1.0)))), 0.0)
    decimals = digits - 1 - mag
    up = decimals >= 0  # dividing by an exact power of ten rounds correctly; multiplying by
    scale = 10.0 ** np.abs(decimals)  # 0.1 would not
    out = np.where(up, np.round(a * scale) / scale, np.round(a / scale) * scale)
    return np.where(finite, out, a)


def round_for_csv(frame: pl.DataFrame) -> pl.DataFrame:
    """``frame`` with every float column rounded as ``csv_rounding`` says (nulls kept)."""
    columns = []
    for name, dtype in frame.schema.items():
        if not dtype.is_float():
            continue
        how, digits = csv_rounding(name)
        col = frame.get_column(name)
        if how == "decimals":
            columns.append(col.round(digits))
        else:
            rounded = pl.Series(name, round_significant(col.to_numpy(), digits), dtype=dtype)
            columns.append(pl.select(pl.when(col.is_null()).then(None).otherwise(rounded))
                           .to_series().alias(name))  # fmt: skip
    return frame.with_columns(columns) if columns else frame


def write_csv(frame: pl.DataFrame, path: Path) -> Path:
    """Write ``frame`` as CSV atomically, its floats rounded (``round_for_csv``): the one CSV
    writer of the report and of re-scoring."""
    with atomic_write(path) as tmp:
        round_for_csv(frame).write_csv(tmp)
    return path


def write_table(table: Table, out_dir: Path) -> tuple[Path, Path]:
    """Write ``<name>.md`` (title, table, caption) and ``<name>.csv``; return both paths."""
    out_dir = Path(out_dir)
    md = write_text_atomic(
        out_dir / f"{table.name}.md", f"# {table.title}\n\n{table.markdown}\n{table.caption}\n"
    )
    csv = write_csv(table.frame, out_dir / f"{table.name}.csv")
    return md, csv


def build_tables(
    train: pl.DataFrame,
    test: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> list[Table]:
    """All report tables from per-drive metrics (`train_metrics` / `eval_metrics` output);
    tables of an empty side are left out."""
    tables: list[Table] = []
    if not train.is_empty():
        tables += [
            total_expert_time_table(train, exclude_iterations, spec),
            expert_time_per_iteration_table(train, spec),
            control_switches_table(train, exclude_iterations, spec),
        ]
    if not test.is_empty():
        tables += [
            falls_summary_table(test, exclude_iterations, spec),
            falls_per_model_table(test, spec),
            eval_drives_table(test, spec),
        ]
        if test.get_column("algorithm").n_unique() > 1:
            tables.append(improvement_table(test, exclude_iterations, spec))
    return tables


def _rows_of_kind(index: pl.DataFrame, kind: str) -> pl.DataFrame:
    return index.filter(pl.col("kind") == kind) if "kind" in index.columns else index


def _config_block(config: dict, note: str = "") -> str:
    block = "```json\n" + json.dumps(config, indent=2, sort_keys=True, default=str) + "\n```\n"
    return f"{note}\n\n{block}" if note else block


def statistics_note(seed_counts: Sequence[int], spec: IntervalSpec) -> str:
    """The report's paragraph on its statistics: seeds as the unit of replication, how the
    intervals are made, and a warning when fewer than `stats.FEW_SEEDS` seeds back them."""
    fewest = min(seed_counts) if seed_counts else 0
    most = max(seed_counts) if seed_counts else 0
    text = (
        "Statistics: seeds are the unit of replication (each seed is a whole run: its own "
        "base drive, models and test drives); the models and drives of one seed are not "
        "independent samples. "
    )
    if most <= 1:
        return text + (
            "**One seed: intervals over seeds are unavailable**; the tables give that run's "
            "values, and they say nothing about the spread between runs.\n"
        )
    if spec.method == stats.STUDENT_T:
        text += f"Intervals: {spec.describe()} over seeds, clipped to the quantity's range. "
    else:
        text += (
            f"Intervals: {spec.describe()}, seeded (the same logs give the same report); "
            "the mean and the interquartile mean (IQM, the mean of the middle half) of each "
            "quantity, resampled within each model where a table pools models. A percentile "
            "interval never leaves the quantity's range (no negative falls or seconds). "
        )
    text += (
        "The probability of improvement P(X has fewer falls than Y) compares the falls of "
        "two algorithms' models over seeds, model by model.\n"
    )
    if fewest < stats.FEW_SEEDS:
        count = f"{fewest}" if fewest == most else f"{fewest} to {most}"
        text += (
            f"\n> **Warning: {count} seeds back these intervals** (fewer than "
            f"{stats.FEW_SEEDS}). A bootstrap over so few seeds can only recombine the values "
            "seen and comes out too narrow; read the intervals as a description of these "
            "seeds, not as a guarantee.\n"
        )
    return text


def write_report(
    out_dir: Path,
    train_index: pl.DataFrame,
    test_index: pl.DataFrame,
    config: dict,
    seeds: Sequence[int],
    *,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
    config_note: str = "",
) -> Path:
    """Write tables (tables/*.md, *.csv), plots (plots/*.png) and ``report.md``; return its path.

        `train_index` and `test_index` are step indexes (rows of other kinds are ignored, so one
        index holding both works for both). `config` and `seeds` are recorded in the report;
        `spec` says how the intervals over seeds are made; `config_note` (where the config comes
    from) heads the Config section. The same logs give the same bytes.
        Raises DataError when neither index has a drive.
    """
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise DataError(f"{out_dir}: the report folder is an existing file")
    out_dir = Path(out_dir)
    train = train_metrics(train_index)
    test = eval_metrics(test_index)
    if train.is_empty() and test.is_empty():
        raise DataError("report: the index has no training drives and no test drives")
    tables = build_tables(train, test, exclude_iterations, spec)
    sources = sources_table(_rows_of_kind(train_index, "train"), _rows_of_kind(test_index, "test"))
    table_dir, plot_dir = out_dir / "tables", out_dir / "plots"
    for table in [*tables, sources]:
        write_table(table, table_dir)
    for name, frame in (("train_metrics", train), ("test_metrics", test)):
        write_csv(frame, table_dir / f"{name}.csv")
    figures = plots.write_plots(train, test, plot_dir, exclude_iterations, spec)

    data_seeds = sorted(
        set(train.get_column("seed").to_list()) | set(test.get_column("seed").to_list())
    )
    seeds_line = (
        f"Seeds: {', '.join(str(s) for s in seeds) or 'none given'} "
        f"({len(seeds)} seed{'s' if len(seeds) != 1 else ''})."
    )
    if sorted(seeds) != data_seeds:
        seeds_line += f" Seeds found in the logs: {', '.join(str(s) for s in data_seeds)}."
    seed_counts = [
        int(n)
        for frame in (train, test)
        if not frame.is_empty()
        for n in frame.group_by("algorithm").agg(pl.col("seed").n_unique()).get_column("seed")
    ]
    lines = [
        "# RG-DAgger evaluation report\n",
        seeds_line + "\n",
        f"Totals: {_excluded_note(exclude_iterations)}.\n",
        statistics_note(seed_counts, spec),
        "Per-drive metrics: [train_metrics.csv](tables/train_metrics.csv), "
        "[test_metrics.csv](tables/test_metrics.csv).\n",
        "## Tables\n",
    ]
    for t in tables:
        lines += [
            f"### {t.title}\n",
            t.markdown,
            f"{t.caption} ([Markdown](tables/{t.name}.md), [CSV](tables/{t.name}.csv))\n",
        ]
    lines.append("## Figures\n")
    for key, path in figures.items():
        caption = plots.FIGURE_TITLES[key]
        rel = path.relative_to(out_dir).as_posix()
        lines += [f"### {caption}\n", f"![{caption}]({rel})\n"]
    lines += [
        "## Sources\n",
        f"{sources.frame.height} log file(s): [sources.md](tables/sources.md), "
        "[sources.csv](tables/sources.csv).\n",
        "## Config\n",
        _config_block(config, config_note),
    ]
    return write_text_atomic(out_dir / "report.md", "\n".join(lines))
