"""Index: MCAP logs -> one polars frame, a row per step, no image decoded.

Each log's rows are the reader's ``steps_frame()`` columns plus per-file columns (``file``,
``file_sha256``, ``algorithm``, ``iteration``, ``seed``, ``kind``, ``schema_version``) and a
few derived ones (``track_kind``, ``track_time``, ``has_frame``). The per-log part is cached as
Parquet keyed by the log's sha256 (plus :data:`INDEX_VERSION`), so re-indexing an unchanged log
opens nothing but the cache; the sha256 itself is memoised by (path, size, mtime, inode), so an
unchanged file is not even re-hashed.

``kind`` ("train" for collection drives, "test" for test drives): the log metadata has no such
field, so it is derived from the kinds of the tracks the metadata lists (all "test" -> "test",
else "train"; a file with no track list falls back to the track ids' prefix).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import mmap
import os
import threading
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import polars as pl

from rgdagger.atomic import atomic_write, write_bytes_atomic
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.log_reader import read_step_table, steps_to_frame, update_sha256
from rgdagger.datasets.records import RunMetadata
from rgdagger.errors import DataError, LogError

INDEX_VERSION = 1
"""Layout version of a cached per-log index; part of the cache key."""

FILE_COLUMNS: tuple[str, ...] = (
    "file",
    "file_sha256",
    "algorithm",
    "iteration",
    "seed",
    "kind",
    "schema_version",
)
"""Per-file columns, first in every index frame."""
DERIVED_COLUMNS: tuple[str, ...] = ("track_kind", "track_time", "has_frame")
"""Columns the index adds to the reader's: the track's kind, time since the track start (s),
and whether the step has a camera frame."""

_HASH_BLOCK = 64 << 20


class IndexWarning(UserWarning):
    """A log was indexed although it is damaged (only its good chunks were used)."""


@dataclass(frozen=True)
class LogSummary:
    """What the index knows of one log file (recorded as a source in dataset.json)."""

    file: str
    sha256: str
    algorithm: str
    iteration: int
    seed: int
    kind: str
    schema_version: str
    tool_version: str
    novice_sha256: str
    dt: float
    steps: int
    frames: int
    problems: tuple[str, ...] = ()
    """Damage the reader found (empty for a clean file); the good chunks were used."""
    cached: bool = False
    """The rows came from the cache (the MCAP was not opened)."""

    def as_source(self) -> dict[str, Any]:
        """The JSON form recorded in dataset.json (no ``cached``: it is not provenance)."""
        out = asdict(self)
        out.pop("cached")
        out["problems"] = list(self.problems)
        return out


@dataclass(frozen=True)
class LogIndex:
    """The index of several logs: one frame, and the summary of each log in input order."""

    frame: pl.DataFrame
    logs: tuple[LogSummary, ...]

    def __len__(self) -> int:
        return self.frame.height


# --- hashing and cache ---------------------------------------------------------------------
def file_sha256(*paths: str | os.PathLike) -> str:
    """sha256 (hex) of the files' bytes, back to back (usually one file), hashed where the
    files are mapped (no copy into Python blocks)."""
    h = hashlib.sha256()
    for path in paths:
        with open(path, "rb") as fh:
            if os.fstat(fh.fileno()).st_size:
                with mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
                    update_sha256(h, mapped, _HASH_BLOCK)
    return h.hexdigest()


def default_cache_dir() -> Path:
    """``$RGDAGGER_CACHE_DIR/index``, else ``$XDG_CACHE_HOME/rgdagger/index``, else
    ``~/.cache/rgdagger/index``. Entries are keyed by content hash, so one cache serves every
    run on the machine."""
    root = os.environ.get("RGDAGGER_CACHE_DIR")
    if root:
        return Path(root) / "index"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "rgdagger" / "index"


class IndexCache:
    """Parquet per log, named by sha256 and INDEX_VERSION, plus a JSON sidecar (the summary).

    The sidecar is written after the Parquet file and both atomically (temporary name, then
    rename), so a present sidecar means a complete entry. ``stat/`` memoises path -> sha256 by
    (size, mtime_ns, inode), as git does, so an unchanged log is not re-hashed.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)

    def _stem(self, sha: str) -> Path:
        return self.root / f"{sha}.v{INDEX_VERSION}"

    def load(self, sha: str) -> tuple[pl.DataFrame, dict[str, Any]] | None:
        stem = self._stem(sha)
        side, table = (
            stem.with_suffix(stem.suffix + ".json"),
            stem.with_suffix(stem.suffix + ".parquet"),
        )
        try:
            info = json.loads(side.read_text())
            frame = pl.read_parquet(table)
        except (OSError, ValueError, pl.exceptions.PolarsError):
            return None
        return frame, info

    def store(self, sha: str, frame: pl.DataFrame, info: dict[str, Any]) -> None:
        stem = self._stem(sha)
        table = stem.with_suffix(stem.suffix + ".parquet")
        side = stem.with_suffix(stem.suffix + ".json")
        with atomic_write(table) as tmp:
            frame.write_parquet(tmp, compression="zstd", statistics=False)
        write_bytes_atomic(side, json.dumps(info, sort_keys=True).encode())

    def _stat_path(self, path: Path) -> Path:
        key = hashlib.sha1(str(path.resolve()).encode()).hexdigest()
        return self.root / "stat" / f"{key}.json"

    def sha256(self, path: Path) -> str:
        """The file's sha256, from the stat memo when size, mtime and inode are unchanged."""
        sha, stamp = self.memo(path)
        if sha is None:
            sha = file_sha256(path)
            self.remember(path, stamp, sha)
        return sha

    def memo(self, path: Path) -> tuple[str | None, list[int]]:
        """(the memoised sha256 or None, the file's stamp now: size, mtime, inode)."""
        st = path.stat()
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        try:
            entry = json.loads(self._stat_path(path).read_text())
            if entry.get("stamp") == stamp and isinstance(entry.get("sha256"), str):
                return entry["sha256"], stamp
        except (OSError, ValueError):
            pass
        return None, stamp

    def remember(self, path: Path, stamp: list[int], sha: str) -> None:
        """Memoise ``sha`` for the file as it was at ``stamp`` (taken before hashing)."""
        memo = self._stat_path(path)
        with contextlib.suppress(OSError):  # a read-only cache still indexes, without the memo
            write_bytes_atomic(memo, json.dumps({"stamp": stamp, "sha256": sha}).encode())


# --- one log -------------------------------------------------------------------------------
def file_kind(
    track_kinds: Sequence[str], track_ids: Iterable[str] = ()
) -> Literal["train", "test"]:
    """'test' when every track of the drive is a test track, else 'train'."""
    kinds = list(track_kinds) or [tid.split("-", 1)[0] for tid in track_ids]
    return "test" if kinds and all(k == "test" for k in kinds) else "train"


def _read_log(path: Path, sha: str) -> tuple[pl.DataFrame, dict[str, Any]]:
    """Read the log: (content columns, summary fields). A closed 1.2 log gives its step
    table (one record); any other is opened and its chunks decoded (damage -> good chunks,
    recorded)."""
    with open(path, "rb") as fh:
        if not os.fstat(fh.fileno()).st_size:
            LogReader(path)  # raises: an empty file is no log
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            hashing = _BackgroundHash(buf) if not sha else None
            try:
                read = _read_mapped(buf, str(path))
            finally:  # the thread reads the map: it ends before the map is closed
                digest = hashing.result() if hashing is not None else sha
        finally:
            with contextlib.suppress(BufferError):  # a view still held: unmapped when it goes
                buf.close()
    return _frame_and_info(digest, *read)


class _BackgroundHash:
    """The sha256 of a mapped file, computed on a thread while the caller reads the same map:
    hashlib releases the GIL, so with a free core the hash (1.3 GB/s here: 8.5 ms of a 15 ms
    cold index of a 600-step 480x640 log) costs no wall time."""

    def __init__(self, buf: Any) -> None:
        self._hash = hashlib.sha256()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(buf,), daemon=True)
        self._thread.start()

    def _run(self, buf: Any) -> None:
        try:
            update_sha256(self._hash, buf, _HASH_BLOCK)
        except BaseException as exc:  # re-raised in the caller's thread
            self._error = exc

    def result(self) -> str:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._hash.hexdigest()


def _read_mapped(buf: Any, name: str) -> tuple[RunMetadata, pl.DataFrame, Any, tuple[str, ...]]:
    """(metadata, steps frame, frame steps, problems) of the log in ``buf``: a closed 1.2 log
    from its step table, any other from its chunks (damage: the good chunks, recorded)."""
    fast = read_step_table(buf, name)
    if fast is not None:
        meta = fast.metadata
        return meta, steps_to_frame(fast.table.columns, meta.dt), fast.table.frame_steps, ()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LogWarning)
        with LogReader(buf, allow_damaged=True, name=name) as reader:
            meta = reader.metadata
            steps = reader.steps_frame()
            frame_steps = reader.frame_steps()
            problems = tuple(reader.report.problems)
    for w in caught:
        if not issubclass(w.category, LogWarning):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return meta, steps, frame_steps, problems


def _frame_and_info(
    sha: str, meta: RunMetadata, steps: pl.DataFrame, frame_steps, problems: tuple[str, ...]
) -> tuple[pl.DataFrame, dict[str, Any]]:
    """The index rows of a log's steps, and its summary fields."""
    track_kinds = {t.track_id: t.kind for t in meta.tracks}
    ids = steps["track_id"].unique().to_list() if steps.height else []
    kind = file_kind([t.kind for t in meta.tracks], ids)
    has_frame = pl.Series(
        np.isin(steps["step"].to_numpy(), np.asarray(frame_steps, dtype=np.int64)),
        dtype=pl.Boolean,
    )
    frame = steps.with_columns(
        track_kind=pl.col("track_id").replace_strict(
            track_kinds,
            default=pl.col("track_id").str.split("-").list.first(),
            return_dtype=pl.String,
        ),
        track_time=pl.col("track_step").cast(pl.Float64) * pl.col("dt"),
        has_frame=has_frame,
    ).select(
        pl.lit(sha).alias("file_sha256"),
        pl.lit(meta.algorithm).alias("algorithm"),
        pl.lit(int(meta.iteration), dtype=pl.Int32).alias("iteration"),
        pl.lit(int(meta.seed), dtype=pl.Int64).alias("seed"),
        pl.lit(kind).alias("kind"),
        pl.lit(meta.schema_version).alias("schema_version"),
        pl.all(),
    )
    info = {
        "sha256": sha,
        "algorithm": meta.algorithm,
        "iteration": int(meta.iteration),
        "seed": int(meta.seed),
        "kind": kind,
        "schema_version": meta.schema_version,
        "tool_version": meta.tool_version,
        "novice_sha256": meta.novice_sha256,
        "dt": float(meta.dt),
        "steps": steps.height,
        "frames": len(frame_steps),
        "problems": list(problems),
    }
    return frame, info


def index_log(
    path: str | os.PathLike,
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    strict: bool = False,
) -> tuple[pl.DataFrame, LogSummary]:
    """Index one log: (rows, summary). A damaged log gives its good chunks' rows and an
    IndexWarning (every time, cached or not), or with ``strict`` a LogError."""
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    cache = IndexCache(cache_dir if cache_dir is not None else default_cache_dir())
    # with the cache, the hash comes first (a known content is not read again); without it,
    # the file is hashed after it is read, from the reader's map
    known = cache.sha256(path) if use_cache else ""
    hit = cache.load(known) if use_cache else None
    if hit is not None:
        frame, info = hit
        sha: str = info["sha256"]
        cached = True
    else:
        frame, info = _read_log(path, known)
        sha = info["sha256"]
        cached = False
        if use_cache:
            try:
                cache.store(sha, frame, info)
            except OSError as exc:
                warnings.warn(
                    f"{path}: index cache not written ({exc})", IndexWarning, stacklevel=2
                )
    summary = LogSummary(
        file=str(path),
        sha256=sha,
        algorithm=info["algorithm"],
        iteration=int(info["iteration"]),
        seed=int(info["seed"]),
        kind=info["kind"],
        schema_version=info["schema_version"],
        tool_version=info["tool_version"],
        novice_sha256=info["novice_sha256"],
        dt=float(info["dt"]),
        steps=int(info["steps"]),
        frames=int(info["frames"]),
        problems=tuple(info["problems"]),
        cached=cached,
    )
    if summary.problems and strict:
        raise LogError(f"{path}: damaged log ({'; '.join(summary.problems)})")
    if summary.problems:
        warnings.warn(
            f"{path}: damaged log, indexed its good chunks only ({summary.steps} steps): "
            + "; ".join(summary.problems),
            IndexWarning,
            stacklevel=2,
        )
    return frame.select(pl.lit(str(path)).alias("file"), pl.all()), summary


def check_same_schema(logs: Sequence[LogSummary]) -> None:
    """DataError when the logs are of different schema majors. Minor versions mix: a minor
    only adds fields or changes the file's layout (1.1: frame chunks), and the reader gives the
    columns of its own schema whatever minor wrote the file."""
    majors = sorted({s.schema_version.split(".")[0] for s in logs})
    if len(majors) > 1:
        versions = sorted({s.schema_version for s in logs})
        by = "; ".join(
            f"{v}: " + ", ".join(s.file for s in logs if s.schema_version == v) for v in versions
        )
        raise DataError(
            f"logs of different schema majors ({by}); index or build logs of one schema "
            f"major at a time (re-collect or convert the older ones)"
        )


def find_logs(paths: Iterable[str | os.PathLike], *, include_partial: bool = True) -> list[Path]:
    """The logs named: files as given, folders searched recursively for *.mcap (and, with
    ``include_partial``, *.mcap.partial left by a crash when no complete file of that name
    exists), in order. LogError when a path does not exist or nothing is found. Reports and
    re-scoring leave partial drives out: half a drive would understate falls and t_full."""
    out: list[Path] = []
    names = [Path(p) for p in paths]
    for path in names:
        if path.is_dir():
            found = sorted(path.rglob("*.mcap"))
            complete = set(found)
            found += [
                p for p in sorted(path.rglob("*.mcap.partial"))
                if include_partial and p.with_name(p.name[: -len(".partial")]) not in complete
            ]  # fmt: skip
            out += sorted(found)
        elif path.is_file():
            out.append(path)
        else:
            raise LogError(f"{path}: no such log file or folder")
    if not out:
        where = ", ".join(str(p) for p in names) or "(no paths given)"
        raise LogError(f"no logs found in {where}: expected .mcap files or folders holding them")
    unique: dict[Path, Path] = {}
    for p in out:
        unique.setdefault(p.resolve(), p)
    return list(unique.values())


def index_logs(
    paths: Sequence[str | os.PathLike],
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    strict: bool = False,
) -> LogIndex:
    """Index several logs into one frame (rows in input order, then step order); ``strict``
    refuses a damaged log (see :func:`index_log`)."""
    if not paths:
        raise DataError("no logs given to index")
    seen: dict[str, str] = {}
    frames, logs = [], []
    for p in paths:
        frame, summary = index_log(p, cache_dir=cache_dir, use_cache=use_cache, strict=strict)
        if summary.sha256 in seen:
            raise DataError(
                f"{p}: same content (sha256 {summary.sha256[:12]}) as {seen[summary.sha256]}; "
                f"a log given twice would count its steps twice"
            )
        seen[summary.sha256] = str(p)
        frames.append(frame)
        logs.append(summary)
    check_same_schema(logs)
    try:
        frame = pl.concat(frames, how="vertical")
    except pl.exceptions.PolarsError as exc:  # same version yet other columns: a bug upstream
        raise DataError(f"the logs' step tables do not line up: {exc}") from None
    return LogIndex(frame, tuple(logs))


def write_index(index: LogIndex, out: str | os.PathLike) -> Path:
    """Write the index frame as Parquet (atomically)."""
    out = Path(out)
    with atomic_write(out) as tmp:
        index.frame.write_parquet(tmp, compression="zstd")
    return out
