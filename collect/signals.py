"""RG-DAgger's safety signals (thesis section 3.6, Table 3.1), from the true road geometry.

signalLane: ten circular layers around the car's reference point (the rear-axle midpoint), at
radii (k+1) * span / 10
(k = 0 innermost), where span is half the road width by default (``lane_span``) or the road
width (the thesis's literal reading). The innermost layer that reaches the road boundary
(radius >= the distance to the nearer edge) gives ``lane_probs[k]``; when no layer reaches
it, 0. Off the road (negative distance) the innermost layer is already over the edge:
``lane_probs[0]``.

signalOrient: the absolute heading error to the road, in degrees, binned at the lower
edges ``orient_edges_deg``: below the first edge 0, in [edge_k, edge_k+1) ``orient_probs[k]``.

Comparisons at a layer radius or bin edge allow ``EDGE_TOLERANCE`` so that values computed
as ``(k + 1) * width / 10`` or ``degrees(radians(25))`` land in the bin they name.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from rgdagger.collect.geometry import Projection
from rgdagger.config.collect import SignalsConfig

EDGE_TOLERANCE = 1e-9
"""Metres (lane) or degrees (orientation) within which a value counts as on an edge."""


@dataclass(frozen=True, slots=True)
class Signals:
    """The raw distance and angle and the two probabilities the RG-DAgger rule draws against."""

    boundary_distance: float
    """Distance to the nearer road edge, metres (negative off the road)."""
    lateral_offset: float
    """Signed distance from the centreline, metres (> 0 left)."""
    heading_error: float
    """Vehicle yaw minus road heading, radians in (-pi, pi]."""
    signal_lane: float
    """Probability from the lane layers."""
    signal_orient: float
    """Probability from the heading-error bins."""


@lru_cache(maxsize=64)
def lane_radii(road_width: float, layers: int) -> tuple[float, ...]:
    """Radii of the lane layers, innermost first: (k + 1) * road_width / layers."""
    if not (math.isfinite(road_width) and road_width > 0):
        raise ValueError(f"road width must be a positive number, got {road_width!r}")
    if layers < 1:
        raise ValueError(f"need at least one lane layer, got {layers}")
    return tuple((k + 1) * road_width / layers for k in range(layers))


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return value


def signal_lane(boundary_distance: float, road_width: float, probs: Sequence[float]) -> float:
    """signalLane for a distance to the nearer road edge (metres; negative off the road)."""
    d = _finite("boundary_distance", boundary_distance)
    if d < 0.0:
        return float(probs[0])
    k = bisect_left(lane_radii(float(road_width), len(probs)), d - EDGE_TOLERANCE)
    return float(probs[k]) if k < len(probs) else 0.0


def signal_orient(
    heading_error_rad: float, edges_deg: Sequence[float], probs: Sequence[float]
) -> float:
    """signalOrient for a heading error (radians, either sign)."""
    a = abs(math.degrees(_finite("heading_error", heading_error_rad)))
    k = bisect_right(edges_deg, a + EDGE_TOLERANCE) - 1
    return float(probs[k]) if k >= 0 else 0.0


def signal_lane_array(
    boundary_distance: np.ndarray, road_width: float, probs: Sequence[float]
) -> np.ndarray:
    """Vectorised :func:`signal_lane` (for re-scoring logs with other tables)."""
    d = np.asarray(boundary_distance, dtype=np.float64)
    if not np.isfinite(d).all():
        raise ValueError("boundary_distance contains NaN or infinite values")
    radii = np.asarray(lane_radii(float(road_width), len(probs)))
    table = np.append(np.asarray(probs, dtype=np.float64), 0.0)
    k = np.searchsorted(radii, d - EDGE_TOLERANCE, side="left")
    return np.where(d < 0.0, table[0], table[k])


def signal_orient_array(
    heading_error_rad: np.ndarray, edges_deg: Sequence[float], probs: Sequence[float]
) -> np.ndarray:
    """Vectorised :func:`signal_orient`."""
    h = np.asarray(heading_error_rad, dtype=np.float64)
    if not np.isfinite(h).all():
        raise ValueError("heading_error contains NaN or infinite values")
    table = np.concatenate([[0.0], np.asarray(probs, dtype=np.float64)])
    k = np.searchsorted(
        np.asarray(edges_deg, dtype=np.float64),
        np.abs(np.degrees(h)) + EDGE_TOLERANCE,
        side="right",
    )
    return table[k]


def lane_span_m(road_width: float, cfg: SignalsConfig) -> float:
    """Distance the lane layers span: half the road width, or the whole (``cfg.lane_span``)."""
    return road_width / 2.0 if cfg.lane_span == "half_width" else road_width


def compute_signals(projection: Projection, road_width: float, cfg: SignalsConfig) -> Signals:
    """Both signals and their raw inputs for one projected vehicle pose."""
    return Signals(
        projection.boundary_distance,
        projection.lateral,
        projection.heading_error,
        signal_lane(projection.boundary_distance, lane_span_m(road_width, cfg), cfg.lane_probs),
        signal_orient(projection.heading_error, cfg.orient_edges_deg, cfg.orient_probs),
    )
