"""Benchmark of the evaluation metrics on a thesis-sized synthetic step index.

Thesis size per seed and algorithm: a 1200 s base drive plus 10 x 300 s training drives and
11 x 900 s test drives at 5 Hz (70,500 steps). Ratios are against one group-by sum per drive
over the same index (the floor of any per-drive metric) and against a per-step Python loop.

The report's statistics over seeds (bootstrap intervals of every table, the probability of
improvement of every pair) are timed on per-drive metrics of 10 seeds x 7 algorithms x 10
models (plus the base), against the issue's bound of one second.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np
import polars as pl

from bench import median_time
from rgdagger.evaluate import stats
from rgdagger.evaluate.metrics import (
    TEST_VALUES,
    TRAIN_VALUES,
    aggregate_seeds,
    eval_metrics,
    improvement_matrix,
    train_metrics,
)
from rgdagger.evaluate.tables import build_tables

ALGORITHMS = ("bc", "vanilla", "ensemble", "rg", "safe", "hg", "rg_doubt")


def synthetic_index(seeds: int, algorithms: tuple[str, ...] = ALGORITHMS) -> pl.DataFrame:
    """A seeded step index: expert control in runs, queries, falls, labels on half the steps."""
    rng = np.random.default_rng(0)
    parts = []
    for alg in algorithms:
        for seed in range(seeds):
            for it in range(11):
                for kind, n in (("train", 6000 if it == 0 else 1500), ("test", 4500)):
                    expert = (
                        np.zeros(n, bool)
                        if kind == "test"
                        else np.repeat(rng.random(n // 5 + 1) < 0.2, 5)[:n]
                    )
                    queried = expert | (rng.random(n) < 0.5)
                    label = np.where(queried, rng.normal(0, 0.3, n), np.nan)
                    parts.append(
                        pl.DataFrame(
                            {
                                "track_index": np.arange(n, dtype=np.int64) // 150,
                                "step": np.arange(n, dtype=np.int64),
                                "controller": np.where(expert, "expert", "novice"),
                                "expert_queried": queried,
                                "expert_steer": label,
                                "novice_mean": rng.normal(0, 0.3, n),
                                "fall": rng.random(n) < 0.002,
                                "speed": np.full(n, 20 / 3.6),
                                "dt": np.full(n, 0.2),
                                "file": f"{alg}/{seed}/{it:02d}/{kind}.mcap",
                                "algorithm": alg,
                                "iteration": np.full(n, it, np.int32),
                                "seed": np.full(n, seed, np.int64),
                                "kind": kind,
                            }
                        ).with_columns(pl.col("expert_steer").fill_nan(None))
                    )
    return pl.concat(parts)


def per_drive_metrics(
    seeds: int, models: int = 10, algorithms: tuple[str, ...] = ALGORITHMS
) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Seeded per-drive metrics (`train_metrics` / `eval_metrics` shapes) without a step index:
    a row per algorithm, seed and iteration 0..models."""
    rng = np.random.default_rng(1)
    keys = [(a, s, i) for a in algorithms for s in range(seeds) for i in range(models + 1)]
    n = len(keys)
    base = {
        "algorithm": [k[0] for k in keys],
        "seed": np.array([k[1] for k in keys], np.int64),
        "iteration": np.array([k[2] for k in keys], np.int32),
    }
    train = pl.DataFrame(base | {v: rng.gamma(2.0, 20.0, n) for v in TRAIN_VALUES})
    test = pl.DataFrame(base | {v: rng.gamma(2.0, 5.0, n) for v in TEST_VALUES})
    return train, test.with_columns(pl.Series("falls", rng.poisson(4.0, n)))


def python_loop_t_full(index: pl.DataFrame) -> dict[tuple, list[float]]:
    """Reference: [t_full, takeovers] per training drive with a per-step Python loop."""
    out: dict[tuple, list[float]] = {}
    previous: tuple | None = None
    columns = ("algorithm", "seed", "iteration", "kind", "file", "track_index", "controller", "dt")
    for alg, seed, it, kind, file, track, ctrl, dt in zip(
        *[index.get_column(c).to_list() for c in columns], strict=True
    ):
        if kind != "train":
            continue
        acc = out.setdefault((alg, seed, it), [0.0, 0.0])
        if ctrl == "expert":
            acc[0] += dt
            if previous is not None and previous[:2] == (file, track) and previous[2] == "novice":
                acc[1] += 1
        previous = (file, track, ctrl)
    return out


def main(quick: bool = False) -> list[dict]:
    seeds = 1 if quick else 3
    repeats = 3 if quick else 5
    index = synthetic_index(seeds)
    rows_n = index.height
    keys = ["algorithm", "seed", "iteration", "kind"]
    t_floor = median_time(lambda: index.group_by(keys).agg(pl.col("dt").sum()), repeats)
    t_train = median_time(lambda: train_metrics(index), repeats)
    t_test = median_time(lambda: eval_metrics(index), repeats)
    floor = "x one group-by sum of dt per drive over the whole index"
    small = index.head(200_000)
    t_loop = median_time(lambda: python_loop_t_full(small), 1) * rows_n / small.height
    rows = [
        {
            "bench": "metrics",
            "metric": "index rows",
            "value": float(rows_n),
            "unit": "steps",
            "ratio": None,
            "bound": f"{len(ALGORITHMS)} algorithms x {seeds} seed(s), thesis size",
        },
        {
            "bench": "metrics",
            "metric": "train_metrics",
            "value": rows_n / t_train / 1e6,
            "unit": "M steps/s",
            "ratio": t_train / t_floor,
            "bound": floor,
        },
        {
            "bench": "metrics",
            "metric": "eval_metrics",
            "value": rows_n / t_test / 1e6,
            "unit": "M steps/s",
            "ratio": t_test / t_floor,
            "bound": floor,
        },
        {
            "bench": "metrics",
            "metric": "train_metrics vs Python loop",
            "value": t_train * 1e3,
            "unit": "ms",
            "ratio": t_loop / t_train,
            "bound": "speed-up over a per-step Python loop (t_full only, extrapolated)",
        },
    ]
    rows += statistics_rows(repeats)
    cols = ["bench", "metric", "value", "unit", "ratio", "bound"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c] or "") for c in cols]
        print("| " + " | ".join(cells) + " |")
    return rows


def _cold(fn: Callable[[], object]) -> Callable[[], object]:
    """`fn` after clearing the statistics' caches: the cost of a first report."""

    def run() -> object:
        stats.clear_caches()
        return fn()

    return run


def cpu_time(fn: Callable[[], object], repeats: int) -> float:
    """Median CPU seconds of this process per call (wall time counts the other jobs sharing
    the cores; CPU time is what the work costs)."""
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        times.append(time.process_time() - t0)
    return statistics.median(times)


def statistics_rows(repeats: int) -> list[dict]:
    """The report's statistics over seeds at 10 seeds x 7 algorithms x 10 models, cold (no
    remembered results: a first report) and warm (the figures after the tables)."""
    train, test = per_drive_metrics(10)
    tables = _cold(lambda: build_tables(train, test))
    t_tables, c_tables = median_time(tables, repeats), cpu_time(tables, repeats)
    t_poi = median_time(_cold(lambda: improvement_matrix(test)), repeats)
    t_strat = median_time(
        _cold(lambda: aggregate_seeds(test, ["falls"], by=("algorithm",), strata="iteration")),
        repeats,
    )
    build_tables(train, test)
    t_warm = median_time(lambda: build_tables(train, test), repeats)
    size = f"{len(ALGORITHMS)} algorithms x 10 seeds x 10 models, 10,000 resamples"
    row = {"bench": "metrics", "unit": "ms"}
    return [
        row | {"metric": "report statistics, all tables (wall)", "value": t_tables * 1e3,
               "ratio": t_tables / 1.0, "bound": f"x the issue's bound of 1 s; {size}"},
        row | {"metric": "report statistics, all tables (CPU)", "value": c_tables * 1e3,
               "ratio": c_tables / 1.0, "bound": "x 1 s, CPU time of this process"},
        row | {"metric": "probability of improvement, 21 pairs", "value": t_poi * 1e3,
               "ratio": t_poi / t_tables, "bound": "x all tables' statistics"},
        row | {"metric": "stratified bootstrap, Table 4.3", "value": t_strat * 1e3,
               "ratio": t_strat / t_tables, "bound": "x all tables' statistics"},
        row | {"metric": "the same tables again (remembered)", "value": t_warm * 1e3,
               "ratio": t_warm / t_tables, "bound": "x the first time (figures reuse tables')"},
    ]  # fmt: skip


if __name__ == "__main__":
    main()
