"""The novice network of the thesis (Fig. 3.3, a slimmed NVIDIA PilotNet) in PyTorch.

Input: raw RGB uint8 frames (B, 66, 200, 3); normalisation to [-1, 1] happens inside the
model, so a checkpoint takes frames exactly as the camera gives them. The (B, H, W, C)
frame permuted to (B, C, H, W) is already a channels_last tensor, so the convolutions run
in that layout without a copy.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

CONV_LAYERS = (  # (in_channels, out_channels, kernel, stride)
    (3, 12, 5, 2),
    (12, 18, 5, 2),
    (18, 24, 5, 2),
    (24, 32, 3, 1),
)
"""Fig. 3.3 convolutions, valid padding, ReLU."""

FC_LAYERS = ((3 * 20 * 32, 25), (25, 15), (15, 10), (10, 1))
"""Fig. 3.3 fully connected layers (the last is the tanh output)."""

DROPOUT = 0.2
"""Fig. 3.3: dropout with keep probability 0.8 after each hidden fully connected layer."""


def normalise(frames: torch.Tensor) -> torch.Tensor:
    """uint8 (B, H, W, 3) -> float (B, 3, H, W) in [-1, 1], channels_last in memory."""
    x = frames.permute(0, 3, 1, 2).to(torch.float32)
    return x.mul_(1.0 / 127.5).sub_(1.0)


class PilotNet(nn.Module):
    """One network of Fig. 3.3; ``forward`` returns the pre-activation output (B,).

    ``steer(frames)`` is tanh of it (the steering command in [-1, 1]); the same body with
    the raw output read as a logit is the SafeDAgger safety classifier.
    """

    def __init__(self) -> None:
        super().__init__()
        convs = [nn.Conv2d(i, o, k, stride=s) for i, o, k, s in CONV_LAYERS]
        self.conv1, self.conv2, self.conv3, self.conv4 = convs
        fcs = [nn.Linear(i, o) for i, o in FC_LAYERS]
        self.fc1, self.fc2, self.fc3, self.out = fcs
        self.dropout = nn.Dropout(DROPOUT)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """Flattened conv4 output (B, 1920) from uint8 frames."""
        x = normalise(frames)
        x = F.relu(self.conv1(x))
        x = F.relu(self.conv2(x))
        x = F.relu(self.conv3(x))
        x = F.relu(self.conv4(x))
        return x.flatten(1)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = self.features(frames)
        x = self.dropout(F.relu(self.fc1(x)))
        x = self.dropout(F.relu(self.fc2(x)))
        x = self.dropout(F.relu(self.fc3(x)))
        return self.out(x).squeeze(1)

    def steer(self, frames: torch.Tensor) -> torch.Tensor:
        """Steering in [-1, 1] (B,)."""
        return torch.tanh(self.forward(frames))


def _parameter_shapes() -> dict[str, tuple[int, ...]]:
    with torch.device("meta"):  # shapes only: no memory, and torch's generator is not drawn
        net = PilotNet()
    return {name: tuple(p.shape) for name, p in net.named_parameters()}


PARAM_SHAPES = _parameter_shapes()
"""Name -> shape of one network's parameters, in ``named_parameters`` order (the checkpoint's
tensor names)."""
PARAM_NAMES = tuple(PARAM_SHAPES)
"""Parameter names of one network, in a fixed order."""


def parameter_count(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def layer_shapes(model: PilotNet, frames: torch.Tensor) -> list[tuple[int, ...]]:
    """(H, W, C) after each convolution, for checking against Fig. 3.3."""
    shapes: list[tuple[int, ...]] = []
    x = normalise(frames)
    for conv in (model.conv1, model.conv2, model.conv3, model.conv4):
        x = F.relu(conv(x))
        shapes.append((x.shape[2], x.shape[3], x.shape[1]))
    return shapes
