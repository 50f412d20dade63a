"""Verify a built training set: its shape, its fingerprint, frames.npy's sha256 when recorded,
and (with the logs at hand) every frame re-decoded and compared byte for byte.

The build records the set's ``fingerprint`` (what determines the frames) and, only with
``build.hash_frames``, ``frames_sha256``; re-decoding is the check that needs no stored hash
of the frames: it says whether frames.npy holds what its logs say it should.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from rgdagger.datasets.build import DATASET_VERSION, dataset_fingerprint
from rgdagger.datasets.frame_decoder import decode_rows, decoder_identity
from rgdagger.datasets.frames_file import FramesFile
from rgdagger.datasets.index import file_sha256
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.errors import DataError


@dataclass(frozen=True)
class Check:
    """One verified property: ``ok`` None when it could not be checked (says why)."""

    name: str
    ok: bool | None
    detail: str


@dataclass(frozen=True)
class VerifyReport:
    root: Path
    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        """No check failed (skipped ones do not count)."""
        return all(c.ok is not False for c in self.checks)

    @property
    def bytes_checked(self) -> bool:
        """Some check read frames.npy's bytes (frames_sha256 or the re-decode), not only its
        header: without one, a set whose frames were overwritten still verifies."""
        reading = ("frames_sha256", "frames = logs")
        return any(c.ok is True for c in self.checks if c.name in reading)

    def table(self) -> str:
        """Markdown table: check, result, detail (and a note when no check read the frames)."""
        mark = {True: "ok", False: "FAILED", None: "skipped"}
        rows = [f"| {c.name} | {mark[c.ok]} | {c.detail} |" for c in self.checks]
        lines = [f"{self.root}:", "| check | result | detail |", "|---|---|---|", *rows]
        if self.ok and not self.bytes_checked:
            lines.append("note: no check read the frames themselves (pass --decode)")
        return "\n".join(lines)


def _info(root: Path) -> dict[str, Any]:
    path = root / "dataset.json"
    if not path.is_file():
        raise DataError(f"{root}: not a training set (no dataset.json)")
    try:
        info = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DataError(f"{path}: not valid JSON: {exc}") from None
    version = info.get("version") if isinstance(info, dict) else None
    if not isinstance(version, int) or not 1 <= version <= DATASET_VERSION:
        raise DataError(
            f"{path}: unsupported version {version!r} (this tool knows 1..{DATASET_VERSION})"
        )
    return info


def _frames(root: Path, n: int) -> tuple[np.memmap | None, Check]:
    path = root / "frames.npy"
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)  # fmt: skip
            shape, _, dtype = read(fh)
            offset = fh.tell()
        need = offset + int(np.prod(shape)) * dtype.itemsize
        if path.stat().st_size != need:
            return None, Check(
                "shape", False,
                f"frames.npy holds {path.stat().st_size} bytes; its header ({dtype} {shape}) "
                f"needs {need} (truncated or padded)",
            )  # fmt: skip
        frames = np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        return None, Check("shape", False, f"frames.npy does not open: {exc}")
    want = (n, *INPUT_SHAPE)
    if frames.dtype != np.uint8 or frames.shape != want:
        return None, Check(
            "shape", False, f"frames.npy is {frames.dtype} {frames.shape}, expected uint8 {want}"
        )
    return frames, Check("shape", True, f"{n} frames of {INPUT_SHAPE}, as the manifest says")


def _identity(root: Path, info: dict[str, Any], header: bytes) -> Check:
    if info["version"] == 1:  # sha256 of manifest.parquet then frames.npy
        got = file_sha256(root / "manifest.parquet", root / "frames.npy")
        want, what = info.get("sha256"), "sha256 (version 1)"
        covers = "manifest.parquet and frames.npy"
    else:
        manifest = (root / "manifest.parquet").read_bytes()
        got = dataset_fingerprint(manifest, header, info.get("decoder") or {})
        want, what = info.get("fingerprint"), "fingerprint"
        covers = "manifest, header and decoder"
    if got == want:
        return Check(what, True, f"{got[:16]}... matches {covers}")
    return Check(what, False, f"recorded {str(want)[:16]}..., recomputed {got[:16]}...")


def _frames_hash(root: Path, info: dict[str, Any]) -> Check:
    want = info.get("frames_sha256")
    if not want:
        return Check("frames_sha256", None, "not recorded (build.hash_frames = false)")
    got = file_sha256(root / "frames.npy")
    if got == want:
        return Check("frames_sha256", True, f"{got[:16]}... matches frames.npy")
    return Check("frames_sha256", False, f"recorded {want[:16]}..., frames.npy has {got[:16]}...")


def _log_files(
    info: dict[str, Any], logs: Sequence[str | os.PathLike], wanted: set[str]
) -> dict[str, str]:
    """source sha256 -> a readable file with those bytes, for the ``wanted`` hashes: ``logs``
    first, then the paths dataset.json recorded; stops hashing once all are found."""

    found: dict[str, str] = {}
    for path in [*map(str, logs), *(s.get("file", "") for s in info.get("sources", []))]:
        if wanted <= found.keys():
            break
        if path and os.path.isfile(path):
            found.setdefault(file_sha256(path), path)
    return found


def _redecode(
    root: Path,
    info: dict[str, Any],
    frames: np.ndarray,
    logs: Sequence[str | os.PathLike],
    threads: int,
    progress: bool,
) -> Check:
    manifest = pl.read_parquet(
        root / "manifest.parquet", columns=["source_sha256", "step", "sim_time"]
    )
    wanted = set(manifest["source_sha256"].unique().to_list())
    files = _log_files(info, logs, wanted)
    missing = sorted(wanted - set(files))
    if missing:  # asked for and not done: a failure, not a skip
        return Check(
            "frames = logs", False,
            f"cannot re-decode: {len(missing)} source log(s) not found "
            f"(sha256 {missing[0][:12]}...); pass --logs",
        )  # fmt: skip
    # next to the set (its disk, not a RAM-backed /tmp), removed afterwards
    tmp = Path(tempfile.mkdtemp(prefix=f".{root.name}.verify-", dir=root.parent))
    try:
        fresh = FramesFile(tmp / "frames.npy", manifest.height)
        try:
            decode_rows(fresh, manifest, np.arange(manifest.height), files, threads, progress)
        except DataError as exc:  # e.g. a step the log does not hold: this check fails
            return Check("frames = logs", False, f"cannot re-decode: {exc}")
        finally:
            fresh.close(fsync=False)
        again = np.load(tmp / "frames.npy", mmap_mode="r")
        bad: list[np.ndarray] = []
        for a in range(0, manifest.height, 1024):
            diff = again[a : a + 1024] != frames[a : a + 1024]
            bad.append(a + np.flatnonzero(diff.reshape(diff.shape[0], -1).any(axis=1)))
        rows = np.concatenate(bad) if bad else np.zeros(0, np.int64)
        del again
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if rows.size == 0:
        return Check("frames = logs", True, f"all {manifest.height} frames re-decoded, identical")
    note = ""
    if info.get("decoder") != decoder_identity():
        note = f"; the set was decoded by {info.get('decoder')}, this is {decoder_identity()}"
    shown = ", ".join(map(str, rows[:5].tolist())) + (", ..." if rows.size > 5 else "")
    detail = f"{rows.size} row(s) differ from their logs ({shown}){note}"
    return Check("frames = logs", False, detail)


def verify_dataset(
    root: str | os.PathLike,
    *,
    decode: bool = False,
    logs: Sequence[str | os.PathLike] = (),
    threads: int = 2,
    progress: bool = False,
) -> VerifyReport:
    """Check the set at ``root``; DataError only when it is not a readable set at all."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads!r}")
    root = Path(root)
    info = _info(root)
    try:
        n = pl.scan_parquet(root / "manifest.parquet").select(pl.len()).collect().item()
    except (OSError, pl.exceptions.PolarsError) as exc:
        raise DataError(f"{root / 'manifest.parquet'}: cannot read: {exc}") from None
    checks = []
    if info.get("n") != n:
        checks.append(Check("n", False, f"dataset.json says {info.get('n')}, manifest has {n}"))
    frames, shape = _frames(root, n)
    checks.append(shape)
    if frames is not None:
        with open(root / "frames.npy", "rb") as fh:
            header = fh.read(int(frames.offset))
        checks += [_identity(root, info, header), _frames_hash(root, info)]
        if decode:
            checks.append(_redecode(root, info, frames, logs, threads, progress))
        else:
            checks.append(Check("frames = logs", None, "not asked (--decode re-decodes them)"))
    return VerifyReport(root, tuple(checks))
