"""Build: index + select + decode the chosen frames once into a training set directory.

Output (``rgdagger.train.data.TrainingSet`` reads it):

- ``frames.npy``: (N, 66, 200, 3) uint8 RGB, C-contiguous, memory-mappable; larger logged
  frames are cropped and resized like the camera's ``to_network_input``.
- ``manifest.parquet``: a row per frame: ``label`` (float32, the expert's steering),
  ``track_id``, ``iteration`` (i32), ``step`` (i64), ``controller``, ``source_file``,
  ``source_sha256``, ``part`` (i16, bootstrap part), provenance columns and every column a
  filter read.
- ``dataset.json``: ``{"version": 2, "n", "fingerprint", "decoder", "frames_sha256",
  "bootstrap": {"parts", "members", ...}, "selection" (named rule, filters, every stage as
  polars expression text, rows per stage), "config", "sources" (every log, with its hash)}``.

Identity: ``fingerprint`` is the sha256 of what determines the frames: manifest.parquet (every
row's source log sha256 and step), the frames.npy header, and the ``decoder`` record (OpenCV
and rgdagger versions, frame shape). It is the dataset's name in a checkpoint card, and it
costs nothing at build time. The sha256 of frames.npy's own bytes adds about a quarter to a
66x200 build (two cores hash and decode), so it is opt-in: ``build.hash_frames = true``
records it as ``frames_sha256`` (equal to ``sha256sum frames.npy``). ``verify_dataset``
checks either, and with the logs at hand re-decodes the frames and compares them byte for
byte.

Frames are read straight from the logs' frame chunks (schema 1.1), each chunk's CRC checked
first: the index does not read them. A frame chunk that fails its CRC is damage under the one
policy: a warning, and the build starts again without those frames (``strict``: an error).

Incremental (:mod:`~rgdagger.datasets.build_reuse`): frames already decoded in a previous set
(``reuse``; by default the output directory itself when it holds a set) are copied by (source
sha256, step) instead of decoded, so iteration i's build decodes only iteration i's log, and
gives the same bytes as a full rebuild. Decoding (:mod:`~rgdagger.datasets.frame_decoder`) runs
on a thread pool (OpenCV releases the GIL; one OpenCV thread each), and each decoded frame goes
to frames.npy (:mod:`~rgdagger.datasets.frames_file`) by ``pwritev`` straight from OpenCV's
array: no staging buffer, whose fresh pages (a new one per build and thread) cost more than the
copy. The directory is built as ``OUT.partial-XXXX`` and renamed into place when complete. What
a build returns and its summary: :mod:`~rgdagger.datasets.build_result`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from rgdagger import __version__, configlib
from rgdagger.algorithms import split_variant
from rgdagger.config.datasets import BuildConfig, SelectConfig
from rgdagger.datasets.bootstrap import Bootstrap, make_bootstrap
from rgdagger.datasets.build_result import BuildResult, BuildWarning
from rgdagger.datasets.build_reuse import copy_reused, previous_frames, reuse_dir, source_rows
from rgdagger.datasets.frame_decoder import FrameChunkDamaged, decode_rows, decoder_identity
from rgdagger.datasets.frames_file import FrameHasher, FramesFile
from rgdagger.datasets.index import LogIndex, LogSummary, index_logs
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.datasets.select import (
    Selection,
    SelectionResult,
    apply_selection,
    plan_selection,
)
from rgdagger.errors import DataError, LogError
from rgdagger.threads import process_threads

DATASET_VERSION = 2
"""2: ``fingerprint`` + ``decoder`` (+ optional ``frames_sha256``); 1 had ``sha256`` of
manifest.parquet then frames.npy."""
FILES = ("frames.npy", "manifest.parquet", "dataset.json")
MANIFEST_BASE: tuple[str, ...] = (
    "label",
    "track_id",
    "iteration",
    "step",
    "controller",
    "source_file",
    "source_sha256",
    "part",
    "track_index",
    "track_step",
    "sim_time",
    "algorithm",
    "expert_queried",
    "takeover",
    "fall",
)
"""Manifest columns always written (then the columns the selection's filters read)."""


def _json_safe(value: Any) -> Any:
    """inf/nan -> strings so dataset.json is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def dataset_fingerprint(manifest: bytes, header: bytes, decoder: dict[str, Any]) -> str:
    """sha256 of manifest.parquet's bytes, frames.npy's header, then the decoder record as
    sorted compact JSON: the set's identity (the manifest names every row's log and step)."""
    h = hashlib.sha256(manifest)
    h.update(header)
    h.update(json.dumps(decoder, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()


def _manifest(result: SelectionResult, parts: np.ndarray) -> pl.DataFrame:
    frame = result.frame.rename({"file": "source_file", "file_sha256": "source_sha256"})
    used = [
        c
        for c in result.selection.columns_used()
        if c not in ("file", "file_sha256") and c not in MANIFEST_BASE
    ]
    return frame.with_columns(part=pl.Series(parts, dtype=pl.Int16)).select(
        pl.col("label").cast(pl.Float32),
        pl.col("track_id").cast(pl.String),
        pl.col("iteration").cast(pl.Int32),
        pl.col("step").cast(pl.Int64),
        pl.col("controller").cast(pl.String),
        *[pl.col(c) for c in MANIFEST_BASE[5:]],
        *[pl.col(c) for c in used],
    )


def _check_out(out: Path) -> None:
    if out.exists() and not (out / "dataset.json").is_file():
        raise DataError(
            f"{out}: exists and is not a training set (no dataset.json); refusing to replace it"
        )


def build_dataset(
    logs: Sequence[str | os.PathLike],
    out: str | os.PathLike,
    select_name: str,
    select_cfg: SelectConfig | None = None,
    build_cfg: BuildConfig | None = None,
    *,
    reuse: str | os.PathLike | bool | None = True,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    strict: bool = False,
    progress: bool = False,
    extra: Sequence[tuple[str, pl.Expr]] = (),
) -> BuildResult:
    """Index ``logs``, select with ``select_name`` + ``select_cfg``, write the set to ``out``.

    ``reuse``: a previous set's directory whose decoded frames are copied; True (default) uses
    ``out`` when it already holds a set; False or None decodes everything. ``strict``: a
    damaged log is an error (default: its verified chunks are used, with a warning).
    """
    out = Path(out)
    select_cfg = select_cfg or SelectConfig()
    build_cfg = build_cfg or BuildConfig()
    _check_out(out)
    index = index_logs(logs, cache_dir=cache_dir, use_cache=use_cache, strict=strict)
    newest = max(s.iteration for s in index.logs)
    selection = plan_selection(select_name, select_cfg, newest_iteration=newest, extra=extra)
    # _warn_algorithms and previous_frames warn with stacklevel=3: called from here, the
    # warning names this function's caller.
    _warn_algorithms(index.logs, select_name)
    decoder = decoder_identity()
    prev_frames, prev_rows = previous_frames(reuse_dir(reuse, out), decoder)
    out.parent.mkdir(parents=True, exist_ok=True)
    frame = index.frame
    while True:  # again without the frames of a frame chunk found damaged (rare)
        try:
            built = _build_into(out, frame, index, selection, decoder, prev_frames, prev_rows,
                                select_cfg, build_cfg, progress)  # fmt: skip
        except FrameChunkDamaged as exc:
            frame = _without_frames(frame, exc, strict)
            logs_seen = tuple(
                replace(s, problems=(*s.problems, str(exc).split(": ", 1)[1]))
                if s.file == exc.path else s for s in index.logs
            )  # fmt: skip
            index = LogIndex(index.frame, logs_seen)  # dataset.json's sources say it
            continue
        break
    frames, result, boot, manifest = built
    return BuildResult(out, frames.n, frames.fingerprint, frames.frames_sha256, frames.decoded,
                       frames.reused, result, boot, manifest)  # fmt: skip


def _build_into(
    out: Path,
    frame: pl.DataFrame,
    index: LogIndex,
    selection: Selection,
    decoder: dict[str, Any],
    prev_frames: np.ndarray | None,
    prev_rows: Any,
    select_cfg: SelectConfig,
    build_cfg: BuildConfig,
    progress: bool,
) -> tuple[_Frames, SelectionResult, Bootstrap, pl.DataFrame]:
    """Select from ``frame`` (the index's rows), write the set into a temporary directory
    beside ``out`` and move it into place."""
    result = apply_selection(frame, selection)
    boot = _bootstrap(result.frame.height, build_cfg)
    manifest = _manifest(result, boot.row_parts)
    tmp = Path(tempfile.mkdtemp(prefix=f"{out.name}.partial-", dir=out.parent))
    try:
        manifest.write_parquet(tmp / "manifest.parquet", compression="zstd", statistics=False)
        src = source_rows(prev_rows, manifest)
        files = {s.sha256: s.file for s in index.logs}
        frames = _write_frames(tmp, manifest, decoder, prev_frames, src, files, build_cfg, progress)
        info = _dataset_info(frames, decoder, boot, selection, result, index, manifest,
                             select_cfg, build_cfg)  # fmt: skip
        text = json.dumps(_json_safe(info), indent=2, sort_keys=True, allow_nan=False)
        (tmp / "dataset.json").write_text(text + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return frames, result, boot, manifest


def _without_frames(frame: pl.DataFrame, exc: FrameChunkDamaged, strict: bool) -> pl.DataFrame:
    """The index rows with ``has_frame`` false for the frames of the damaged chunk, after a
    warning (the policy: what verifies is used, and said); LogError with ``strict``."""
    if strict:
        raise LogError(str(exc)) from None
    warnings.warn(f"{exc}; the build leaves those frames out", BuildWarning, stacklevel=4)
    lost = (pl.col("file") == exc.path) & pl.col("step").is_in(exc.steps)
    return frame.with_columns(has_frame=pl.col("has_frame") & ~lost)


def _bootstrap(n: int, cfg: BuildConfig) -> Bootstrap:
    """The parts and members of a set of ``n`` rows."""
    return make_bootstrap(
        n, cfg.parts, cfg.members, cfg.seed, cfg.member_fraction, cfg.part_probability
    )


@dataclass(frozen=True)
class _Frames:
    """What writing frames.npy gave: its identity and how its rows were filled."""

    n: int
    fingerprint: str
    frames_sha256: str | None
    decoded: int
    reused: int


def _write_frames(
    tmp: Path,
    manifest: pl.DataFrame,
    decoder: dict[str, Any],
    prev_frames: np.ndarray | None,
    src: np.ndarray,
    files: dict[str, str],
    build_cfg: BuildConfig,
    progress: bool,
) -> _Frames:
    """Write ``tmp/frames.npy`` for ``manifest`` (already written beside it): the rows found in
    the previous set (``src`` >= 0) copied from ``prev_frames``, the others decoded from their
    logs (``files``: sha256 -> path); hashed as they fill when ``build.hash_frames``."""
    n = manifest.height
    frames = FramesFile(tmp / "frames.npy", n)
    try:
        header = frames.header()
        fingerprint = dataset_fingerprint((tmp / "manifest.parquet").read_bytes(), header, decoder)
        hasher = FrameHasher(header, frames) if build_cfg.hash_frames else None
        try:
            reused_rows = copy_reused(prev_frames, src, frames, hasher)
            todo = np.flatnonzero(src < 0)
            threads = process_threads(build_cfg.threads).count  # decoding: one OpenCV thread each
            decoded = decode_rows(frames, manifest, todo, files, threads, progress, hasher)
            frames_sha = hasher.hexdigest() if hasher is not None else None
        except BaseException:
            if hasher is not None:
                hasher.cancel()
            raise
    finally:
        frames.close(fsync=build_cfg.fsync)
    return _Frames(n, fingerprint, frames_sha, decoded, int(reused_rows.size))


def _dataset_info(
    frames: _Frames,
    decoder: dict[str, Any],
    boot: Bootstrap,
    selection: Selection,
    result: SelectionResult,
    index: LogIndex,
    manifest: pl.DataFrame,
    select_cfg: SelectConfig,
    build_cfg: BuildConfig,
) -> dict[str, Any]:
    """The dataset.json record (before ``_json_safe``)."""
    used = {s.sha256 for s in index.logs} & set(manifest["source_sha256"].unique().to_list())
    return {
        "version": DATASET_VERSION,
        "n": frames.n,
        "fingerprint": frames.fingerprint,
        "decoder": decoder,
        "frames_sha256": frames.frames_sha256,
        "frame_shape": list(INPUT_SHAPE),
        "bootstrap": boot.as_dict(),
        "selection": {
            **selection.describe(),
            "counts": [
                {"name": c.name, "mode": c.mode, "before": c.before, "after": c.after}
                for c in result.counts
            ],
            "indexed": result.total,
        },
        "config": {
            "select": configlib.to_dict(select_cfg),
            "build": configlib.to_dict(build_cfg),
        },
        "sources": [dict(s.as_source(), used=s.sha256 in used) for s in index.logs],
        "tool_version": __version__,
    }


def _warn_algorithms(logs: Sequence[LogSummary], name: str) -> None:
    # a budget variant (rg@10) is its algorithm's
    other = [s for s in logs if s.iteration > 0 and s.kind == "train"
             and split_variant(s.algorithm)[0] != name]  # fmt: skip
    if other:
        names = ", ".join(f"{s.file} ({s.algorithm})" for s in other)
        warnings.warn(
            f"selection {name!r} over logs collected by another algorithm: {names}",
            BuildWarning,
            stacklevel=3,
        )


def _replace_dir(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out``; an older set there is removed after the swap."""
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-", dir=out.parent))
        os.replace(out, old / out.name)
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
