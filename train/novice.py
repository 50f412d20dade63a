"""The Novice protocol (what the collection loop and the rules see) and how to load one.

Importing this module does not import torch; the loaders do, on first use.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from rgdagger.train.ensemble import EnsembleNovice


class NoviceOutput(NamedTuple):
    """One step's novice prediction."""

    mean: float
    """Steering in [-1, 1] (the ensemble mean for an ensemble)."""
    var: float | None
    """Ensemble variance over members (ddof 0); None for a single network."""
    p_unsafe: float | None
    """SafeDAgger: P(novice error² > tau); None without a safety head."""


@dataclass(frozen=True)
class NoviceBatch:
    """Predictions for many frames, as (B,) float32 arrays."""

    mean: np.ndarray
    var: np.ndarray | None
    p_unsafe: np.ndarray | None


@runtime_checkable
class Novice(Protocol):
    """A trained (or initial) novice policy."""

    def predict(self, frame: np.ndarray) -> NoviceOutput:
        """RGB uint8 (66, 200, 3) -> NoviceOutput."""
        ...

    def predict_batch(self, frames: np.ndarray) -> NoviceBatch:
        """RGB uint8 (B, 66, 200, 3) -> NoviceBatch."""
        ...


def load_novice(path: str | Path, device: str = "cpu") -> EnsembleNovice:
    """Load ``X.safetensors`` (or its card ``X.json``; both must exist) as a Novice."""
    # lazy: this module stays torch-free, and the ensemble module imports it (a cycle)
    from rgdagger.train.checkpoint import load_checkpoint
    from rgdagger.train.ensemble import EnsembleNovice

    ckpt = load_checkpoint(path)
    return EnsembleNovice(ckpt.steer, ckpt.safety, ckpt.card, device=device)


def load_novice_bytes(weights: bytes, card: bytes, device: str = "cpu") -> EnsembleNovice:
    """Load a novice from the checkpoint's bytes (e.g. the attachments of a log)."""
    # lazy: this module stays torch-free, and the ensemble module imports it (a cycle)
    from rgdagger.train.checkpoint import decode
    from rgdagger.train.ensemble import EnsembleNovice

    ckpt = decode(weights, card, where="checkpoint bytes")
    return EnsembleNovice(ckpt.steer, ckpt.safety, ckpt.card, device=device)


def init_novice(
    members: int,
    seed: int,
    out: str | Path,
    safety: bool = False,
    config: dict[str, Any] | None = None,
) -> Path:
    """Write a randomly initialised checkpoint (PyTorch default init, seeded) to ``out``."""
    # lazy: this module stays torch-free, and the ensemble module imports it (a cycle)
    import torch

    from rgdagger.train.checkpoint import new_checkpoint, save_checkpoint
    from rgdagger.train.ensemble import stack_states
    from rgdagger.train.model import PilotNet

    def nets(count: int, stream: int) -> dict[str, torch.Tensor]:
        states = []
        for m in range(count):
            torch.manual_seed(int(np.random.SeedSequence([seed, stream, m]).generate_state(1)[0]))
            states.append(PilotNet().state_dict())
        return stack_states(states)

    ckpt = new_checkpoint(
        nets(members, 0),
        nets(1, 1) if safety else None,
        kind="random-init",
        seed=seed,
        config=config or {},
    )
    return save_checkpoint(out, ckpt)
