"""Training: split by blocks, bootstrap rows, overfitting, determinism, paths, augmentation,
warm start, CLI."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from rgdagger.config.train import TrainConfig
from rgdagger.errors import CheckpointError, DataError
from rgdagger.train import trainer
from rgdagger.train.__main__ import main as train_cli
from rgdagger.train.checkpoint import Checkpoint, card_path, load_checkpoint
from rgdagger.train.data import TrainingSet, member_rows, split_by_blocks
from rgdagger.train.ensemble import stack_states
from rgdagger.train.model import PilotNet
from rgdagger.train.novice import load_novice
from rgdagger.train.synthetic import make_synthetic_set, write_training_set
from rgdagger.train.trainer import (
    BatchReader,
    augment_batch,
    choose_member_path,
    fit,
    init_net,
    train_novice,
)

FAST = TrainConfig(epochs=2, batch_size=8, val_fraction=0.25, threads=1, progress=False)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> TrainingSet:
    return TrainingSet.open(
        make_synthetic_set(tmp_path_factory.mktemp("set") / "d", n=48, tracks=4)
    )


# --- pure pieces -----------------------------------------------------------------------------


def test_split_holds_out_blocks_of_every_iteration():
    # iteration 0: one 1000-step base track; iterations 1 and 2: the same two tracks, 20 steps
    ids = np.array(["base"] * 1000 + ["a"] * 20 + ["b"] * 20 + ["a"] * 20 + ["b"] * 20)
    steps = np.concatenate([np.arange(1000), np.arange(20), np.arange(20, 40)] * 1
                           + [np.arange(20), np.arange(20, 40)])  # fmt: skip
    iters = np.array([0] * 1000 + [1] * 40 + [2] * 40)
    split = split_by_blocks(ids, steps, iters, val_fraction=0.25, seed=0, block_steps=10)
    assert split.by == "block"
    val_iters = iters[split.val]
    # every iteration loses at most its own quarter, and keeps at least three quarters
    for it, n in ((0, 1000), (1, 40), (2, 40)):
        held = int((val_iters == it).sum())
        assert 0 < held <= n // 4, (it, held)
    # blocks are whole: a held-out block of 10 steps is entirely held out
    for key in split.val_groups:
        it, rest = key.split("/")
        track, block = rest.split("#")
        rows = (iters == int(it)) & (ids == track) & (steps // 10 == int(block))
        assert set(np.flatnonzero(rows)) <= set(split.val.tolist())
    assert sorted(np.concatenate([split.train, split.val]).tolist()) == list(range(len(ids)))
    again = split_by_blocks(ids, steps, iters, 0.25, seed=0, block_steps=10)  # seeded
    assert np.array_equal(again.val, split.val)
    assert len(split_by_blocks(ids, steps, iters, 0.0, seed=0).val) == 0


def test_split_of_one_track_is_contiguous_blocks():
    ids = np.array(["base"] * 1000)
    split = split_by_blocks(ids, np.arange(1000), np.zeros(1000), 0.15, seed=1, block_steps=100)
    assert split.by == "block" and len(split.val) == 100  # one block of 100 fits 150
    val_steps = np.sort(split.val)
    assert val_steps[-1] - val_steps[0] == 99  # contiguous


def test_member_rows_follow_bootstrap_with_replacement():
    train = np.array([0, 1, 2, 3, 4, 5])
    parts = np.array([0, 0, 1, 1, 2, 9, 9])  # row 6 (part 9) is validation: not in train
    rows = member_rows(train, parts, [[0, 1, 1], [2, 9]], members=2)
    assert rows[0].tolist() == [0, 1, 2, 2, 3, 3]
    assert rows[1].tolist() == [4, 5]
    assert member_rows(train, parts, [], members=1)[0].tolist() == train.tolist()
    with pytest.raises(DataError, match="bootstrap parts for 2 members, 3 were asked"):
        member_rows(train, parts, [[0], [1]], members=3)


def test_member_path_choice():
    cpu, gpu = torch.device("cpu"), torch.device("cuda")
    ens = dataclasses.replace(FAST, members=10)
    assert choose_member_path(ens, cpu) == "sequential"
    assert choose_member_path(ens, gpu) == "batched"
    assert choose_member_path(dataclasses.replace(ens, member_path="batched"), cpu) == "batched"
    assert choose_member_path(FAST, gpu) == "sequential"  # one network: nothing to batch


def test_augment_flips_with_negated_steering():
    x = torch.zeros((6, 66, 200, 3), dtype=torch.uint8)
    x[:, :, :10] = 200  # bright on the left
    y = torch.linspace(-0.5, 0.5, 6)
    ax, ay = augment_batch(x, y, torch.Generator().manual_seed(0))
    assert ax.dtype == torch.uint8 and ax.shape == x.shape
    flipped = ay == -y
    assert torch.all(flipped | (ay == y)) and flipped.any() and (~flipped).any()
    left, right = ax[:, :, :30].float().mean((1, 2, 3)), ax[:, :, 170:].float().mean((1, 2, 3))
    assert torch.all((right > left) == flipped)
    again = augment_batch(x, y, torch.Generator().manual_seed(0))
    assert torch.equal(again[0], ax)


def test_training_set_errors(tmp_path):
    with pytest.raises(DataError, match="not found"):
        TrainingSet.open(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    with pytest.raises(DataError, match=r"frames\.npy missing"):
        TrainingSet.open(tmp_path / "half")
    empty = write_training_set(
        tmp_path / "empty",
        np.zeros((0, 66, 200, 3), np.uint8),
        np.zeros(0),
        [],
        np.zeros(0),
        np.zeros(0),
        [],
    )
    with pytest.raises(DataError, match="empty"):
        TrainingSet.open(empty)


# --- training --------------------------------------------------------------------------------


def test_tiny_set_overfits(tmp_path):
    data = TrainingSet.open(make_synthetic_set(tmp_path / "d", n=32, tracks=1, members=1))
    assert float(np.var(data.labels)) > 0.2
    cfg = TrainConfig(epochs=40, batch_size=8, lr=3e-3, val_fraction=0.0, threads=1, progress=False)
    result = train_novice(data, cfg, seed=0)
    assert result.metrics["ensemble_train_mse"] < 0.05  # label variance > 0.2
    hist = result.metrics["members"][0]
    assert hist["train_loss"][-1] < hist["train_loss"][0] and len(hist["train_loss"]) == 40


def test_same_seed_same_weights_and_members_differ(tiny):
    cfg = dataclasses.replace(FAST, members=2)
    a = train_novice(tiny, cfg, seed=3).checkpoint
    b = train_novice(tiny, cfg, seed=3).checkpoint
    c = train_novice(tiny, cfg, seed=4).checkpoint
    for name in a.steer:
        assert torch.equal(a.steer[name], b.steer[name])
    assert any(not torch.equal(a.steer[n], c.steer[n]) for n in a.steer)
    assert not torch.equal(a.steer["fc1.weight"][0], a.steer["fc1.weight"][1])
    split = split_by_blocks(
        tiny.track_ids, tiny.steps, tiny.row_iterations, cfg.val_fraction, 3, cfg.val_block_steps
    )
    rows = member_rows(split.train, tiny.parts, tiny.bootstrap_members, 2)
    assert not np.array_equal(rows[0], rows[1])  # bootstrap: each member its own rows
    metrics = a.card["metrics"]
    assert metrics["member_path"] == "sequential" and len(metrics["members"]) == 2
    assert metrics["split"]["by"] == "block" and metrics["split"]["val"] > 0
    assert not set(split.val.tolist()) & set(split.train.tolist())


@pytest.mark.parametrize("augment", [False, True])
def test_batched_path_equals_sequential_without_dropout(tiny, augment):
    """Stacked Adam on a summed loss = each member on its own (dropout off to compare), with
    augmentation too: each member augments its batches with its own generator."""
    cfg = dataclasses.replace(FAST, epochs=1, channels_last=False, augment=augment)
    rows = [np.arange(0, 32), np.arange(8, 40)]
    val = np.arange(40, 48)
    cpu = torch.device("cpu")
    reader = BatchReader(tiny.frames, tiny.labels, cpu)
    seq = []
    for m in range(2):
        net, rngs = init_net(0, 0, [m], cfg, cpu)
        net.dropout.p = 0.0
        fit(net, reader, rows[m : m + 1], val, cfg, rngs, cfg.epochs)
        seq.append(net.stacked_state())
    stacked, rngs = init_net(0, 0, range(2), cfg, cpu)
    stacked.dropout.p = 0.0
    hists = fit(stacked, reader, rows, val, cfg, rngs, 1)
    for name, t in stacked.stacked_state().items():
        want = torch.cat([s[name] for s in seq])
        torch.testing.assert_close(t, want, atol=2e-5, rtol=1e-4)
    assert len(hists) == 2 and hists[0].val_loss


def test_one_network_trains_like_plain_pilotnet(tiny):
    """M = 1 of the one loop is Adam + MSE on the Fig. 3.3 network: a hand-written loop over
    the same batches gives the same weights (dropout off)."""
    cfg = dataclasses.replace(FAST, epochs=1, channels_last=False)
    rows, cpu = np.arange(0, 36), torch.device("cpu")  # 36 = 4 full batches and one of 4
    reader = BatchReader(tiny.frames, tiny.labels, cpu)
    net, rngs = init_net(0, 0, [0], cfg, cpu)
    ref = net.member(0)
    net.dropout.p = ref.dropout.p = 0.0
    fit(net, reader, [rows], rows[:0], cfg, rngs, 1)
    _, (order_rng,) = init_net(0, 0, [0], cfg, cpu)  # the same seeded generator again
    order_rng.integers(2**62)  # fit draws each member's augmentation seed first
    order = order_rng.permutation(rows)
    opt = torch.optim.Adam(ref.parameters(), lr=cfg.lr)
    for i in range(0, len(order), cfg.batch_size):
        x, y = reader.get(np.sort(order[i : i + cfg.batch_size]))
        loss = torch.nn.functional.mse_loss(torch.tanh(ref(x)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    got = net.stacked_state()
    for name, t in ref.state_dict().items():
        torch.testing.assert_close(got[name][0], t, atol=2e-6, rtol=1e-5)


@pytest.mark.parametrize(
    ("members", "path", "safety"),
    [(1, "sequential", False), (2, "sequential", False), (2, "batched", False), (1, "auto", True)],
)
def test_augmentation_applied_on_every_path(tiny, monkeypatch, members, path, safety):
    """train.augment reaches every steering batch, whichever path trains the members (the
    batched loop once trained without it); the safety head's batches stay as they are."""
    seen: list[int] = []

    def spy(x, y, gen):
        seen.append(len(y))
        return augment_batch(x, y, gen)

    monkeypatch.setattr(trainer, "augment_batch", spy)
    cfg = dataclasses.replace(
        FAST, members=members, member_path=path, safety_head=safety, safety_epochs=1
    )
    off = train_novice(tiny, cfg, seed=0, tau=0.05)
    assert seen == []
    on = train_novice(tiny, dataclasses.replace(cfg, augment=True), seed=0, tau=0.05)
    steer_samples = sum(h["samples"] for h in on.metrics["members"])
    assert steer_samples > 0 and sum(seen) == steer_samples
    if safety:
        assert on.metrics["safety"]["history"]["samples"] > 0  # trained, never augmented
    steer_on, steer_off = on.checkpoint.steer, off.checkpoint.steer
    assert any(not torch.equal(steer_on[k], steer_off[k]) for k in steer_on)


def test_batched_path_trains_members(tiny):
    cfg = dataclasses.replace(FAST, members=3, member_path="batched")
    result = train_novice(tiny, cfg, seed=0)
    assert result.metrics["member_path"] == "batched"
    assert all(np.isfinite(h["val_loss"]).all() for h in result.metrics["members"])
    assert result.checkpoint.members == 3


def test_warm_start_and_safety_head(tiny):
    base = train_novice(
        tiny,
        dataclasses.replace(FAST, members=2, safety_head=True, safety_epochs=1),
        seed=0,
        tau=0.05,
    )
    assert base.checkpoint.safety is not None
    assert 0.0 <= base.metrics["safety"]["train_unsafe_fraction"] <= 1.0
    frozen = dataclasses.replace(FAST, members=2, lr=1e-12, epochs=1)
    warm = train_novice(tiny, frozen, seed=5, init=base.checkpoint).checkpoint
    for name, t in base.checkpoint.steer.items():
        torch.testing.assert_close(warm.steer[name], t, atol=1e-6, rtol=0)
    assert warm.card["init"]["weights_sha256"] is None  # in memory: not saved yet
    with pytest.raises(CheckpointError, match="3 members"):
        single = Checkpoint(stack_states([PilotNet().state_dict()] * 3), None, {})
        train_novice(tiny, frozen, seed=0, init=single)


# --- the command -----------------------------------------------------------------------------


def test_cli_writes_checkpoint_and_card(tiny, tmp_path, capsys):
    out = tmp_path / "iter_01" / "novice.safetensors"
    rc = train_cli(
        [
            "--data",
            str(tiny.root),
            "--out",
            str(out),
            "--members",
            "2",
            "--seed",
            "7",
            "--set",
            "train.epochs=1",
            "--set",
            "train.threads=1",
            "--set",
            "train.batch_size=16",
            "--safety-head",
        ]
    )
    assert rc == 0 and out.is_file() and card_path(out).is_file()
    card = json.loads(card_path(out).read_text())
    assert card["members"] == 2 and card["safety_head"] and card["seed"] == 7
    assert card["dataset"]["fingerprint"] == tiny.fingerprint and card["dataset"]["n"] == 48
    assert card["config"]["train"]["members"] == 2 and card["config"]["rules"]["tau"] == 0.8
    assert card["parameter_count"] == {"member": 72684, "total": 3 * 72684}
    assert len(card["metrics"]["members"][0]["train_loss"]) == 1
    assert card["rgdagger_version"]
    novice = load_novice(out)
    assert novice.members == 2 and novice.has_safety
    warm = tmp_path / "iter_02" / "novice.safetensors"
    rc = train_cli(
        [
            "--data",
            str(tiny.root),
            "--out",
            str(warm),
            "--members",
            "2",
            "--warm-start",
            str(out),
            "--set",
            "train.epochs=1",
            "--set",
            "train.threads=1",
        ]
    )
    assert rc == 0
    assert load_checkpoint(warm).card["init"]["weights_sha256"] == card["weights_sha256"]


def test_cli_random_init(tmp_path):
    out = tmp_path / "init.safetensors"
    assert train_cli(["--random-init", "--members", "3", "--out", str(out)]) == 0
    assert load_novice(out).members == 3


def test_cli_errors_are_one_line(tmp_path, capsys):
    rc = train_cli(["--data", str(tmp_path / "missing"), "--out", str(tmp_path / "x.safetensors")])
    assert rc == 2 and "error:" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x80\x04junk")
    card_path(bad).write_text("{}")
    data = make_synthetic_set(tmp_path / "d", n=16, tracks=2)
    rc = train_cli(
        ["--data", str(data), "--out", str(tmp_path / "y.safetensors"), "--warm-start", str(bad)]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "pickle" in err
    rc = train_cli(["--data", str(data), "--out", str(tmp_path / "y.pt")])
    assert rc == 2 and ".safetensors" in capsys.readouterr().err


# --- an ensemble's members as separate tasks -------------------------------------------------


def _same_except_timing(a: dict, b: dict) -> None:
    """Cards' metrics agree but for what a clock, a thread count or the path measured."""
    skip = {"seconds", "member_samples_per_second", "member_path", "threads", "threads_from",
            "member_threads"}  # fmt: skip

    def timeless(m: dict) -> dict:
        hists = [{k: v for k, v in h.items() if k != "seconds"} for h in m["members"]]
        return {**{k: v for k, v in m.items() if k not in skip}, "members": hists}

    assert timeless(a) == timeless(b)


@pytest.mark.parametrize("warm_start", [False, True])
def test_members_as_tasks_then_merged_equal_one_process(tiny, warm_start):
    cfg = dataclasses.replace(FAST, members=3)
    init = train_novice(tiny, cfg, seed=1).checkpoint if warm_start else None
    whole = train_novice(tiny, cfg, seed=2, init=init).checkpoint
    parts = [train_novice(tiny, cfg, seed=2, init=init, member=k).checkpoint for k in (2, 0, 1)]
    assert [p.members for p in parts] == [1, 1, 1]
    assert parts[0].card["kind"] == "member" and parts[0].card["member"] == {"index": 2, "of": 3}
    merged = trainer.merge_members(tiny, parts, cfg, seed=2, init=init)  # any order of parts
    for name, t in whole.steer.items():
        assert torch.equal(merged.checkpoint.steer[name], t), name  # bit for bit
    _same_except_timing(merged.metrics, whole.card["metrics"])
    assert merged.checkpoint.card["init"] == whole.card["init"]
    assert merged.metrics["member_path"] == "tasks"
    assert merged.metrics["member_threads"] == [1, 1, 1]


def test_merge_refuses_wrong_parts(tiny, tmp_path):
    cfg = dataclasses.replace(FAST, members=2)
    p0 = train_novice(tiny, cfg, seed=0, member=0).checkpoint
    p1 = train_novice(tiny, cfg, seed=0, member=1).checkpoint
    other_seed = train_novice(tiny, cfg, seed=9, member=1).checkpoint
    with pytest.raises(CheckpointError, match=r"members 0\.\.1 of 2 once each, got \[0, 0\]"):
        trainer.merge_members(tiny, [p0, p0], cfg, seed=0)
    with pytest.raises(CheckpointError, match="seed 9, not 0"):
        trainer.merge_members(tiny, [p0, other_seed], cfg, seed=0)
    whole = train_novice(tiny, cfg, seed=0).checkpoint
    with pytest.raises(CheckpointError, match="'trained' checkpoint is not one member"):
        trainer.merge_members(tiny, [p0, whole], cfg, seed=0)
    other = TrainingSet.open(make_synthetic_set(tmp_path / "o", n=40, tracks=4))
    with pytest.raises(CheckpointError, match="another training set"):
        trainer.merge_members(other, [p0, p1], cfg, seed=0)
    with pytest.raises(DataError, match=r"must be in 0\.\.1"):
        train_novice(tiny, cfg, seed=0, member=2)
    with pytest.raises(DataError, match="--members >= 2"):
        train_novice(tiny, FAST, seed=0, member=0)


def test_cli_member_tasks_and_merge(tiny, tmp_path, capsys):
    flags = ["--data", str(tiny.root), "--members", "2", "--seed", "4",
             "--set", "train.epochs=1", "--set", "train.threads=1"]  # fmt: skip
    parts = [tmp_path / f"m{k}.safetensors" for k in range(2)]
    for k, part in enumerate(parts):
        assert train_cli([*flags, "--member", str(k), "--out", str(part)]) == 0
    merged, whole = tmp_path / "merged.safetensors", tmp_path / "whole.safetensors"
    assert train_cli([*flags, "--merge", *map(str, parts), "--out", str(merged)]) == 0
    assert train_cli([*flags, "--out", str(whole)]) == 0
    a, b = load_checkpoint(merged), load_checkpoint(whole)
    assert a.card["weights_sha256"] == b.card["weights_sha256"]
    assert a.card["metrics"]["threads"] == 1 and a.card["metrics"]["threads_from"] == "config"
    capsys.readouterr()
    rc = train_cli([*flags, "--member", "0", "--merge", str(parts[0]), "--out", str(merged)])
    assert rc == 2 and "give one of them" in capsys.readouterr().err


def test_the_cards_train_mse_uses_at_most_the_limit_of_evenly_spaced_rows():
    rows = np.arange(10, 20)
    assert trainer.mse_sample(rows, 10) is rows
    assert trainer.mse_sample(rows, 4).tolist() == [10, 13, 16, 19]  # linspace 0, 3, 6, 9
    assert trainer.mse_sample(np.array([2, 5, 7]), 2).tolist() == [2, 7]


def test_a_sampled_train_mse_is_the_mean_over_those_rows(tmp_path, monkeypatch):
    data = TrainingSet.open(make_synthetic_set(tmp_path / "d", n=48, tracks=4, members=1))
    cfg = TrainConfig(epochs=1, batch_size=8, val_fraction=0.25, threads=1, progress=False)
    full = train_novice(data, cfg, seed=0).metrics
    monkeypatch.setattr(trainer, "TRAIN_MSE_ROWS", 5)
    result = train_novice(data, cfg, seed=0)
    sampled = result.metrics
    n_train = full["split"]["train"]
    assert full["ensemble_train_mse_rows"] == n_train and sampled["ensemble_train_mse_rows"] == 5
    assert sampled["ensemble_val_mse"] == pytest.approx(full["ensemble_val_mse"], rel=1e-5)
    split = trainer._split(data, cfg, 0)
    rows = trainer.mse_sample(split.train, 5)
    net = trainer.StackedNet.from_stacked(result.checkpoint.steer)
    reader = BatchReader(data.frames, data.labels, torch.device("cpu"))
    pred = torch.tanh(trainer.predict_raw(net, reader, rows)).mean(0)
    by_hand = float(((pred - reader.targets[torch.from_numpy(rows)]) ** 2).mean())
    assert sampled["ensemble_train_mse"] == pytest.approx(by_hand, rel=1e-5)
