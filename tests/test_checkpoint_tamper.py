"""Tampered checkpoints are refused, naming the file and the field: another architecture, a
wrong parameter_count, an extra tensor, non-finite weights; training stops on a non-finite loss."""

from __future__ import annotations

import dataclasses
import hashlib
import json

import pytest
import torch
from safetensors.torch import load, save

from rgdagger.config.train import TrainConfig
from rgdagger.errors import CheckpointError, DataError
from rgdagger.train.checkpoint import (
    card_path,
    load_checkpoint,
    new_checkpoint,
    read_bytes,
    save_checkpoint,
)
from rgdagger.train.data import TrainingSet
from rgdagger.train.ensemble import stack_states
from rgdagger.train.model import PilotNet
from rgdagger.train.novice import load_novice
from rgdagger.train.synthetic import make_synthetic_set
from rgdagger.train.trainer import train_novice

torch.set_num_threads(1)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    steer = stack_states([PilotNet().state_dict() for _ in range(2)])
    ckpt = new_checkpoint(steer, None, kind="random-init", seed=0, config={})
    return save_checkpoint(tmp_path / "novice.safetensors", ckpt)


def _retamper(path, *, card=None, tensors=None):
    """Rewrite the checkpoint with edited card fields and/or tensors, the card's hash updated
    (so only the edit itself can be caught)."""
    weights, card_bytes = read_bytes(path)
    data = load(weights)
    if tensors is not None:
        tensors(data)
    weights = save(data, metadata={"format": "rgdagger.novice/1"})
    info = json.loads(card_bytes)
    info.update(card or {})
    info["weights_sha256"] = hashlib.sha256(weights).hexdigest()
    path.write_bytes(weights)
    card_path(path).write_text(json.dumps(info))
    return path


def test_a_card_claiming_another_architecture_is_refused(saved):
    _retamper(saved, card={"architecture": "resnet-18"})
    with pytest.raises(CheckpointError, match=rf"{saved}: the card's architecture is 'resnet-18'"):
        load_novice(saved)


def test_a_wrong_parameter_count_is_refused(saved):
    _retamper(saved, card={"parameter_count": {"member": 72684, "total": 72684}})
    with pytest.raises(CheckpointError, match=rf"{saved}: the card's parameter_count .* 145368"):
        load_checkpoint(saved)


def test_an_extra_tensor_is_refused(saved):
    def extra(t):
        t["backdoor.weight"] = torch.zeros(3)

    _retamper(saved, tensors=extra)
    with pytest.raises(CheckpointError, match=rf"{saved}: unexpected tensor\(s\) backdoor\.weight"):
        load_checkpoint(saved)


def test_safety_tensors_the_card_does_not_declare_are_refused(saved):
    def safety(t):
        for k in [k for k in t if k.startswith("steer.")]:
            t["safety." + k[6:]] = t[k][:1].clone()

    _retamper(saved, tensors=safety)
    with pytest.raises(CheckpointError, match="safety_head is false"):
        load_checkpoint(saved)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_naming_the_tensor(saved, value):
    def poison(t):
        t["steer.fc1.weight"][1, 0, 0] = value

    _retamper(saved, tensors=poison)
    with pytest.raises(CheckpointError, match=rf"{saved}: tensor steer\.fc1\.weight holds 1 non-"):
        load_novice(saved)


def test_training_stops_on_a_non_finite_loss(tmp_path):
    data = TrainingSet.open(make_synthetic_set(tmp_path / "d", n=24, tracks=2, members=1))
    torch.manual_seed(0)
    state = PilotNet().state_dict()
    state = {k: torch.full_like(v, float("nan")) for k, v in state.items()}
    init = new_checkpoint(stack_states([state]), None, kind="trained", seed=0, config={})
    cfg = TrainConfig(epochs=2, batch_size=8, val_fraction=0.25, threads=1, progress=False)
    with pytest.raises(DataError, match=r"loss of member\(s\) \[0\] is nan at epoch 1"):
        train_novice(data, dataclasses.replace(cfg, members=1), seed=0, init=init)


def test_datasets_build_members_0_is_refused(tmp_path, capsys):
    from rgdagger.datasets.__main__ import main as datasets_main
    from rgdagger.datasets.synthetic import write_synthetic_log

    log = write_synthetic_log(tmp_path / "d.mcap", n_tracks=1, steps_per_track=5)
    argv = ["build", str(log), "--select", "rg", "--out", str(tmp_path / "ds"),
            "--members", "0", "--no-cache", "--no-progress"]  # fmt: skip
    assert datasets_main(argv) == 2
    assert "build.members must be >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
