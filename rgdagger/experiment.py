"""The thesis's experiment as make rules: every file of a run, what it needs, what makes it.

    python -m rgdagger.experiment makefile --config configs/quick.toml --out runs/quick/targets.mk

``experiment.mk`` includes the generated rules, so ``make`` knows what is done, redoes only
what changed, and an iteration is one target. Per seed, under ``runs/<config name>/seed_<s>/``:

    base/drive.mcap              iteration 0: the expert alone on the base track (shared)
    base/data/                   D0, a training set (frames.npy + manifest.parquet)
    base/novice_<variant>        pi_0 per novice variant (single, ensemble, safe)
    <algo>/iter_00/test.mcap     pi_0 on the held-out test track
    <algo>/iter_NN/drive.mcap    iteration NN, driven by pi_{NN-1} and the algorithm's rule
    <algo>/iter_NN/data/         D_NN = D0 ∪ D_1 ∪ ... ∪ D_NN (the algorithm's selection)
    <algo>/iter_NN/novice.*      pi_NN trained on D_NN
    <algo>/iter_NN/test.mcap     pi_NN on the held-out test track

Config sections are fingerprinted into ``stamps/*.json``, rewritten only when their content
changes: a changed training setting retrains, a changed simulator setting re-drives.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rgdagger.algorithms import ALGORITHMS, BASE, CALIBRATED, NoviceVariant, budget_variant
from rgdagger.atomic import atomic_write
from rgdagger.cli import add_common_args, run_main
from rgdagger.config import Config, config_dict, load_config
from rgdagger.errors import ConfigError

PY = "$(PY)"
QUIET = "--no-progress"
"""Every planned command runs without a progress bar."""
STAMP_SECTIONS = {
    "drive": ("seed", "sim", "tracks", "camera", "signals", "expert", "rules", "log"),
    "data": ("select", "build", "experiment.ensemble_members"),
    "train": ("train", "rules", "experiment.ensemble_members"),
}
"""Which config sections (or dotted keys) each kind of target depends on."""


@dataclass(frozen=True)
class Target:
    """One make rule: the file, the files it needs, the command that makes it."""

    path: str
    deps: tuple[str, ...]
    command: str
    folder: str | None = None
    """Folder to create first (default: the target's own folder)."""


@dataclass(frozen=True)
class Plan:
    """Every target of a run plus the phony aliases (iter-<algo>-<n>, experiment, ...)."""

    run_dir: str
    targets: tuple[Target, ...]
    aliases: dict[str, tuple[str, ...]]


def run_dir(config_path: str | Path, cfg: Config) -> str:
    """runs/<config file stem> (what experiment.mk computes without Python)."""
    return f"{cfg.experiment.runs_dir}/{Path(config_path).stem}"


def plan(cfg: Config, config_path: str) -> Plan:
    """All targets of the experiment described by ``cfg``: per seed the base (iteration 0)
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
    """The targets and aliases of one plan, collected in the order they are planned."""

    def __init__(self, cfg: Config, config_path: str) -> None:
        self.cfg = cfg
        self.root = run_dir(config_path, cfg)
        self.conf = shlex.quote(str(config_path))
        self.stamps = {k: f"{self.root}/stamps/{k}.json" for k in STAMP_SECTIONS}
        self.targets: list[Target] = []
        self.aliases: dict[str, list[str]] = {"experiment": [], "drives": []}

    def plan(self) -> Plan:
        aliases = {k: tuple(v) for k, v in self.aliases.items()}
        return Plan(self.root, tuple(self.targets), aliases)

    # --- the DAG, top to bottom -----------------------------------------------------------------
    def base_targets(self, seed: int) -> _Base:
        """Iteration 0 of a seed: the expert drives the base track, D0 is built from that
        drive (the bc selection), and pi_0 is trained on D0 for each novice variant."""
        base = self.base_dir(seed)
        drive = self.drive(seed, f"{base}/drive.mcap", "rgdagger.collect", 0, "drives")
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
            extra = ""
            if budget is not None:
                calib = self.calibration(f"{d}/calib.toml", logs[-1], algo, budget, i, novice)
                extra = f"--config {calib} --set rules.target_rate={budget!r}"
            drive = self.drive(
                seed, f"{d}/drive.mcap", "rgdagger.collect", i, "drives", algo=name,
                novice=novice, extra=extra,
            )  # fmt: skip
            logs.append(drive)
            data_json = self.data(seed, f"{d}/data", logs, algo, reuse=data_dir)
            novice = self.novice(seed, f"{d}/novice.safetensors", data_json, variant, init=novice)
            data_dir = f"{d}/data"
            self.test_drive(seed, name, i, novice)

    def calibration(self, out: str, log: str, algo: str, budget: float, i: int, novice: str) -> str:
        """Iteration i's ``[rules]`` fragment for ``budget``: the previous drive ``log``
        scored by pi_{i-1} (``novice``) where the rule reads novice outputs."""
        scored = ALGORITHMS[algo].variant != "single"  # ensemble, safe and rg_doubt read it
        flags = f" --novice {novice}" if scored else ""
        deps = (log, self.stamps["drive"]) + ((novice,) if scored else ())
        cmd = (f"{PY} -m rgdagger.evaluate calibrate {log} --rule {algo} --budget {budget!r} "
               f"--iteration {i}{flags} --config {self.conf} --out $@")  # fmt: skip
        return self.add(Target(out, deps, cmd))

    def test_drive(self, seed: int, algo: str, i: int, novice: str) -> str:
        """pi_i on the held-out test track: a target of iter-<algo>-<i> and experiment."""
        out = f"{self.iteration_dir(seed, algo, i)}/test.mcap"
        return self.drive(
            seed, out, "rgdagger.evaluate drive", i, f"iter-{algo}-{i}", "experiment",
            algo=algo, novice=novice,
        )  # fmt: skip

    def report_target(self) -> None:
        """The report over every drive and test drive of every seed."""
        report = f"{self.root}/report/report.md"
        logs = tuple(self.aliases["drives"] + self.aliases["experiment"])
        cmd = f"{PY} -m rgdagger.evaluate report --config {self.conf} --out $(dir $@) $^"
        self.add(Target(report, logs, cmd))
        self.aliases["report"] = [report]

    def replay_targets(self) -> None:
        """One Rerun recording per algorithm: the first seed's drives, base to last iteration."""
        seed = self.cfg.seeds[0]
        replays = []
        for algo in self.cfg.experiment.algorithms:
            logs = [f"{self.base_dir(seed)}/drive.mcap"] + [
                f"{self.iteration_dir(seed, algo, i)}/drive.mcap"
                for i in range(1, self.cfg.experiment.iterations + 1)
            ]
            rrd = f"{self.root}/replay/{algo}_seed{seed}.rrd"
            cmd = f"{PY} -m rgdagger.evaluate replay --session --quiet --rrd $@ $^"
            replays.append(self.add(Target(rrd, tuple(logs), cmd)))
        self.aliases["replay"] = replays

    # --- one target of each kind ----------------------------------------------------------------
    def drive(
        self, seed: int, out: str, command: str, iteration: int, *aliases: str,
        algo: str | None = None, novice: str | None = None, extra: str = "",
    ) -> str:  # fmt: skip
        """A drive's log, made by ``command`` (a collection or a test drive) with the novice
        ``novice`` (none: the expert drives alone), listed under ``aliases``; ``extra``: more
        flags (a calibrated drive's ``--config calib.toml``, a dependency too)."""
        flags = ([f"--algo {algo}"] if algo else []) + [f"--iteration {iteration}"]
        flags += [f"--novice {novice}"] if novice else []
        flags += [extra] if extra else []
        calib = tuple(w for w in extra.split() if w.endswith("calib.toml"))
        deps = ((novice,) if novice else ()) + calib + (self.stamps["drive"],)
        cmd = f"{PY} -m {command} {self.common(seed)} {' '.join(flags)} --out $@ {QUIET}"
        return self.add(Target(out, deps, cmd), *aliases)

    def data(self, seed: int, out_dir: str, logs: list[str], select: str, reuse: str | None) -> str:
        """A training set built from ``logs`` by the ``select`` selection, reusing the frames
        already decoded into ``reuse`` (the previous iteration's set); its dataset.json."""
        members = self.cfg.experiment.ensemble_members
        cmd = (f"{PY} -m rgdagger.datasets build {self.common(seed)} --logs {' '.join(logs)} "
               f"--select {select} --members {members} --parts {members} "
               f"--out {out_dir} {QUIET}"
               + (f" --reuse {reuse}" if reuse else ""))  # fmt: skip
        deps = (*logs, self.stamps["data"]) + ((f"{reuse}/dataset.json",) if reuse else ())
        target = Target(f"{out_dir}/dataset.json", deps, cmd, folder=str(Path(out_dir).parent))
        return self.add(target)

    def novice(
        self, seed: int, out: str, data_json: str, variant: NoviceVariant, init: str | None
    ) -> str:
        """A novice of ``variant`` trained on a set, warm-started from ``init`` when the
        config says so."""
        members = self.cfg.experiment.ensemble_members
        flags = {"single": "--members 1", "ensemble": f"--members {members}",
                 "safe": "--members 1 --safety-head"}[variant]  # fmt: skip
        warm = f" --warm-start {init}" if init and self.cfg.train.warm_start else ""
        deps = (data_json, self.stamps["train"]) + ((init,) if init and warm else ())
        cmd = f"{PY} -m rgdagger.train {self.common(seed)} --data $(dir $<) --out $@ {flags}{warm}"
        return self.add(Target(out, deps, cmd))

    # --- paths and the shared flags -------------------------------------------------------------
    def base_dir(self, seed: int) -> str:
        return f"{self.root}/seed_{seed}/{BASE}"

    def iteration_dir(self, seed: int, algo: str, i: int) -> str:
        return f"{self.root}/seed_{seed}/{algo}/iter_{i:02d}"

    def common(self, seed: int) -> str:
        return f"--config {self.conf} --seed {seed}"

    def add(self, target: Target, *aliases: str) -> str:
        """Plan ``target``, list it under each of ``aliases``; its path."""
        self.targets.append(target)
        for name in aliases:
            self.aliases.setdefault(name, []).append(target.path)
        return target.path


def render_makefile(p: Plan) -> str:
    """The plan as make rules (each command runs with the outputs' folder created)."""
    lines = [
        "# Generated by `python -m rgdagger.experiment makefile`; do not edit.",
        f"RUN_DIR := {p.run_dir}",
        f".PHONY: {' '.join(sorted(p.aliases))}",
        "",
    ]
    for name, deps in p.aliases.items():
        lines.append(f"{name}: {' '.join(deps)}")
    lines.append("")
    for t in p.targets:
        lines.append(f"{t.path}: {' '.join(t.deps)}")
        lines.append(f"\t@mkdir -p {t.folder or '$(dir $@)'}")
        lines.append(f"\t{t.command}")
        lines.append("")
    return "\n".join(lines)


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


def write_if_changed(path: Path, text: str) -> bool:
    """Write ``text`` atomically unless the file already holds it (keeps its mtime)."""
    if path.exists() and path.read_text() == text:
        return False
    with atomic_write(path) as tmp:
        tmp.write_text(text)
    return True


def makefile_main(argv: Sequence[str] | None = None) -> int:
    """Write the rules and the section stamps of a config's experiment."""
    parser = argparse.ArgumentParser(
        prog="python -m rgdagger.experiment", description=__doc__.splitlines()[0]
    )
    parser.add_argument(
        "action",
        choices=["makefile", "plan"],
        help="makefile: write the rules; plan: list every target",
    )
    parser.add_argument("--out", type=Path, default=None, help="where to write the rules")
    add_common_args(parser)
    args = parser.parse_args(argv)
    if args.config is None or len(args.config) != 1:
        raise ConfigError("--config FILE is required, once (e.g. configs/quick.toml)")
    cfg = load_config(args.config, args.overrides)
    p = plan(cfg, args.config[0])
    if args.action == "plan":
        for t in p.targets:
            print(t.path)
        return 0
    for name, text in section_fingerprints(cfg).items():
        write_if_changed(Path(p.run_dir) / "stamps" / f"{name}.json", text)
    out = args.out or Path(p.run_dir) / "targets.mk"
    write_if_changed(out, render_makefile(p))
    out.touch()  # newer than the config: make re-reads it once, then it is up to date
    digest = hashlib.sha256(out.read_bytes()).hexdigest()[:12]
    print(f"{out}: {len(p.targets)} targets (rules {digest})", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point with the shared error handling."""
    return run_main(makefile_main, argv)


if __name__ == "__main__":
    sys.exit(main())
