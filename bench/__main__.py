"""Run every benchmark (bench/bench_*.py) and print one table of ratios against their bounds.

    python -m bench            # all stages
    python -m bench camera log # only these
    python -m bench --quick    # fewer repeats
    python -m bench --threads 2  # intra-op threads of torch/OpenCV/BLAS (default 1)

Each module's ``main(quick)`` returns rows {bench, metric, value, unit, ratio, bound}; the
combined table, each row with the pinned thread count, is also written to
out/bench/results.md (headed by the date and the machine's load) and results.csv.

Threads are pinned before any module loads torch: with torch's default (one thread per core),
one other busy process collapses its pool (a training bench fell from 1,440 to 150 samples/s).
"""

from __future__ import annotations

import argparse
import csv
import importlib
import os
import sys
import time
from pathlib import Path

from bench import COLUMNS, markdown
from rgdagger.threads import Threads, apply_threads

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    parser.add_argument("stages", nargs="*", help="bench_<stage> modules to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--out", default="out/bench", help="folder for results.md/.csv")
    parser.add_argument("--threads", type=int, default=1, help="intra-op threads (default 1)")
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    os.environ.setdefault("RERUN_ANALYTICS", "off")
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # read by torch when it loads
        os.environ[var] = str(args.threads)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    started = time.strftime("%Y-%m-%d %H:%M")
    names = args.stages or sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    rows: list[dict] = []
    for name in names:
        print(f"## bench_{name}", flush=True)
        module = importlib.import_module(f"bench.bench_{name}")
        apply_threads(Threads(args.threads, "bench --threads"))  # the module may have loaded them
        rows.extend(
            {**r, "threads": r.get("threads", args.threads)} for r in module.main(quick=args.quick)
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(rows)
    head = f"{started}, load {load:.1f} at start, {args.threads} thread(s)"
    (out / "results.md").write_text(f"{head}\n\n{table}\n")
    with (out / "results.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(
            fh,
            fieldnames=list(COLUMNS),
            extrasaction="ignore",
        )
        writer.writeheader()
        writer.writerows(rows)
    print(f"\n{head}\n\n{table}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
