"""Run every benchmark (bench/bench_*.py) and print one table of ratios against their bounds.

    python -m bench            # all stages
    python -m bench camera log # only these
    python -m bench --quick    # fewer repeats

Each module's ``main(quick)`` returns rows {bench, metric, value, unit, ratio, bound}; the
combined table is also written to out/bench/results.md and results.csv.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import os
import sys
from pathlib import Path

from bench import markdown

HERE = Path(__file__).resolve().parent


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    parser.add_argument("stages", nargs="*", help="bench_<stage> modules to run (default: all)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats")
    parser.add_argument("--out", default="out/bench", help="folder for results.md/.csv")
    args = parser.parse_args(argv)
    os.environ.setdefault("RERUN_ANALYTICS", "off")
    names = args.stages or sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    rows: list[dict] = []
    for name in names:
        print(f"## bench_{name}", flush=True)
        module = importlib.import_module(f"bench.bench_{name}")
        rows.extend(module.main(quick=args.quick))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown(rows)
    (out / "results.md").write_text(table + "\n")
    with (out / "results.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(
            fh,
            fieldnames=["bench", "metric", "value", "unit", "ratio", "bound"],
            extrasaction="ignore",
        )
        writer.writeheader()
        writer.writerows(rows)
    print("\n" + table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
