"""Benchmark of the executors: what running the plan on Ray costs against make, and how close
the Ray executor's schedule comes to the plan's critical path.

- overhead: the tiny test config, make -j2 against Ray local mode with 2 CPUs, wall time
  ratio (goal <= 1.1). Both run the same commands with one thread each.
- fork server: the same command (a random-init `rgdagger-train`, torch imported) through the
  timing wrapper as make runs it, forked from a warm server against a fresh interpreter
  (median ratio of alternating runs), and the tiny config's make -j2 with the fork server
  against `experiment.fork_server = false`.
- scheduling: the quick config's plan with every command replaced by a sleep of its kind's
  expected length (x SCALE) on a local Ray with plenty of logical CPUs, so the run is bound
  by its longest chain: critical path (from the measured task times) / the span from the
  first task's start to the last one's end (goal >= 0.9; Ray's start-up is quoted apart).
  Sleeps leave the two cores free, so this measures the executor, not the work.

Ray binds the machine's own address, so the Ray parts run in a private network namespace
(`unshare --net`, as root); without one, the rows say so instead of a number.
"""

from __future__ import annotations

import json
import os
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import row

ROOT = Path(__file__).resolve().parents[1]
TINY = (ROOT / "configs/tiny.toml").read_text()
"""The test config (two algorithms, two iterations): 22 tasks."""
SCALE = 0.05
"""Sleep seconds per expected second of a node (schedule.DEFAULT_SECONDS)."""
ENV = {"RERUN_ANALYTICS": "off", "RAY_USAGE_STATS_ENABLED": "0", "OMP_NUM_THREADS": "1"}


def private_network() -> str | None:
    """Why Ray cannot run here, or None (see the module docstring)."""
    if os.geteuid() != 0 or not shutil.which("unshare") or not shutil.which("ip"):
        return "needs root + unshare for a private network namespace"
    return None


def in_private_network(argv: list[str], cwd: Path) -> subprocess.CompletedProcess:
    script = "ip link set lo up && exec " + " ".join(map(shlex.quote, argv))
    return subprocess.run(["unshare", "--net", "sh", "-c", script], cwd=cwd, text=True,
                          capture_output=True, env={**os.environ, **ENV})  # fmt: skip


def timed(argv: list[str], cwd: Path, private: bool = False) -> float:
    t0 = time.perf_counter()
    proc = (in_private_network(argv, cwd) if private else
            subprocess.run(argv, cwd=cwd, text=True, capture_output=True,
                           env={**os.environ, **ENV}))  # fmt: skip
    if proc.returncode != 0:
        raise RuntimeError(f"{argv[:4]} failed:\n{proc.stderr[-2000:]}")
    return time.perf_counter() - t0


def overhead(pairs: int) -> list[dict]:
    """Alternating make and Ray runs of the tiny config from scratch; median wall ratio."""
    ratios, makes, rays = [], [], []
    for _ in range(pairs):
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            (d / "tiny.toml").write_text(TINY)
            make = ["make", "--no-print-directory", "-f", str(ROOT / "experiment.mk"), "-j2",
                    "CONFIG=tiny.toml", "RUNS=make", f"PY={sys.executable}", "experiment",
                    "report"]  # fmt: skip
            ray = [sys.executable, "-m", "rgdagger.experiment", "run", "--config", "tiny.toml",
                   "--set", "experiment.runs_dir=ray", "--executor", "ray", "-j2",
                   "--no-progress"]  # fmt: skip
            makes.append(timed(make, d))
            rays.append(timed(ray, d, private=True))
            ratios.append(rays[-1] / makes[-1])
    return [
        row("experiment", "tiny config, make -j2 (22 tasks)", statistics.median(makes), "s"),
        row("experiment", "tiny config, Ray local 2 CPUs", statistics.median(rays), "s",
            statistics.median(ratios), "Ray / make wall time (goal <= 1.1), 1 thread/task"),
    ]  # fmt: skip


def fork_server(pairs: int) -> list[dict]:
    """One command warm against cold, and a whole tiny make run with and without the server."""
    from rgdagger.experiment import forkserver

    ratios, warm, cold = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        serve = [sys.executable, "-m", "rgdagger.experiment.forkserver", str(d / "srv")]
        server = subprocess.Popen(serve, cwd=ROOT, env={**os.environ, **ENV})
        try:
            deadline = time.monotonic() + 120
            while not (d / "srv" / forkserver.SOCKET).exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            for i in range(pairs * 3):
                argv = [sys.executable, "-m", "rgdagger.experiment.timed", "--timings",
                        str(d / "t.csv"), "--kind", "train", "--output", "o"]  # fmt: skip
                cmd = [
                    "--",
                    "-m",
                    "rgdagger.train",
                    "--random-init",
                    "--out",
                    str(d / f"{i}.safetensors"),
                ]
                cold.append(timed([*argv, *cmd], ROOT))
                warm.append(timed([*argv, "--server", str(d / "srv"), *cmd], ROOT))
                ratios.append(warm[-1] / cold[-1])
        finally:
            server.terminate()
            server.wait(30)
    makes: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(pairs):
        for on in (False, True):
            with tempfile.TemporaryDirectory() as tmp:
                d = Path(tmp)
                text = TINY.replace(
                    "[experiment]\n", f"[experiment]\nfork_server = {str(on).lower()}\n"
                )
                (d / "tiny.toml").write_text(text)
                make = ["make", "--no-print-directory", "-f", str(ROOT / "experiment.mk"), "-j2",
                        "CONFIG=tiny.toml", "RUNS=make", f"PY={sys.executable}", "experiment",
                        "report"]  # fmt: skip
                makes[on].append(timed(make, d))
    whole = statistics.median(a / b for a, b in zip(makes[True], makes[False], strict=True))
    return [
        row("experiment", "one command, fresh interpreter (random-init rgdagger-train)",
            statistics.median(cold), "s"),
        row("experiment", "one command, forked from the warm server", statistics.median(warm),
            "s", statistics.median(ratios), "warm / fresh wall time (lower is better)"),
        row("experiment", "tiny config, make -j2 with the fork server",
            statistics.median(makes[True]), "s", whole,
            f"/ without it ({statistics.median(makes[False]):.1f} s), 1 thread/task"),
    ]  # fmt: skip


def schedule_run() -> dict:
    """(In the private namespace.) The quick plan as sleeps on a wide local Ray."""
    from rgdagger.config import load_config
    from rgdagger.experiment.plan import Node, plan
    from rgdagger.experiment.ray_executor import run_on_ray
    from rgdagger.experiment.schedule import Costs, critical_path

    p = plan(load_config(ROOT / "configs/quick.toml"), "configs/quick.toml")
    costs = Costs()
    nodes = [
        Node(n.kind, n.output, n.inputs, ("-c", f"import time; time.sleep({costs.of(n) * SCALE})"),
             ".", n.threads, n.members)
        for n in p.nodes
    ]  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run = run_on_ray(nodes, cwd=Path(tmp), cpus=64)
        total = time.perf_counter() - t0
    measured = {t.output: t.seconds for t in run.timings}
    wall = max(t.start + t.seconds for t in run.timings) - min(t.start for t in run.timings)
    length, path = critical_path(nodes, measured)
    planned, _ = critical_path(nodes, {n.output: costs.of(n) * SCALE for n in nodes})
    return {"nodes": len(nodes), "wall": wall, "total": total, "critical": length,
            "planned": planned, "path": len(path)}  # fmt: skip


def scheduling() -> list[dict]:
    proc = in_private_network([sys.executable, "-m", "bench.bench_experiment", "schedule"], ROOT)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    r = json.loads(proc.stdout.splitlines()[-1])
    return [row("experiment", f"quick plan as sleeps, {r['nodes']} tasks on 64 logical CPUs",
                r["wall"], "s", r["critical"] / r["wall"],
                f"critical path {r['critical']:.1f} s ({r['path']} tasks) / first start to last "
                f"end (goal >= 0.9); with Ray's start-up {r['total']:.1f} s")]  # fmt: skip


def main(quick: bool = False) -> list[dict]:
    rows = fork_server(1 if quick else 3)
    why = private_network()
    if why:
        return [*rows, row("experiment", f"Ray executor: not measured ({why})", 0.0, "")]
    rows += scheduling()
    rows += overhead(1 if quick else 3)
    return rows


if __name__ == "__main__":
    if sys.argv[1:] == ["schedule"]:
        print(json.dumps(schedule_run()))
    else:
        from bench import markdown

        print(markdown(main(quick="--quick" in sys.argv)))
