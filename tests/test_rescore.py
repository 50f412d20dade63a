"""Offline re-scoring and the evaluate commands (drive, report, rescore) on tiny real logs."""

from __future__ import annotations

import csv

import numpy as np
import polars as pl
import pytest

from rgdagger.collect.camera import Camera
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import DriveJob, rule_rng, run_drive
from rgdagger.config import load_config
from rgdagger.datasets.index import find_logs
from rgdagger.datasets.log import LogReader
from rgdagger.errors import DataError
from rgdagger.evaluate.__main__ import main as evaluate_cli
from rgdagger.evaluate.logs import rescore_logs, split_index
from rgdagger.evaluate.rescore import novice_error, rescore_rule
from rgdagger.train.novice import init_novice, load_novice

TINY = ["tracks.train_tracks=2", "tracks.train_seconds=8", "tracks.test_seconds=6"]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    cfg = load_config(overrides=TINY)
    ckpt = init_novice(members=1, seed=3, out=root / "n.safetensors")
    out = {}
    for algo in ("vanilla", "rg"):
        out[algo] = root / f"{algo}.mcap"
        run_drive(cfg, DriveJob(algo, 2, "train", ckpt), out[algo], progress=False)
    out["test"] = root / "test.mcap"
    run_drive(cfg, DriveJob("vanilla", 2, "test", ckpt), out["test"], progress=False)
    out["ckpt"] = ckpt
    return out


def test_novice_error_by_hand():
    err = novice_error(np.array([0.1, 0.5, -0.2]), np.array([0.0, np.nan, 0.2]))
    assert err["labelled"] == 2
    assert err["mse"] == pytest.approx((0.01 + 0.16) / 2)
    assert err["mae"] == pytest.approx((0.1 + 0.4) / 2)
    with pytest.raises(DataError, match="no step"):
        novice_error(np.zeros(2), np.full(2, np.nan))


def test_vanilla_rescored_with_its_own_seed_reproduces_the_log(logs):
    reader = LogReader(logs["vanilla"])
    steps, meta = reader.steps_frame(), reader.metadata
    rule = make_rule("vanilla", load_config().rules)
    res = rescore_rule(steps, rule, meta.iteration, rule_rng(meta.seed, "vanilla", 2), meta.dt)
    logged = (steps["controller"] == "expert").to_numpy()
    assert np.array_equal(res.controls, logged) and res.agreement == 1.0
    assert res.t_full == pytest.approx(logged.sum() * meta.dt)
    # another seed gives another sequence
    other = rescore_rule(steps, rule, meta.iteration, np.random.default_rng(99), meta.dt)
    assert other.agreement < 1.0
    # a larger beta0 hands the expert more time on the same states
    greedy = make_rule("vanilla", load_config(overrides=["rules.beta0=1.0", "rules.lam=1.0"]).rules)
    assert rescore_rule(
        steps, greedy, 2, np.random.default_rng(0), meta.dt
    ).t_full == pytest.approx(steps.height * meta.dt)


def test_rg_log_cannot_be_rescored_by_a_rule_that_needs_every_label(logs):
    with pytest.raises(DataError, match="no logged expert label"):
        rescore_logs([logs["rg"]], load_config(), rule="vanilla")
    # ... but RG itself only queries where it controls: re-scoring RG on a Vanilla log works
    table = rescore_logs([logs["vanilla"]], load_config(), rule="rg")
    assert table["t_limited"][0] == table["t_full"][0]


def test_rescore_command_writes_tables_and_scores_the_attached_novice(logs, tmp_path, capsys):
    rc = evaluate_cli(["rescore", str(logs["vanilla"]), str(logs["test"]), "--rule", "vanilla",
                       "--attached", "--out", str(tmp_path)])  # fmt: skip
    assert rc == 0
    rows = list(csv.DictReader((tmp_path / "rescore.csv").open()))
    assert [r["algorithm"] for r in rows] == ["vanilla", "vanilla"]
    assert float(rows[0]["agreement"]) == 1.0
    reader = LogReader(logs["test"])
    steps = reader.steps_frame()
    pred = (
        load_novice(logs["ckpt"]).predict_batch(np.stack([f for _, f in reader.iter_frames()])).mean
    )
    mse = float(np.mean((pred - steps["expert_steer"].to_numpy()) ** 2))
    assert float(rows[1]["attached_mse"]) == pytest.approx(mse, rel=1e-5)
    assert "| vanilla |" in capsys.readouterr().out


def test_rescore_without_a_rule_uses_each_logs_own_rule(logs, tmp_path, capsys):
    paths = [str(logs[k]) for k in ("vanilla", "rg", "test")]
    rc = evaluate_cli(["rescore", *paths, "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader((tmp_path / "rescore.csv").open()))
    # each log's own rule, as it was driven (a test drive: the novice alone), with the drive's
    # seed: the logged controller sequence exactly
    assert [r["rule"] for r in rows] == ["vanilla", "rg", "test"]
    assert [float(r["agreement"]) for r in rows] == [1.0, 1.0, 1.0]
    assert [r["t_full"] for r in rows] == [r["logged_t_full"] for r in rows]
    assert float(rows[2]["t_full"]) == 0.0


@pytest.mark.parametrize(
    ("rule", "lacks"),
    [
        ("ensemble", "the novice's variance (novice_var) at every step, which 80 of 80 steps "
                     "lack (it is logged by drives with an ensemble novice (Ensemble DAgger, "
                     "RG-DAgger + doubt))"),
        ("safe", "the novice's P(unsafe) (novice_p_unsafe) at every step, which 80 of 80 steps "
                 "lack (it is logged by drives with a safety-head novice (SafeDAgger))"),
    ],
)  # fmt: skip
def test_a_rule_whose_inputs_a_log_lacks_says_what_is_missing(logs, capsys, rule, lacks):
    # before: "rule 'ensemble' cannot be applied to this log: step 0: rule 'ensemble' needs
    # novice_var at every step, got np.float64(nan)"
    rc = evaluate_cli(["rescore", str(logs["vanilla"]), "--rule", rule])
    err = capsys.readouterr().err
    assert rc == 2
    assert err == (
        f"error: {logs['vanilla']}: rule {rule!r} cannot be re-scored on this log: it needs "
        f"{lacks}\n"
    )
    assert "nan" not in err


def test_report_command_on_real_logs(logs, tmp_path, capsys):
    rc = evaluate_cli(["report", str(logs["vanilla"]), str(logs["rg"]), str(logs["test"]),
                       "--out", str(tmp_path / "rep")])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    report = (tmp_path / "rep" / "report.md").read_text()
    assert "RG-DAgger" in report and "Vanilla DAgger" in report
    t41 = list(
        csv.DictReader((tmp_path / "rep" / "tables" / "table_4_1_total_expert_time.csv").open())
    )
    got = {r["mode"]: r for r in t41} if "mode" in t41[0] else None
    rg = LogReader(logs["rg"]).steps_frame()
    expected_rg_full = float((rg["controller"] == "expert").sum() * 0.2)
    assert got is not None
    assert float(got["t_full"]["rg"]) == pytest.approx(expected_rg_full)


def test_split_index_gives_the_base_drive_to_every_algorithm():
    frame = pl.DataFrame({
        "algorithm": ["base", "rg", "vanilla", "rg"], "kind": ["train", "train", "train", "test"],
        "iteration": [0, 1, 1, 1],
    })  # fmt: skip
    train, test = split_index(frame)
    assert sorted(train.filter(pl.col("iteration") == 0)["algorithm"].to_list()) == [
        "rg",
        "vanilla",
    ]
    assert test.height == 1


def test_drive_command_errors(tmp_path, capsys):
    rc = evaluate_cli(["drive", "--novice", str(tmp_path / "none.safetensors"), "--iteration", "1",
                       "--out", str(tmp_path / "t.mcap")])  # fmt: skip
    assert rc == 2 and "not found" in capsys.readouterr().err
    rc = evaluate_cli(["report", str(tmp_path), "--out", str(tmp_path / "r")])
    assert rc == 2 and "no" in capsys.readouterr().err.lower()


def test_bad_outputs_and_names_fail_before_work(logs, tmp_path, capsys):
    report_file = tmp_path / "report.md"
    report_file.write_text("not a folder")
    with pytest.raises(SystemExit) as exit_:  # argparse: the usage and the reason
        evaluate_cli(["report", str(logs["vanilla"]), "--out", str(report_file)])
    assert exit_.value.code == 2
    assert f"{report_file}: is a file, expected a report folder (DIR)" in capsys.readouterr().err
    rc = evaluate_cli(["drive", "--novice", str(logs["ckpt"]), "--algo", "rgg", "--iteration", "1",
                       "--out", str(tmp_path / "t.mcap")])  # fmt: skip
    assert rc == 2 and "unknown decision rule 'rgg'" in capsys.readouterr().err
    assert not (tmp_path / "t.mcap").exists()


def test_reports_leave_partial_drives_out(logs, tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "a.mcap").write_bytes(logs["vanilla"].read_bytes())
    (folder / "b.mcap.partial").write_bytes(logs["rg"].read_bytes()[:5000])
    assert [p.name for p in find_logs([folder])] == ["a.mcap", "b.mcap.partial"]
    assert [p.name for p in find_logs([folder], include_partial=False)] == ["a.mcap"]


def test_rescore_crops_large_frames(tmp_path):
    cfg = load_config(overrides=[*TINY, "camera.width=400", "camera.height=132"])
    ckpt = init_novice(members=1, seed=3, out=tmp_path / "n.safetensors")
    out = tmp_path / "big.mcap"
    run_drive(cfg, DriveJob("vanilla", 1, "test", ckpt), out, progress=False)
    table = rescore_logs([out], cfg, checkpoint=ckpt)
    reader = LogReader(out)
    cam = Camera(cfg.camera)
    frames = np.stack([cam.to_network_input(f) for _, f in reader.iter_frames()])
    pred = load_novice(ckpt).predict_batch(frames).mean
    labels = reader.steps_frame()["expert_steer"].to_numpy()
    assert table["checkpoint_mse"][0] == pytest.approx(float(np.mean((pred - labels) ** 2)))


def test_rescore_with_the_logged_rules_ignores_the_command_config(logs):
    """--rules logged: each log's own [rules] (a calibrated drive's thresholds), not the
    command's; with the drive's seed it reproduces the log."""
    other = load_config(overrides=["rules.beta0=1.0", "rules.lam=1.0"])
    mine = rescore_logs([logs["vanilla"]], other, rule="vanilla", rules="logged")
    assert mine["agreement"][0] == 1.0
    theirs = rescore_logs([logs["vanilla"]], other, rule="vanilla")
    assert theirs["agreement"][0] < 1.0 and theirs["t_full"][0] > mine["t_full"][0]
