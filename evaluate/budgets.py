"""The comparison at equal expert time: falls against expert time, and the budgets achieved.

Two tables and one figure beside the thesis's (``write_budget_report``, called by the
report command after ``write_report``):

- ``tradeoff_falls_vs_expert_time``: one row per algorithm (a budget variant such as
  ``rg@10`` is an algorithm of its own) and model iteration i: the expert time spent up to
  iteration i (t_full summed over the drives 1..i; 0 for the base model, whose D0 every
  algorithm shares) and the falls per km of model i on the test track, mean and 95% CI over
  seeds. The figure plots them, one point per algorithm × iteration × budget.
- ``budget_achieved``: per calibrated drive (iteration i >= 1 of a variant, or of a chain
  run with ``rules.target_rate``), the target share, the realised share t_full / drive time
  and their relative gap (realised / target − 1): how far iteration i's expert time fell from
  the target its thresholds were set for on iteration i-1's data (the counterfactual gap:
  the states change once the thresholds do), mean and CI over seeds.

Pure frame functions (``tradeoff_per_seed``, ``budget_per_seed``) feed the over-seed
aggregation of ``rgdagger.evaluate.metrics``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rgdagger.algorithms import CALIBRATED, split_variant
from rgdagger.atomic import atomic_write, write_text_atomic
from rgdagger.evaluate.metrics import aggregate_seeds, display_name, eval_metrics, train_metrics
from rgdagger.evaluate.plots import DPI, FIGSIZE, algorithm_color
from rgdagger.evaluate.stats import NONNEGATIVE, UNBOUNDED
from rgdagger.evaluate.tables import (
    Table,
    format_estimate,
    format_number,
    markdown_table,
    write_table,
)

TRADEOFF = "tradeoff_falls_vs_expert_time"
BUDGETS = "budget_achieved"
FIGURE = "tradeoff_falls_vs_expert_time.png"
FIGURE_TITLE = "Falls per km on the test track against expert time"
SECTION = "## Equal expert-time budgets"


def target_of(algorithm: str, target_rate: float = 0.0) -> float | None:
    """The budget a drive of ``algorithm`` was calibrated for: the variant's (``rg@10``:
    0.1), else ``target_rate`` for a calibrated algorithm when it is set; None: uncalibrated."""
    base, budget = split_variant(algorithm)
    if budget is not None:
        return budget
    if base in CALIBRATED and target_rate > 0:
        return target_rate
    return None


def tradeoff_per_seed(train: pl.DataFrame, test: pl.DataFrame) -> pl.DataFrame:
    """Per (algorithm, seed, iteration) of the test drives: the expert time up to that model
    (``expert_s``: t_full of drives 1..i; base iteration 0 counts 0) and ``falls_per_km``.

    ``train`` and ``test`` are ``train_metrics`` / ``eval_metrics`` outputs."""
    spent = (
        train.filter(pl.col("iteration") > 0)
        .select("algorithm", "seed", "iteration", "t_full")
        .sort("algorithm", "seed", "iteration")
        .with_columns(expert_s=pl.col("t_full").cum_sum().over("algorithm", "seed"))
        .drop("t_full")
    )
    out = test.select("algorithm", "seed", "iteration", "falls_per_km", "falls").join(
        spent, on=["algorithm", "seed", "iteration"], how="left"
    )
    return out.with_columns(
        pl.when(pl.col("iteration") == 0).then(0.0).otherwise(pl.col("expert_s")).alias("expert_s")
    ).filter(pl.col("expert_s").is_not_null())


def budget_per_seed(train: pl.DataFrame, target_rate: float = 0.0) -> pl.DataFrame:
    """Per calibrated drive (algorithm, seed, iteration >= 1): ``target``, ``realised``
    (t_full / drive time) and ``gap`` (realised / target − 1)."""
    rows = train.filter(pl.col("iteration") > 0)
    names = rows.get_column("algorithm").unique().to_list()
    targets = {a: target_of(a, target_rate) for a in names}
    targets = {a: t for a, t in targets.items() if t is not None}
    if not targets:
        return pl.DataFrame(
            schema={"algorithm": pl.String, "seed": pl.Int64, "iteration": pl.Int64,
                    "target": pl.Float64, "realised": pl.Float64, "gap": pl.Float64}
        )  # fmt: skip
    return (
        rows.filter(pl.col("algorithm").is_in(list(targets)))
        .with_columns(
            target=pl.col("algorithm").replace_strict(targets, return_dtype=pl.Float64),
            realised=pl.col("t_full") / pl.col("drive_s"),
        )
        .with_columns(gap=pl.col("realised") / pl.col("target") - 1.0)
        .select("algorithm", "seed", "iteration", "target", "realised", "gap")
    )


def _cell(row: Mapping[str, Any], value: str, decimals: int = 2) -> str:
    """``mean [low, high]``: the mean over seeds and its 95% bootstrap interval."""
    return format_estimate(
        row[f"{value}_mean"], row[f"{value}_mean_low"], row[f"{value}_mean_high"], decimals
    )


def tradeoff_table(per_seed: pl.DataFrame) -> Table:
    """The trade-off: expert time spent against falls per km, per algorithm and model."""
    agg = aggregate_seeds(per_seed, ["expert_s", "falls_per_km", "falls"])
    rows = [
        [display_name(r["algorithm"]), str(r["iteration"]), str(r["n_seeds"]),
         _cell(r, "expert_s", 1), _cell(r, "falls_per_km"), _cell(r, "falls")]
        for r in agg.iter_rows(named=True)
    ]  # fmt: skip
    headers = ["Algorithm", "Model", "Seeds", "Expert time (s)", "Falls per km", "Falls"]
    caption = (
        "Expert time: t_full summed over the drives 1..i that model i was trained on (the "
        "shared base drive not counted); falls on the held-out test track; means over seeds "
        "with the 95% percentile-bootstrap interval in brackets (none with one seed)."
    )
    return Table(TRADEOFF, "Falls against expert time", caption, agg, markdown_table(headers, rows))


def budget_table(per_seed: pl.DataFrame) -> Table:
    """Achieved against target budget per calibrated algorithm and iteration, and overall."""
    agg = aggregate_seeds(
        per_seed,
        ["target", "realised", "gap"],
        bounds={"target": NONNEGATIVE, "realised": NONNEGATIVE, "gap": UNBOUNDED},
    )  # fmt: skip (a gap may be below 0)
    rows = [
        [display_name(r["algorithm"]), str(r["iteration"]), str(r["n_seeds"]),
         format_number(r["target_mean"], 3), _cell(r, "realised", 3),
         _cell(r, "gap", 2)]
        for r in agg.iter_rows(named=True)
    ]  # fmt: skip
    headers = ["Algorithm", "Iteration", "Seeds", "Target", "Realised", "Gap"]
    caption = (
        "Target: the share of the drive's steps the expert should control, the thresholds "
        "having been set on the previous iteration's drive (scored by the novice that drives); "
        "realised: t_full / drive time of this iteration's drive; gap: realised / target − 1."
    )
    return Table(BUDGETS, "Expert-time budget: achieved against target", caption, agg,
                 markdown_table(headers, rows))  # fmt: skip


def plot_tradeoff(per_seed: pl.DataFrame, path: Path) -> Path:
    """Falls per km against expert time: a line per algorithm through its models, error bars
    the 95% intervals over seeds (both axes); budget variants dashed, in their algorithm's
    colour."""
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    agg = aggregate_seeds(per_seed, ["expert_s", "falls_per_km"])
    for (alg,), part in agg.group_by(["algorithm"], maintain_order=True):
        base, budget = split_variant(str(alg))

        def err(col: str, part: pl.DataFrame = part) -> np.ndarray | None:
            """Asymmetric error bars: mean - low, high - mean (none without intervals)."""
            low, high = part.get_column(f"{col}_mean_low"), part.get_column(f"{col}_mean_high")
            if low.null_count() == len(low):
                return None
            mean = part.get_column(f"{col}_mean").to_numpy().astype(float)
            lo = np.nan_to_num(low.to_numpy().astype(float), nan=0.0)
            hi = np.nan_to_num(high.to_numpy().astype(float), nan=0.0)
            known = ~np.isnan(low.to_numpy().astype(float))
            return np.vstack([np.where(known, mean - lo, 0.0), np.where(known, hi - mean, 0.0)])

        ax.errorbar(
            part.get_column("expert_s_mean").to_numpy(),
            part.get_column("falls_per_km_mean").to_numpy(),
            xerr=err("expert_s"), yerr=err("falls_per_km"),
            color=algorithm_color(base), linestyle="--" if budget is not None else "-",
            marker="s" if budget is not None else "o", markersize=4, capsize=3,
            label=display_name(str(alg)),
        )  # fmt: skip
    if agg.is_empty():
        ax.text(0.5, 0.5, "no test drives", ha="center", va="center", transform=ax.transAxes)
    n = max(agg.get_column("n_seeds").to_list(), default=0)
    ax.set_xlabel("expert time spent up to the model, t_full (s)")
    ax.set_ylabel("falls per km (test track)")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title(f"{FIGURE_TITLE} ({n} seed{'s' if n != 1 else ''})")
    if not agg.is_empty():
        ax.legend(fontsize=7, ncol=2)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def write_budget_report(
    out_dir: Path,
    train_index: pl.DataFrame,
    test_index: pl.DataFrame,
    config: Mapping[str, Any],
) -> list[Path]:
    """Write the two tables and the figure under ``out_dir`` and add their section to
    ``out_dir/report.md`` (written by ``write_report`` first). Returns the files written."""
    out_dir = Path(out_dir)
    train = train_metrics(train_index.filter(pl.col("kind") == "train"))
    test = eval_metrics(test_index.filter(pl.col("kind") == "test"))
    rate = float(config.get("rules", {}).get("target_rate", 0.0) or 0.0)
    written: list[Path] = []
    tradeoff = tradeoff_table(tradeoff_per_seed(train, test)) if not test.is_empty() else None
    budgets = budget_table(budget_per_seed(train, rate)) if not train.is_empty() else None
    lines = [f"{SECTION}\n"]
    for table in (tradeoff, budgets):
        if table is None or table.frame.is_empty():
            continue
        written += write_table(table, out_dir / "tables")
        lines += [f"### {table.title}\n", table.markdown,
                  f"{table.caption} ([Markdown](tables/{table.name}.md), "
                  f"[CSV](tables/{table.name}.csv))\n"]  # fmt: skip
    if tradeoff is not None:
        fig = plot_tradeoff(tradeoff_per_seed(train, test), out_dir / "plots" / FIGURE)
        written.append(fig)
        lines += [f"### {FIGURE_TITLE}\n", f"![{FIGURE_TITLE}](plots/{FIGURE})\n"]
    report = out_dir / "report.md"
    if report.exists():
        text = report.read_text()
        text = text.split(f"\n{SECTION}\n")[0].rstrip("\n") + "\n\n" + "\n".join(lines)
        written.append(write_text_atomic(report, text))
    return written
