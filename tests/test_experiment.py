"""The experiment through the real Makefile rules on a tiny config (the slowest test, ~1 min)."""

from __future__ import annotations

import csv
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest

from rgdagger.algorithms import ALGORITHMS
from rgdagger.config import load_config
from rgdagger.datasets.log import LogReader
from rgdagger.experiment import plan, section_fingerprints

ROOT = Path(__file__).resolve().parents[1]
TINY = (ROOT / "configs/tiny.toml").read_text()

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


# --- the same plan on Ray ---------------------------------------------------------------------
def _private_network_ok() -> str | None:
    """Why Ray cannot run here, or None. Ray binds the machine's own address, so its tests run
    in a private network namespace (root, `unshare --net`), where it uses 127.0.0.1."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return "needs ray (the `cluster` extra)"
    if os.geteuid() != 0 or shutil.which("unshare") is None or shutil.which("ip") is None:
        return "needs root, unshare and ip for a private network namespace"
    probe = subprocess.run(["unshare", "--net", "true"], capture_output=True)
    return None if probe.returncode == 0 else "unshare --net is not permitted here"


NO_RAY = _private_network_ok()
needs_ray = pytest.mark.skipif(NO_RAY is not None, reason=NO_RAY or "")


def in_private_network(*argv: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """Run ``argv`` (from the repository root) inside a new network namespace with loopback."""
    script = "ip link set lo up && exec " + " ".join(shlex.quote(a) for a in argv)
    env = {**os.environ, "RERUN_ANALYTICS": "off", "RAY_USAGE_STATS_ENABLED": "0"}
    return subprocess.run(["unshare", "--net", "sh", "-c", script], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip


def ray_run(cfg: Path, runs: Path, *goals: str) -> subprocess.CompletedProcess:
    return in_private_network(
        sys.executable, "-m", "rgdagger.experiment", "run", "--config", str(cfg),
        "--set", f"experiment.runs_dir={runs}", "--executor", "ray", "-j2", "--no-progress",
        *goals,
    )  # fmt: skip


def steps_without_wall_time(log: Path) -> list[dict]:
    rows = LogReader(log).steps_frame().drop("wall_time").to_dicts()
    assert rows, log
    return rows


def assert_same_outputs(a: Path, b: Path, relative: list[str]) -> None:
    """Identical step records (but the wall clock) and frames in every log, identical
    training frames and manifests (but the source logs' names and hashes, which hold the wall
    clock), identical weights, identical report tables."""
    for rel in relative:
        x, y = a / rel, b / rel
        if rel.endswith(".mcap"):
            assert steps_without_wall_time(x) == steps_without_wall_time(y), rel
            rx, ry = LogReader(x), LogReader(y)
            assert all(rx.frame_bytes(s) == ry.frame_bytes(s) for s in rx.frame_steps()), rel
        elif rel.endswith("dataset.json"):
            assert (x.parent / "frames.npy").read_bytes() == (y.parent / "frames.npy").read_bytes()
            drop = ["source_file", "source_sha256"]
            mx, my = (pl.read_parquet(p.parent / "manifest.parquet").drop(drop) for p in (x, y))
            assert mx.equals(my), rel
        elif rel.endswith(".safetensors") or rel.startswith("report/"):
            assert x.read_bytes() == y.read_bytes(), rel


def planned(exp: Path, kinds: tuple[str, ...] = ()) -> list[str]:
    """Every file a tiny run makes (relative to its run folder) but the replays."""
    cfg = load_config(exp.parent.parent / "tiny.toml", [f"experiment.runs_dir={exp.parent}"])
    p = plan(cfg, str(exp.parent.parent / "tiny.toml"))
    return [str(Path(n.output).relative_to(exp)) for n in p.nodes if n.kind != "replay"]


@pytest.fixture(scope="module")
def ray_exp(run):
    cfg, runs, _ = run
    ray_runs = runs.parent / "ray_runs"
    proc = ray_run(cfg, ray_runs)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "22 of 22 tasks to run" in proc.stderr
    return ray_runs / "tiny"


@needs_ray
def test_ray_and_make_give_the_same_outputs(run, ray_exp):
    _, _, exp = run
    files = planned(exp)
    files += [
        f"report/tables/{p.name}"
        for p in (exp / "report/tables").iterdir()
        if not p.name.startswith("sources.")
    ]  # fmt: skip (sources name the run folder)
    assert len(files) > 30
    assert_same_outputs(exp, ray_exp, files)
    assert not list(ray_exp.rglob("*.partial*")) and not list(ray_exp.rglob(".*.tmp"))
    timings = list(csv.DictReader((ray_exp / "timings.csv").open()))
    assert len(timings) == 22 and {r["kind"] for r in timings} == {
        "drive", "test", "data", "train", "report"
    }  # fmt: skip


@needs_ray
def test_a_second_ray_run_submits_nothing(run, ray_exp):
    cfg, _, _ = run
    before = {p: p.stat().st_mtime_ns for p in ray_exp.rglob("*.mcap")}
    proc = ray_run(cfg, ray_exp.parent)
    assert proc.returncode == 0 and "0 of 22 tasks to run" in proc.stderr, proc.stderr
    assert {p: p.stat().st_mtime_ns for p in ray_exp.rglob("*.mcap")} == before


@needs_ray
def test_a_failing_task_stops_the_ray_run_with_its_message(run, ray_exp):
    cfg, _, _ = run
    log = ray_exp / "seed_3/rg/iter_02/drive.mcap"
    good = log.read_bytes()
    try:
        log.write_bytes(b"not a log at all" * 64)  # newer than D_2: the build re-runs, fails
        proc = ray_run(cfg, ray_exp.parent)
        assert proc.returncode == 2, proc.stderr
        err = proc.stderr
        assert "4 of 22 tasks to run" in err  # D_2, pi_2, its test drive, the report
        assert f"task failed: {ray_exp}/seed_3/rg/iter_02/data/dataset.json: exit status 2" in err
        assert "drive.mcap" in err and "0 of 4 tasks finished" in err
        assert "Traceback" not in err
    finally:
        log.write_bytes(good)


@needs_ray
def test_a_killed_worker_and_a_removed_node_are_survived(run, tmp_path):
    cfg, _, exp = run
    (tmp_path / "tiny.toml").write_text(cfg.read_text())
    proc = in_private_network(sys.executable, "tests/ray_faults.py", str(tmp_path / "tiny.toml"),
                              str(tmp_path / "runs"), "iter-rg-1")  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    events = json.loads(proc.stdout.splitlines()[-1])
    assert events["killed_worker"] and events["removed_node"]  # both faults happened mid-task
    assert sorted(events["tasks"]) == sorted(events["planned"]) and len(events["planned"]) == 7
    got = tmp_path / "runs/tiny"
    files = [f for f in planned(exp) if f.startswith(("seed_3/base/", "seed_3/rg/iter_01/"))]
    assert len(files) == 7
    assert_same_outputs(exp, got, files)
    assert not list(got.rglob("*.partial*")) and not list(got.rglob(".*.tmp"))
