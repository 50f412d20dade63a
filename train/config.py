"""Config section of novice training."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class TrainConfig:
    """Adam + MSE on a built training set, with a validation split by track."""

    epochs: int = 30
    """Maximum epochs."""
    batch_size: int = 64
    """Mini-batch size."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    val_fraction: float = 0.15
    """Fraction of tracks (not frames) held out for validation."""
    patience: int = 5
    """Early stopping: epochs without validation improvement."""
    members: int = 1
    """Ensemble members (the thesis's Ensemble DAgger: 10)."""
    member_path: Literal["auto", "sequential", "batched"] = "auto"
    """How ensemble members train: auto picks by device (sequential on CPU, batched on GPU)."""
    warm_start: bool = False
    """Initialise from the previous iteration's checkpoint."""
    augment: bool = False
    """Brightness, shadow, flip and shift augmentations (off for thesis fidelity)."""
    device: str = "auto"
    """'auto' (GPU when present), 'cpu' or 'cuda'."""
    threads: int = 0
    """CPU threads for torch; 0 = one per core."""

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "members"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"train.{name} must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"train.lr must be positive, got {self.lr!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"train.val_fraction must be in [0, 1), got {self.val_fraction!r}")
