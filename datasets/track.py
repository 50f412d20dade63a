"""A road: a seeded, uniformly sampled centreline with its width and visual theme.

The log contract owns this description (a log records the road it was driven on); generation
lives in ``rgdagger.collect.tracks`` and queries in ``rgdagger.collect.geometry``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

TrackKind = Literal["base", "train", "test"]


@dataclass(frozen=True, eq=False)
class Track:
    """One road. Arrays are read-only; ``points[i]`` is ``s[i]`` metres along the road."""

    track_id: str
    """Stable name, e.g. 'train-000123' (kind and seed)."""
    kind: TrackKind
    """Which seed stream made it: base, train or test."""
    seed: int
    """The seed the road and its look were generated from."""
    points: np.ndarray
    """(N, 2) float64 centreline, metres, uniformly spaced by ``spacing``."""
    heading: np.ndarray
    """(N,) float64 road direction at each point, radians (atan2 of the tangent)."""
    width: float
    """Road width in metres."""
    theme: str
    """Visual theme name (e.g. 'fields', 'city', 'desert')."""
    spacing: float = 0.5
    """Distance between consecutive centreline points, metres."""
    s: np.ndarray = field(init=False)
    """(N,) float64 arclength of each point."""

    def __post_init__(self) -> None:
        pts = np.ascontiguousarray(self.points, dtype=np.float64)
        hdg = np.ascontiguousarray(self.heading, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"track {self.track_id}: points must be (N>=2, 2), got {pts.shape}")
        if hdg.shape != (len(pts),):
            raise ValueError(f"track {self.track_id}: heading must be ({len(pts)},)")
        s = np.arange(len(pts), dtype=np.float64) * self.spacing
        for arr in (pts, hdg, s):
            arr.setflags(write=False)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "heading", hdg)
        object.__setattr__(self, "s", s)

    @property
    def length(self) -> float:
        """Length of the centreline in metres."""
        return float(self.s[-1])

    @property
    def normals(self) -> np.ndarray:
        """(N, 2) unit normals pointing to the left of the driving direction."""
        return np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)

    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) road edges, each (N, 2)."""
        offset = self.normals * (self.width / 2.0)
        return self.points + offset, self.points - offset
