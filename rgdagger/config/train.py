"""Config section of novice training."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class TrainConfig:
    """Adam + MSE on a built training set, with a validation split by blocks of steps."""

    epochs: int = 30
    """Maximum epochs."""
    batch_size: int = 64
    """Mini-batch size."""
    lr: float = 1e-3
    """Adam learning rate."""
    weight_decay: float = 0.0
    """Adam weight decay."""
    val_fraction: float = 0.15
    """Fraction of each iteration's rows held out for validation, as whole blocks of
    ``val_block_steps`` consecutive steps of one track (not single frames: near-twins leak)."""
    patience: int = 5
    """Early stopping: epochs without validation improvement."""
    members: int = 1
    """Ensemble members (the thesis's Ensemble DAgger: 10)."""
    member_path: Literal["auto", "sequential", "batched"] = "auto"
    """How ensemble members train: auto picks by device (sequential on CPU, batched on GPU)."""
    warm_start: bool = False
    """Initialise each iteration's novice from the previous one (the experiment passes
    --warm-start)."""
    augment: bool = False
    """Brightness, shadow, flip and shift augmentations (off for thesis fidelity)."""
    device: str = "auto"
    """'auto' (GPU when present), 'cpu' or 'cuda'."""
    threads: int = 0
    """CPU threads for torch; 0: the thread rule (rgdagger.threads): the executor's slot
    (OMP_NUM_THREADS), else the cores shared among make's -jN jobs, else one per core."""
    channels_last: bool = True
    """channels_last memory layout for the convolutions (never slower here on CPU; 1.0-1.36x)."""
    val_block_steps: int = 100
    """Length of a validation block: this many consecutive steps of one track in one iteration
    are held out together."""
    safety_head: bool = False
    """Also train the SafeDAgger safety classifier (P(novice error² > rules.tau))."""
    warm_epochs: int = 0
    """Maximum epochs when warm-started from the previous iteration (0: same as epochs)."""
    safety_epochs: int = 10
    """Maximum epochs of the safety classifier (same early stopping)."""
    progress: bool = True
    """Show a progress bar with the loss (on a terminal)."""

    def __post_init__(self) -> None:
        if not isinstance(self.warm_epochs, int) or self.warm_epochs < 0:
            raise ValueError(f"train.warm_epochs must be an integer >= 0, got {self.warm_epochs!r}")
        for name in ("epochs", "batch_size", "members", "val_block_steps", "safety_epochs"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"train.{name} must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"train.lr must be positive, got {self.lr!r}")
        if not self.weight_decay >= 0:
            raise ValueError(f"train.weight_decay must be >= 0, got {self.weight_decay!r}")
        if not isinstance(self.patience, int) or self.patience < 0:
            raise ValueError(f"train.patience must be an integer >= 0, got {self.patience!r}")
        if not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"train.threads must be an integer >= 0, got {self.threads!r}")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ValueError(
                f"train.device must be 'auto', 'cpu' or 'cuda[:N]', got {self.device!r}"
            )
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"train.val_fraction must be in [0, 1), got {self.val_fraction!r}")
