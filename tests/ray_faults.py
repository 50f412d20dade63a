"""Faults on a simulated Ray cluster (``ray.cluster_utils.Cluster``: several nodes on this
machine): run a plan's goal while a worker is SIGKILLed and a node is removed mid-task.

    unshare --net sh -c 'ip link set lo up; python tests/ray_faults.py CONFIG RUNS GOAL'

Prints one JSON line: what was killed and removed, and the tasks that ran. The test then
checks the outputs against a make run of the same config. Runs inside a private network
namespace because Ray binds the machine's own address (see the README).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "error")

from ray.cluster_utils import Cluster  # after the environment above, which ray reads

from rgdagger.config import load_config
from rgdagger.experiment.makefile import write_stamps
from rgdagger.experiment.plan import plan
from rgdagger.experiment.ray_executor import run_on_ray
from rgdagger.experiment.schedule import needed, stale


def children(*markers: str) -> list[tuple[int, int]]:
    """(pid, parent pid) of every process whose command line contains all ``markers``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        if all(m in cmd for m in markers) and "ray_faults" not in cmd:
            found.append((int(entry.name), ppid))
    return found


def parent(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def saboteur(cluster: Cluster, runs: str, events: dict, stop: threading.Event) -> None:
    """SIGKILL the worker of the first training task; then remove the node running the
    first iteration's drive, while it drives. Only this run's commands (their arguments name
    ``runs``): other runs on the machine are left alone."""
    while not stop.is_set() and "removed_node" not in events:
        if "killed_worker" not in events:
            for _, worker in children("-m rgdagger.train", runs):
                os.kill(worker, signal.SIGKILL)
                events["killed_worker"] = worker
                break
        else:
            for _, worker in children("-m rgdagger.collect", "--iteration 1", runs):
                try:
                    raylet = parent(worker)
                except (OSError, ValueError, IndexError):
                    continue  # the worker ended meanwhile
                for node in list(cluster.worker_nodes):
                    if node.all_processes["raylet"][0].process.pid == raylet:
                        cluster.remove_node(node, allow_graceful=False)
                        events["removed_node"] = raylet
                break
        time.sleep(0.05)


def main(config: str, runs: str, goal: str) -> int:
    cfg = load_config(config, [f"experiment.runs_dir={runs}"])
    p = plan(cfg, config)
    write_stamps(cfg, p)
    todo = stale(needed(p, [goal]), lambda f: os.stat(f).st_mtime_ns if os.path.exists(f) else None)
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    for _ in range(2):
        cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    events: dict = {}
    stop = threading.Event()
    thread = threading.Thread(target=saboteur, args=(cluster, runs, events, stop), daemon=True)
    thread.start()
    try:
        run = run_on_ray(todo, cwd=Path.cwd(), address=cluster.address, max_retries=3)
    finally:
        stop.set()
        thread.join()
        cluster.shutdown()
    events["tasks"] = [t.output for t in run.timings]
    events["planned"] = [n.output for n in todo]
    print(json.dumps(events))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:4]))
