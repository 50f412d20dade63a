"""Novice checkpoints: ``X.safetensors`` (stacked member weights) plus ``X.json`` (the card).

Tensors: ``steer.<name>`` of shape (members, *shape) and, when the SafeDAgger classifier
exists, ``safety.<name>`` of shape (1, *shape), with the parameter names of one PilotNet.
The card records the format version, the config, the training set's hash, metrics, the
parameter count, the member count, whether a safety head exists, the tool version and the
sha256 of the weights file (checked on load, so a card never pairs with other weights).

Nothing here unpickles: ``torch.load`` is never called, and a file that is not safetensors
(a pickle, a ``torch.save`` archive, anything else) is refused with a CheckpointError.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load, save

from rgdagger import __version__
from rgdagger.atomic import write_bytes_atomic
from rgdagger.errors import CheckpointError
from rgdagger.train.model import PARAM_NAMES, PARAM_SHAPES

ARCHITECTURE = "pilotnet-fig3.3"
"""The card's name for the network of every member (``rgdagger.train.model``)."""

CARD_FORMAT = "rgdagger.novice"
CARD_VERSION = 1
"""Major version of the card; a reader refuses a newer one."""

MAX_HEADER = 16 * 1024 * 1024


@dataclass(frozen=True)
class Checkpoint:
    """A checkpoint in memory: canonical stacked states and the card."""

    steer: dict[str, torch.Tensor]
    safety: dict[str, torch.Tensor] | None
    card: dict[str, Any]

    @property
    def members(self) -> int:
        return int(self.steer[PARAM_NAMES[0]].shape[0])


def new_checkpoint(
    steer: dict[str, torch.Tensor],
    safety: dict[str, torch.Tensor] | None,
    *,
    kind: str,
    seed: int,
    config: Mapping[str, Any],
    dataset: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
    **extra: Any,
) -> Checkpoint:
    """A new checkpoint with its card: what made it (``kind``: 'random-init', 'trained'), the
    seed, config, training set, metrics and parameter count, plus ``extra`` fields (a trained
    card's ``tau`` and ``init``); ``encode`` adds the format, member count and weights hash."""
    card = {
        "rgdagger_version": __version__,
        "architecture": ARCHITECTURE,
        "kind": kind,
        "seed": seed,
        "config": dict(config),
        "dataset": None if dataset is None else dict(dataset),
        "parameter_count": parameter_count(int(steer[PARAM_NAMES[0]].shape[0]), safety is not None),
        "metrics": dict(metrics or {}),
        **extra,
    }
    return Checkpoint(steer=steer, safety=safety, card=card)


def parameter_count(members: int, safety: bool) -> dict[str, int]:
    """The card's ``parameter_count``: of one network, and of all (members + safety head)."""
    per = sum(math.prod(shape) for shape in PARAM_SHAPES.values())
    return {"member": per, "total": per * (members + int(safety))}


def card_path(weights: str | Path) -> Path:
    """The card next to ``X.safetensors`` is ``X.json``."""
    return Path(weights).with_suffix(".json")


def weights_path(path: str | Path) -> Path:
    """Accept ``X.safetensors`` or its card ``X.json``; return the weights path."""
    path = Path(path)
    return path.with_suffix(".safetensors") if path.suffix == ".json" else path


def encode(ckpt: Checkpoint) -> tuple[bytes, bytes]:
    """(safetensors bytes, card JSON bytes); the card gets the weights' sha256."""
    tensors = {f"steer.{k}": v.contiguous() for k, v in ckpt.steer.items()}
    if ckpt.safety is not None:
        tensors.update({f"safety.{k}": v.contiguous() for k, v in ckpt.safety.items()})
    # one metadata key: safetensors orders metadata by a hash map, and the same weights
    # must give the same bytes (and sha256)
    weights = save(tensors, metadata={"format": f"{CARD_FORMAT}/{CARD_VERSION}"})
    card = dict(ckpt.card)
    card.setdefault("architecture", ARCHITECTURE)
    card.setdefault("parameter_count", parameter_count(ckpt.members, ckpt.safety is not None))
    card.update(
        format=CARD_FORMAT,
        format_version=CARD_VERSION,
        members=ckpt.members,
        safety_head=ckpt.safety is not None,
        weights_sha256=hashlib.sha256(weights).hexdigest(),
    )
    return weights, (json.dumps(card, indent=2, sort_keys=True) + "\n").encode()


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> Path:
    """Write ``path`` (.safetensors) and its card atomically (temp name, then rename)."""
    path = Path(path)
    if path.suffix != ".safetensors":
        raise CheckpointError(f"{path}: a checkpoint path must end in .safetensors")
    weights, card = encode(ckpt)
    write_bytes_atomic(path, weights, fsync=True)
    write_bytes_atomic(card_path(path), card, fsync=True)
    return path


def check_safetensors(data: bytes, where: str) -> None:
    """Refuse anything that is not a safetensors file, naming pickles explicitly."""
    n = int.from_bytes(data[:8], "little") if len(data) >= 8 else 0
    if 2 <= n <= min(MAX_HEADER, len(data) - 8) and data[8:9] == b"{":
        try:
            json.loads(data[8 : 8 + n])
            return
        except (json.JSONDecodeError, UnicodeDecodeError):
            pass
    if data[:1] == b"\x80" or data[:1] in (b"(", b"}", b"]", b"c"):
        raise CheckpointError(
            f"{where}: this is a Python pickle; refusing to unpickle it "
            "(checkpoints must be safetensors: unpickling runs arbitrary code)"
        )
    if data[:4] == b"PK\x03\x04":
        raise CheckpointError(
            f"{where}: this is a zip archive (a torch.save file, which holds a pickle); "
            "refusing to load it (checkpoints must be safetensors)"
        )
    raise CheckpointError(f"{where}: not a safetensors file (no valid header)")


def decode(weights: bytes, card_bytes: bytes, where: str = "checkpoint") -> Checkpoint:
    """Parse and validate a checkpoint from its two byte strings (e.g. log attachments)."""
    check_safetensors(weights, where)
    try:
        card = json.loads(card_bytes)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{where}: the card is not valid JSON: {exc}") from None
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT:
        raise CheckpointError(f"{where}: the card is not an rgdagger novice card")
    version = card.get("format_version")
    if not isinstance(version, int) or version > CARD_VERSION:
        raise CheckpointError(
            f"{where}: card format_version {version!r} is newer than this reader ({CARD_VERSION})"
        )
    digest = hashlib.sha256(weights).hexdigest()
    if card.get("weights_sha256") != digest:
        raise CheckpointError(
            f"{where}: the card's weights_sha256 does not match the weights file "
            f"({card.get('weights_sha256')} != {digest})"
        )
    try:
        tensors = load(weights)
    except Exception as exc:  # safetensors raises its own error type for damaged files
        raise CheckpointError(f"{where}: damaged safetensors file: {exc}") from None
    unknown = sorted(k for k in tensors if k.partition(".")[0] not in ("steer", "safety"))
    if unknown:
        raise CheckpointError(
            f"{where}: unexpected tensor(s) {', '.join(unknown)} (a checkpoint holds steer.* "
            f"and, with a safety head, safety.* only)"
        )
    steer = _group(tensors, "steer", where)
    safety = _group(tensors, "safety", where)
    if steer is None:
        raise CheckpointError(f"{where}: no steer.* tensors")
    if card.get("safety_head") and safety is None:
        raise CheckpointError(f"{where}: the card says safety_head but no safety.* tensors")
    if safety is not None and not card.get("safety_head"):
        raise CheckpointError(f"{where}: safety.* tensors, but the card's safety_head is false")
    if safety is not None and int(safety[PARAM_NAMES[0]].shape[0]) != 1:
        raise CheckpointError(f"{where}: safety.* tensors must hold one network")
    ckpt = Checkpoint(steer=steer, safety=safety, card=card)
    if card.get("architecture") != ARCHITECTURE:
        raise CheckpointError(
            f"{where}: the card's architecture is {card.get('architecture')!r}, this network is "
            f"{ARCHITECTURE!r}"
        )
    if card.get("members") != ckpt.members:
        raise CheckpointError(
            f"{where}: the card says {card.get('members')} members, the weights hold {ckpt.members}"
        )
    counts = parameter_count(ckpt.members, safety is not None)
    if card.get("parameter_count") != counts:
        raise CheckpointError(
            f"{where}: the card's parameter_count is {card.get('parameter_count')!r}, the "
            f"weights hold {counts!r}"
        )
    for prefix, group in (("steer", steer), ("safety", safety or {})):
        for name, t in group.items():
            if not bool(torch.isfinite(t).all()):
                bad = int((~torch.isfinite(t)).sum())
                raise CheckpointError(
                    f"{where}: tensor {prefix}.{name} holds {bad} non-finite value(s) (NaN or "
                    f"inf): the weights are unusable"
                )
    return ckpt


def _group(
    tensors: dict[str, torch.Tensor], prefix: str, where: str
) -> dict[str, torch.Tensor] | None:
    names = {k[len(prefix) + 1 :] for k in tensors if k.startswith(prefix + ".")}
    if not names:
        return None
    if names != set(PARAM_NAMES):
        extra, missing = sorted(names - set(PARAM_NAMES)), sorted(set(PARAM_NAMES) - names)
        raise CheckpointError(
            f"{where}: {prefix} tensors do not match the Fig. 3.3 network "
            f"(missing {missing}, unexpected {extra})"
        )
    out = {}
    m = None
    for name in PARAM_NAMES:
        t = tensors[f"{prefix}.{name}"]
        m = t.shape[0] if m is None else m
        if tuple(t.shape) != (m, *PARAM_SHAPES[name]) or t.dtype != torch.float32:
            raise CheckpointError(
                f"{where}: {prefix}.{name} has shape {tuple(t.shape)} {t.dtype}, "
                f"expected ({m}, {', '.join(map(str, PARAM_SHAPES[name]))}) float32"
            )
        out[name] = t
    return out


def read_bytes(path: str | Path) -> tuple[bytes, bytes]:
    """The two files of a checkpoint as bytes (to attach to a log, or to decode)."""
    path = weights_path(path)
    card = card_path(path)
    for p in (path, card):
        if not p.is_file():
            raise CheckpointError(f"{p}: checkpoint file not found")
    return path.read_bytes(), card.read_bytes()


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read and validate ``X.safetensors`` with its card ``X.json``."""
    weights, card = read_bytes(path)
    return decode(weights, card, where=str(weights_path(path)))
