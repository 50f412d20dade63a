"""Config sections of the data stage: the session log (MCAP), the user's selection filters on
top of an algorithm's named selection, and how a training set is built."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class LogConfig:
    """How drives are written to MCAP."""

    image_format: Literal["jpeg", "png"] = "jpeg"
    """Camera frame encoding: JPEG (default) or lossless PNG."""
    jpeg_quality: int = 90
    """JPEG quality, 1-100."""
    png_compression: int = 3
    """PNG zlib level, 0-9 (higher: smaller and slower)."""
    chunk_seconds: float = 1.0
    """Sim-time per zstd chunk: a killed drive loses at most this much driving (the open
    chunk's steps and the step in flight; a chunk is written when one more step would pass it)."""
    chunk_max_mib: float = 16.0
    """A chunk also closes when it holds this many MiB (large frames, long steps)."""
    zstd_level: int = 1
    """zstd level of the chunks, -7 (fastest) to 19 (smallest); JPEG frames barely compress."""

    fsync: bool = False
    """Also fsync every chunk (survives power loss, not only a killed process; slower)."""
    writer: Literal["inline", "process"] = "inline"
    """Where the file side runs (the frames' JPEG, chunks, zstd, writes): in the drive's
    process, or in a writer process of its own, which takes that work off the drive where a
    core is free (not under ``make -j2`` on two cores, where it costs more than it saves). The
    bytes are the same; a killed drive loses nothing it handed over."""

    def __post_init__(self) -> None:
        if self.writer not in ("inline", "process"):
            raise ValueError(f"log.writer must be 'inline' or 'process', got {self.writer!r}")
        if self.image_format not in ("jpeg", "png"):
            raise ValueError(f"log.image_format must be 'jpeg' or 'png', got {self.image_format!r}")
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"log.jpeg_quality must be in 1..100, got {self.jpeg_quality!r}")
        if not isinstance(self.png_compression, int) or not 0 <= self.png_compression <= 9:
            raise ValueError(f"log.png_compression must be in 0..9, got {self.png_compression!r}")
        if not self.chunk_seconds > 0:
            raise ValueError(f"log.chunk_seconds must be positive, got {self.chunk_seconds!r}")
        if not self.chunk_max_mib > 0:
            raise ValueError(f"log.chunk_max_mib must be positive, got {self.chunk_max_mib!r}")
        if not isinstance(self.zstd_level, int) or not -7 <= self.zstd_level <= 19:
            raise ValueError(f"log.zstd_level must be in -7..19, got {self.zstd_level!r}")


# --- user filters --------------------------------------------------------------------------
@dataclass(frozen=True)
class SelectConfig:
    """User filters, applied after the algorithm's named selection (all must hold)."""

    upto: int | None = None
    """Aggregate iterations 0..upto (D <- D ∪ D_i); default: the newest iteration in the logs."""
    iterations: tuple[int, ...] = ()
    """Keep only these iterations (empty: all up to `upto`); naming them can drop the base."""
    tracks: tuple[str, ...] = ()
    """Keep only these track ids (empty: all)."""
    controller: Literal["any", "expert", "novice"] = "any"
    """Keep only steps this controller drove."""
    time: tuple[tuple[float, float], ...] = ()
    """Sim-time windows [start, end) in s (tracks laid end to end); a step in any is kept."""
    track_time: tuple[tuple[float, float], ...] = ()
    """Windows [start, end) of time since the track's start, s; a step in any is kept."""
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    """Column -> [low, high] (inclusive; inf/-inf for open ends), e.g. signal_lane = [0.3, 1]."""
    drop_after_takeover: int = 0
    """Drop the first k expert-controlled steps of each takeover (the takeover step counts):
    the expert's reaction lag (thesis 3.5)."""
    add_before_takeover: int = 0
    """Add the n steps before each takeover (the lead-up to a mistake) where the expert was
    queried (they need its label)."""
    falls: Literal["keep", "exclude", "only"] = "keep"
    """Steps where the car left the road: keep them, exclude them, or keep only them."""
    dedup: bool = False
    """Drop a row whose pose and label fall in the same cells as the previous selected row's
    (same track): near-identical consecutive frames, e.g. a stopped car."""
    dedup_position_m: float = 0.05
    """De-duplication cell size of x and y, m."""
    dedup_yaw_rad: float = 0.01
    """De-duplication cell size of yaw, rad."""
    dedup_steer: float = 0.01
    """De-duplication cell size of the label."""
    where: str = ""
    """An extra condition as a polars SQL expression, e.g. "signal_lane > 0.3 AND NOT fall"."""

    def __post_init__(self) -> None:
        for name in ("drop_after_takeover", "add_before_takeover"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"select.{name} must be an integer >= 0, got {v!r}")
        if self.upto is not None and self.upto < 0:
            raise ValueError(f"select.upto must be >= 0, got {self.upto!r}")
        if self.controller not in ("any", "expert", "novice"):
            raise ValueError(
                f"select.controller must be any, expert or novice, got {self.controller!r}"
            )
        if self.falls not in ("keep", "exclude", "only"):
            raise ValueError(f"select.falls must be keep, exclude or only, got {self.falls!r}")
        for name in ("time", "track_time"):
            for lo, hi in getattr(self, name):
                if not (lo < hi) or math.isnan(lo) or math.isnan(hi):
                    raise ValueError(f"select.{name}: window [{lo}, {hi}) is empty")
        for col, (lo, hi) in self.ranges.items():
            if not (lo <= hi):
                raise ValueError(f"select.ranges.{col}: [{lo}, {hi}] is empty")
        for name in ("dedup_position_m", "dedup_yaw_rad", "dedup_steer"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"select.{name} must be positive, got {v!r}")


@dataclass(frozen=True)
class BuildConfig:
    """How a training set is built (the selection is SelectConfig)."""

    members: int = 10
    """Bootstrap members recorded for an ensemble (thesis: 10); a single network ignores them."""
    parts: int = 10
    """Bootstrap parts K the data is split into (thesis: one per member)."""
    member_fraction: float = 0.8
    """Share of the data each member trains on (thesis: 80%)."""
    part_probability: float = 0.5
    """Chance a member takes a part on each pass (thesis: 50%)."""
    seed: int = 0
    """Seed of the bootstrap parts and draws."""
    threads: int = 0
    """Decoding threads (one OpenCV thread each); 0: the thread rule (rgdagger.threads): the
    executor's slot (OMP_NUM_THREADS), else the cores shared among make's -jN jobs, else
    every core."""
    fsync: bool = False
    """Also fsync frames.npy before the rename (survives power loss, not only a killed
    process; slower), as log.fsync does for the logs."""
    hash_frames: bool = False
    """Also record frames_sha256, the sha256 of frames.npy's bytes, for archiving or moving a
    set between machines (one sha256 pass: about 25 µs per 66x200 frame of CPU)."""

    def __post_init__(self) -> None:
        if self.members < 1:  # 0 wrote a set no ensemble can train on, with exit status 0
            raise ValueError(f"build.members must be >= 1, got {self.members!r}")
        if self.parts < 1:
            raise ValueError(f"build.parts must be >= 1, got {self.parts!r}")
        if not 0 < self.member_fraction <= 1:
            raise ValueError(
                f"build.member_fraction must be in (0, 1], got {self.member_fraction!r}"
            )
        if not 0 < self.part_probability <= 1:
            raise ValueError(
                f"build.part_probability must be in (0, 1], got {self.part_probability!r}"
            )
        if not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"build.threads must be an integer >= 0, got {self.threads!r}")
