"""Benchmark of the evaluation metrics on a thesis-sized synthetic step index.

Thesis size per seed and algorithm: a 1200 s base drive plus 10 x 300 s training drives and
11 x 900 s test drives at 5 Hz (70,500 steps). Ratios are against one group-by sum per drive
over the same index (the floor of any per-drive metric) and against a per-step Python loop.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from bench import median_time
from rgdagger.evaluate.metrics import eval_metrics, train_metrics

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
    cols = ["bench", "metric", "value", "unit", "ratio", "bound"]
    print("| " + " | ".join(cols) + " |\n|" + "---|" * len(cols))
    for r in rows:
        cells = [f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c] or "") for c in cols]
        print("| " + " | ".join(cells) + " |")
    return rows


if __name__ == "__main__":
    main()
