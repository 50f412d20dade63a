"""What an executor must run, in what order, and how long it will take: pure functions of a
plan, the files' modification times and measured task times (no I/O, no Ray).

- :func:`needed` is the part of the plan a set of goals needs; :func:`stale` is what of that
  make would redo (an output missing, older than an input, or downstream of a redone node).
- :func:`bottom_levels` ranks nodes by the longest chain of work they start: submitting the
  highest first runs the critical path (the ensemble chain) as early as make ``-j`` would.
- :func:`critical_path` and :func:`list_schedule` turn measured times into the numbers a user
  sizes a cluster with: the length of the longest chain, and the run's length on N workers.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from rgdagger.experiment.plan import Node, NodeKind, Plan

DEFAULT_SECONDS: dict[NodeKind, float] = {
    "calib": 5.0, "drive": 10.0, "test": 10.0, "data": 5.0, "train": 20.0, "merge": 3.0,
    "report": 5.0, "replay": 10.0,
}  # fmt: skip
"""A guess per kind before anything was measured (a train node: per member)."""


def needed(p: Plan, goals: Sequence[str]) -> list[Node]:
    """The nodes ``goals`` need (their producers and everything upstream), in plan order."""
    producers = p.producers()
    want: set[str] = set()
    todo = list(p.goal_outputs(goals))
    while todo:
        out = todo.pop()
        if out in want or out not in producers:
            continue
        want.add(out)
        todo += producers[out].inputs
    return [n for n in p.nodes if n.output in want]


def stale(nodes: Sequence[Node], mtime: Callable[[str], int | None]) -> list[Node]:
    """The nodes make would run: an output that is missing, older than one of its inputs, or
    made from an input that is itself redone. ``nodes`` in plan (topological) order;
    ``mtime(path)`` is the file's modification time in ns, None when it does not exist.

    Raises FileNotFoundError for an input that no node makes and that does not exist (make's
    "no rule to make target").
    """
    ours = {n.output for n in nodes}
    redo: set[str] = set()
    out: list[Node] = []
    for n in nodes:
        made = mtime(n.output)
        dirty = made is None
        for path in n.inputs:
            if path in redo:
                dirty = True
                continue
            t = mtime(path)
            if t is None:
                if path not in ours:
                    raise FileNotFoundError(f"{path} (needed by {n.output}) does not exist")
                dirty = True
            elif made is not None and t > made:
                dirty = True
        if dirty:
            redo.add(n.output)
            out.append(n)
    return out


def upstream(nodes: Sequence[Node]) -> dict[str, list[str]]:
    """Output -> the outputs among ``nodes`` it reads (its dependencies within the set)."""
    ours = {n.output for n in nodes}
    return {n.output: [i for i in n.inputs if i in ours] for n in nodes}


def downstream(nodes: Sequence[Node]) -> dict[str, list[str]]:
    """Output -> the outputs among ``nodes`` that read it."""
    users: dict[str, list[str]] = {n.output: [] for n in nodes}
    for out, deps in upstream(nodes).items():
        for d in deps:
            users[d].append(out)
    return users


@dataclass
class Costs:
    """Seconds a node of each kind takes: measured means where known, guesses otherwise."""

    seconds: dict[NodeKind, float] = field(default_factory=lambda: dict(DEFAULT_SECONDS))
    _sum: dict[NodeKind, float] = field(default_factory=dict)
    _count: dict[NodeKind, int] = field(default_factory=dict)

    def of(self, node: Node) -> float:
        """Expected seconds of ``node`` (training scales with the members it trains)."""
        return self.seconds[node.kind] * (node.members if node.kind == "train" else 1)

    def measured(self, node: Node, seconds: float) -> None:
        """Fold one measured run of ``node`` into its kind's mean."""
        per = seconds / (node.members if node.kind == "train" else 1)
        self._sum[node.kind] = self._sum.get(node.kind, 0.0) + per
        self._count[node.kind] = self._count.get(node.kind, 0) + 1
        self.seconds[node.kind] = self._sum[node.kind] / self._count[node.kind]


def bottom_levels(nodes: Sequence[Node], cost: Callable[[Node], float]) -> dict[str, float]:
    """Output -> the node's cost plus the longest chain of costs after it (its bottom level):
    the work that cannot start before it ends. The critical path starts at the maximum."""
    users = downstream(nodes)
    level: dict[str, float] = {}
    for n in reversed(nodes):  # reverse topological: users first
        level[n.output] = cost(n) + max((level[u] for u in users[n.output]), default=0.0)
    return level


def critical_path(nodes: Sequence[Node], seconds: Mapping[str, float]) -> tuple[float, list[str]]:
    """The longest chain of ``seconds`` (output -> measured time) through ``nodes``: its
    length and its outputs in order. No schedule can finish sooner, whatever the workers."""
    if not nodes:
        return 0.0, []
    level = bottom_levels(nodes, lambda n: seconds[n.output])
    users = downstream(nodes)
    deps = upstream(nodes)
    start = max((n.output for n in nodes if not deps[n.output]), key=level.__getitem__)
    path = [start]
    while users[path[-1]]:
        path.append(max(users[path[-1]], key=level.__getitem__))
    return level[start], path


def list_schedule(
    nodes: Sequence[Node], seconds: Mapping[str, float], cpus: int
) -> tuple[float, dict[str, float]]:
    """Simulate ``cpus`` CPUs running ``nodes`` highest bottom level first, each node taking
    its ``Node.cpus`` for ``seconds[output]``: the run's length and each node's start.

    This is the policy the Ray executor follows, so its makespan is what a cluster of that
    size gives, up to scheduling overhead; ``critical_path`` is the bound it approaches.
    """
    level = bottom_levels(nodes, lambda n: seconds[n.output])
    deps = {k: set(v) for k, v in upstream(nodes).items()}
    users = downstream(nodes)
    by_out = {n.output: n for n in nodes}
    ready = [(-level[o], o) for o, d in deps.items() if not d]
    heapq.heapify(ready)
    running: list[tuple[float, str]] = []
    free, now, start = cpus, 0.0, {}
    while ready or running:
        while ready:
            need = min(cpus, by_out[ready[0][1]].cpus)
            if need > free:
                break
            _, out = heapq.heappop(ready)
            free -= need
            start[out] = now
            heapq.heappush(running, (now + seconds[out], out))
        now, out = heapq.heappop(running)
        free += min(cpus, by_out[out].cpus)
        for u in users[out]:
            deps[u].discard(out)
            if not deps[u]:
                heapq.heappush(ready, (-level[u], u))
    return now, start


@dataclass
class Tally:
    """Tasks per kind: done, running, failed and left (for the one progress view)."""

    left: dict[NodeKind, int] = field(default_factory=dict)
    running: dict[NodeKind, int] = field(default_factory=dict)
    done: dict[NodeKind, int] = field(default_factory=dict)
    failed: dict[NodeKind, int] = field(default_factory=dict)

    @classmethod
    def of(cls, nodes: Iterable[Node]) -> Tally:
        t = cls()
        for n in nodes:
            t.left[n.kind] = t.left.get(n.kind, 0) + 1
        return t

    def move(self, kind: NodeKind, src: dict[NodeKind, int], dst: dict[NodeKind, int]) -> None:
        src[kind] -= 1
        dst[kind] = dst.get(kind, 0) + 1

    def line(self) -> str:
        """``drive 3/10 (1 running) · train 1/8 · ...`` in kind order."""
        parts = []
        for kind in self.left.keys() | self.done.keys() | self.running.keys():
            total = sum(d.get(kind, 0) for d in (self.left, self.running, self.done, self.failed))
            s = f"{kind} {self.done.get(kind, 0)}/{total}"
            if self.running.get(kind):
                s += f" ({self.running[kind]} running)"
            if self.failed.get(kind):
                s += f" ({self.failed[kind]} failed)"
            parts.append((list(DEFAULT_SECONDS).index(kind), s))
        return " · ".join(s for _, s in sorted(parts))


def time_left(
    remaining: Sequence[Node], costs: Costs, cpus: int, running_left: float = 0.0
) -> float:
    """Seconds the run still needs: the larger of the longest remaining chain (plus what the
    running tasks have left) and the remaining work spread over ``cpus``."""
    if not remaining:
        return running_left
    level = bottom_levels(remaining, costs.of)
    work = sum(costs.of(n) * n.cpus for n in remaining)
    return max(running_left + max(level.values()), work / max(1, cpus))
