"""PNG plots in the shapes of the thesis's Figures 4.1-4.4 (matplotlib, Agg, no pyplot state).

Inputs are the per-drive metrics of `rgdagger.evaluate.metrics` (`train_metrics`,
`eval_metrics`). Figures are drawn on the Agg canvas directly (`Figure` +
`FigureCanvasAgg`), so importing this module does not touch pyplot or the global backend.
Values are means over seeds; with several seeds, whiskers show the interval of the mean
over seeds (by default the 95% percentile bootstrap, `rgdagger.evaluate.stats`), and the bar
charts (Figures 4.2 and 4.4) show each seed's value as a point over its bar, so the spread is
there to see. The probability-of-improvement matrix (falls per model, every pair of
algorithms) is a figure of its own. Every figure is `FIGSIZE` inches at `DPI` (so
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
from rgdagger.evaluate import stats
from rgdagger.evaluate.metrics import (
    BASE_ITERATIONS,
    aggregate_seeds,
    algorithm_order,
    display_name,
    expert_time_totals,
    falls_per_seed,
    improvement_matrix,
    without_iterations,
)
from rgdagger.evaluate.stats import DEFAULT_INTERVALS, IntervalSpec

FIGSIZE: tuple[float, float] = (8.0, 4.5)
"""Figure size in inches."""
DPI: int = 100
"""Pixels per inch: the PNGs are 800 x 450."""

FIGURE_FILES: dict[str, str] = {
    "fig_4_1": "fig_4_1_expert_time_per_iteration.png",
    "fig_4_2": "fig_4_2_total_expert_time.png",
    "fig_4_3": "fig_4_3_falls_per_model.png",
    "fig_4_4": "fig_4_4_total_falls.png",
    "improvement": "fig_improvement_falls.png",
}
"""File name of each figure under the plot folder."""

FIGURE_TITLES: dict[str, str] = {
    "fig_4_1": "Figure 4.1: Expert time per iteration",
    "fig_4_2": "Figure 4.2: Total expert time",
    "fig_4_3": "Figure 4.3: Falls per model on the test track",
    "fig_4_4": "Figure 4.4: Total falls on the test track",
    "improvement": "Probability of improvement: P(row has fewer falls than column) per model",
}
"""Title of each figure (also its caption in report.md)."""

_PALETTE = [to_rgb(c) for c in matplotlib.color_sequences["tab10"]]


_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*", "h", "<", ">")
MARKER_SIZE: float = 5.0
"""Marker size (points) of Figures 4.1 (t_full) and 4.3."""
LIMITED_MARKER_SIZE: float = 8.0
"""Figure 4.1's hollow t_limited markers: larger, so a filled t_full marker shows inside."""
DODGE_SPAN: float = 0.6
"""Figures 4.1 and 4.3: the algorithms at one iteration stand side by side over at most this
much of an iteration ..."""
DODGE_MAX_STEP: float = 0.15
"""... and at most this far apart."""


def _algorithm_slot(algorithm: str) -> int:
    keys = list(ALGORITHMS)
    return keys.index(algorithm) if algorithm in keys else len(keys) + sum(map(ord, algorithm))


def algorithm_color(algorithm: str) -> tuple[float, float, float]:
    """A fixed colour per algorithm, the same in every figure."""
    return _PALETTE[_algorithm_slot(algorithm) % len(_PALETTE)]


def algorithm_marker(algorithm: str) -> str:
    """A fixed marker shape per algorithm (the seven known ones all differ), so that lines of
    equal values still show every algorithm."""
    return _MARKERS[_algorithm_slot(algorithm) % len(_MARKERS)]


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


def _whiskers(part: pl.DataFrame, value: str) -> np.ndarray | None:
    """``(2, n)`` whisker lengths below and above the mean (its interval over seeds), or None
    with a single seed everywhere; 0 where a group has no interval."""
    if _most(part.get_column("n_seeds")) < 2:
        return None
    mean = part.get_column(f"{value}_mean").fill_null(0.0).to_numpy()
    low = part.get_column(f"{value}_mean_low").to_numpy()
    high = part.get_column(f"{value}_mean_high").to_numpy()
    low = np.where(np.isnan(low.astype(np.float64)), mean, low)
    high = np.where(np.isnan(high.astype(np.float64)), mean, high)
    return np.clip(np.stack([mean - low, high - mean]), 0.0, None)


def _most(n_seeds: pl.Series) -> int:
    """The largest seed count (0 for an empty or all-null column)."""
    top = n_seeds.max()
    return int(top) if isinstance(top, int | float) else 0


def _empty(ax: Axes, message: str) -> None:
    ax.text(0.5, 0.5, message, ha="center", va="center", transform=ax.transAxes)
    ax.set_axis_off()


def _seeds_label(n: int, spec: IntervalSpec, points: bool = False) -> str:
    if n <= 1:
        return "one seed"
    what = "bootstrap" if spec.method == stats.BOOTSTRAP else "Student-t"
    return f"mean, {spec.percent}% {what} CI over {n} seeds" + ("; dots: seeds" if points else "")


def _aggregate(
    per_seed: pl.DataFrame, values: list[str], by: tuple[str, ...], spec: IntervalSpec
) -> pl.DataFrame:
    return aggregate_seeds(
        per_seed, values, by, spec.confidence, method=spec.method, resamples=spec.resamples,
        seed=spec.seed,
    )  # fmt: skip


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
    train: pl.DataFrame,
    path: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Path:
    """Figure 4.1 as a PNG (see :func:`figure_expert_time_per_iteration`)."""
    return _save(figure_expert_time_per_iteration(train, exclude_iterations, spec), path)


def figure_expert_time_per_iteration(
    train: pl.DataFrame,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Figure:
    """Figure 4.1: expert time per iteration per algorithm; t_full solid with filled markers,
    t_limited dashed with hollow (larger) markers of the same shape, so where the two are
    equal the filled marker sits in its ring.

    Algorithms whose values coincide stay visible: each has its own marker shape and a small
    x offset (:func:`_dodge`), and the legend sits outside the axes. The base iteration is
    left out by default (its 1200 s would flatten the rest).
    """
    fig, ax = _new_figure()
    agg = _aggregate(
        without_iterations(train, exclude_iterations), ["t_full", "t_limited"],
        ("algorithm", "iteration"), spec,
    )  # fmt: skip
    if agg.is_empty():
        _empty(ax, "no training drives")
        return fig
    for k, ((alg,), part) in enumerate(agg.group_by(["algorithm"], maintain_order=True)):
        it = part.get_column("iteration").to_numpy() + _dodge(k, agg)
        for value, style in (("t_limited", "--"), ("t_full", "-")):
            limited = value == "t_limited"
            ax.errorbar(
                it,
                part.get_column(f"{value}_mean").to_numpy(),
                yerr=_whiskers(part, value),
                color=algorithm_color(alg),
                linestyle=style,
                linewidth=1.0 if limited else 1.5,
                marker=algorithm_marker(alg),
                markersize=LIMITED_MARKER_SIZE if limited else MARKER_SIZE,
                markerfacecolor="none" if limited else algorithm_color(alg),
                markeredgewidth=1.0,
                capsize=3,
                label=f"{display_name(alg)} {value}",
                zorder=2 if limited else 3,
            )
    handles = [
        Line2D([], [], color=algorithm_color(a), marker=algorithm_marker(a),
               markersize=MARKER_SIZE, label=display_name(a))
        for a in agg.get_column("algorithm").unique(maintain_order=True).to_list()
    ]  # fmt: skip
    handles += [
        Line2D([], [], color="black", linestyle="-", marker="o", markersize=MARKER_SIZE,
               label="t_full (expert controls)"),
        Line2D([], [], color="black", linestyle="--", linewidth=1.0, marker="o",
               markersize=LIMITED_MARKER_SIZE, markerfacecolor="none",
               label="t_limited (expert queried)"),
    ]  # fmt: skip
    ax.set_xlabel("DAgger iteration (algorithms side by side)")
    ax.set_ylabel("expert time (s)")
    ax.set_xticks(np.unique(agg.get_column("iteration").to_numpy()))
    _floor_band(ax)
    ax.grid(alpha=0.3)
    ax.set_title(f"{FIGURE_TITLES['fig_4_1']} ({_seeds_label(_max(agg), spec)})", fontsize=10)
    _outside_legend(ax, handles)
    return fig


def _floor_band(ax: Axes) -> None:
    """A little room under 0, so markers at 0 (an algorithm that never asks the expert) are
    drawn whole instead of cut in half by the axis."""
    _, top = ax.get_ylim()
    top = max(top, 1.0)
    ax.set_ylim(-0.05 * top, top * 1.04)


def _outside_legend(ax: Axes, handles: list | None = None) -> None:
    """The legend in a band right of the axes (constrained layout makes room for it), so it
    never covers data."""
    kw = {} if handles is None else {"handles": handles}
    ax.legend(**kw, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _dodge(k: int, agg: pl.DataFrame) -> float:
    """The x offset of the k-th of n algorithms: they stand side by side around each iteration,
    over at most 0.6 of an iteration, so that equal values (and error bars) do not hide one
    another."""
    n = agg.get_column("algorithm").n_unique()
    if n < 2:
        return 0.0
    step = min(DODGE_MAX_STEP, DODGE_SPAN / n)
    return (k - (n - 1) / 2) * step


def _max(agg: pl.DataFrame) -> int:
    return _most(agg.get_column("n_seeds")) if not agg.is_empty() else 0


def _bars(
    ax: Axes,
    agg: pl.DataFrame,
    per_seed: pl.DataFrame,
    values: list[tuple[str, str]],
    ylabel: str,
    note: str,
) -> None:
    """Grouped bars: a group per algorithm, a bar per (value column, label); whiskers: the
    interval of the mean; with several seeds each seed's value (`per_seed`) as a dot."""
    algs = agg.get_column("algorithm").to_list()
    x = np.arange(len(algs))
    width = 0.8 / len(values)
    several = _max(agg) > 1
    for j, (value, label) in enumerate(values):
        heights = agg.get_column(f"{value}_mean").fill_null(0.0).to_numpy()
        err = _whiskers(agg, value)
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
            error_kw={"zorder": 4},
        )
        tops = heights + (err[1] if err is not None else 0.0)
        if several:
            _seed_points(ax, per_seed, algs, centres, value, width)
            top_seed = per_seed.group_by("algorithm").agg(pl.col(value).cast(pl.Float64).max())
            most = dict(top_seed.iter_rows())
            tops = np.maximum(tops, [float(most.get(a) or 0.0) for a in algs])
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
    ax.set_ylim(bottom=0)
    ax.grid(axis="y", alpha=0.3)
    ax.margins(y=0.12)


def _seed_points(
    ax: Axes,
    per_seed: pl.DataFrame,
    algs: list[str],
    centres: np.ndarray,
    value: str,
    width: float,
) -> None:
    """Each seed's value as a dot over its bar, spread evenly across the bar in seed order
    (no random jitter: the figure is the same for the same logs)."""
    for alg, cx in zip(algs, centres, strict=True):
        part = per_seed.filter(pl.col("algorithm") == alg).sort("seed")
        y = part.get_column(value).cast(pl.Float64).to_numpy()
        y = y[~np.isnan(y)]
        if not y.size:
            continue
        offsets = np.linspace(-0.3, 0.3, y.size) * width if y.size > 1 else np.zeros(1)
        ax.scatter(
            cx + offsets, y, s=12, color="white", edgecolors="black", linewidths=0.7, zorder=5
        )


def plot_total_expert_time(
    train: pl.DataFrame,
    path: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Path:
    """Figure 4.2: total expert time per algorithm, bars for t_full and t_limited, dots for
    the seeds."""
    fig, ax = _new_figure()
    totals = expert_time_totals(train, exclude_iterations)
    agg = _aggregate(totals, ["t_full", "t_limited"], ("algorithm",), spec)
    if agg.is_empty():
        _empty(ax, "no training drives")
        return _save(fig, path)
    _bars(
        ax,
        agg,
        totals,
        [("t_full", "t_full (expert controls)"), ("t_limited", "t_limited (expert queried)")],
        "total expert time (s)",
        _iterations_note(train, exclude_iterations, "iterations"),
    )
    ax.legend(fontsize=8)
    title = _seeds_label(_max(agg), spec, points=True)
    ax.set_title(f"{FIGURE_TITLES['fig_4_2']} ({title})", fontsize=10)
    return _save(fig, path)


def plot_falls_per_model(
    test: pl.DataFrame,
    path: Path,
    exclude_iterations: Collection[int] = (),
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Path:
    """Figure 4.3 as a PNG (see :func:`figure_falls_per_model`)."""
    return _save(figure_falls_per_model(test, exclude_iterations, spec), path)


def figure_falls_per_model(
    test: pl.DataFrame,
    exclude_iterations: Collection[int] = (),
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Figure:
    """Figure 4.3: falls on the test track per model iteration per algorithm (0 included);
    each algorithm its own marker and x offset, the legend outside the axes."""
    fig, ax = _new_figure()
    agg = _aggregate(
        without_iterations(test, exclude_iterations), ["falls"], ("algorithm", "iteration"), spec
    )
    if agg.is_empty():
        _empty(ax, "no test drives")
        return fig
    for k, ((alg,), part) in enumerate(agg.group_by(["algorithm"], maintain_order=True)):
        ax.errorbar(
            part.get_column("iteration").to_numpy() + _dodge(k, agg),
            part.get_column("falls_mean").to_numpy(),
            yerr=_whiskers(part, "falls"),
            color=algorithm_color(alg),
            marker=algorithm_marker(alg),
            markersize=MARKER_SIZE,
            capsize=3,
            label=display_name(alg),
        )
    ax.set_xlabel("model (DAgger iteration; algorithms side by side)")
    ax.set_ylabel("falls")
    ax.set_xticks(np.unique(agg.get_column("iteration").to_numpy()))
    _floor_band(ax)
    ax.grid(alpha=0.3)
    ax.set_title(f"{FIGURE_TITLES['fig_4_3']} ({_seeds_label(_max(agg), spec)})", fontsize=10)
    _outside_legend(ax)
    return fig


def plot_total_falls(
    test: pl.DataFrame,
    path: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Path:
    """Figure 4.4: total falls of all models per algorithm (base model left out by default),
    dots for the seeds."""
    fig, ax = _new_figure()
    per_seed = falls_per_seed(test, exclude_iterations)
    agg = _aggregate(per_seed, ["total_falls"], ("algorithm",), spec)
    if agg.is_empty():
        _empty(ax, "no test drives")
        return _save(fig, path)
    _bars(
        ax,
        agg,
        per_seed,
        [("total_falls", "total falls")],
        "total falls",
        _iterations_note(test, exclude_iterations, "models"),
    )
    title = _seeds_label(_max(agg), spec, points=True)
    ax.set_title(f"{FIGURE_TITLES['fig_4_4']} ({title})", fontsize=10)
    return _save(fig, path)


def plot_improvement(
    test: pl.DataFrame,
    path: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> Path:
    """The probability-of-improvement matrix on falls per model: cell (row X, column Y) is
    P(X's model has fewer falls than Y's), with its interval beneath; 0.5 is white."""
    fig, ax = _new_figure()
    matrix = improvement_matrix(
        test, "falls", exclude_iterations, spec.confidence, resamples=spec.resamples,
        seed=spec.seed,
    )  # fmt: skip
    if matrix.is_empty():
        _empty(ax, "fewer than two algorithms with test drives")
        return _save(fig, path)
    algs = algorithm_order(set(matrix.get_column("x").to_list()))
    at = {a: i for i, a in enumerate(algs)}
    grid = np.full((len(algs), len(algs)), np.nan)
    labels = [[""] * len(algs) for _ in algs]
    for r in matrix.iter_rows(named=True):
        i, j = at[r["x"]], at[r["y"]]
        if r["p"] is None:
            continue
        grid[i, j] = r["p"]
        labels[i][j] = f"{r['p']:.2f}"
        if r["p_low"] is not None:
            labels[i][j] += f"\n[{r['p_low']:.2f}, {r['p_high']:.2f}]"
    image = ax.imshow(np.ma.masked_invalid(grid), cmap="RdBu", vmin=0.0, vmax=1.0, aspect="auto")
    for i in range(len(algs)):
        for j in range(len(algs)):
            if labels[i][j]:
                dark = abs(grid[i, j] - 0.5) > 0.3
                ax.text(j, i, labels[i][j], ha="center", va="center", fontsize=6,
                        color="white" if dark else "black")  # fmt: skip
    ax.set_facecolor("0.85")  # the diagonal: no algorithm is compared with itself
    names = [display_name(a) for a in algs]
    ax.set_xticks(range(len(algs)), names, fontsize=7, rotation=20, ha="right")
    ax.set_yticks(range(len(algs)), names, fontsize=7)
    ax.set_xlabel("Y (column)", fontsize=8)
    ax.set_ylabel("X (row): P(X has fewer falls than Y)", fontsize=8)
    fig.colorbar(image, ax=ax, fraction=0.04)
    seeds = int(max([0, *matrix.get_column("seeds_x").to_list()]))
    note = (
        "one seed: no intervals"
        if seeds <= 1
        else f"{spec.percent}% bootstrap CI, {spec.resamples:,} resamples, {seeds} seeds"
    )
    ax.set_title(f"P(row has fewer falls than column) per model ({note})", fontsize=9)
    return _save(fig, path)


def write_plots(
    train: pl.DataFrame,
    test: pl.DataFrame,
    out_dir: Path,
    exclude_iterations: Collection[int] = BASE_ITERATIONS,
    spec: IntervalSpec = DEFAULT_INTERVALS,
) -> dict[str, Path]:
    """All figures into `out_dir` (figures of an empty side are skipped, the improvement
    matrix with fewer than two algorithms); key -> path."""
    out_dir = Path(out_dir)
    written: dict[str, Path] = {}
    if not train.is_empty():
        written["fig_4_1"] = plot_expert_time_per_iteration(
            train, out_dir / FIGURE_FILES["fig_4_1"], exclude_iterations, spec
        )
        written["fig_4_2"] = plot_total_expert_time(
            train, out_dir / FIGURE_FILES["fig_4_2"], exclude_iterations, spec
        )
    if not test.is_empty():
        written["fig_4_3"] = plot_falls_per_model(
            test, out_dir / FIGURE_FILES["fig_4_3"], spec=spec
        )
        written["fig_4_4"] = plot_total_falls(
            test, out_dir / FIGURE_FILES["fig_4_4"], exclude_iterations, spec
        )
        if test.get_column("algorithm").n_unique() > 1:
            written["improvement"] = plot_improvement(
                test, out_dir / FIGURE_FILES["improvement"], exclude_iterations, spec
            )
    return written
