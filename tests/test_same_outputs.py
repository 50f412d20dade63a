"""Same inputs, same outputs: times are step counts x dt (no float sum whose rounding depends on
row order or chunking), so the report's bytes do not depend on what the index cache holds."""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest

from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.datasets.index import index_logs
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.evaluate.metrics import train_metrics


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("logs")
    return [
        write_synthetic_log(root / f"d{seed}.mcap", steps_per_track=150, seed=seed)
        for seed in (0, 1)
    ]


def test_expert_times_are_step_counts_times_dt(logs):
    frame = index_logs(logs, use_cache=False).frame
    metrics = train_metrics(frame)
    for row in metrics.iter_rows(named=True):
        steps = frame.filter(pl.col("seed") == row["seed"])
        expert = steps["controller"] == "expert"
        queried = steps["expert_queried"] | expert
        assert row["t_full"] == round(int(expert.sum()) * 0.2, 9)
        assert row["t_limited"] == round(int(queried.sum()) * 0.2, 9)
        assert row["drive_s"] == round(steps.height * 0.2, 9)
    # the same rows in other chunks and another order: the same numbers, to the bit
    k = frame.height // 3
    pieces = pl.concat([frame.slice(2 * k), frame.slice(0, k), frame.slice(k, k)], rechunk=False)
    assert train_metrics(pieces).equals(metrics)


def test_the_report_is_byte_identical_whatever_the_cache_holds(logs, tmp_path, monkeypatch):
    from rgdagger.evaluate.__main__ import main as evaluate_main

    outs = []
    for name, fill in (("filled", True), ("fresh", False)):
        monkeypatch.setenv("RGDAGGER_CACHE_DIR", str(tmp_path / f"cache-{name}"))
        if fill:
            argv = ["build", *map(str, logs), "--select", "rg", "--no-progress",
                    "--out", str(tmp_path / "ds")]  # fmt: skip
            assert datasets_main(argv) == 0
        out = tmp_path / f"report-{name}"
        assert evaluate_main(["report", *map(str, logs), "--out", str(out)]) == 0
        outs.append(out)
    files = sorted(
        p.relative_to(outs[0]) for p in outs[0].rglob("*") if p.is_file() and p.suffix != ".png"
    )
    assert files and any(f.suffix == ".csv" for f in files)
    for f in files:
        assert (outs[0] / f).read_bytes() == (outs[1] / f).read_bytes(), f
