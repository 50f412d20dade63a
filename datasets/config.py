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
    chunk_seconds: float = 1.0
    """Target sim-time per zstd chunk: a crash loses at most about this much driving."""

    def __post_init__(self) -> None:
        if not isinstance(self.jpeg_quality, int) or not 1 <= self.jpeg_quality <= 100:
            raise ValueError(f"log.jpeg_quality must be in 1..100, got {self.jpeg_quality!r}")
        if not self.chunk_seconds > 0:
            raise ValueError(f"log.chunk_seconds must be positive, got {self.chunk_seconds!r}")
