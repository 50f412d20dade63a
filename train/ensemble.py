"""Many Fig. 3.3 networks as one module: every member in one batched forward.

Member weights are stacked along a leading member axis. Convolutions run as grouped
convolutions (group m holds member m's channels) and the fully connected layers as batched
matrix products, so an ensemble of M members costs 4 convolution and 4 ``baddbmm`` calls,
however large M is. With one frame shared by all members (inference), the first
convolution is a plain convolution with M*12 output channels: the frame is read once.
With one batch per member (training the members together), the member batches are stacked
along the channel axis and the first convolution is grouped too.

The canonical stacked state (what checkpoints store) is ``{name: (M, *shape)}`` with the
names and shapes of one ``PilotNet``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.train.model import (
    CONV_LAYERS,
    DROPOUT,
    FC_LAYERS,
    PARAM_NAMES,
    PARAM_SHAPES,
    PilotNet,
    normalise,
)
from rgdagger.train.novice import NoviceBatch, NoviceOutput

_CONVS = ("conv1", "conv2", "conv3", "conv4")
_FCS = ("fc1", "fc2", "fc3", "out")


class StackedNet(nn.Module):
    """M PilotNets with stacked weights; ``forward`` gives pre-activations (M, B)."""

    out_weight: nn.Parameter
    """(M, 1, 10): the output layer of every member (registered by name in ``__init__``)."""
    out_bias: nn.Parameter

    def __init__(self, members: int) -> None:
        super().__init__()
        if members < 1:
            raise ValueError(f"members must be >= 1, got {members}")
        self.members = members
        m = members
        for name, (cin, cout, k, _stride) in zip(_CONVS, CONV_LAYERS, strict=True):
            self.register_parameter(
                f"{name}_weight", nn.Parameter(torch.empty(m * cout, cin, k, k))
            )
            self.register_parameter(f"{name}_bias", nn.Parameter(torch.empty(m * cout)))
        for name, (fin, fout) in zip(_FCS, FC_LAYERS, strict=True):
            self.register_parameter(f"{name}_weight", nn.Parameter(torch.empty(m, fout, fin)))
            self.register_parameter(f"{name}_bias", nn.Parameter(torch.empty(m, 1, fout)))
        self.dropout = nn.Dropout(DROPOUT)

    # --- weights ---------------------------------------------------------------------------

    @classmethod
    def from_members(cls, nets: Sequence[PilotNet]) -> StackedNet:
        """Stack separately trained networks."""
        out = cls(len(nets))
        out.load_stacked(stack_states([n.state_dict() for n in nets]))
        return out

    @classmethod
    def from_stacked(cls, state: Mapping[str, torch.Tensor]) -> StackedNet:
        """From a canonical stacked state ``{name: (M, *shape)}``."""
        out = cls(int(state[PARAM_NAMES[0]].shape[0]))
        out.load_stacked(state)
        return out

    def load_stacked(self, state: Mapping[str, torch.Tensor]) -> None:
        """Copy a canonical stacked state in (shapes checked)."""
        missing = [n for n in PARAM_NAMES if n not in state]
        if missing:
            raise KeyError(f"missing tensors: {', '.join(missing)}")
        with torch.no_grad():
            for name in PARAM_NAMES:
                t = state[name]
                want = (self.members, *PARAM_SHAPES[name])
                if tuple(t.shape) != want:
                    raise ValueError(f"{name}: shape {tuple(t.shape)}, expected {want}")
                param = getattr(self, name.replace(".", "_"))
                param.copy_(t.reshape(param.shape))

    def stacked_state(self) -> dict[str, torch.Tensor]:
        """Canonical stacked state (contiguous CPU tensors, detached)."""
        out = {}
        for name in PARAM_NAMES:
            p = getattr(self, name.replace(".", "_")).detach()
            out[name] = p.reshape(self.members, *PARAM_SHAPES[name]).to("cpu").contiguous().clone()
        return out

    def member(self, i: int) -> PilotNet:
        """A standalone copy of member i."""
        net = PilotNet()
        net.load_state_dict({k: v[i] for k, v in self.stacked_state().items()})
        return net

    # --- forward ---------------------------------------------------------------------------

    def _convs(self, x: torch.Tensor, shared: bool) -> torch.Tensor:
        m = self.members
        for j, (name, (_cin, _cout, _k, stride)) in enumerate(
            zip(_CONVS, CONV_LAYERS, strict=True)
        ):
            w = getattr(self, f"{name}_weight")
            b = getattr(self, f"{name}_bias")
            groups = 1 if (j == 0 and shared) else m
            x = F.relu_(F.conv2d(x, w, b, stride=stride, groups=groups))  # in place: no copy
        return x

    def _fcs(self, x: torch.Tensor) -> torch.Tensor:
        """x (M, B, 1920) -> pre-activation (M, B)."""
        for name in _FCS[:-1]:
            w = getattr(self, f"{name}_weight")
            b = getattr(self, f"{name}_bias")
            x = self.dropout(F.relu_(torch.baddbmm(b, x, w.transpose(1, 2))))
        x = torch.baddbmm(self.out_bias, x, self.out_weight.transpose(1, 2))
        return x.squeeze(2)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """Every member on the same frames: uint8 (B, 66, 200, 3) -> (M, B)."""
        x = self._convs(normalise(frames), shared=True)
        b = x.shape[0]
        x = x.reshape(b, self.members, -1).transpose(0, 1)
        return self._fcs(x)

    def forward_members(self, frames: torch.Tensor) -> torch.Tensor:
        """Member m on its own batch: uint8 (M, B, 66, 200, 3) -> (M, B)."""
        m, b = frames.shape[:2]
        if m != self.members:
            raise ValueError(f"expected {self.members} member batches, got {m}")
        h, w, c = frames.shape[2:]
        x = frames.permute(1, 2, 3, 0, 4).reshape(b, h, w, m * c)  # member-major channels
        x = self._convs(normalise(x), shared=False)
        x = x.reshape(b, m, -1).transpose(0, 1)
        return self._fcs(x)


def stack_states(states: Sequence[Mapping[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Member state dicts -> canonical stacked state."""
    return {
        name: torch.stack([s[name].detach().to("cpu") for s in states]).contiguous()
        for name in PARAM_NAMES
    }


class EnsembleNovice:
    """A loaded novice: steering members (and the safety classifier) in one forward.

    The safety classifier, when present, is one more group of the same stacked network,
    so ``predict`` is a single batched forward however many members there are. Inputs are
    copied into a preallocated tensor; everything runs under ``torch.inference_mode``.
    """

    def __init__(
        self,
        steer: Mapping[str, torch.Tensor],
        safety: Mapping[str, torch.Tensor] | None = None,
        card: Mapping | None = None,
        device: str = "cpu",
        channels_last: bool = True,
    ) -> None:
        self.members = int(steer[PARAM_NAMES[0]].shape[0])
        self.has_safety = safety is not None
        state = dict(steer)
        if safety is not None:
            state = {k: torch.cat([steer[k], safety[k]]) for k in PARAM_NAMES}
        self.card = dict(card or {})
        self.device = torch.device(device)
        net = StackedNet.from_stacked(state).eval()
        if channels_last:
            net = net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # stubs omit it
        self.net = net.to(self.device)
        self._frame = torch.empty((1, *INPUT_SHAPE), dtype=torch.uint8, device="cpu")
        self._frame_np = self._frame.numpy()

    @property
    def weights_sha256(self) -> str | None:
        return self.card.get("weights_sha256")

    def _stats(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Pre-activations (M, B) -> mean, variance (ddof 0), P(unsafe), each (B,) float32.

        Done in numpy: on a handful of numbers it costs microseconds, torch ops ~10 µs each.
        """
        steer = np.tanh(raw[: self.members])
        mean = steer.mean(0)
        var = steer.var(0) if self.members > 1 else None
        p = 1.0 / (1.0 + np.exp(-raw[self.members])) if self.has_safety else None
        return mean, var, p

    def predict(self, frame: np.ndarray) -> NoviceOutput:
        """One RGB uint8 (66, 200, 3) frame -> NoviceOutput(mean, var, p_unsafe)."""
        if frame.shape != INPUT_SHAPE or frame.dtype != np.uint8:
            raise ValueError(
                f"novice input must be uint8 {INPUT_SHAPE}, got {frame.dtype} {frame.shape}"
            )
        self._frame_np[0] = frame
        with torch.inference_mode():
            raw = self.net(self._frame.to(self.device, non_blocking=True)).cpu().numpy()
        mean, var, p = self._stats(raw[:, 0])
        return NoviceOutput(
            float(mean), None if var is None else float(var), None if p is None else float(p)
        )

    def predict_batch(self, frames: np.ndarray, chunk: int = 256) -> NoviceBatch:
        """(B, 66, 200, 3) uint8 -> NoviceBatch of (B,) float32 arrays."""
        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[1:] != INPUT_SHAPE or frames.dtype != np.uint8:
            h, w, c = INPUT_SHAPE
            raise ValueError(
                f"novice input must be uint8 (B, {h}, {w}, {c}), got {frames.dtype} {frames.shape}"
            )
        raws = []
        with torch.inference_mode():
            for i in range(0, len(frames), chunk):
                x = torch.from_numpy(np.array(frames[i : i + chunk])).to(self.device)
                raws.append(self.net(x).cpu().numpy())
        raw = np.concatenate(raws, axis=1) if raws else np.zeros((self.net.members, 0), np.float32)
        return NoviceBatch(*self._stats(raw))
