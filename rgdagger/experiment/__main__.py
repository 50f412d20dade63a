"""``rgdagger-experiment COMMAND``: the experiment's plan, its make rules, and running it.

    rgdagger-experiment makefile --config configs/quick.toml      # runs/quick/targets.mk
    rgdagger-experiment plan --config configs/quick.toml          # every node, one per line
    rgdagger-experiment run --config configs/quick.toml --executor ray [--address auto]
    rgdagger-experiment plan --config C --timings runs/c/timings.csv --cpus 10 40

``make experiment`` runs the make executor; ``make experiment EXECUTOR=ray`` this command.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import re
import signal
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from rgdagger.cli import Subcommand, SubcommandTool
from rgdagger.config import Config, load_config
from rgdagger.errors import ConfigError
from rgdagger.experiment.makefile import render_makefile, write_if_changed, write_stamps
from rgdagger.experiment.plan import Plan, plan
from rgdagger.experiment.schedule import (
    DEFAULT_SECONDS,
    critical_path,
    list_schedule,
    needed,
    stale,
)

ROOT = Path(__file__).resolve().parents[2]
"""The repository root: where experiment.mk lives and make runs."""
DEFAULT_GOALS = ("experiment", "report")


def _load(args: argparse.Namespace) -> tuple[Config, Plan]:
    """The config (one file: its name is the run's) and its plan."""
    if args.config is None or len(args.config) != 1:
        raise ConfigError("--config FILE is required, once (e.g. configs/quick.toml)")
    cfg = load_config(args.config, args.overrides)
    return cfg, plan(cfg, args.config[0])


# --- makefile ---------------------------------------------------------------------------------
def _makefile_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=None, help="where to write the rules")


def _makefile(args: argparse.Namespace) -> int:
    """Write the rules and the section stamps of a config's experiment."""
    cfg, p = _load(args)
    write_stamps(cfg, p)
    out = args.out or Path(p.run_dir) / "targets.mk"
    write_if_changed(out, render_makefile(p, cfg.experiment.fork_server))
    out.touch()  # newer than the config: make re-reads it once, then it is up to date
    digest = hashlib.sha256(out.read_bytes()).hexdigest()[:12]
    print(f"{out}: {len(p.nodes)} targets (rules {digest})", file=sys.stderr)
    return 0


# --- plan -------------------------------------------------------------------------------------
def _plan_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "goals",
        nargs="*",
        default=[],
        help="aliases or files (default: all; with --timings: experiment report)",
    )
    p.add_argument(
        "--timings", type=Path, default=None, metavar="CSV",
        help="a run's timings.csv (this config's or one of the same shape): print the "
        "critical path and the run's length on --cpus (a seed it lacks takes the times of a "
        "seed it has)",
    )  # fmt: skip
    p.add_argument(
        "--scale", nargs="+", default=[], metavar="KIND=F",
        help="with --timings: multiply a kind's measured times (e.g. train=6 for a config "
        "with six times the training work; a training's members are scaled apart)",
    )  # fmt: skip
    p.add_argument("--cpus", type=int, nargs="+", default=[2], metavar="N",
                   help="CPU counts to estimate the run's length for (with --timings)")  # fmt: skip


@dataclass(frozen=True)
class Measured:
    """One node's measured time, as a timings.csv row gives it."""

    kind: str
    seconds: float
    members: int


def read_timings(path: Path) -> dict[str, Measured]:
    """Output, relative to the run folder holding the file -> its measured time (the latest
    run of each output). Relative names let one config's times stand in for another's."""
    run = str(path.parent) + "/"
    try:
        with open(path, newline="") as fh:
            return {
                row["output"].removeprefix(run): Measured(
                    row["kind"], float(row["seconds"]), int(row.get("members") or 1)
                )
                for row in csv.DictReader(fh)
            }
    except (KeyError, ValueError) as e:
        raise ConfigError(f"{path}: not a timings.csv ({e})") from None


SEED_DIR = re.compile(r"^seed_\d+/")


def seed_stand_ins(measured: dict[str, Measured], outputs: list[str]) -> dict[str, Measured]:
    """``measured`` plus, for an output of an unmeasured seed, the time of the same node of a
    measured seed (the lowest): one seed's run sizes a many-seed plan."""
    seeds = sorted({m.group(0) for o in measured if (m := SEED_DIR.match(o))})
    out = dict(measured)
    for o in outputs:
        if o in out or not SEED_DIR.match(o):
            continue
        for seed_dir in seeds:
            stand_in = SEED_DIR.sub(seed_dir, o, count=1)
            if stand_in in measured:
                out[o] = measured[stand_in]
                break
    return out


MEMBER_PART = re.compile(r"^(.*)\.members/m\d+\.safetensors$")


def member_stand_ins(measured: dict[str, Measured], outputs: list[str]) -> dict[str, Measured]:
    """``measured`` plus, for one member's task (``X.members/mKK.safetensors``) not measured,
    the time of its first sibling (a plan with more members than the measured run), else of
    the whole ensemble's training ``X.safetensors`` measured before the members became tasks
    (its members weight scales it down to one)."""
    out = dict(measured)
    for o in outputs:
        part = MEMBER_PART.match(o)
        if o in out or part is None:
            continue
        sibling = measured.get(f"{part.group(1)}.members/m00.safetensors")
        whole = measured.get(f"{part.group(1)}.safetensors")
        if sibling is not None:
            out[o] = sibling
        elif whole is not None and whole.kind == "train":
            out[o] = whole
    return out


def parse_scales(items: list[str]) -> dict[str, float]:
    """``KIND=FACTOR`` pairs (``--scale train=6``)."""
    scales: dict[str, float] = {}
    for item in items:
        kind, _, factor = item.partition("=")
        try:
            scales[kind] = float(factor)
        except ValueError:
            raise ConfigError(f"--scale {item!r}: expected KIND=FACTOR, e.g. train=6") from None
        if kind not in DEFAULT_SECONDS or scales[kind] <= 0:
            raise ConfigError(f"--scale {item!r}: kind one of {', '.join(DEFAULT_SECONDS)}, "
                              "factor > 0")  # fmt: skip
    return scales


ITER_GOAL = re.compile(r"iter-(?P<algo>.+)-(?P<n>[^-]+)")
"""``make iter ALGO=rg N=3`` asks for the alias ``iter-rg-3``."""


def unknown_goal(p: Plan, goals: Sequence[str]) -> str:
    """What a goal the plan lacks should have been: for ``iter-ALGO-N`` the algorithms and
    iterations this config plans (``make iter`` checks with it), else the aliases."""
    known = set(p.aliases) | {n.output for n in p.nodes}
    bad = next(g for g in goals if g not in known)
    iters: dict[str, list[int]] = {}
    for alias in p.aliases:
        m = ITER_GOAL.fullmatch(alias)
        if m and m["n"].isdigit():
            iters.setdefault(m["algo"], []).append(int(m["n"]))
    m = ITER_GOAL.fullmatch(bad)
    if m and iters:
        algos = ", ".join(sorted(iters))
        if m["algo"] not in iters:
            return f"unknown algorithm {m['algo']!r} (ALGO=): this config plans {algos}"
        ns = sorted(iters[m["algo"]])
        return (
            f"{m['algo']} has no iteration {m['n']!r} (N=): this config plans iterations "
            f"{ns[0]}..{ns[-1]}"
        )
    return (
        f"unknown goal {bad!r}: the aliases are {', '.join(sorted(p.aliases))}, or any planned file"
    )


def _plan(args: argparse.Namespace) -> int:
    """List the nodes (kind, output); with --timings, the critical path and run lengths."""
    _, p = _load(args)
    goals = args.goals or (DEFAULT_GOALS if args.timings else ())
    try:
        nodes = needed(p, goals) if goals else list(p.nodes)
    except KeyError:
        raise ConfigError(unknown_goal(p, goals)) from None
    if args.timings is None:
        for n in nodes:
            print(f"{n.kind}\t{n.output}")
        return 0
    scales = parse_scales(args.scale)
    run = p.run_dir + "/"
    rel = {n.output: n.output.removeprefix(run) for n in nodes}
    outputs = list(rel.values())
    measured = member_stand_ins(seed_stand_ins(read_timings(args.timings), outputs), outputs)
    guessed = {
        n.output for n in nodes if n.kind == "merge" and _kind(measured, rel[n.output]) != "merge"
    }
    missing = [o for n in nodes if (o := rel[n.output]) not in measured and n.output not in guessed]
    if missing:
        raise ConfigError(f"{args.timings} has no time for {len(missing)} nodes, e.g. {missing[0]}")
    seconds = {}
    for n in nodes:
        if n.output in guessed:  # an ensemble measured as one task: its merge was never timed
            seconds[n.output] = DEFAULT_SECONDS["merge"] * scales.get("merge", 1.0)
            continue
        m = measured[rel[n.output]]
        per_member = n.members / m.members if n.kind == "train" else 1.0
        seconds[n.output] = m.seconds * scales.get(n.kind, 1.0) * per_member
    length, path = critical_path(nodes, seconds)
    work = sum(seconds[n.output] * n.cpus for n in nodes)
    print(f"nodes: {len(nodes)}; work: {work:.0f} CPU-s; critical path: {length:.0f} s "
          f"over {len(path)} nodes")  # fmt: skip
    if guessed:
        print(f"({len(guessed)} merges not measured: {DEFAULT_SECONDS['merge']:.0f} s each)")
    for cpus in args.cpus:
        makespan, _ = list_schedule(nodes, seconds, cpus)
        print(f"{cpus} CPUs: {makespan:.0f} s ({length / makespan:.2f} of the critical path)")
    return 0


def _kind(measured: dict[str, Measured], output: str) -> str | None:
    m = measured.get(output)
    return None if m is None else m.kind


# --- run --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunOptions:
    """How ``run`` executes the plan (the config says what the plan is)."""

    goals: tuple[str, ...] = DEFAULT_GOALS
    executor: str = "make"
    """make: this machine, ``make -j JOBS``; ray: a Ray cluster (or a local one)."""
    address: str | None = None
    """Ray: ``auto``, ``HOST:PORT`` or ``ray://HOST:PORT``; none: start a local Ray."""
    jobs: int | None = None
    """make: -j JOBS; a local Ray: its CPUs (default: this machine's cores)."""
    dashboard: bool = False
    """Ray's dashboard (local Ray: on 127.0.0.1 only)."""
    max_retries: int = 3
    """Ray: retries of a task whose worker or node died (a failing command is not retried)."""
    progress: bool = True

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> RunOptions:
        if args.jobs is not None and args.jobs < 1:
            raise ConfigError(f"--jobs must be >= 1, got {args.jobs}")
        if args.address and args.executor != "ray":
            raise ConfigError("--address needs --executor ray")
        return cls(tuple(args.goals) or DEFAULT_GOALS, args.executor, args.address or None,
                   args.jobs, args.dashboard, args.max_retries, not args.no_progress)  # fmt: skip


def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("goals", nargs="*", default=[], metavar="GOAL",
                   help="aliases (experiment, report, replay, iter-ALGO-N, drives) or files "
                   "(default: experiment report)")  # fmt: skip
    p.add_argument("--executor", choices=["make", "ray"], default="make")
    p.add_argument(
        "--address",
        default=None,
        help="Ray cluster: auto, HOST:PORT or ray://HOST:PORT (default: local Ray)",
    )
    p.add_argument(
        "-j",
        "--jobs",
        type=int,
        default=None,
        help="make -j / a local Ray's CPUs (default: the machine's cores)",
    )
    p.add_argument("--dashboard", action="store_true", help="Ray's dashboard (localhost)")
    p.add_argument(
        "--max-retries",
        type=int,
        default=3,
        help="Ray: retries of a task whose worker or node died",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress view")


def _run(args: argparse.Namespace) -> int:
    opts = RunOptions.from_args(args)
    cfg, p = _load(args)
    if opts.executor == "make":
        return _run_make(args, cfg, opts)
    return _run_ray(cfg, p, opts)


def _run_make(args: argparse.Namespace, cfg: Config, opts: RunOptions) -> int:
    """experiment.mk with this config, the same goals and -j."""
    if args.overrides:
        raise ConfigError("--set applies to --executor ray only; put make's values in the config")
    jobs = opts.jobs or os.cpu_count() or 1
    cmd = ["make", "--no-print-directory", "-f", str(ROOT / "experiment.mk"), f"-j{jobs}",
           f"CONFIG={args.config[0]}", f"RUNS={cfg.experiment.runs_dir}",
           f"PY={sys.executable}", *opts.goals]  # fmt: skip
    return subprocess.call(cmd)


def _run_ray(cfg: Config, p: Plan, opts: RunOptions) -> int:
    """Write the stamps, find what is stale and run it on Ray."""
    from rgdagger.experiment.progress import ProgressView  # (tqdm)
    from rgdagger.experiment.ray_executor import run_on_ray  # (ray)

    try:
        goals = needed(p, opts.goals)
    except KeyError as e:
        raise ConfigError(str(e.args[0])) from None
    write_stamps(cfg, p)
    todo = stale(goals, _mtime_ns)
    print(f"{len(todo)} of {len(goals)} tasks to run", file=sys.stderr)
    if not todo:
        return 0
    signal.signal(signal.SIGTERM, _interrupt)  # a killed run ends as Ctrl-C does: timings kept
    server = str(Path(p.run_dir).resolve()) if cfg.experiment.fork_server else None
    with ProgressView(len(todo), enabled=opts.progress) as view:
        run_on_ray(todo, cwd=Path.cwd(), address=opts.address, cpus=opts.jobs,
                   dashboard=opts.dashboard, max_retries=opts.max_retries,
                   timings=Path(p.run_dir) / "timings.csv", progress=view.update,
                   fork_server=server)  # fmt: skip
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _mtime_ns(path: str) -> int | None:
    try:
        return os.stat(path).st_mtime_ns
    except FileNotFoundError:
        return None


TOOL = SubcommandTool(
    prog="rgdagger-experiment",
    description=__doc__.splitlines()[0],
    commands={
        "makefile": Subcommand("write targets.mk and the config stamps", _makefile_args,
                               _makefile, config=True, examples="""
            rgdagger-experiment makefile --config configs/quick.toml   # runs/quick/targets.mk
        """),
        "plan": Subcommand("list the plan's nodes, or time it from a timings.csv", _plan_args,
                           _plan, config=True, examples="""
            rgdagger-experiment plan --config configs/quick.toml iter-rg-1
            rgdagger-experiment plan --config configs/thesis.toml \\
                --timings runs/quick/timings.csv --cpus 10 40
        """),
        "run": Subcommand("run the plan with make or on Ray", _run_args, _run, config=True,
                          examples="""
            rgdagger-experiment run --config configs/quick.toml
            rgdagger-experiment run --config configs/quick.toml --executor ray --address auto
        """),
    },
)  # fmt: skip
main = TOOL.main

if __name__ == "__main__":
    sys.exit(main())
