"""Config section of the session log (MCAP)."""

from __future__ import annotations

from dataclasses import dataclass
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
    """Target sim-time per zstd chunk: a crash loses at most about this much driving."""
    chunk_max_mib: float = 16.0
    """A chunk also closes when it holds this many MiB (large frames, long steps)."""
    zstd_level: int = 1
    """zstd level of the chunks, -7 (fastest) to 19 (smallest); JPEG frames barely compress."""

    fsync: bool = False
    """Also fsync every chunk (survives power loss, not only a killed process; slower)."""

    def __post_init__(self) -> None:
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
