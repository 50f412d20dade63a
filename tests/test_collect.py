"""Per-iteration collection: a whole run on tiny tracks, its log, and its failure paths."""

from __future__ import annotations

import numpy as np
import pytest

from rgdagger.collect.__main__ import main as collect_cli
from rgdagger.collect.session import (
    DriveJob,
    held_out_tracks,
    iteration_tracks,
    rule_rng,
    run_drive,
)
from rgdagger.config import load_config
from rgdagger.datasets.log import LogReader
from rgdagger.errors import ConfigError
from rgdagger.threads import process_threads

TINY = ["tracks.train_tracks=2", "tracks.train_seconds=6", "tracks.base_seconds=8",
        "tracks.test_seconds=6"]  # fmt: skip


@pytest.fixture(scope="module")
def tiny_cfg():
    return load_config(overrides=TINY)


@pytest.fixture(scope="module")
def ensemble_ckpt(tmp_path_factory):
    from rgdagger.train.novice import init_novice

    out = tmp_path_factory.mktemp("ckpt") / "ens.safetensors"
    return init_novice(members=3, seed=1, out=out)


@pytest.fixture(scope="module")
def single_ckpt(tmp_path_factory):
    from rgdagger.train.novice import init_novice

    out = tmp_path_factory.mktemp("ckpt") / "one.safetensors"
    return init_novice(members=1, seed=2, out=out)


def test_iteration_tracks_follow_the_thesis(tiny_cfg):
    (base,) = iteration_tracks(tiny_cfg, 0)
    assert base[0].kind == "base" and base[1] == 8.0
    one, three = iteration_tracks(tiny_cfg, 1), iteration_tracks(tiny_cfg, 3)
    assert [t.track_id for t, _ in one] == [t.track_id for t, _ in three]  # same ten each time
    assert all(t.kind == "train" and s == 6.0 for t, s in one)
    fresh = load_config(overrides=[*TINY, "tracks.fresh_each_iteration=true"])
    ids1 = {t.track_id for t, _ in iteration_tracks(fresh, 1)}
    ids2 = {t.track_id for t, _ in iteration_tracks(fresh, 2)}
    assert not ids1 & ids2
    (test,) = held_out_tracks(tiny_cfg)
    assert test[0].kind == "test" and test[0].track_id not in ids1


def test_collection_writes_a_valid_log_whose_counts_match(tmp_path, tiny_cfg, ensemble_ckpt):
    out = tmp_path / "ens.mcap"
    summary = run_drive(tiny_cfg, DriveJob("ensemble", 1, "train", ensemble_ckpt), out,
                        progress=False)  # fmt: skip
    assert out.exists() and not out.with_name(out.name + ".partial").exists()
    reader = LogReader(out)
    steps = reader.steps_frame()
    assert steps.height == summary.steps == 2 * 30
    meta = reader.metadata
    assert (meta.algorithm, meta.iteration, meta.seed) == ("ensemble", 1, 0)
    assert meta.threads == str(process_threads())  # the thread rule's answer, recorded
    assert reader.novice_checkpoint() is not None
    dt = tiny_cfg.sim.dt
    # t_full / t_limited from the log equal the rule's own counts
    assert (steps["controller"] == "expert").sum() * dt == pytest.approx(summary.t_full)
    assert steps["expert_queried"].sum() * dt == pytest.approx(summary.t_limited)
    # ensemble: expert queried every step, variance logged, applied = who controls
    assert steps["expert_queried"].all() and steps["novice_var"].null_count() == 0
    expert = steps.filter(steps["controller"] == "expert")
    assert (expert["applied_steer"] == expert["expert_steer"]).all()
    novice = steps.filter(steps["controller"] == "novice")
    assert np.allclose(novice["applied_steer"], novice["novice_mean"].clip(-1, 1))
    assert int(steps["takeover"].sum() + steps["handback"].sum()) == summary.switches


def test_rg_queries_the_expert_only_when_it_drives(tmp_path, tiny_cfg, single_ckpt):
    out = tmp_path / "rg.mcap"
    run_drive(tiny_cfg, DriveJob("rg", 2, "train", single_ckpt), out, progress=False)
    steps = LogReader(out).steps_frame()
    queried = steps["expert_queried"].to_numpy()
    assert np.array_equal(queried, (steps["controller"] == "expert").to_numpy())
    assert steps.filter(~steps["expert_queried"])["expert_steer"].null_count() == int(
        (~steps["expert_queried"]).sum()
    )
    # the logged z is the rule's seeded stream, one draw per step
    z = rule_rng(0, "rg", 2).random(steps.height)
    assert np.allclose(steps["rule_z"].to_numpy(), z)


def test_same_seed_same_decisions(tmp_path, tiny_cfg, single_ckpt):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for out in (a, b):
        run_drive(tiny_cfg, DriveJob("vanilla", 1, "train", single_ckpt), out, progress=False)
    sa, sb = LogReader(a).steps_frame(), LogReader(b).steps_frame()
    assert sa.drop("wall_time").equals(sb.drop("wall_time"))


def test_base_iteration_is_the_expert_alone(tmp_path, tiny_cfg):
    out = tmp_path / "base.mcap"
    summary = run_drive(tiny_cfg, DriveJob("rg", 0), out, progress=False)
    reader = LogReader(out)
    assert reader.metadata.algorithm == "base" and reader.novice_checkpoint() is None
    steps = reader.steps_frame()
    assert (steps["controller"] == "expert").all() and steps["novice_mean"].null_count() == 40
    assert summary.falls == 0 and summary.t_full == pytest.approx(8.0)


def test_cli_end_to_end_and_errors(tmp_path, capsys, single_ckpt):
    out = tmp_path / "cli.mcap"
    args = [f"--set={s}" for s in TINY]
    rc = collect_cli(["--algo", "vanilla", "--iteration", "1", "--novice", str(single_ckpt),
                      "--out", str(out), "--no-progress", *args])  # fmt: skip
    assert rc == 0 and out.exists()
    assert "t_full" in capsys.readouterr().out
    cases = [
        (["--algo", "nope", "--iteration", "1"], "unknown decision rule 'nope'"),
        (["--algo", "rg", "--iteration", "1"], "needs the previous novice"),
        (["--algo", "rg", "--iteration", "1", "--novice", str(tmp_path / "missing.safetensors")],
         "not found"),
        (["--algo", "ensemble", "--iteration", "1", "--novice", str(single_ckpt)],
         "needs a variance"),
        (["--algo", "rg", "--iteration", "1", "--set", "sim.speed_kmh=-3"], "sim.speed_kmh"),
    ]  # fmt: skip
    for extra, message in cases:
        rc = collect_cli([*extra, "--out", str(tmp_path / "bad.mcap"), "--no-progress", *args])
        err = capsys.readouterr().err
        assert rc == 2, (extra, err)
        assert message in err and "Traceback" not in err
        assert not (tmp_path / "bad.mcap").exists()


def test_bad_job_errors(tiny_cfg, tmp_path):
    with pytest.raises(ConfigError, match="test drive needs a novice"):
        run_drive(tiny_cfg, DriveJob("rg", 1, "test"), tmp_path / "x.mcap", progress=False)
    with pytest.raises(ConfigError, match="iteration must be"):
        iteration_tracks(tiny_cfg, -1)


def test_out_folder_is_refused_before_driving(tmp_path, tiny_cfg):
    with pytest.raises(ConfigError, match="is a folder"):
        run_drive(tiny_cfg, DriveJob("rg", 0), tmp_path, progress=False)
    assert not list(tmp_path.iterdir())
