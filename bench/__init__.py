"""Benchmarks: each bench_<stage>.py prints a ratio against the relevant bound."""

from __future__ import annotations

COLUMNS = ("bench", "metric", "value", "unit", "ratio", "bound")
"""The fields of a benchmark row, in table order."""


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:,.3g}" if abs(value) < 1000 else f"{value:,.0f}"
    return "" if value is None else str(value)


def markdown(rows: list[dict]) -> str:
    cols = COLUMNS
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)
