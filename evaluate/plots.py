"""PNG plots in the shapes of the thesis's Figures 4.1-4.4 (matplotlib, Agg, no pyplot state).

Inputs are the per-drive metrics of `rgdagger.evaluate.metrics` (`train_metrics`,
`eval_metrics`). Figures are drawn on the Agg canvas directly (`Figure` +
`FigureCanvasAgg`), so importing this module does not touch pyplot or the global backend.
Values are means over seeds; with several seeds, error bars show ±1
standard deviation over seeds. Every figure is `FIGSIZE` inches at `DPI` (so
``FIGSIZE * DPI`` pixels) and is written to a temporary name, then renamed.
"""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path

import matplotlib
import numpy as np
import polars as pl
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from rgdagger.algorithms import ALGORITHMS
from rgdagger.atomic import atomic_write
from rgdagger.evaluate.metrics import (
    BASE_ITERATIONS,
    aggregate_seeds,
    display_name,
    expert_time_totals,
    falls_per_seed,
    without_iterations,
)

FIGSIZE: tuple[float, float] = (8.0, 4.5)
"""Figure size in inches."""
DPI: int = 100
"""Pixels per inch: the PNGs are 800 x 450."""

FIGURE_FILES: dict[str, str] = {
    "fig_4_1": "fig_4_1_expert_time_per_iteration.png",
    "fig_4_2": "fig_4_2_total_expert_time.png",
    "fig_4_3": "fig_4_3_falls_per_model.png",
    "fig_4_4": "fig_4_4_total_falls.png",
}
"""File name of each figure under the plot folder."""

FIGURE_TITLES: dict[str, str] = {
    "fig_4_1": "Figure 4.1: Expert time per iteration",
    "fig_4_2": "Figure 4.2: Total expert time",
    "fig_4_3": "Figure 4.3: Falls per model on the test track",
    "fig_4_4": "Figure 4.4: Total falls on the test track",
}
"""Title of each figure (also its caption in report.md)."""

_PALETTE = [to_rgb(c) for c in matplotlib.color_sequences["tab10"]]


def algorithm_color(algorithm: str) -> tuple[float, float, float]:
    """A fixed colour per algorithm, the same in every figure."""
    keys = list(ALGORITHMS)
    i = keys.index(algorithm) if algorithm in keys else len(keys) + sum(map(ord, algorithm))
    return _PALETTE[i % len(_PALETTE)]


def _new_figure() -> tuple[Figure, Axes]:
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _save(fig: Figure, path: Path) -> Path:
    """Save as PNG via a temporary name beside `path`, then rename (no half-written file)."""
    path = Path(path)
    with atomic_write(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return path


def _spread(std: pl.Series, n_seeds: pl.Series) -> np.ndarray | None:
    """Error bar half-lengths (std over seeds) or None with a single seed everywhere."""
    if _most(n_seeds) < 2:
        return None
    return std.fill_null(0.0).to_numpy()


def _most(n_seeds: pl.Series) -> int:
    """The largest seed count (0 for an empty or all-null column)."""
    top = n_seeds.max()
    return int(top) if isinstance(top, int | float) else 0


def _empty(ax: Axes, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()


def _seeds_label(n: int) -> str:
    return f"mean ± std over {n} seeds" if n > 1 else "one seed"


def _iterations_note(frame: pl.DataFrame, exclude_iterations: Collection[int], what: str) -> str:
    """E.g. "sum over iterations 1-10 (0 left out)" for the x label of a totals chart."""
    its = sorted(
        set(without_iterations(frame, exclude_iterations).get_column("iteration").to_list())
    )
    span = f"{its[0]}-{its[-1]}" if len(its) > 1 else ", ".join(map(str, its))
    left = sorted(set(exclude_iterations) & set(frame.get_column("iteration").to_list()))
    out = f"sum over {what} {span}"
    return out + (f" ({', '.join(map(str, left))} left out)" if left else "")


def plot_expert_time_per_iteration(
    train: pl.DataFrame, path: Path, exclude_iterations: Collection[int] = BASE_ITERATIONS
) -> Path:
    """Figure 4.1: expert time per iteration per algorithm; t_full solid, t_limited dashed.

    The base iteration is left out by default (its 1200 s would flatten the rest).
    """
    fig, ax = _new_figure()
    agg = aggregate_seeds(without_iterations(train, exclude_iterations), ["t_full", "t_limited"])
    if agg.is_empty():
        _empty(ax, "no training drives")
        return _save(fig, path)
    for k, ((alg,), part) in enumerate(agg.group_by(["algorithm"], maintain_order=True)):
        it = part.get_column("iteration").to_numpy() + _dodge(k, agg)
        for value, style in (("t_limited", "--"), ("t_full", "-")):
            # t_limited underneath, wide and faded: where it equals t_full the pair shows as a
            # solid line in a dashed halo.
            limited = value == "t_limited"
            ax.errorbar(
                it,
                part.get_column(f"{value}_mean").to_numpy(),
                yerr=_spread(part.get_column(f"{value}_std"), part.get_column("n_seeds")),
                color=algorithm_color(alg),
                linestyle=style,
                linewidth=3.0 if limited else 1.5,
                alpha=0.5 if limited else 1.0,
                marker=None if limited else "o",
                markersize=4,
                capsize=3,
            )
    handles = [
        Line2D([], [], color=algorithm_color(a), marker="o", markersize=4, label=display_name(a))
        for a in agg.get_column("algorithm").unique(maintain_order=True).to_list()
    ]
    handles += [
        Line2D([], [], color="black", linestyle="-", label="t_full (expert controls)"),
        Line2D(
            [],
            [],
            color="black",
            linestyle="--",
            linewidth=3.0,
            alpha=0.5,
            label="t_limited (expert queried)",
        ),
    ]
    ax.set_xlabel("DAgger iteration")
    ax.set_ylabel("expert time (s)")
    ax.set_xticks(np.unique(agg.get_column("iteration").to_numpy()))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title(f"{FIGURE_TITLES['fig_4_1']} ({_seeds_label(_max(agg))})")
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def _dodge(k: int, agg: pl.DataFrame, step: float = 0.06) -> float:
    """Small x offset of the k-th algorithm so that error bars at one iteration do not overlap."""
    n = agg.get_column("algorithm").n_unique()
    return (k - (n - 1) / 2) * step if _max(agg) > 1 else 0.0


def _max(agg: pl.DataFrame) -> int:
    return _most(agg.get_column("n_seeds")) if not agg.is_empty() else 0


def _bars(
    ax: Axes, agg: pl.DataFrame, values: list[tuple[str, str]], ylabel: str, note: str
) -> None:
    """Grouped bars: a group per algorithm, a bar per (value column, label)."""
    algs = agg.get_column("algorithm").to_list()
    x = np.arange(len(algs))
    width = 0.8 / len(values)
    for j, (value, label) in enumerate(values):
        heights = agg.get_column(f"{value}_mean").fill_null(0.0).to_numpy()
        err = _spread(agg.get_column(f"{value}_std"), agg.get_column("n_seeds"))
        centres = x + (j - (len(values) - 1) / 2) * width
        ax.bar(
            centres,
            heights,
            width,
            yerr=err,
            capsize=3,
            color=[algorithm_color(a) for a in algs],
            alpha=1.0 if j == 0 else 0.45,
            hatch=None if j == 0 else "//",
            edgecolor="black",
            linewidth=0.5,
            label=label,
        )
        tops = heights + (err if err is not None else 0.0)
        for cx, top, h in zip(centres, tops, heights, strict=True):
            ax.annotate(
                f"{h:.0f}",
                (cx, top),
                xytext=(0, 2),
                textcoords="offset points",
                ha="center",
                va="bottom",
                fontsize=7,
            )
    ax.set_xticks(x, [display_name(a) for a in algs], fontsize=8)
    ax.set_xlabel(note, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.margins(y=0.12)


def plot_total_expert_time(
    train: pl.DataFrame, path: Path, exclude_iterations: Collection[int] = BASE_ITERATIONS
) -> Path:
    """Figure 4.2: total expert time per algorithm, bars for t_full and t_limited."""
    fig, ax = _new_figure()
    totals = expert_time_totals(train, exclude_iterations)
    agg = aggregate_seeds(totals, ["t_full", "t_limited"], by=("algorithm",))
    if agg.is_empty():
        _empty(ax, "no training drives")
        return _save(fig, path)
    _bars(
        ax,
        agg,
        [("t_full", "t_full (expert controls)"), ("t_limited", "t_limited (expert queried)")],
        "total expert time (s)",
        _iterations_note(train, exclude_iterations, "iterations"),
    )
    ax.legend(fontsize=8)
    ax.set_title(f"{FIGURE_TITLES['fig_4_2']} ({_seeds_label(_max(agg))})")
    return _save(fig, path)


def plot_falls_per_model(
    test: pl.DataFrame, path: Path, exclude_iterations: Collection[int] = ()
) -> Path:
    """Figure 4.3: falls on the test track per model iteration per algorithm (0 included)."""
    fig, ax = _new_figure()
    agg = aggregate_seeds(without_iterations(test, exclude_iterations), ["falls"])
    if agg.is_empty():
        _empty(ax, "no test drives")
        return _save(fig, path)
    for k, ((alg,), part) in enumerate(agg.group_by(["algorithm"], maintain_order=True)):
        ax.errorbar(
            part.get_column("iteration").to_numpy() + _dodge(k, agg),
            part.get_column("falls_mean").to_numpy(),
            yerr=_spread(part.get_column("falls_std"), part.get_column("n_seeds")),
            color=algorithm_color(alg),
            marker="o",
            markersize=4,
            capsize=3,
            label=display_name(alg),
        )
    ax.set_xlabel("model (DAgger iteration)")
    ax.set_ylabel("falls")
    ax.set_xticks(np.unique(agg.get_column("iteration").to_numpy()))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.set_title(f"{FIGURE_TITLES['fig_4_3']} ({_seeds_label(_max(agg))})")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_total_falls(
    test: pl.DataFrame, path: Path, exclude_iterations: Collection[int] = BASE_ITERATIONS
) -> Path:
    """Figure 4.4: total falls of all models per algorithm (base model left out by default)."""
    fig, ax = _new_figure()
    agg = aggregate_seeds(
        falls_per_seed(test, exclude_iterations), ["total_falls"], by=("algorithm",)
    )
    if agg.is_empty():
        _empty(ax, "no test drives")
        return _save(fig, path)
    _bars(
        ax,
        agg,
        [("total_falls", "total falls")],
        "total falls",
        _iterations_note(test, exclude_iterations, "models"),
    )
    ax.set_title(f"{FIGURE_TITLES['fig_4_4']} ({_seeds_label(_max(agg))})")
    return _save(fig, path)


def write_plots(
    train: pl.DataFrame,
    test: pl.DataFrame,
    out_dir: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
) -> dict[str, Path]:
    """All four figures into `out_dir` (figures of an empty side are skipped); key -> path."""
    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    if not train.is_empty():
        written["fig_4_1"] = plot_expert_time_per_iteration(
            train, out_dir / FIGURE_FILES["fig_4_1"], exclude_iterations
        )
        written["fig_4_2"] = plot_total_expert_time(
            train, out_dir / FIGURE_FILES["fig_4_2"], exclude_iterations
        )
    if not test.is_empty():
        written["fig_4_3"] = plot_falls_per_model(test, out_dir / FIGURE_FILES["fig_4_3"])
        written["fig_4_4"] = plot_total_falls(
            test, out_dir / FIGURE_FILES["fig_4_4"], exclude_iterations
        )
    return written
