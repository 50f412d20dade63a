"""Reading a built training set, the validation split by step blocks and the bootstrap members.

A training set is a directory with ``frames.npy`` (N, 66, 200, 3) uint8, memory-mapped so
that a batch reads only its own frames; ``manifest.parquet`` (a row per frame: ``label``,
``track_id``, ``step``, ``part``, provenance) and ``dataset.json`` (version, n, fingerprint and the
bootstrap: ``{"parts": K, "members": [[part ids...], ...]}``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.errors import DataError

DATASET_VERSION = 2
"""Newest dataset.json version this reader understands (1 named a set by ``sha256``)."""

MANIFEST_COLUMNS = ("label", "track_id", "step", "part")
"""Manifest columns the trainer reads (the file has more: provenance)."""


@dataclass(frozen=True)
class TrainingSet:
    """An opened training set: memory-mapped frames and the manifest columns as arrays."""

    root: Path
    frames: np.ndarray
    """(N, 66, 200, 3) uint8, memory-mapped read-only."""
    labels: np.ndarray
    """(N,) float32 expert steering."""
    track_ids: np.ndarray
    """(N,) str."""
    steps: np.ndarray
    """(N,) int64."""
    parts: np.ndarray
    """(N,) int64 bootstrap part of each row."""
    info: dict[str, Any]
    """dataset.json."""
    iterations: np.ndarray | None = None
    """(N,) int64 DAgger iteration of each row (None: all from one)."""

    @property
    def row_iterations(self) -> np.ndarray:
        """(N,) the iteration of each row (zeros when the manifest has none)."""
        if self.iterations is None:
            return np.zeros(len(self.labels), dtype=np.int64)
        return self.iterations

    def __len__(self) -> int:
        return int(self.labels.shape[0])

    @property
    def fingerprint(self) -> str | None:
        """The set's identity (version 1 sets: their ``sha256``)."""
        return self.info.get("fingerprint") or self.info.get("sha256")

    @property
    def bootstrap_members(self) -> list[list[int]]:
        return [list(m) for m in (self.info.get("bootstrap") or {}).get("members", [])]

    @classmethod
    def open(cls, root: str | Path) -> TrainingSet:
        """Open ``root``; every problem is a DataError naming the file and what is wrong."""
        root = Path(root)
        if not root.is_dir():
            raise DataError(f"{root}: training set directory not found")
        paths = {n: root / n for n in ("frames.npy", "manifest.parquet", "dataset.json")}
        for name, path in paths.items():
            if not path.is_file():
                raise DataError(f"{root}: not a training set ({name} missing)")
        try:
            info = json.loads(paths["dataset.json"].read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{paths['dataset.json']}: not valid JSON: {exc}") from None
        if not isinstance(info, dict):
            raise DataError(f"{paths['dataset.json']}: expected a JSON object")
        version = info.get("version")
        if not isinstance(version, int) or version > DATASET_VERSION or version < 1:
            raise DataError(
                f"{paths['dataset.json']}: unsupported version {version!r} "
                f"(this reader knows 1..{DATASET_VERSION})"
            )
        try:
            frames = np.load(paths["frames.npy"], mmap_mode="r", allow_pickle=False)
        except ValueError as exc:
            raise DataError(f"{paths['frames.npy']}: not a plain .npy array: {exc}") from None
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[1:] != INPUT_SHAPE:
            h, w, c = INPUT_SHAPE
            raise DataError(
                f"{paths['frames.npy']}: expected uint8 (N, {h}, {w}, {c}), "
                f"got {frames.dtype} {frames.shape}"
            )
        try:
            manifest = pl.read_parquet(paths["manifest.parquet"], columns=list(MANIFEST_COLUMNS))
        except Exception as exc:  # polars raises several types for bad/missing columns
            raise DataError(
                f"{paths['manifest.parquet']}: cannot read {MANIFEST_COLUMNS}: {exc}"
            ) from None
        n = manifest.height
        if n == 0:
            raise DataError(f"{root}: the training set is empty (0 frames)")
        if frames.shape[0] != n or info.get("n", n) != n:
            raise DataError(
                f"{root}: frames.npy has {frames.shape[0]} frames, manifest {n} rows, "
                f"dataset.json n={info.get('n')}"
            )
        labels = manifest["label"].cast(pl.Float32).to_numpy()
        if not np.all(np.isfinite(labels)) or np.abs(labels).max() > 1.0:
            raise DataError(f"{paths['manifest.parquet']}: labels must be finite and in [-1, 1]")
        parts = manifest["part"].cast(pl.Int64).to_numpy()
        if parts.min() < 0:
            raise DataError(f"{paths['manifest.parquet']}: negative bootstrap part {parts.min()}")
        return cls(
            root=root,
            frames=frames,
            labels=np.ascontiguousarray(labels, dtype=np.float32),
            track_ids=manifest["track_id"].cast(pl.String).to_numpy(),
            steps=manifest["step"].cast(pl.Int64).to_numpy(),
            parts=parts,
            info=info,
            iterations=manifest["iteration"].cast(pl.Int64).to_numpy()
            if "iteration" in manifest.columns
            else None,
        )


@dataclass(frozen=True)
class Split:
    """Row indices of the training and validation frames, and how groups were formed."""

    train: np.ndarray
    val: np.ndarray
    by: str
    """'block' (blocks of steps within each track and iteration) or 'none'."""
    val_groups: tuple[str, ...]


def split_by_blocks(
    track_ids: np.ndarray,
    steps: np.ndarray,
    iterations: np.ndarray,
    val_fraction: float,
    seed: int,
    block_steps: int = 100,
) -> Split:
    """Hold out contiguous blocks of steps, about ``val_fraction`` of every iteration's rows.

    A group is ``block_steps`` consecutive steps of one track in one iteration, so no frame's
    near-twin sits on the other side (frames leak only at block edges). Groups are drawn in a
    seeded order per iteration while they fit that iteration's budget, so the newest DAgger
    data stays ~85% in training. Holding out whole tracks instead would, with the thesis's
    ten training tracks driven again every iteration, drop every iteration's data of the
    held-out tracks, and the small per-iteration sets all fit the budget, so none of D_i
    would reach training.
    """
    n = len(track_ids)
    all_rows = np.arange(n)
    if val_fraction <= 0 or n < 2:
        return Split(all_rows, all_rows[:0], "none", ())
    blocks = (np.asarray(steps, dtype=np.int64) // max(1, block_steps)).astype(str)
    iters = np.asarray(iterations, dtype=np.int64)
    keys = np.char.add(np.char.add(np.char.add(iters.astype(str), "/"), track_ids.astype(str)),
                       np.char.add("#", blocks))  # fmt: skip
    groups, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    group_iter = np.zeros(len(groups), dtype=np.int64)
    group_iter[inverse] = iters
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    chosen: list[int] = []
    for it in np.unique(group_iter):
        members = np.flatnonzero(group_iter == it)
        budget = val_fraction * counts[members].sum()
        total = 0
        for g in rng.permutation(members):
            if total + counts[g] <= budget and len(chosen) < len(groups) - 1:
                chosen.append(int(g))
                total += counts[g]
    if not chosen:
        return Split(all_rows, all_rows[:0], "none", ())
    val_mask = np.isin(inverse, chosen)
    return Split(all_rows[~val_mask], all_rows[val_mask], "block", tuple(sorted(groups[chosen])))


def member_rows(
    train_rows: np.ndarray,
    parts: np.ndarray,
    bootstrap: list[list[int]],
    members: int,
) -> list[np.ndarray]:
    """Training rows of each member: all of them for one network, else its bootstrap parts.

    A part listed twice in a member's draw (sampling with replacement) gives its rows twice.
    """
    if members == 1:
        return [train_rows]
    if len(bootstrap) < members:
        raise DataError(
            f"the training set has bootstrap parts for {len(bootstrap)} members, "
            f"{members} were asked for (rebuild the set with more members)"
        )
    row_parts = parts[train_rows]
    out = []
    for m in range(members):
        if not bootstrap[m]:
            raise DataError(f"bootstrap member {m} lists no parts")
        ids, mult = np.unique(np.asarray(bootstrap[m], dtype=np.int64), return_counts=True)
        weight = np.zeros(int(max(ids.max(), row_parts.max())) + 1, dtype=np.int64)
        weight[ids] = mult
        rows = np.repeat(train_rows, weight[row_parts])
        if rows.size == 0:
            raise DataError(f"bootstrap member {m} has no training rows (parts {bootstrap[m]})")
        out.append(rows)
    return out
