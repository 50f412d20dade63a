"""One rule for every stage's intra-op threads (torch, OpenCV's pool, BLAS).

The cost it prevents is oversubscription: under ``make -j2`` on two cores, two processes that
each start one torch thread per core fight for the cores and torch's pool collapses (the same
test drive took 18.2 s instead of 3.0 s). Every stage asks :func:`process_threads` once at
start, applies the answer with :func:`apply_threads` and records it (checkpoint card, log
metadata), so a figure can be reproduced. The rule, first match wins:

1. ``config``: the stage's own ``threads`` key, when > 0 (e.g. ``train.threads = 4``);
2. ``OMP_NUM_THREADS`` in the environment: the slot both executors give each
   planned node (make's recipes and Ray's tasks set it from the node's CPUs);
3. ``make -jN``: the cores shared among make's job slots (``-jN`` in ``MAKEFLAGS``, which make
   passes to every recipe): cores // N, at least one;
4. ``cores``: every core this process may use (a command run by hand, alone).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Mapping
from dataclasses import dataclass

_JOBS = re.compile(r"(?:^|\s)(?:-j\s*(\d*)|--jobs(?:=(\d+))?)(?=\s|$)")


@dataclass(frozen=True)
class Threads:
    """How many intra-op threads a process uses, and which step of the rule chose them."""

    count: int
    source: str
    """'config', 'OMP_NUM_THREADS', 'make -jN' or 'cores'."""

    def record(self) -> dict[str, int | str]:
        """The fields a checkpoint card or a log's metadata keeps."""
        return {"threads": self.count, "threads_from": self.source}

    def __str__(self) -> str:
        return f"{self.count} ({self.source})"


def make_jobs(makeflags: str) -> int | None:
    """Job slots of the make that runs this process, from ``MAKEFLAGS``: ``-j2`` -> 2; a bare
    ``-j`` (no limit) -> 0; not under a parallel make -> None."""
    for short, long in _JOBS.findall(makeflags):
        return int(short or long or 0)
    return None


def choose_threads(configured: int, env: Mapping[str, str], cores: int) -> Threads:
    """The rule above, pure: ``configured`` (0: not set), the environment, the usable cores."""
    if configured < 0:
        raise ValueError(f"threads must be >= 0, got {configured}")
    if configured:
        return Threads(configured, "config")
    pinned = env.get("OMP_NUM_THREADS", "").strip()
    if pinned.isdigit() and int(pinned) > 0:
        return Threads(int(pinned), "OMP_NUM_THREADS")
    jobs = make_jobs(env.get("MAKEFLAGS", ""))
    if jobs is not None and jobs != 1:
        slots = jobs or cores  # -j without a limit: as many jobs as cores
        return Threads(max(1, cores // slots), f"make -j{jobs or ''}")
    return Threads(max(1, cores), "cores")


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask, else the machine's count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def process_threads(configured: int = 0) -> Threads:
    """The rule for this process."""
    return choose_threads(configured, os.environ, usable_cores())


def apply_threads(threads: Threads) -> Threads:
    """Give torch and OpenCV ``threads`` (only those already imported: a drive without a
    novice never loads torch for this)."""
    torch = sys.modules.get("torch")
    if torch is not None and torch.get_num_threads() != threads.count:
        torch.set_num_threads(threads.count)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.setNumThreads(threads.count)
    return threads
