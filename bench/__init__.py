"""Benchmarks: each bench_<stage>.py prints a ratio against the relevant bound."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

COLUMNS = ("bench", "metric", "value", "unit", "ratio", "bound", "threads")
"""The fields of a benchmark row, in table order (``threads``: the process's intra-op
threads, torch's and OpenCV's, that ``python -m bench`` pinned; a figure is reproducible only
with the same setting)."""


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:,.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return "" if value is None else str(value)


def markdown(rows: list[dict]) -> str:
    cols = COLUMNS
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall seconds of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def row(bench: str, metric: str, value: float, unit: str, ratio: float | None = None,
        bound: str = "") -> dict:  # fmt: skip
    """One benchmark row (the fields of :data:`COLUMNS`)."""
    return {"bench": bench, "metric": metric, "value": value, "unit": unit, "ratio": ratio,
            "bound": bound}  # fmt: skip
