"""Incremental builds: frames already decoded in a previous training set are copied.

A previous set (``reuse``; by default the output directory itself when it holds a set) gives
its frames by (source sha256, step); a new build copies those rows instead of decoding them,
so iteration i's build decodes only iteration i's log and gives the same bytes as a full
rebuild. Only frames made by the same decoder (:func:`~rgdagger.datasets.frame_decoder.
decoder_identity`) are reused.
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from rgdagger.datasets.build_result import BuildWarning
from rgdagger.datasets.frames_file import FrameHasher, FramesFile
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.errors import DataError

_COPY_ROWS = 1024
"""Reused rows copied per ``write_frames`` call."""


def reuse_dir(reuse: str | os.PathLike | bool | None, out: Path) -> Path | None:
    """The previous set a build reuses: ``out`` itself for True when it holds a set, none for
    False or None, else the given directory."""
    if reuse is True:
        return out if (out / "dataset.json").is_file() else None
    if reuse in (False, None):
        return None
    assert not isinstance(reuse, bool)  # True and False were handled above
    return Path(reuse)


def previous_frames(
    reuse: Path | None, decoder: dict[str, Any]
) -> tuple[np.ndarray | None, dict[tuple[str, int], int]]:
    """The previous set's frames and (source_sha256, step) -> row, or (None, {}); also
    (None, {}) with a BuildWarning when another decoder made them."""
    if reuse is None:
        return None, {}
    if not (reuse / "dataset.json").is_file():
        raise DataError(f"--reuse {reuse}: not a training set (no dataset.json)")
    try:
        theirs = json.loads((reuse / "dataset.json").read_text()).get("decoder")
    except (OSError, ValueError, AttributeError) as exc:
        raise DataError(f"--reuse {reuse}: cannot read dataset.json: {exc}") from None
    if theirs != decoder:
        warnings.warn(
            f"--reuse {reuse}: its frames were decoded by {theirs or 'an unrecorded decoder'}, "
            f"not {decoder}; decoding every frame again",
            BuildWarning,
            stacklevel=3,
        )
        return None, {}
    try:
        frames = np.load(reuse / "frames.npy", mmap_mode="r", allow_pickle=False)
        prev = pl.read_parquet(reuse / "manifest.parquet", columns=["source_sha256", "step"])
    except (OSError, ValueError, pl.exceptions.PolarsError) as exc:
        raise DataError(f"--reuse {reuse}: cannot read the previous set: {exc}") from None
    if (
        frames.dtype != np.uint8
        or frames.shape[1:] != INPUT_SHAPE
        or frames.shape[0] != prev.height
    ):
        raise DataError(
            f"--reuse {reuse}: frames.npy {frames.dtype} {frames.shape} does not match its "
            f"manifest ({prev.height} rows of {INPUT_SHAPE})"
        )
    keys = zip(prev["source_sha256"].to_list(), prev["step"].to_list(), strict=True)
    return frames, {k: i for i, k in enumerate(keys)}


def source_rows(prev_rows: dict[tuple[str, int], int], manifest: pl.DataFrame) -> np.ndarray:
    """(n,) the previous set's row of each manifest row's (source sha256, step), -1 if none."""
    shas = manifest["source_sha256"].to_list()
    steps = manifest["step"].to_list()
    return np.fromiter(
        (prev_rows.get(k, -1) for k in zip(shas, steps, strict=True)), np.int64, count=len(shas)
    )


def copy_reused(
    prev_frames: np.ndarray | None,
    src: np.ndarray,
    frames: FramesFile,
    hasher: FrameHasher | None,
) -> np.ndarray:
    """Copy the rows found in the previous set (``src >= 0``) into ``frames``; those rows."""
    reused_rows = np.flatnonzero(src >= 0)
    if prev_frames is not None:
        for a in range(0, reused_rows.size, _COPY_ROWS):
            rows = reused_rows[a : a + _COPY_ROWS]
            frames.write_frames(rows.tolist(), list(prev_frames[src[rows]]))
            if hasher is not None:
                hasher.mark(rows)
    return reused_rows
