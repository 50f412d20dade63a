"""The experiment through the real Makefile rules on a tiny config (the slowest test, ~1 min)."""

from __future__ import annotations

import csv
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rgdagger.algorithms import ALGORITHMS
from rgdagger.config import load_config
from rgdagger.datasets.log import LogReader
from rgdagger.experiment import plan, section_fingerprints

ROOT = Path(__file__).resolve().parents[1]
TINY = """
seed = 3
[tracks]
base_seconds = 40.0
train_tracks = 1
train_seconds = 6.0
test_seconds = 6.0
[train]
epochs = 2
threads = 1
[experiment]
algorithms = ["bc", "rg"]
iterations = 2
ensemble_members = 2
"""

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def make(cfg: Path, runs: Path, *targets: str, dry: bool = False) -> subprocess.CompletedProcess:
    cmd = ["make", "--no-print-directory", "-f", "experiment.mk", f"CONFIG={cfg}",
           f"RUNS={runs}", f"PY={sys.executable}", *(["-n"] if dry else []), *targets]  # fmt: skip
    env = {**os.environ, "RERUN_ANALYTICS": "off"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


def commands(output: str) -> list[str]:
    """The stage commands make ran (or would run)."""
    return [line for line in output.splitlines() if " -m rgdagger." in line]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    cfg = root / "tiny.toml"
    cfg.write_text(TINY)
    runs = root / "runs"
    make(cfg, runs, "experiment", "report")
    return cfg, runs, runs / "tiny"


def test_every_planned_file_exists(run):
    cfg_path, runs, _ = run
    cfg = load_config(cfg_path, [f"experiment.runs_dir={runs}"])
    p = plan(cfg, str(cfg_path))
    missing = [n.output for n in p.nodes if n.kind != "replay" and not Path(n.output).exists()]
    assert not missing
    assert not list(Path(p.run_dir).rglob("*.partial*"))
    assert not list(Path(p.run_dir).rglob(".*.tmp"))  # atomic_write's temporaries
    assert ALGORITHMS["ensemble"].variant == "ensemble" and ALGORITHMS["safe"].variant == "safe"


def test_report_numbers_agree_with_the_logs(run):
    _, _, exp = run
    rows = list(
        csv.DictReader((exp / "report/tables/table_4_2_expert_time_per_iteration.csv").open())
    )
    by_iter = {int(r["iteration"]): r for r in rows}
    for i in (1, 2):
        steps = LogReader(exp / f"seed_3/rg/iter_{i:02d}/drive.mcap").steps_frame()
        t_full = float((steps["controller"] == "expert").sum() * 0.2)
        assert float(by_iter[i]["rg_t_full"]) == pytest.approx(t_full)
        assert float(by_iter[i]["bc_t_full"]) == pytest.approx(6.0)
    falls = list(csv.DictReader((exp / "report/tables/falls_per_model.csv").open()))
    test = LogReader(exp / "seed_3/bc/iter_02/test.mcap").steps_frame()
    row = next(r for r in falls if int(r["iteration"]) == 2)
    assert float(row["bc"]) == pytest.approx(float(test["fall"].sum()))


def test_second_make_does_nothing(run):
    cfg, runs, _ = run
    out = make(cfg, runs, "experiment", "report")
    assert commands(out.stdout) == []


def test_removing_a_checkpoint_rebuilds_exactly_what_depends_on_it(run):
    cfg, runs, exp = run
    ckpt = exp / "seed_3/rg/iter_01/novice.safetensors"
    ckpt.unlink()
    planned = commands(make(cfg, runs, "experiment", "report", dry=True).stdout)
    outs = sorted(re.search(r"--out (\S+)", c).group(1).rstrip("/") for c in planned)
    expected = sorted([
        str(ckpt),
        f"{exp}/seed_3/rg/iter_01/test.mcap",
        f"{exp}/seed_3/rg/iter_02/drive.mcap",
        f"{exp}/seed_3/rg/iter_02/data",
        f"{exp}/seed_3/rg/iter_02/novice.safetensors",
        f"{exp}/seed_3/rg/iter_02/test.mcap",
        f"{exp}/report",
    ])  # fmt: skip
    assert outs == expected
    before = (exp / "seed_3/bc/iter_02/test.mcap").stat().st_mtime_ns
    time.sleep(0.01)
    ran = commands(make(cfg, runs, "experiment", "report").stdout)
    assert len(ran) == len(expected) and ckpt.exists()
    assert (exp / "seed_3/bc/iter_02/test.mcap").stat().st_mtime_ns == before


def test_a_changed_training_setting_retrains_but_does_not_redrive_the_base(run):
    cfg, runs, exp = run
    text = cfg.read_text()
    cfg.write_text(text.replace("epochs = 2", "epochs = 1"))
    try:
        planned = commands(make(cfg, runs, "experiment", dry=True).stdout)
        # the makefile is regenerated first (a dry run still remakes included makefiles)
        planned = commands(make(cfg, runs, "experiment", dry=True).stdout)
        outs = {re.search(r"--out (\S+)", c).group(1) for c in planned}
        assert f"{exp}/seed_3/base/drive.mcap" not in outs
        assert f"{exp}/seed_3/base/novice_single.safetensors" in outs
    finally:
        cfg.write_text(text)
        make(cfg, runs, "experiment", dry=True)


def test_section_fingerprints_follow_what_each_target_reads():
    base = section_fingerprints(load_config())
    for override, changed in (
        ("experiment.ensemble_members=5", {"data", "train"}),
        ("train.epochs=3", {"train"}),
        ("sim.speed_kmh=25", {"drive"}),
        ("select.falls=exclude", {"data"}),
        ("experiment.iterations=3", set()),
    ):
        other = section_fingerprints(load_config(overrides=[override]))
        assert {k for k in base if base[k] != other[k]} == changed, override


def test_each_algorithm_trains_the_novice_variant_of_its_spec():
    cfg = load_config(overrides=[f"experiment.algorithms={list(ALGORITHMS)}",
                                 "experiment.iterations=1"])  # fmt: skip
    p = plan(cfg, "configs/x.toml")
    members = {
        "single": "--members 1",
        "ensemble": "--members 10",
        "safe": "--members 1 --safety-head",
    }
    nodes = {n.output: n for n in p.nodes}
    seed = f"{p.run_dir}/seed_0"
    for name, algo in ALGORITHMS.items():
        base = f"{seed}/base/novice_{algo.variant}.safetensors"
        assert base in nodes[f"{seed}/{name}/iter_00/test.mcap"].inputs, name
        command = " ".join(nodes[f"{seed}/{name}/iter_01/novice.safetensors"].args)
        assert command.endswith(members[algo.variant]) or f"{members[algo.variant]} " in command
        assert ("--safety-head" in command) == (algo.variant == "safe"), name
