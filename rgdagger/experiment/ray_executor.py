"""The plan on a Ray cluster: each stale node becomes a Ray task once its inputs exist.

Ray places the tasks, retries those whose worker or node died (``max_retries``), and reports
what each finished; this module only decides what is ready, in which order to submit it
(highest bottom level first, so the critical path starts early) and when the run must stop.
A task runs the node's command in a subprocess, exactly as make would, in the same folder and
with the same environment: the outputs are the same files, written to temporary names and
renamed by the stages themselves. Tasks pass paths, never frames: every node must see the runs
folder at the same path (a shared filesystem; see the README).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rgdagger.errors import RgDaggerError
from rgdagger.experiment import forkserver
from rgdagger.experiment.makefile import thread_env
from rgdagger.experiment.plan import Node
from rgdagger.experiment.schedule import (
    Costs,
    Tally,
    bottom_levels,
    downstream,
    time_left,
    upstream,
)
from rgdagger.experiment.timings import Timing, write_timings

TASK_ENV = {"RERUN_ANALYTICS": "off", "PYTHONHASHSEED": "0", "RAY_USAGE_STATS_ENABLED": "0"}
"""What experiment.mk exports to every command, plus Ray's usage statistics off."""
OBJECT_STORE_BYTES = 100 * 2**20
"""A local Ray's object store: tasks pass paths and small dicts, never frames."""
TIMINGS_EVERY_S = 10.0
"""How often a run rewrites timings.csv while it runs."""
STDERR_TAIL = 4000
"""Characters of a failed command's stderr kept for the error message."""


class TaskFailed(RgDaggerError):
    """A node's command failed (or its task could not be completed): the run stopped."""


def _die_with_parent() -> None:
    """In the child: get SIGKILL when the worker that started it dies, so a task Ray retries
    never races an orphan of its first attempt writing the same files."""
    import ctypes  # (only in the forked child, before exec)

    PR_SET_PDEATHSIG = 1
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def run_node_command(
    args: Sequence[str], cwd: str, env: dict[str, str], folder: str, server: str | None = None
) -> dict:
    """Run one node's command (the body of a Ray task): its exit status, seconds, the host and
    the tail of its stderr. A failing command is a result, not an exception, so Ray does not
    retry it: only a dead worker or node is retried. With ``server`` (a run folder), the
    command is forked from this host's fork server for that run, as make's recipes are."""
    os.makedirs(os.path.join(cwd, folder), exist_ok=True)
    t0 = time.time()
    full_env = {**os.environ, **env}
    rc = None
    with tempfile.TemporaryFile("w+") as err, open(os.devnull, "r+b") as null:
        if server is not None:
            stdio = (null.fileno(), null.fileno(), err.fileno())
            rc = forkserver.run(forkserver.local_folder(server), args, full_env, cwd, stdio)
        if rc is None:
            rc = forkserver.shell_status(subprocess.run(
                [sys.executable, *args], cwd=cwd, env=full_env, stdout=subprocess.DEVNULL,
                stderr=err, preexec_fn=_die_with_parent,
            ).returncode)  # fmt: skip
        err.seek(0)
        stderr = err.read()
    return {
        "rc": rc,
        "seconds": time.time() - t0,
        "start": t0,
        "host": socket.gethostname(),
        "stderr": stderr[-STDERR_TAIL:],
    }


@dataclass
class RayRun:
    """The state of one run: what is left, running, done; the measured costs."""

    nodes: list[Node]
    cpus: Callable[[], float]
    """The cluster's CPUs now (nodes may join or leave)."""
    gpus: bool
    costs: Costs = field(default_factory=Costs)
    timings: list[Timing] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.by_out = {n.output: n for n in self.nodes}
        self.waiting = {k: set(v) for k, v in upstream(self.nodes).items()}
        self.users = downstream(self.nodes)
        self.level = bottom_levels(self.nodes, self.costs.of)
        self.ready = [o for o, d in self.waiting.items() if not d]
        self.running: dict[Any, tuple[Node, float]] = {}
        self.tally = Tally.of(self.nodes)
        self.failure: str | None = None
        self.ended: set[str] = set()
        """Outputs whose task finished (well or not)."""

    def options(self, node: Node) -> dict[str, Any]:
        """Ray resources: one CPU per thread; a GPU for training when the cluster has one."""
        opts: dict[str, Any] = {"num_cpus": node.cpus, "name": node.output}
        if node.kind == "train" and self.gpus:
            opts["num_gpus"] = 1
        return opts

    def next_ready(self) -> Node | None:
        """The ready node with the highest bottom level, if the cluster has room for it
        (always, when nothing runs: a node wider than the cluster still gets to run)."""
        if not self.ready or self.failure:
            return None
        self.ready.sort(key=lambda o: self.level[o])
        node = self.by_out[self.ready[-1]]
        busy = sum(n.cpus for n, _ in self.running.values())
        if self.running and busy + node.cpus > self.cpus():
            return None
        self.ready.pop()
        return node

    def started(self, ref: Any, node: Node) -> None:
        self.running[ref] = (node, time.time())
        self.tally.move(node.kind, self.tally.left, self.tally.running)

    def finished(self, ref: Any, result: dict | None, error: str | None) -> None:
        """Record a task's end: release its users, or note why the run must stop."""
        node, _ = self.running.pop(ref)
        self.ended.add(node.output)
        if error is None and result is not None and result["rc"] != 0:
            error = f"exit status {result['rc']}\n{result['stderr'].rstrip()}"
        if error is not None:
            self.tally.move(node.kind, self.tally.running, self.tally.failed)
            self.failure = self.failure or f"{node.output}: {error}"
            return
        assert result is not None
        self.tally.move(node.kind, self.tally.running, self.tally.done)
        self.costs.measured(node, result["seconds"])
        self.timings.append(Timing(node.output, node.kind, result["seconds"], result["start"],
                                   result["host"], node.members))  # fmt: skip
        for user in self.users[node.output]:
            self.waiting[user].discard(node.output)
            if not self.waiting[user]:
                self.ready.append(user)

    def eta(self) -> float:
        """Seconds left, from the measured costs (see ``schedule.time_left``)."""
        now = time.time()
        running_left = max(
            (max(0.0, self.costs.of(n) - (now - t0)) for n, t0 in self.running.values()),
            default=0.0,
        )
        busy = {n.output for n, _ in self.running.values()} | self.ended
        left = [n for n in self.nodes if n.output not in busy]
        return time_left(left, self.costs, int(self.cpus()), running_left)


@contextlib.contextmanager
def ray_session(address: str | None, cpus: int | None, dashboard: bool) -> Iterator[Any]:
    """Connect to ``address`` (``auto``, ``ray://HOST:PORT``, ``HOST:PORT``) or start a
    local Ray with ``cpus`` CPUs; the dashboard only when asked, and then on localhost."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")  # its C++ notices on our stderr
    import ray  # (the optional `cluster` extra; make runs never need it)

    kwargs: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING}
    if address:
        kwargs["address"] = address  # the cluster's own dashboard settings apply
    else:  # "local": a Ray of our own, never a cluster found in RAY_ADDRESS or /tmp/ray
        kwargs.update(address="local", num_cpus=cpus, object_store_memory=OBJECT_STORE_BYTES,
                      include_dashboard=dashboard)  # fmt: skip
        if dashboard:
            kwargs["dashboard_host"] = "127.0.0.1"
    ray.init(**kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()


def run_on_ray(
    nodes: list[Node], *, cwd: Path, address: str | None = None, cpus: int | None = None,
    dashboard: bool = False, max_retries: int = 3, timings: Path | None = None,
    progress: Callable[[RayRun], None] | None = None, fork_server: str | None = None,
) -> RayRun:  # fmt: skip
    """Run ``nodes`` (stale nodes, plan order) on Ray; raise :class:`TaskFailed` with the
    first failed task's error once the tasks already running have finished. ``fork_server``
    (the run's folder): each host forks the commands from a warm server of its own."""
    with ray_session(address, cpus, dashboard) as ray:
        task = ray.remote(run_node_command)
        gpus = ray.cluster_resources().get("GPU", 0) > 0
        run = RayRun(nodes, lambda: ray.cluster_resources().get("CPU", 1.0), gpus)
        written = time.time()

        def tick(run: RayRun) -> None:
            """The progress view; timings.csv every few seconds (a killed run keeps them)."""
            nonlocal written
            if progress is not None:
                progress(run)
            if timings is not None and time.time() - written > TIMINGS_EVERY_S:
                write_timings(timings, run.timings)
                written = time.time()

        try:
            _drive(ray, task, run, str(cwd), max_retries, tick, fork_server)
        finally:
            if timings is not None:
                write_timings(timings, run.timings)
    if run.failure:
        done = sum(run.tally.done.values())
        raise TaskFailed(
            f"task failed: {run.failure}\n"
            f"{done} of {len(nodes)} tasks finished; a re-run picks up from there"
        )
    return run


def _drive(
    ray: Any,
    task: Any,
    run: RayRun,
    cwd: str,
    retries: int,
    tick: Callable[[RayRun], None],
    server: str | None = None,
) -> None:
    """Submit ready nodes while there is room, collect finished ones, until nothing is left
    (or, after a failure, until the running ones have finished)."""
    while run.ready or run.running:
        while (node := run.next_ready()) is not None:
            env = {**TASK_ENV, **thread_env(node, reserved=True)}
            opts = {**run.options(node), "max_retries": retries, "retry_exceptions": False}
            run.started(task.options(**opts).remote(node.args, cwd, env, node.folder, server), node)
        if not run.running:
            break
        done, _ = ray.wait(list(run.running), num_returns=1, timeout=1.0)
        for ref in done:
            try:
                run.finished(ref, ray.get(ref), None)
            except ray.exceptions.RayError as e:  # worker or node lost after every retry
                run.finished(ref, None, f"{type(e).__name__}: {str(e).splitlines()[0]}")
        tick(run)
