"""The thesis's experiment as a plan: every file of a run, what it needs, what makes it.

The plan is the one description of a run that both executors read: make (through the
generated ``targets.mk``, on one machine) and Ray (``rgdagger-experiment run --executor ray``,
across machines). Per seed, under ``runs/<config name>/seed_<s>/``:

    base/drive.mcap              iteration 0: the expert alone on the base track (shared)
    base/data/                   D0, a training set (frames.npy + manifest.parquet)
    base/novice_<variant>        pi_0 per novice variant (single, ensemble, safe)
    <algo>/iter_00/test.mcap     pi_0 on the held-out test track
    <algo>/iter_NN/drive.mcap    iteration NN, driven by pi_{NN-1} and the algorithm's rule
    <algo>/iter_NN/data/         D_NN = D0 ∪ D_1 ∪ ... ∪ D_NN (the algorithm's selection)
    <algo>/iter_NN/novice.*      pi_NN trained on D_NN (an ensemble: merged from its members,
                                 novice.members/mKK.*, each trained by a task of its own)
    <algo>/iter_NN/test.mcap     pi_NN on the held-out test track

Config sections are fingerprinted into ``stamps/*.json``, rewritten only when their content
changes: a changed training setting retrains, a changed simulator setting re-drives.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from rgdagger.algorithms import ALGORITHMS, BASE, CALIBRATED, NoviceVariant, budget_variant
from rgdagger.config import Config, config_dict

NodeKind = Literal["calib", "drive", "test", "data", "train", "merge", "report", "replay"]
QUIET = "--no-progress"
"""Every planned command runs without a progress bar."""
STAMP_SECTIONS = {
    "drive": ("seed", "sim", "tracks", "camera", "signals", "expert", "rules", "log"),
    "data": ("select", "build", "experiment.ensemble_members"),
    "train": ("train", "rules", "experiment.ensemble_members"),
}
"""Which config sections (or dotted keys) each kind of target depends on."""


@dataclass(frozen=True)
class Node:
    """One step of a run: the file it makes, the files it needs, the command that makes it.

    ``args`` follow the Python interpreter (``-m rgdagger.collect ...``); every path in them
    is spelled out (no make variables), so make and Ray run the very same command.
    """

    kind: NodeKind
    output: str
    """The file the node makes (a training set: its dataset.json)."""
    inputs: tuple[str, ...]
    """Files it reads: other nodes' outputs and the config stamps."""
    args: tuple[str, ...]
    folder: str
    """Folder to create before the command runs."""
    threads: int = 1
    """Intra-op threads (OMP_NUM_THREADS) both executors give the node; 0: the library's
    default (``train.threads = 0``, one per core), left unpinned."""
    members: int = 1
    """Networks trained or run at once (the ensemble's size): a weight for cost estimates."""

    @property
    def cpus(self) -> int:
        """CPUs a scheduler reserves for the node: its threads, at least one."""
        return max(1, self.threads)


@dataclass(frozen=True)
class Plan:
    """Every node of a run plus the named goals (iter-<algo>-<n>, experiment, report, ...)."""

    run_dir: str
    nodes: tuple[Node, ...]
    aliases: dict[str, tuple[str, ...]]

    def producers(self) -> dict[str, Node]:
        """Output path -> the node that makes it."""
        return {n.output: n for n in self.nodes}

    def goal_outputs(self, goals: Sequence[str]) -> list[str]:
        """The outputs named by ``goals`` (aliases or output paths), in order, without repeats."""
        made = self.producers()
        out: list[str] = []
        for goal in goals:
            if goal in self.aliases:
                out += self.aliases[goal]
            elif goal in made:
                out.append(goal)
            else:
                known = ", ".join(sorted(self.aliases))
                raise KeyError(f"unknown goal {goal!r} (aliases: {known}, or any planned file)")
        return list(dict.fromkeys(out))


def run_dir(config_path: str | Path, cfg: Config) -> str:
    """runs/<config file stem> (what experiment.mk computes without Python)."""
    return f"{cfg.experiment.runs_dir}/{Path(config_path).stem}"


def plan(cfg: Config, config_path: str) -> Plan:
    """All nodes of the experiment described by ``cfg``: per seed the base (iteration 0)
    and one chain of iterations per algorithm, then the report over every log and a Rerun
    replay of each algorithm's drives."""
    planner = _Planner(cfg, config_path)
    for seed in cfg.seeds:
        base = planner.base_targets(seed)
        for algo in _chain_order(cfg.experiment.algorithms):
            planner.iteration_targets(seed, algo, base)
            for budget in cfg.experiment.budgets if algo in CALIBRATED else ():
                planner.iteration_targets(seed, algo, base, budget=budget)
    planner.report_target()
    planner.replay_targets()
    return planner.plan()


def _chain_order(algorithms: Sequence[str]) -> list[str]:
    """The ensemble chains first: they are the critical path (each iteration trains ten
    members and needs the previous model), so ``make -j2`` should start them early."""
    return sorted(algorithms, key=lambda a: ALGORITHMS[a].variant != "ensemble")


@dataclass(frozen=True)
class _Base:
    """A seed's iteration 0, shared by every algorithm."""

    drive: str
    """The expert's drive on the base track."""
    data: str
    """D0's folder."""
    novices: dict[NoviceVariant, str]
    """pi_0 per novice variant."""


class _Planner:
    """The nodes and aliases of one plan, collected in the order they are planned."""

    def __init__(self, cfg: Config, config_path: str) -> None:
        self.cfg = cfg
        self.root = run_dir(config_path, cfg)
        self.conf = str(config_path)
        self.stamps = {k: f"{self.root}/stamps/{k}.json" for k in STAMP_SECTIONS}
        self.nodes: list[Node] = []
        self.aliases: dict[str, list[str]] = {"experiment": [], "drives": []}

    def plan(self) -> Plan:
        aliases = {k: tuple(v) for k, v in self.aliases.items()}
        return Plan(self.root, tuple(self.nodes), aliases)

    # --- the DAG, top to bottom -----------------------------------------------------------------
    def base_targets(self, seed: int) -> _Base:
        """Iteration 0 of a seed: the expert drives the base track, D0 is built from that
        drive (the bc selection), and pi_0 is trained on D0 for each novice variant."""
        base = self.base_dir(seed)
        drive = self.drive(seed, f"{base}/drive.mcap", "drive", 0, "drives")
        d0 = self.data(seed, f"{base}/data", [drive], "bc", reuse=None)
        variants = sorted({ALGORITHMS[a].variant for a in self.cfg.experiment.algorithms})
        novices = {
            v: self.novice(seed, f"{base}/novice_{v}.safetensors", d0, v, init=None)
            for v in variants
        }
        return _Base(drive, f"{base}/data", novices)

    def iteration_targets(
        self, seed: int, algo: str, base: _Base, budget: float | None = None
    ) -> None:
        """One algorithm's chain: pi_0 is tested (iteration 0); iteration i drives with
        pi_{i-1} and the algorithm's rule, aggregates D_i from every drive so far, trains
        pi_i on it (warm-started from pi_{i-1}) and tests pi_i. With an expert-time
        ``budget`` (the variant ``algo@<percent>``) or ``rules.target_rate``, the rule's
        thresholds of iteration i are calibrated first (``calib.toml``) from the previous
        drive, scored by pi_{i-1}, and layered over the config of the drive."""
        variant = ALGORITHMS[algo].variant
        name = budget_variant(algo, budget) if budget is not None else algo
        if budget is None and algo in CALIBRATED and self.cfg.rules.target_rate > 0:
            budget = self.cfg.rules.target_rate
        novice, data_dir, logs = base.novices[variant], base.data, [base.drive]
        self.test_drive(seed, name, 0, novice)
        for i in range(1, self.cfg.experiment.iterations + 1):
            d = self.iteration_dir(seed, name, i)
            calib = None
            if budget is not None:
                calib = self.calibration(f"{d}/calib.toml", logs[-1], algo, budget, i, novice)
            drive = self.drive(seed, f"{d}/drive.mcap", "drive", i, "drives", algo=name,
                               novice=novice, calib=(calib, budget))  # fmt: skip
            logs.append(drive)
            data_json = self.data(seed, f"{d}/data", logs, algo, reuse=data_dir)
            novice = self.novice(seed, f"{d}/novice.safetensors", data_json, variant, init=novice)
            data_dir = f"{d}/data"
            self.test_drive(seed, name, i, novice)

    def calibration(self, out: str, log: str, algo: str, budget: float, i: int, novice: str) -> str:
        """Iteration i's ``[rules]`` fragment for ``budget``: the previous drive ``log``
        scored by pi_{i-1} (``novice``) where the rule reads novice outputs."""
        scored = ALGORITHMS[algo].variant != "single"  # ensemble, safe and rg_doubt read it
        inputs = (log, self.stamps["drive"]) + ((novice,) if scored else ())
        args = ("-m", "rgdagger.evaluate", "calibrate", log, "--rule", algo,
                "--budget", repr(budget), "--iteration", str(i),
                *(("--novice", novice) if scored else ()), "--config", self.conf,
                "--out", out)  # fmt: skip
        return self.add(Node("calib", out, inputs, args, str(Path(out).parent)))

    def test_drive(self, seed: int, algo: str, i: int, novice: str) -> str:
        """pi_i on the held-out test track: a goal of iter-<algo>-<i> and experiment."""
        out = f"{self.iteration_dir(seed, algo, i)}/test.mcap"
        return self.drive(
            seed, out, "test", i, f"iter-{algo}-{i}", "experiment", algo=algo, novice=novice
        )

    def report_target(self) -> None:
        """The report over every drive and test drive of every seed."""
        folder = f"{self.root}/report"
        logs = tuple(dict.fromkeys(self.aliases["drives"] + self.aliases["experiment"]))
        args = ("-m", "rgdagger.evaluate", "report", "--config", self.conf, "--out", f"{folder}/")
        self.add(Node("report", f"{folder}/report.md", logs, args + logs, folder), "report")

    def replay_targets(self) -> None:
        """One Rerun recording per algorithm: the first seed's drives, base to last iteration."""
        seed = self.cfg.seeds[0]
        for algo in self.cfg.experiment.algorithms:
            iterations = range(1, self.cfg.experiment.iterations + 1)
            chain = (f"{self.iteration_dir(seed, algo, i)}/drive.mcap" for i in iterations)
            logs = (f"{self.base_dir(seed)}/drive.mcap", *chain)
            rrd = f"{self.root}/replay/{algo}_seed{seed}.rrd"
            args = ("-m", "rgdagger.evaluate", "replay", "--session", "--quiet", "--rrd", rrd)
            self.add(Node("replay", rrd, logs, args + logs, str(Path(rrd).parent)), "replay")

    # --- one node of each kind ------------------------------------------------------------------
    def drive(
        self, seed: int, out: str, kind: Literal["drive", "test"], iteration: int,
        *aliases: str, algo: str | None = None, novice: str | None = None,
        calib: tuple[str | None, float | None] = (None, None),
    ) -> str:  # fmt: skip
        """A drive's log: a collection (``drive``) or a test drive (``test``) with the novice
        ``novice`` (none: the expert drives alone), listed under ``aliases``; ``calib``: a
        calibrated drive's ``[rules]`` fragment (layered over the config) and its budget."""
        module = {"drive": ("rgdagger.collect",), "test": ("rgdagger.evaluate", "drive")}[kind]
        flags = (("--algo", algo) if algo else ()) + ("--iteration", str(iteration))
        flags += ("--novice", novice) if novice else ()
        fragment, budget = calib
        if fragment is not None:
            flags += ("--config", fragment, "--set", f"rules.target_rate={budget!r}")
        inputs = ((novice,) if novice else ()) + ((fragment,) if fragment else ())
        inputs += (self.stamps["drive"],)
        args = ("-m", *module, *self.common(seed), *flags, "--out", out, QUIET)
        return self.add(Node(kind, out, inputs, args, str(Path(out).parent)), *aliases)

    def data(self, seed: int, out_dir: str, logs: list[str], select: str, reuse: str | None) -> str:
        """A training set built from ``logs`` by the ``select`` selection, reusing the frames
        already decoded into ``reuse`` (the previous iteration's set); its dataset.json."""
        members = str(self.cfg.experiment.ensemble_members)
        args = ("-m", "rgdagger.datasets", "build", *logs, *self.common(seed),
                "--select", select, "--members", members, "--parts", members,
                "--out", out_dir, QUIET) + (("--reuse", reuse) if reuse else ())  # fmt: skip
        inputs = (*logs, self.stamps["data"]) + ((f"{reuse}/dataset.json",) if reuse else ())
        node = Node("data", f"{out_dir}/dataset.json", inputs, args, str(Path(out_dir).parent))
        return self.add(node)

    def novice(
        self, seed: int, out: str, data_json: str, variant: NoviceVariant, init: str | None
    ) -> str:
        """A novice of ``variant`` trained on a set, warm-started from ``init`` when the
        config says so. An ensemble (``experiment.member_tasks``): one task per member, each
        on its own bootstrap draw, then a merge that stacks them into ``out`` (the members are
        independent, so the executors run them side by side: the critical path of the thesis
        protocol is the ensemble's chain)."""
        members = self.cfg.experiment.ensemble_members if variant == "ensemble" else 1
        flags = ("--members", str(members)) + (("--safety-head",) if variant == "safe" else ())
        warm = ("--warm-start", init) if init and self.cfg.train.warm_start else ()
        inputs = (data_json, self.stamps["train"]) + ((init,) if warm and init else ())
        data = str(Path(data_json).parent)
        args = ("-m", "rgdagger.train", *self.common(seed), "--data", data, *flags, *warm)
        folder, threads = str(Path(out).parent), self.cfg.train.threads
        if members == 1 or not self.cfg.experiment.member_tasks:
            return self.add(Node("train", out, inputs, (*args, "--out", out), folder, threads,
                                 members))  # fmt: skip
        stem = out.removesuffix(".safetensors")
        parts = [f"{stem}.members/m{k:02d}.safetensors" for k in range(members)]
        for k, part in enumerate(parts):
            member = (*args, "--member", str(k), "--out", part)
            self.add(Node("train", part, inputs, member, str(Path(part).parent), threads))
        merge = (*args, "--merge", *parts, "--out", out)
        return self.add(Node("merge", out, (*inputs, *parts), merge, folder, threads))

    # --- paths and the shared flags -------------------------------------------------------------
    def base_dir(self, seed: int) -> str:
        return f"{self.root}/seed_{seed}/{BASE}"

    def iteration_dir(self, seed: int, algo: str, i: int) -> str:
        return f"{self.root}/seed_{seed}/{algo}/iter_{i:02d}"

    def common(self, seed: int) -> tuple[str, ...]:
        return ("--config", self.conf, "--seed", str(seed))

    def add(self, node: Node, *aliases: str) -> str:
        """Plan ``node``, list its output under each of ``aliases``; its output."""
        self.nodes.append(node)
        for name in aliases:
            self.aliases.setdefault(name, []).append(node.output)
        return node.output


def section_fingerprints(cfg: Config) -> dict[str, str]:
    """Stamp name -> canonical JSON of the config sections it covers."""
    data = config_dict(cfg)

    def value(dotted: str) -> Any:
        node: Any = data
        for part in dotted.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        return node

    return {
        name: json.dumps({k: value(k) for k in keys}, sort_keys=True, indent=1)
        for name, keys in STAMP_SECTIONS.items()
    }
