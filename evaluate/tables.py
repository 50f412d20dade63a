"""The evaluation report: tables in the shapes of the thesis (Markdown + CSV), plots, report.md.

Tables (thesis chapter 4), each written as ``tables/<name>.md`` and ``tables/<name>.csv``:

- ``table_4_1_total_expert_time``: rows t_limited, t_full; a column per algorithm; seconds
  summed over the iterations (base iteration 0 left out by default).
- ``table_4_2_expert_time_per_iteration``: a row per iteration (0 included); columns
  algorithm x {t_full, t_limited}.
- ``table_4_3_falls``: a row per algorithm: mean and standard deviation of the falls of its
  models (base model left out by default), as in the thesis; with several seeds also the
  spread of that mean over seeds and its 95% confidence interval.
- ``falls_per_model``: a row per model iteration, a column per algorithm (Fig. 4.3's data).
- ``control_switches``: takeovers, handbacks, switches and mean takeover length per algorithm.
- ``test_drives``: per algorithm and model: distance, falls, falls per km, novice MSE.
- ``sources``: the logs the report was made from, with their SHA-256.

Numbers are means over seeds; with several seeds the Markdown shows ``mean ± std`` and the
CSV has ``<col>_std`` and ``<col>_ci95`` (Student-t half-width) next to each mean column
(null with one seed). CSV column names use the algorithm keys (``bc``, ``rg`` ...), Markdown
the thesis's names.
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
from rgdagger.evaluate import plots
from rgdagger.evaluate.metrics import (
    BASE_ITERATIONS,
    aggregate_seeds,
    algorithm_order,
    ci_suffix,
    display_name,
    eval_metrics,
    expert_time_totals,
    falls_per_seed,
    train_metrics,
)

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


def format_interval(mean: float | None, half_width: float | None, decimals: int = 2) -> str:
    """``[low, high]`` of a confidence interval, or `MISSING` when there is none."""
    if mean is None or half_width is None or not math.isfinite(half_width):
        return MISSING
    low = format_number(mean - half_width, decimals)
    high = format_number(mean + half_width, decimals)
    return f"[{low}, {high}]"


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


def _seed_note(n_seeds: int, confidence: float) -> str:
    if n_seeds <= 1:
        return "one seed: no standard deviation or confidence interval over seeds"
    return (
        f"mean ± std over {n_seeds} seeds; {round(confidence * 100)}% Student-t confidence "
        "intervals in the CSV"
    )


def _excluded_note(exclude_iterations: Collection[int]) -> str:
    if not exclude_iterations:
        return "all iterations included"
    its = ", ".join(str(i) for i in sorted(exclude_iterations))
    return f"iteration(s) {its} left out (the base track, shared by all algorithms)"


def _max_seeds(frame: pl.DataFrame) -> int:
    most = frame.get_column("n_seeds").max() if not frame.is_empty() else None
    return int(most) if isinstance(most, int | float) else 0


def _wide(
    agg: pl.DataFrame,
    index: str,
    values: Sequence[str],
    suffix: str,
    column: Callable[[str, str], str],
) -> pl.DataFrame:
    """Long aggregate (algorithm, index, v_mean, v_std, v_ci) -> a row per index value and
    columns `column(alg, v)`, `column(alg, v)_std`, `column(alg, v)_<suffix>` per algorithm."""
    keys = agg.select(index).unique().sort(index)
    for alg in algorithm_order(agg.get_column("algorithm").unique().to_list()):
        part = agg.filter(pl.col("algorithm") == alg)
        renames: dict[str, str] = {}
        for v in values:
            name = column(alg, v)
            renames[f"{v}_mean"] = name
            renames[f"{v}_std"] = f"{name}_std"
            renames[f"{v}_{suffix}"] = f"{name}_{suffix}"
        keys = keys.join(part.select(index, *renames).rename(renames), on=index, how="left")
    return keys


def total_expert_time_table(
    train: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    confidence: float = 0.95,
) -> Table:
    """Table 4.1: total t_limited and t_full per algorithm (seconds, summed over iterations)."""
    suffix = ci_suffix(confidence)
    agg = aggregate_seeds(
        expert_time_totals(train, exclude_iterations),
        ["t_limited", "t_full"],
        by=("algorithm",),
        confidence=confidence,
    )
    algs = agg.get_column("algorithm").to_list()
    data: dict[str, list] = {"mode": ["t_limited", "t_full"]}
    for row in agg.iter_rows(named=True):
        a = row["algorithm"]
        data[a] = [row["t_limited_mean"], row["t_full_mean"]]
        data[f"{a}_std"] = [row["t_limited_std"], row["t_full_std"]]
        data[f"{a}_{suffix}"] = [row[f"t_limited_{suffix}"], row[f"t_full_{suffix}"]]
    frame = pl.DataFrame(data, schema={k: (pl.String if k == "mode" else pl.Float64) for k in data})
    n_seeds = _max_seeds(agg)
    rows = []
    for i, mode in enumerate(("t_limited", "t_full")):
        rows.append([mode, *[format_mean(data[a][i], data[f"{a}_std"][i]) for a in algs]])
    if n_seeds > 1:
        for i, mode in enumerate(("t_limited", "t_full")):
            rows.append(
                [
                    f"{mode} {round(confidence * 100)}% CI",
                    *[format_interval(data[a][i], data[f"{a}_{suffix}"][i]) for a in algs],
                ]
            )
    markdown = markdown_table(["Mode", *[display_name(a) for a in algs]], rows)
    caption = (
        f"Total expert time in seconds, summed over the training iterations; "
        f"{_excluded_note(exclude_iterations)}; {_seed_note(n_seeds, confidence)}."
    )
    return Table(
        "table_4_1_total_expert_time", "Table 4.1: Total expert time", caption, frame, markdown
    )


def expert_time_per_iteration_table(train: pl.DataFrame, confidence: float = 0.95) -> Table:
    """Table 4.2: t_full and t_limited per iteration (rows) and algorithm (columns)."""
    suffix = ci_suffix(confidence)
    values = ["t_full", "t_limited"]
    agg = aggregate_seeds(train, values, by=("algorithm", "iteration"), confidence=confidence)
    frame = _wide(agg, "iteration", values, suffix, lambda a, v: f"{a}_{v}")
    algs = algorithm_order(agg.get_column("algorithm").unique().to_list())
    headers = ["Iteration"] + [f"{display_name(a)} {v}" for a in algs for v in values]
    rows = [
        [str(r["iteration"])]
        + [format_mean(r[f"{a}_{v}"], r[f"{a}_{v}_std"]) for a in algs for v in values]
        for r in frame.iter_rows(named=True)
    ]
    caption = (
        "Expert time in seconds per DAgger iteration (iteration 0: the base track); "
        f"{_seed_note(_max_seeds(agg), confidence)}."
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
    confidence: float = 0.95,
) -> Table:
    """Table 4.3: mean and standard deviation of the falls of each algorithm's models."""
    suffix = ci_suffix(confidence)
    values = ["models", "mean_falls", "std_falls", "total_falls"]
    agg = aggregate_seeds(
        falls_per_seed(test, exclude_iterations), values, by=("algorithm",), confidence=confidence
    )
    frame = agg.select(
        "algorithm",
        pl.col("algorithm").map_elements(display_name, return_dtype=pl.String).alias("name"),
        "n_seeds",
        pl.col("models_mean").alias("models"),
        pl.col("mean_falls_mean").alias("mean_falls"),
        pl.col("std_falls_mean").alias("std_falls"),
        pl.col("mean_falls_std").alias("mean_falls_std_over_seeds"),
        pl.col(f"mean_falls_{suffix}").alias(f"mean_falls_{suffix}"),
        pl.col("total_falls_mean").alias("total_falls"),
        pl.col("total_falls_std").alias("total_falls_std_over_seeds"),
        pl.col(f"total_falls_{suffix}").alias(f"total_falls_{suffix}"),
    )
    n_seeds = _max_seeds(agg)
    headers = ["DAgger variant", "Mean (Average)", "Standard deviation"]
    if n_seeds > 1:
        headers += ["Mean: std over seeds", f"Mean: {round(confidence * 100)}% CI", "Seeds"]
    rows = []
    for r in frame.iter_rows(named=True):
        row = [r["name"], format_number(r["mean_falls"]), format_number(r["std_falls"])]
        if n_seeds > 1:
            row += [
                format_number(r["mean_falls_std_over_seeds"]),
                format_interval(r["mean_falls"], r[f"mean_falls_{suffix}"]),
                str(r["n_seeds"]),
            ]
        rows.append(row)
    caption = (
        "Falls per model on the test track: mean and standard deviation (ddof = 1) over the "
        f"models of each seed, averaged over seeds; {_excluded_note(exclude_iterations)}"
        f"; {_seed_note(n_seeds, confidence)}."
    )
    return Table(
        "table_4_3_falls",
        "Table 4.3: Falls per model",
        caption,
        frame,
        markdown_table(headers, rows),
    )


def falls_per_model_table(test: pl.DataFrame, confidence: float = 0.95) -> Table:
    """Falls of each model (rows: model iteration) per algorithm (columns): Fig. 4.3's data."""
    suffix = ci_suffix(confidence)
    agg = aggregate_seeds(test, ["falls"], by=("algorithm", "iteration"), confidence=confidence)
    frame = _wide(agg, "iteration", ["falls"], suffix, lambda a, v: a)
    algs = algorithm_order(agg.get_column("algorithm").unique().to_list())
    rows = [
        [str(r["iteration"]), *[format_mean(r[a], r[f"{a}_std"]) for a in algs]]
        for r in frame.iter_rows(named=True)
    ]
    caption = (
        "Falls on the test track of the model trained after each iteration; "
        f"{_seed_note(_max_seeds(agg), confidence)}."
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
) -> Table:
    """A table with a row per `keys` and a cell per (value, header, decimals) of `columns`."""
    frame = agg.with_columns(
        pl.col("algorithm").map_elements(display_name, return_dtype=pl.String).alias("name")
    ).select(*keys, "name", pl.exclude(*keys, "name"))
    headers = ["Algorithm", *[k.capitalize() for k in keys if k != "algorithm"]]
    headers += [h for _, h, _ in columns]
    rows = [
        [r["name"], *[str(r[k]) for k in keys if k != "algorithm"]]
        + [format_mean(r[f"{v}_mean"], r[f"{v}_std"], d) for v, _, d in columns]
        for r in frame.iter_rows(named=True)
    ]
    return Table(name, title, caption, frame, markdown_table(headers, rows))


def control_switches_table(
    train: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    confidence: float = 0.95,
) -> Table:
    """A human expert's burden per algorithm: takeovers, handbacks, switches, takeover length."""
    columns = [
        ("takeovers", "Takeovers", 2),
        ("handbacks", "Handbacks", 2),
        ("switches", "Switches", 2),
        ("mean_takeover_s", "Mean takeover (s)", 2),
        ("t_full", "t_full (s)", 2),
    ]
    agg = aggregate_seeds(
        expert_time_totals(train, exclude_iterations),
        [c for c, _, _ in columns],
        by=("algorithm",),
        confidence=confidence,
    )
    caption = (
        "Control switches in the training drives, summed over iterations: a takeover hands "
        "control to the expert, a handback returns it (never at a track's first step); the "
        "mean takeover is the expert time after takeovers per takeover; "
        f"{_excluded_note(exclude_iterations)}; {_seed_note(_max_seeds(agg), confidence)}."
    )
    return _long_table(agg, ["algorithm"], columns, "control_switches", "Control switches", caption)


def eval_drives_table(test: pl.DataFrame, confidence: float = 0.95) -> Table:
    """Per algorithm and model: distance, falls, falls per km and novice MSE on the test drive."""
    columns = [
        ("distance_m", "Distance (m)", 1),
        ("falls", "Falls", 2),
        ("falls_per_km", "Falls per km", 3),
        ("novice_mse", "Novice MSE", 4),
    ]
    agg = aggregate_seeds(
        test, [c for c, _, _ in columns], by=("algorithm", "iteration"), confidence=confidence
    )
    caption = (
        "Test drives per model: the novice drives; the MSE is of the novice's steering "
        "against the expert's labels where the expert was queried; "
        f"{_seed_note(_max_seeds(agg), confidence)}."
    )
    return _long_table(
        agg, ["algorithm", "iteration"], columns, "test_drives", "Test drives", caption
    )


SOURCE_COLUMNS = ("file", "file_sha256", "algorithm", "seed", "iteration", "kind")


def sources_table(*indexes: pl.DataFrame) -> Table:
    """The logs behind the report: one row per file with its hash, keys and step count."""
    parts = [
        ix.group_by([c for c in SOURCE_COLUMNS if c in ix.columns]).agg(steps=pl.len())
        for ix in indexes
        if not ix.is_empty()
    ]
    frame = (
        pl.concat(parts, how="diagonal_relaxed").unique().sort("file")
        if parts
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


def write_table(table: Table, out_dir: Path) -> tuple[Path, Path]:
    """Write ``<name>.md`` (title, table, caption) and ``<name>.csv``; return both paths."""
    out_dir = Path(out_dir)
    md = write_text_atomic(
        out_dir / f"{table.name}.md", f"# {table.title}\n\n{table.markdown}\n{table.caption}\n"
    )
    csv = out_dir / f"{table.name}.csv"
    with atomic_write(csv) as tmp:
        table.frame.write_csv(tmp)
    return md, csv


def build_tables(
    train: pl.DataFrame,
    test: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    confidence: float = 0.95,
) -> list[Table]:
    """All report tables from per-drive metrics (`train_metrics` / `eval_metrics` output);
    tables of an empty side are left out."""
    tables: list[Table] = []
    if not train.is_empty():
        tables += [
            total_expert_time_table(train, exclude_iterations, confidence),
            expert_time_per_iteration_table(train, confidence),
            control_switches_table(train, exclude_iterations, confidence),
        ]
    if not test.is_empty():
        tables += [
            falls_summary_table(test, exclude_iterations, confidence),
            falls_per_model_table(test, confidence),
            eval_drives_table(test, confidence),
        ]
    return tables


def _rows_of_kind(index: pl.DataFrame, kind: str) -> pl.DataFrame:
    return index.filter(pl.col("kind") == kind) if "kind" in index.columns else index


def _config_block(config: dict) -> str:
    return "```json\n" + json.dumps(config, indent=2, sort_keys=True, default=str) + "\n```\n"


def write_report(
    out_dir: Path,
    train_index: pl.DataFrame,
    test_index: pl.DataFrame,
    config: dict,
    seeds: Sequence[int],
    *,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    confidence: float = 0.95,
) -> Path:
    """Write tables (tables/*.md, *.csv), plots (plots/*.png) and ``report.md``; return its path.

    `train_index` and `test_index` are step indexes (rows of other kinds are ignored, so one
    index holding both works for both). `config` and `seeds` are recorded in the report.
    Raises DataError when neither index has a drive.
    """
    if Path(out_dir).exists() and not Path(out_dir).is_dir():
        raise DataError(f"{out_dir}: the report folder is an existing file")
    out_dir = Path(out_dir)
    train = train_metrics(train_index)
    test = eval_metrics(test_index)
    if train.is_empty() and test.is_empty():
        raise DataError("report: the index has no training drives and no test drives")
    tables = build_tables(train, test, exclude_iterations, confidence)
    sources = sources_table(_rows_of_kind(train_index, "train"), _rows_of_kind(test_index, "test"))
    table_dir, plot_dir = out_dir / "tables", out_dir / "plots"
    for table in [*tables, sources]:
        write_table(table, table_dir)
    for name, frame in (("train_metrics", train), ("test_metrics", test)):
        with atomic_write(table_dir / f"{name}.csv") as tmp:
            frame.write_csv(tmp)
    figures = plots.write_plots(train, test, plot_dir, exclude_iterations)

    data_seeds = sorted(
        set(train.get_column("seed").to_list()) | set(test.get_column("seed").to_list())
    )
    seeds_line = (
        f"Seeds: {', '.join(str(s) for s in seeds) or 'none given'} "
        f"({len(seeds)} seed{'s' if len(seeds) != 1 else ''})."
    )
    if sorted(seeds) != data_seeds:
        seeds_line += f" Seeds found in the logs: {', '.join(str(s) for s in data_seeds)}."
    lines = [
        "# RG-DAgger evaluation report\n",
        seeds_line + "\n",
        f"Totals: {_excluded_note(exclude_iterations)}. "
        f"Confidence intervals: {round(confidence * 100)}% Student t over seeds "
        "(none with a single seed).\n",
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
        _config_block(config),
    ]
    return write_text_atomic(out_dir / "report.md", "\n".join(lines))
