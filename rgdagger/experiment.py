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

from rgdagger.algorithms import ALGORITHMS, BASE
from rgdagger.atomic import atomic_write
from rgdagger.cli import add_common_args, run_main
from rgdagger.config import Config, config_dict, load_config
from rgdagger.errors import ConfigError

PY = "$(PY)"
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
    """All targets of the experiment described by ``cfg``."""
    exp = cfg.experiment
    root = run_dir(config_path, cfg)
    conf = shlex.quote(str(config_path))
    stamps = {k: f"{root}/stamps/{k}.json" for k in STAMP_SECTIONS}
    targets: list[Target] = []
    aliases: dict[str, list[str]] = {"experiment": [], "drives": []}
    members = exp.ensemble_members
    quiet = "--no-progress"
    for seed in cfg.seeds:
        r = f"{root}/seed_{seed}"
        common = f"--config {conf} --seed {seed}"
        base = f"{r}/{BASE}"
        base_drive = f"{base}/drive.mcap"
        targets.append(
            Target(
                base_drive,
                (stamps["drive"],),
                f"{PY} -m rgdagger.collect {common} --iteration 0 --out $@ {quiet}",
            )
        )
        aliases["drives"].append(base_drive)

        def data(
            out_dir: str, logs: list[str], select: str, reuse: str | None, common: str = common
        ) -> str:
            target = f"{out_dir}/dataset.json"
            cmd = (f"{PY} -m rgdagger.datasets build {common} --logs {' '.join(logs)} "
                   f"--select {select} --members {members} --parts {members} "
                   f"--out {out_dir} {quiet}"
                   + (f" --reuse {reuse}" if reuse else ""))  # fmt: skip
            deps = (*logs, stamps["data"]) + ((f"{reuse}/dataset.json",) if reuse else ())
            targets.append(Target(target, deps, cmd, folder=str(Path(out_dir).parent)))
            return target

        def novice(
            out: str, data_json: str, kind: str, init: str | None, common: str = common
        ) -> str:
            flags = {"single": "--members 1", "ensemble": f"--members {members}",
                     "safe": "--members 1 --safety-head"}[kind]  # fmt: skip
            warm = f" --warm-start {init}" if init and cfg.train.warm_start else ""
            deps = (data_json, stamps["train"]) + ((init,) if init and warm else ())
            targets.append(Target(
                out, deps,
                f"{PY} -m rgdagger.train {common} --data $(dir $<) --out $@ {flags}{warm}",
            ))  # fmt: skip
            return out

        base_data = data(f"{base}/data", [base_drive], "bc", None)
        base_novice = {
            v: novice(f"{base}/novice_{v}.safetensors", base_data, v, None)
            for v in sorted({ALGORITHMS[a].variant for a in exp.algorithms})
        }
        # the ensemble chains first: they are the critical path (each iteration trains ten
        # members and needs the previous model), so `make -j2` should start them early
        for algo in sorted(exp.algorithms, key=lambda a: ALGORITHMS[a].variant != "ensemble"):
            v = ALGORITHMS[algo].variant
            prev_novice, prev_data = base_novice[v], f"{base}/data"
            logs = [base_drive]
            for i in range(exp.iterations + 1):
                d = f"{r}/{algo}/iter_{i:02d}"
                if i == 0:
                    current = base_novice[v]
                else:
                    drive = f"{d}/drive.mcap"
                    targets.append(Target(
                        drive, (prev_novice, stamps["drive"]),
                        f"{PY} -m rgdagger.collect {common} --algo {algo} --iteration {i} "
                        f"--novice {prev_novice} --out $@ {quiet}",
                    ))  # fmt: skip
                    aliases["drives"].append(drive)
                    logs = [*logs, drive]
                    data_json = data(f"{d}/data", logs, algo, prev_data)
                    current = novice(f"{d}/novice.safetensors", data_json, v, prev_novice)
                    prev_data = f"{d}/data"
                test = f"{d}/test.mcap"
                targets.append(Target(
                    test, (current, stamps["drive"]),
                    f"{PY} -m rgdagger.evaluate drive {common} --algo {algo} --iteration {i} "
                    f"--novice {current} --out $@ {quiet}",
                ))  # fmt: skip
                aliases.setdefault(f"iter-{algo}-{i}", []).append(test)
                aliases["experiment"].append(test)
                prev_novice = current
    report = f"{root}/report/report.md"
    all_logs = tuple(aliases["drives"] + aliases["experiment"])
    targets.append(Target(
        report, all_logs,
        f"{PY} -m rgdagger.evaluate report --config {conf} --out $(dir $@) $^",
    ))  # fmt: skip
    aliases["report"] = [report]
    replays = []
    for algo in exp.algorithms:
        seed = cfg.seeds[0]
        logs = [f"{root}/seed_{seed}/{BASE}/drive.mcap"] + [
            f"{root}/seed_{seed}/{algo}/iter_{i:02d}/drive.mcap"
            for i in range(1, exp.iterations + 1)
        ]
        rrd = f"{root}/replay/{algo}_seed{seed}.rrd"
        targets.append(
            Target(
                rrd, tuple(logs), f"{PY} -m rgdagger.evaluate replay --session --quiet --rrd $@ $^"
            )
        )
        replays.append(rrd)
    aliases["replay"] = replays
    return Plan(root, tuple(targets), {k: tuple(v) for k, v in aliases.items()})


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
    if args.config is None:
        raise ConfigError("--config FILE is required (e.g. configs/quick.toml)")
    cfg = load_config(args.config, args.overrides)
    p = plan(cfg, args.config)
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
