"""The Fig. 3.3 network, the stacked ensemble and its one-forward prediction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rgdagger.train.ensemble import EnsembleNovice, StackedNet, stack_states
from rgdagger.train.model import (
    PARAM_NAMES,
    PARAM_SHAPES,
    PilotNet,
    layer_shapes,
    normalise,
    parameter_count,
)
from rgdagger.train.novice import Novice

torch.set_num_threads(1)


def frames(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 66, 200, 3), dtype=torch.uint8, generator=g)


def nets(count: int, seed: int = 0) -> list[PilotNet]:
    torch.manual_seed(seed)
    return [PilotNet().eval() for _ in range(count)]


def test_layer_shapes_are_fig_3_3():
    assert layer_shapes(PilotNet(), frames(2)) == [
        (31, 98, 12),
        (14, 47, 18),
        (5, 22, 24),
        (3, 20, 32),
    ]


def test_parameter_count_by_hand():
    conv = (
        (5 * 5 * 3 + 1) * 12 + (5 * 5 * 12 + 1) * 18 + (5 * 5 * 18 + 1) * 24 + (3 * 3 * 24 + 1) * 32
    )
    assert conv == 912 + 5418 + 10824 + 6944
    fc = (3 * 20 * 32 + 1) * 25 + (25 + 1) * 15 + (15 + 1) * 10 + (10 + 1) * 1
    assert fc == 48025 + 390 + 160 + 11
    assert parameter_count(PilotNet()) == conv + fc == 72684


def test_parameter_names_come_from_the_model():
    net = PilotNet()
    assert PARAM_NAMES == tuple(net.state_dict()) == tuple(n for n, _ in net.named_parameters())
    assert {n: tuple(p.shape) for n, p in net.named_parameters()} == PARAM_SHAPES
    # the checkpoint's tensor names (a file format): weight and bias of each layer in order
    layers = ("conv1", "conv2", "conv3", "conv4", "fc1", "fc2", "fc3", "out")
    assert tuple(f"{layer}.{p}" for layer in layers for p in ("weight", "bias")) == PARAM_NAMES
    torch.manual_seed(0)
    a = torch.rand(3)
    torch.manual_seed(0)
    StackedNet(2).stacked_state()  # shapes known without building (and seeding) a PilotNet
    assert torch.equal(torch.rand(3), a)


def test_dropout_keep_08_and_tanh_output():
    net = PilotNet()
    assert net.dropout.p == pytest.approx(0.2)
    net.fc1.bias.data.fill_(50.0)  # large pre-activations: tanh keeps the output in [-1, 1]
    out = net.eval().steer(frames(4))
    assert out.shape == (4,) and torch.all(out.abs() <= 1.0)
    net.train()
    torch.manual_seed(0)
    a, b = net(frames(1)), net(frames(1))
    assert not torch.equal(a, b)  # dropout active in training mode


def test_normalise_inside_the_model():
    x = torch.tensor([0, 255, 127], dtype=torch.uint8).reshape(1, 1, 1, 3).expand(1, 66, 200, 3)
    y = normalise(x.contiguous())
    assert y.shape == (1, 3, 66, 200) and y.dtype == torch.float32
    assert y[0, :, 0, 0].tolist() == pytest.approx([-1.0, 1.0, 127 / 127.5 - 1], abs=1e-6)
    assert y.is_contiguous(memory_format=torch.channels_last)


def test_stacked_forward_equals_members():
    members = nets(3)
    stacked = StackedNet.from_members(members).eval()
    x = frames(5)
    with torch.no_grad():
        want = torch.stack([m(x) for m in members])
        torch.testing.assert_close(stacked(x), want, atol=1e-5, rtol=1e-5)
        per = frames(3 * 5, seed=1).view(3, 5, 66, 200, 3)
        want = torch.stack([m(per[i]) for i, m in enumerate(members)])
        torch.testing.assert_close(stacked.forward_members(per), want, atol=1e-5, rtol=1e-5)
        cl = StackedNet.from_members(members).eval().to(memory_format=torch.channels_last)
        torch.testing.assert_close(cl(x), stacked(x), atol=1e-5, rtol=1e-5)


def test_stacked_state_round_trip_and_member_copy():
    members = nets(2, seed=3)
    stacked = StackedNet.from_members(members)
    state = stacked.stacked_state()
    assert state["conv1.weight"].shape == (2, 12, 3, 5, 5) and state["fc1.weight"].shape == (
        2,
        25,
        1920,
    )
    again = StackedNet.from_stacked(state)
    for name, t in again.stacked_state().items():
        assert torch.equal(t, state[name])
    for name, t in again.member(1).state_dict().items():
        assert torch.equal(t, members[1].state_dict()[name])
    with pytest.raises(ValueError, match="shape"):
        StackedNet(3).load_stacked(state)


@torch.no_grad()
def test_ensemble_variance_zero_when_identical_positive_when_different():
    x = frames(1)[0].numpy()
    one = nets(1, seed=5)[0]
    same = EnsembleNovice(stack_states([one.state_dict()] * 4))
    out = same.predict(x)
    assert out.var == pytest.approx(0.0, abs=1e-12)
    assert out.mean == pytest.approx(float(one.steer(torch.from_numpy(x)[None])), abs=1e-5)
    different = EnsembleNovice(stack_states([n.state_dict() for n in nets(4, seed=6)]))
    out = different.predict(x)
    each = [float(n.steer(torch.from_numpy(x)[None])) for n in nets(4, seed=6)]
    assert out.var > 0
    assert out.mean == pytest.approx(np.mean(each), abs=1e-5)
    assert out.var == pytest.approx(np.var(each), rel=1e-3)
    assert out.p_unsafe is None


@torch.no_grad()
def test_single_network_has_no_variance_and_safety_gives_probability():
    a, b = nets(2, seed=7)
    novice = EnsembleNovice(stack_states([a.state_dict()]), stack_states([b.state_dict()]))
    assert isinstance(novice, Novice)
    x = frames(3, seed=2).numpy()
    out = novice.predict(x[0])
    assert out.var is None and 0.0 <= out.p_unsafe <= 1.0
    p = float(torch.sigmoid(b(torch.from_numpy(x[:1]))))
    assert out.p_unsafe == pytest.approx(p, abs=1e-5)
    batch = novice.predict_batch(x)
    assert batch.var is None and batch.mean.shape == (3,) and batch.p_unsafe.shape == (3,)
    assert batch.mean[0] == pytest.approx(out.mean, abs=1e-5)


def test_predict_rejects_wrong_input():
    novice = EnsembleNovice(stack_states([nets(1)[0].state_dict()]))
    with pytest.raises(ValueError, match=r"uint8 \(66, 200, 3\)"):
        novice.predict(np.zeros((66, 200, 3), dtype=np.float32))
    with pytest.raises(ValueError, match="uint8"):
        novice.predict(np.zeros((480, 640, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        novice.predict_batch(np.zeros((66, 200, 3), dtype=np.uint8))
