"""Checkpoints: safetensors + card round trips, and nothing pickled is ever loaded."""

from __future__ import annotations

import hashlib
import json
import pickle

import numpy as np
import pytest
import torch
from safetensors.torch import save

from rgdagger.errors import CheckpointError
from rgdagger.train.checkpoint import (
    ARCHITECTURE,
    Checkpoint,
    card_path,
    check_safetensors,
    encode,
    load_checkpoint,
    new_checkpoint,
    read_bytes,
    save_checkpoint,
)
from rgdagger.train.ensemble import EnsembleNovice, stack_states
from rgdagger.train.model import PilotNet
from rgdagger.train.novice import init_novice, load_novice, load_novice_bytes

torch.set_num_threads(1)


def make_ckpt(members: int = 3, safety: bool = True, seed: int = 0) -> Checkpoint:
    torch.manual_seed(seed)
    steer = stack_states([PilotNet().state_dict() for _ in range(members)])
    safe = stack_states([PilotNet().state_dict()]) if safety else None
    return Checkpoint(steer=steer, safety=safe, card={"note": "test", "metrics": {"best_epoch": 2}})


def frames(n: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, size=(n, 66, 200, 3), dtype=np.uint8)


def test_round_trip_predictions_equal(tmp_path):
    ckpt = make_ckpt()
    path = save_checkpoint(tmp_path / "novice.safetensors", ckpt)
    assert card_path(path).is_file()
    card = json.loads(card_path(path).read_text())
    assert card["members"] == 3 and card["safety_head"] is True and card["format_version"] == 1
    assert card["note"] == "test"
    before = EnsembleNovice(ckpt.steer, ckpt.safety)
    after = load_novice(path)
    also = load_novice(card_path(path))  # the card's path works too
    x = frames(4)
    for i in range(4):
        assert after.predict(x[i]) == before.predict(x[i]) == also.predict(x[i])
    b1, b2 = before.predict_batch(x), after.predict_batch(x)
    for a, b in ((b1.mean, b2.mean), (b1.var, b2.var), (b1.p_unsafe, b2.p_unsafe)):
        np.testing.assert_array_equal(a, b)
    loaded = load_checkpoint(path)
    for name, t in ckpt.steer.items():
        assert torch.equal(loaded.steer[name], t)
    assert after.weights_sha256 == card["weights_sha256"]


def test_bytes_round_trip(tmp_path):
    path = save_checkpoint(tmp_path / "n.safetensors", make_ckpt(members=2, safety=False))
    weights, card = read_bytes(path)
    novice = load_novice_bytes(weights, card)
    x = frames(1)[0]
    assert novice.predict(x) == load_novice(path).predict(x)
    assert novice.predict(x).p_unsafe is None and novice.predict(x).var is not None


def test_atomic_write_leaves_no_temp_files(tmp_path):
    save_checkpoint(tmp_path / "a.safetensors", make_ckpt(members=1, safety=False))
    save_checkpoint(tmp_path / "a.safetensors", make_ckpt(members=2, safety=False))  # replace
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.safetensors"]
    assert load_checkpoint(tmp_path / "a.safetensors").members == 2
    with pytest.raises(CheckpointError, match=r"\.safetensors"):
        save_checkpoint(tmp_path / "a.pt", make_ckpt())


def test_pickle_refused(tmp_path):
    _, card = encode(make_ckpt(members=1, safety=False))
    path = tmp_path / "evil.safetensors"
    card_path(path).write_bytes(card)
    path.write_bytes(pickle.dumps({"conv1.weight": [1.0, 2.0]}))
    with pytest.raises(CheckpointError, match="pickle"):
        load_novice(path)
    with pytest.raises(CheckpointError, match="pickle"):
        load_novice_bytes(pickle.dumps({"a": 1}, protocol=0), card)
    torch.save({"conv1.weight": torch.zeros(3)}, path)
    with pytest.raises(CheckpointError, match=r"torch\.save"):
        load_novice(path)
    path.write_bytes(b"hello, not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_novice(path)


def test_header_length_starting_with_0x80_is_not_mistaken_for_a_pickle():
    """A safetensors header of 0x?80 bytes begins with the pickle protocol byte."""
    for pad in range(64):
        data = save({"x": torch.zeros(1)}, metadata={"pad": "p" * pad})
        if data[0] == 0x80:
            check_safetensors(data, "test")  # accepted
            return
    raise AssertionError("no padding gave a header length starting with 0x80")


def test_card_problems_are_clear(tmp_path):
    path = save_checkpoint(tmp_path / "n.safetensors", make_ckpt(members=2, safety=False))
    weights, card_bytes = read_bytes(path)
    card = json.loads(card_bytes)
    with pytest.raises(CheckpointError, match="weights_sha256 does not match"):
        load_novice_bytes(encode(make_ckpt(members=2, safety=False, seed=9))[0], card_bytes)
    with pytest.raises(CheckpointError, match="newer than this reader"):
        load_novice_bytes(weights, json.dumps({**card, "format_version": 99}).encode())
    with pytest.raises(CheckpointError, match="says 5 members"):
        load_novice_bytes(weights, json.dumps({**card, "members": 5}).encode())
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_novice_bytes(weights, b"{broken")
    with pytest.raises(CheckpointError, match="not an rgdagger novice card"):
        load_novice_bytes(weights, b"{}")
    card_path(path).unlink()
    with pytest.raises(CheckpointError, match="not found"):
        load_novice(path)


def test_foreign_tensors_refused():
    weights = save({"steer.conv1.weight": torch.zeros(1, 12, 3, 5, 5)})
    card = {
        "format": "rgdagger.novice",
        "format_version": 1,
        "members": 1,
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
    }
    with pytest.raises(CheckpointError, match=r"do not match the Fig\. 3\.3 network"):
        load_novice_bytes(weights, json.dumps(card).encode())


def test_init_novice_seeded(tmp_path):
    a = init_novice(3, seed=1, out=tmp_path / "a.safetensors", safety=True)
    b = init_novice(3, seed=1, out=tmp_path / "b.safetensors", safety=True)
    c = init_novice(3, seed=2, out=tmp_path / "c.safetensors", safety=True)
    assert a.read_bytes() == b.read_bytes() != c.read_bytes()
    novice = load_novice(a)
    out = novice.predict(frames(1)[0])
    assert -1 <= out.mean <= 1 and out.var > 0 and 0 <= out.p_unsafe <= 1
    assert (
        novice.card["kind"] == "random-init" and novice.card["parameter_count"]["member"] == 72684
    )


def test_random_and_trained_cards_come_from_one_builder(tmp_path):
    steer = make_ckpt(members=2, safety=False).steer
    trained = new_checkpoint(steer, None, kind="trained", seed=4, config={"a": 1}, tau=0.5)
    card = trained.card
    assert card["architecture"] == ARCHITECTURE and card["kind"] == "trained"
    assert card["parameter_count"] == {"member": 72684, "total": 2 * 72684}
    assert card["tau"] == 0.5 and card["dataset"] is None and card["metrics"] == {}
    random = load_novice(init_novice(1, seed=0, out=tmp_path / "r.safetensors", safety=True)).card
    assert random["architecture"] == ARCHITECTURE
    assert random["parameter_count"] == {"member": 72684, "total": 2 * 72684}
    assert "tau" not in random and "init" not in random  # trained-only fields
    assert set(card) - {"tau"} <= set(random)  # the same fields; encode adds format, members
