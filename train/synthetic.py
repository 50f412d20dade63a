"""A small synthetic training set in the built-set format, for tests and benchmarks.

Each frame is a track-coloured noisy background with one bright vertical bar; the steering
label is a linear function of the bar's column, so a network can learn it from pixels.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import polars as pl

from rgdagger.datasets.build import dataset_fingerprint
from rgdagger.datasets.network_input import INPUT_SHAPE

BAR_WIDTH = 8


def bar_frames(
    columns: np.ndarray, backgrounds: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """(N,) bar columns and (N, 3) background colours -> (N, 66, 200, 3) uint8 frames."""
    h, w, _ = INPUT_SHAPE
    n = len(columns)
    noise = rng.integers(-20, 21, size=(n, h, w, 1), dtype=np.int16)
    frames = np.clip(backgrounds[:, None, None, :].astype(np.int16) + noise, 0, 255)
    cols = np.arange(w)[None, :]
    bar = (cols >= columns[:, None]) & (cols < columns[:, None] + BAR_WIDTH)  # (N, W)
    frames = np.where(bar[:, None, :, None], np.int16(250), frames)
    return frames.astype(np.uint8)


def bar_label(columns: np.ndarray) -> np.ndarray:
    """Steering for a bar at ``columns``: -0.9 at the far left, +0.9 at the far right."""
    w = INPUT_SHAPE[1]
    return (0.9 * (2.0 * columns / (w - BAR_WIDTH) - 1.0)).astype(np.float32)


def draw_bootstrap(
    part_sizes: np.ndarray,
    members: int,
    rng: np.random.Generator,
    fraction: float = 0.8,
    p: float = 0.5,
) -> list[list[int]]:
    """Thesis 3.5: each member draws parts (each with probability p, with replacement)
    until it holds ``fraction`` of the frames."""
    total = float(part_sizes.sum())
    out = []
    for _ in range(members):
        chosen: list[int] = []
        size = 0.0
        while size < fraction * total:
            for part in rng.permutation(len(part_sizes)):
                if rng.random() < p:
                    chosen.append(int(part))
                    size += part_sizes[part]
                    if size >= fraction * total:
                        break
        out.append(sorted(chosen))
    return out


def write_training_set(
    root: str | Path,
    frames: np.ndarray,
    labels: np.ndarray,
    track_ids: list[str] | np.ndarray,
    steps: np.ndarray,
    parts: np.ndarray,
    bootstrap: list[list[int]],
) -> Path:
    """Write a set in the built-set format (frames.npy, manifest.parquet, dataset.json)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    n = len(labels)
    np.save(root / "frames.npy", np.ascontiguousarray(frames, dtype=np.uint8))
    manifest = pl.DataFrame(
        {
            "label": np.asarray(labels, dtype=np.float32),
            "track_id": [str(t) for t in track_ids],
            "iteration": np.zeros(n, dtype=np.int32),
            "step": np.asarray(steps, dtype=np.int64),
            "controller": ["expert"] * n,
            "source_file": ["synthetic"] * n,
            "source_sha256": [""] * n,
            "part": np.asarray(parts, dtype=np.int16),
        }
    )
    manifest.write_parquet(root / "manifest.parquet")
    frames_file = (root / "frames.npy").read_bytes()
    header = frames_file[: len(frames_file) - n * int(np.prod(INPUT_SHAPE))]
    frames_sha = hashlib.sha256(frames_file).hexdigest()
    # frames made here, not decoded from logs: their hash is the recipe the fingerprint names
    decoder = {"synthetic": "rgdagger.train.synthetic", "frames_sha256": frames_sha}
    k = int(np.max(parts)) + 1 if n else 0
    info = {
        "version": 2,
        "n": n,
        "fingerprint": dataset_fingerprint(
            (root / "manifest.parquet").read_bytes(), header, decoder
        ),
        "decoder": decoder,
        "frames_sha256": frames_sha,
        "bootstrap": {"parts": k, "members": bootstrap},
        "selection": {"synthetic": True},
        "config": {},
    }
    (root / "dataset.json").write_text(json.dumps(info, indent=2))
    return root


def make_synthetic_set(
    root: str | Path,
    n: int = 64,
    tracks: int = 4,
    parts: int = 5,
    members: int = 3,
    seed: int = 0,
) -> Path:
    """A learnable set of ``n`` frames over ``tracks`` tracks, with ``parts`` bootstrap parts."""
    rng = np.random.default_rng(seed)
    w = INPUT_SHAPE[1]
    track_of = np.sort(rng.integers(0, tracks, size=n))
    track_of[:tracks] = np.arange(tracks)  # every track has frames
    track_of.sort()
    colours = rng.integers(30, 180, size=(tracks, 3))
    columns = rng.integers(0, w - BAR_WIDTH + 1, size=n)
    frames = bar_frames(columns, colours[track_of], rng)
    steps = np.zeros(n, dtype=np.int64)
    for t in range(tracks):
        rows = np.flatnonzero(track_of == t)
        steps[rows] = np.arange(len(rows))
    part = (np.arange(n) * parts // n).astype(np.int16)
    sizes = np.bincount(part, minlength=parts)
    boot = draw_bootstrap(sizes, members, rng)
    ids = [f"synthetic-{t:02d}" for t in track_of]
    return write_training_set(root, frames, bar_label(columns), ids, steps, part, boot)
