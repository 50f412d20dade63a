"""Many polygons clipped against one plane at once: the camera's near-line clipping.

The road near the car is drawn as polygons between offset polylines; the part behind the
camera's near line must be cut off before projection. :func:`poly_layout` lays polygons out
as one flat vertex gather, and :func:`clip` clips them all in one vectorised
Sutherland-Hodgman pass.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PolyLayout:
    """Polygons as one flat vertex gather plus, per vertex, its polygon and next vertex."""

    gather: np.ndarray  # (M,) indices into the flat vertex source
    poly: np.ndarray  # (M,) polygon id of each vertex
    nxt: np.ndarray  # (M,) position (in 0..M-1) of the next vertex of the same polygon
    counts: np.ndarray  # (P,) vertices per polygon


def poly_layout(polys: list[np.ndarray]) -> PolyLayout:
    """The layout of polygons given as index arrays into a flat vertex source."""
    counts = np.array([len(p) for p in polys], np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    gather = np.concatenate(polys).astype(np.int64)
    poly = np.repeat(np.arange(len(polys)), counts)
    local = np.arange(len(gather)) - starts[poly]
    nxt = starts[poly] + (local + 1) % counts[poly]
    return PolyLayout(gather, poly, nxt, counts)


def clip(verts: np.ndarray, dist: np.ndarray, layout: PolyLayout) -> tuple[np.ndarray, np.ndarray]:
    """Clip many polygons against the half-space ``dist >= 0`` at once (Sutherland-Hodgman).

    ``verts`` (M, C) are the vertex attributes (interpolated at crossings), ``dist`` (M,)
    their signed distances. Returns the clipped vertices and the new per-polygon counts.
    Works for non-convex polygons too (a clipped strip may gain edges along the plane).
    """
    inside = dist >= 0.0
    if inside.all():
        return verts, layout.counts
    j = layout.nxt
    cross = inside != inside[j]
    denom = np.where(cross, dist - dist[j], 1.0)
    t = (dist / denom)[:, None]
    hit = verts + t * (verts[j] - verts)
    cand = np.stack([verts, hit], axis=1).reshape(-1, verts.shape[1])
    keep = np.stack([inside, cross], axis=1).ravel()
    ids = np.repeat(layout.poly, 2)[keep]
    return cand[keep], np.bincount(ids, minlength=len(layout.counts))
