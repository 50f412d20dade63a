"""timings.csv: how long each node of a run took, whichever executor ran it.

One row per output (the latest run of each): the Ray executor rewrites the file every few
seconds, and under make every recipe runs through ``python -m rgdagger.experiment.timed``,
which adds its node's row when the command succeeds. ``rgdagger-experiment plan --timings``
reads it back into the critical path and the run's length on N CPUs.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from rgdagger.atomic import atomic_write


@dataclass
class Timing:
    """One finished task, as timings.csv records it."""

    output: str
    kind: str
    seconds: float
    start: float
    host: str
    members: int = 1
    """Networks the node trained or ran: what scales a training's time to another size."""


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """One writer at a time (``make -j`` finishes two recipes at once)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


TIMING_FIELDS = ("output", "kind", "seconds", "started", "host", "members")


def write_timings(path: Path, timings: Sequence[Timing]) -> None:
    """timings.csv: one row per node, the latest run of each (this run's rows replace those of
    earlier runs; the rest are kept, so a resumed run still has every node's time)."""
    if not timings:
        return
    with _locked(path):
        _merge(path, timings)


def _merge(path: Path, timings: Sequence[Timing]) -> None:
    rows: dict[str, dict[str, str]] = {}
    if path.exists():
        with open(path, newline="") as fh:
            rows = {r["output"]: r for r in csv.DictReader(fh) if "output" in r}
    for t in timings:
        rows[t.output] = {"output": t.output, "kind": t.kind, "seconds": f"{t.seconds:.3f}",
                          "started": f"{t.start:.3f}", "host": t.host,
                          "members": str(t.members)}  # fmt: skip
    buf = io.StringIO()
    w = csv.DictWriter(buf, TIMING_FIELDS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    w.writerows(sorted(rows.values(), key=lambda r: float(r.get("started") or 0)))
    with atomic_write(path) as tmp:
        tmp.write_text(buf.getvalue())
