"""Calibration to an expert-time budget: the pure searches by hand, the [rules] fragment's round
trip through --config and --set, the calibrate command on real logs, the logged thresholds
reproducing a calibrated drive offline, and the clear errors where the logs cannot answer."""

from __future__ import annotations

import csv
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rgdagger import configlib
from rgdagger.collect.rule_calibration import (
    MissingInputs,
    NothingToCalibrate,
    calibrate,
    rules_fragment,
    share_scaled,
    solve_scale,
    threshold_above,
    union_tail_thresholds,
)
from rgdagger.collect.rule_types import StepArrays
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import DriveJob, rule_rng, run_drive
from rgdagger.config import load_config
from rgdagger.config.collect import RulesConfig
from rgdagger.datasets.log import LogReader
from rgdagger.errors import ConfigError
from rgdagger.evaluate.__main__ import main as evaluate_cli
from rgdagger.evaluate.calibrate import calibrate_logs
from rgdagger.evaluate.rescore import logged_rules, rescore_rule
from rgdagger.train.novice import init_novice

NAN = math.nan
ROOT = Path(__file__).resolve().parents[1]


def steps(n: int, **columns) -> StepArrays:
    base = {k: [NAN] * n for k in ("lateral_offset", "heading_error", "signal_lane",
                                   "signal_orient", "novice_mean", "novice_var")}  # fmt: skip
    base.update({"lateral_offset": [0.0] * n, "heading_error": [0.0] * n})
    return StepArrays.from_columns({**base, **columns}, 2)


# --- the searches, by hand -------------------------------------------------------------------


def test_threshold_above_is_the_k_plus_first_largest():
    v = np.array([0.3, 0.1, 0.5, 0.2])
    assert threshold_above(v, 0) == 0.5 and np.count_nonzero(v > 0.5) == 0
    assert threshold_above(v, 1) == 0.3 and np.count_nonzero(v > 0.3) == 1
    assert threshold_above(v, 3) == 0.1
    assert threshold_above(v, 4) == -math.inf


def test_union_tail_thresholds_by_hand():
    d = np.array([0.9, 0.1, 0.5, 0.05, 0.3])
    v = np.array([0.01, 0.08, 0.02, 0.07, 0.001])
    # k = 1: tau = 0.5 (d > 0.5: step 0), chi = 0.07 (v > 0.07: step 1): two steps
    assert union_tail_thresholds(d, v, 2.0) == (0.5, 0.07, 2)
    # target 3: k = 1 gives 2, k = 2 (tau 0.3, chi 0.02) gives {0, 2} | {1, 3} = 4; a tie: k = 1
    assert union_tail_thresholds(d, v, 3.0) == (0.5, 0.07, 2)
    assert union_tail_thresholds(d, v, 3.6) == (0.3, 0.02, 4)
    assert union_tail_thresholds(d, v, 0.0)[2] == 0


def test_solve_scale_by_hand():
    m, w = np.array([0.1, 0.1, 0.4, 0.0]), np.ones(4)
    # nothing saturated: s·(0.1 + 0.1 + 0.4) = 0.25·4 -> s = 5/3 (< 1/0.4)
    s, share = solve_scale(m, w, 0.25)
    assert s == pytest.approx(5 / 3) and share == pytest.approx(0.25)
    assert share_scaled(m, w, s) == pytest.approx(0.25)
    # 0.4 saturated: 1 + s·0.2 = 2.4 -> s = 7
    assert solve_scale(m, w, 0.6) == (pytest.approx(7.0), pytest.approx(0.6))
    # beyond reach (the step with p = 0 never hands over): every live step saturated
    assert solve_scale(m, w, 0.9) == (pytest.approx(10.0), pytest.approx(0.75))
    # weights (rg_doubt's familiarity factor): s·(0.1·1 + 0.4·0.5) = 0.1·2 -> s = 2/3
    s, _ = solve_scale(np.array([0.1, 0.4]), np.array([1.0, 0.5]), 0.1)
    assert s == pytest.approx(2 / 3)


def test_calibrate_each_rule_on_synthetic_columns():
    cfg = RulesConfig()
    lanes = [0.1, 0.1, 0.4, 0.0]
    cols = {"signal_lane": lanes, "signal_orient": [0.0] * 4,
            "novice_mean": [0.0, 0.3, -0.2, 0.1], "novice_var": [0.01, 0.04, 0.0, 0.02],
            "novice_p_unsafe": [0.2, 0.9, 0.6, 0.1]}  # fmt: skip
    st = steps(4, **cols)
    labels = np.array([0.0, 0.0, 0.0, 0.0])
    rg = calibrate("rg", st, labels, 0.25, cfg, 2)
    assert rg.values == {"rg_scale": pytest.approx(5 / 3)} and rg.predicted == pytest.approx(0.25)
    # vanilla: beta_2 = 0.91^2 beta0 = 0.1
    van = calibrate("vanilla", st, labels, 0.1, cfg, 2)
    assert van.values["beta0"] == pytest.approx(0.1 / 0.91**2)
    assert van.predicted == pytest.approx(0.1)
    assert calibrate("vanilla", st, labels, 0.9, cfg, 2).values["beta0"] == 1.0  # capped
    # safe: k = round(0.5·4) = 2 -> the third largest P(unsafe), 0.2: steps 1 and 2 exceed it
    safe = calibrate("safe", st, labels, 0.5, cfg, 2)
    assert safe.values == {"safe_threshold": 0.2} and safe.predicted == 0.5
    # ensemble: d = [0, 0.09, 0.04, 0.01], v = [0.01, 0.04, 0, 0.02]; k = 1: tau = 0.04,
    # chi = 0.02 -> d > 0.04: step 1; v > 0.02: step 1 -> one step (target 1)
    ens = calibrate("ensemble", st, labels, 0.25, cfg, 2)
    assert ens.values == {"tau": pytest.approx(0.04), "chi": 0.02} and ens.predicted == 0.25
    # rg_doubt: f = min(1, v / 0.02) = [0.5, 1, 0, 1]; m·f = [0.05, 0.1, 0, 0]
    # s·0.15 = 0.1·4 -> s = 8/3 (< 1/0.1): the expected share is 0.1
    doubt = calibrate("rg_doubt", st, labels, 0.1, cfg, 2)
    assert doubt.values["rg_scale"] == pytest.approx(8 / 3)


def test_rules_without_a_threshold_say_so():
    st = steps(2, signal_lane=[0.1, 0.1], signal_orient=[0.0, 0.0])
    with pytest.raises(NothingToCalibrate, match="hg has no hyperparameter of its own"):
        calibrate("hg", st, np.zeros(2), 0.1, RulesConfig(), 1)
    with pytest.raises(NothingToCalibrate, match="the expert always drives"):
        calibrate("bc", st, np.zeros(2), 0.1, RulesConfig(), 1)
    with pytest.raises(ConfigError, match=r"--budget must be a share in \(0, 1\)"):
        calibrate("rg", st, np.zeros(2), 1.0, RulesConfig(), 1)


def test_missing_inputs_name_the_column():
    st = steps(3, signal_lane=[0.1] * 3, signal_orient=[0.0] * 3, novice_mean=[0.0] * 3)
    with pytest.raises(MissingInputs, match="lack novice_var at 3 of 3 steps"):
        calibrate("ensemble", st, np.zeros(3), 0.1, RulesConfig(), 1)
    with pytest.raises(MissingInputs, match="lack novice_p_unsafe at 3 of 3 steps"):
        calibrate("safe", st, np.zeros(3), 0.1, RulesConfig(), 1)
    st = steps(3, signal_lane=[0.1] * 3, signal_orient=[0.0] * 3, novice_mean=[0.0] * 3,
               novice_var=[0.01] * 3)  # fmt: skip
    with pytest.raises(MissingInputs, match="lack expert_steer at 1 of 3 steps"):
        calibrate("ensemble", st, np.array([0.0, NAN, 0.1]), 0.1, RulesConfig(), 1)


def test_the_fragment_round_trips_through_config_and_set(tmp_path):
    st = steps(4, signal_lane=[0.1, 0.2, 0.3, 0.7], signal_orient=[0.0] * 4,
               novice_mean=[0.1, 0.2, 0.0, -0.1], novice_var=[0.001, 0.003, 0.03, 0.5])  # fmt: skip
    labels = np.array([0.0, 0.3, -0.4, 0.2])
    cals = [calibrate(r, st, labels, 0.3, RulesConfig(), 1) for r in ("ensemble", "rg", "safe")
            if r != "safe"]  # fmt: skip
    text = rules_fragment(cals, "a comment\non two lines")
    frag = tmp_path / "calib.toml"
    frag.write_text(text)
    alone = load_config(frag)
    layered = load_config(["configs/quick.toml", frag])
    for cal in cals:
        for key, value in cal.values.items():
            assert getattr(alone.rules, key) == value  # exact: repr round-trips a float
            assert getattr(layered.rules, key) == value
            assert getattr(load_config(overrides=[f"rules.{key}={value!r}"]).rules, key) == value
    assert layered.tracks.base_seconds == 300.0  # the rest of quick.toml is kept
    with pytest.raises(ConfigError, match="rg_scale found twice"):
        rules_fragment([calibrate("rg", st, labels, 0.3, RulesConfig(), 1),
                        calibrate("rg_doubt", st, labels, 0.3, RulesConfig(), 1)])  # fmt: skip


# --- on real logs ----------------------------------------------------------------------------

TINY = ["tracks.train_tracks=2", "tracks.train_seconds=8", "tracks.test_seconds=6"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("calib")
    cfg = load_config(overrides=TINY)
    single = init_novice(members=1, seed=3, out=root / "single.safetensors")
    ens = init_novice(members=2, seed=4, out=root / "ens.safetensors")
    out = {"single": single, "ens": ens, "root": root}
    for name, algo, ckpt in (("vanilla", "vanilla", single), ("ensemble", "ensemble", ens)):
        out[name] = root / f"{name}.mcap"
        run_drive(cfg, DriveJob(algo, 2, "train", ckpt), out[name], progress=False)
    return out


def test_calibrate_command_writes_fragment_and_table(logs, tmp_path, capsys):
    frag = tmp_path / "calib.toml"
    rc = evaluate_cli(["calibrate", str(logs["ensemble"]), "--rule", "ensemble", "--rule", "rg",
                       "--budget", "0.2", "--out", str(frag)])  # fmt: skip
    assert rc == 0
    rows = {r["rule"]: r for r in csv.DictReader(frag.with_suffix(".csv").open())}
    assert set(rows) == {"ensemble", "rg"}
    assert abs(float(rows["ensemble"]["predicted"]) - 0.2) <= 1.0 / 80 + 1e-9  # 80 steps
    assert float(rows["rg"]["predicted"]) == pytest.approx(0.2)
    cfg = load_config(["configs/quick.toml", frag])
    # the predicted share is what re-scoring with the fragment gives on the same log
    reader = LogReader(logs["ensemble"])
    frame, meta = reader.steps_frame(), reader.metadata
    res = rescore_rule(frame, make_rule("ensemble", cfg.rules), 2, None, meta.dt)
    assert res.t_full / (frame.height * meta.dt) == pytest.approx(
        float(rows["ensemble"]["predicted"])
    )
    assert int(rows["ensemble"]["switches"]) == res.switches
    assert "| ensemble |" in capsys.readouterr().out
    assert frag.with_suffix(".md").read_text().startswith("# Calibration")


def test_calibrate_with_a_novice_scores_the_frames(logs, tmp_path):
    # a Vanilla log of a single network has no variance; the ensemble checkpoint supplies one
    with pytest.raises(MissingInputs, match="novice_var"):
        calibrate_logs([logs["vanilla"]], ["rg_doubt"], 0.1, load_config())
    run = calibrate_logs([logs["vanilla"]], ["rg_doubt"], 0.1, load_config(), novice=logs["ens"])
    assert run.calibrations[0].values["rg_scale"] > 0 and run.seconds["novice"] > 0


def test_calibrate_errors_are_one_line(logs, capsys):
    rc = evaluate_cli(["calibrate", str(logs["vanilla"]), "--rule", "safe", "--budget", "0.1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "error:" in err and "novice_p_unsafe" in err and "Traceback" not in err
    rc = evaluate_cli(["calibrate", str(logs["vanilla"]), "--rule", "hg", "--budget", "0.1"])
    assert rc == 2 and "no hyperparameter of its own" in capsys.readouterr().err


def test_a_calibrated_drive_is_reproduced_from_its_logged_thresholds(logs, tmp_path):
    """The drive reads the fragment; its log's metadata records the rules in force, and
    re-scoring with them and the drive's own seed gives the logged controller sequence."""
    frag = tmp_path / "calib.toml"
    assert evaluate_cli(["calibrate", str(logs["vanilla"]), "--rule", "rg", "--budget", "0.3",
                         "--out", str(frag)]) == 0  # fmt: skip
    cfg = load_config([frag], TINY)
    assert cfg.rules.rg_scale != 1.0
    out = tmp_path / "rg@30.mcap"
    run_drive(cfg, DriveJob("rg@30", 3, "train", logs["single"]), out, progress=False)
    reader = LogReader(out)
    frame, meta = reader.steps_frame(), reader.metadata
    assert meta.algorithm == "rg@30"
    rules = logged_rules(meta.config, where=str(out))
    assert rules.rg_scale == cfg.rules.rg_scale
    rng = rule_rng(meta.seed, meta.algorithm, meta.iteration)
    res = rescore_rule(frame, make_rule(meta.algorithm, rules), 3, rng, meta.dt)
    assert res.agreement == 1.0
    # the default thresholds would not have
    plain = rescore_rule(frame, make_rule("rg"), 3, rule_rng(meta.seed, meta.algorithm, 3), meta.dt)
    assert plain.agreement < 1.0
    with pytest.raises(ConfigError, match="no \\[rules\\]"):
        logged_rules({}, where="x.mcap")


def test_fragment_values_are_validated_as_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[rules]\nrg_scale = -1.0\n")
    with pytest.raises(ConfigError, match="rg_scale must be positive"):
        load_config(["configs/quick.toml", bad])
    assert configlib.config_paths(None) == []


# --- the plan and a tiny experiment with budgets ----------------------------------------------


def test_plan_runs_every_calibrated_algorithm_at_each_budget():
    from rgdagger.experiment import plan

    cfg = load_config(overrides=['experiment.algorithms=["bc", "rg", "hg", "ensemble"]',
                                 "experiment.iterations=2",
                                 "experiment.budgets=[0.05, 0.2]"])  # fmt: skip
    targets = {n.output: n for n in plan(cfg, "configs/x.toml").nodes}
    seed = "runs/x/seed_0"
    chains = {p.split("/")[3] for p in targets if p.startswith(f"{seed}/") and "/iter_" in p}
    assert chains == {"bc", "rg", "hg", "ensemble", "rg@5", "rg@20", "ensemble@5", "ensemble@20"}
    calib = targets[f"{seed}/ensemble@20/iter_02/calib.toml"]
    assert calib.inputs[0] == f"{seed}/ensemble@20/iter_01/drive.mcap"  # the previous drive
    assert f"{seed}/ensemble@20/iter_01/novice.safetensors" in calib.inputs  # scored by pi_1
    assert "--rule ensemble --budget 0.2 --iteration 2 --novice" in " ".join(calib.args)
    first = targets[f"{seed}/rg@5/iter_01/calib.toml"]
    assert first.inputs[0] == f"{seed}/base/drive.mcap" and "--novice" not in first.args
    assert first.kind == "calib"
    drive = targets[f"{seed}/rg@5/iter_01/drive.mcap"]
    assert f"{seed}/rg@5/iter_01/calib.toml" in drive.inputs
    words = " ".join(drive.args)
    assert "--algo rg@5 " in words and "--set rules.target_rate=0.05" in words
    assert words.index("--config configs/x.toml") < words.index("--config runs/x/seed_0/rg@5")
    data = targets[f"{seed}/rg@5/iter_01/data/dataset.json"]
    assert "--select rg " in " ".join(data.args)  # the variant's labels are its algorithm's
    assert not any(p.endswith("calib.toml") for p in targets if "/rg/" in p or "/bc/" in p)
    # rules.target_rate alone calibrates the calibrated algorithms' own chains
    rate = load_config(overrides=['experiment.algorithms=["bc", "rg"]', "rules.target_rate=0.1",
                                  "experiment.iterations=1"])  # fmt: skip
    paths = {n.output for n in plan(rate, "configs/x.toml").nodes}
    assert f"{seed}/rg/iter_01/calib.toml" in paths and f"{seed}/bc/iter_01/calib.toml" not in paths
    with pytest.raises(ConfigError, match="not a share"):
        load_config(overrides=["experiment.budgets=[1.5]"])


TINY_EXPERIMENT = """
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
budgets = [0.2]
"""


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_tiny_experiment_with_budgets_writes_the_tradeoff(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_EXPERIMENT)
    runs = tmp_path / "runs"
    cmd = ["make", "--no-print-directory", "-f", "experiment.mk", f"CONFIG={cfg}",
           f"RUNS={runs}", f"PY={sys.executable}", "experiment", "report"]  # fmt: skip
    env = {**os.environ, "RERUN_ANALYTICS": "off", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    exp = runs / "tiny"
    report = exp / "report"
    assert (report / "plots/tradeoff_falls_vs_expert_time.png").stat().st_size > 10_000
    text = (report / "report.md").read_text()
    assert "## Equal expert-time budgets" in text and "RG-DAgger @20%" in text
    assert "Table 4.1" in text  # the thesis's tables keep their place
    rows = list(csv.DictReader((report / "tables/budget_achieved.csv").open()))
    assert [(r["algorithm"], int(r["iteration"])) for r in rows] == [("rg@20", 1), ("rg@20", 2)]
    for r in rows:
        i = int(r["iteration"])
        drive = exp / f"seed_3/rg@20/iter_{i:02d}/drive.mcap"
        reader = LogReader(drive)
        frame, meta = reader.steps_frame(), reader.metadata
        share = float((frame["controller"] == "expert").mean())
        assert float(r["realised_mean"]) == pytest.approx(share)
        assert float(r["target_mean"]) == 0.2
        # the drive ran with its calib.toml's thresholds, recorded in its metadata
        frag = load_config([exp / f"seed_3/rg@20/iter_{i:02d}/calib.toml"])
        assert meta.config["rules"]["rg_scale"] == frag.rules.rg_scale
        assert meta.config["rules"]["target_rate"] == 0.2
        res = rescore_rule(frame, make_rule(meta.algorithm, logged_rules(meta.config)), i,
                           rule_rng(meta.seed, meta.algorithm, i), meta.dt)  # fmt: skip
        assert res.agreement == 1.0
    trade = list(csv.DictReader((report / "tables/tradeoff_falls_vs_expert_time.csv").open()))
    by = {(r["algorithm"], int(r["iteration"])): r for r in trade}
    assert set(by) == {(a, i) for a in ("bc", "rg", "rg@20") for i in (0, 1, 2)}
    assert float(by[("bc", 2)]["expert_s_mean"]) == pytest.approx(12.0)  # 2 drives of 6 s
    assert float(by[("rg@20", 0)]["expert_s_mean"]) == 0.0
