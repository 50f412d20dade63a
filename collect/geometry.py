"""Where a point is relative to the road: nearest centreline point, lateral offset, heading.

Queries are local. A single query with a ``hint`` (the index found at the previous step)
walks along the centreline from the hint, which costs a few microseconds; without a hint,
or when the walk runs too far (the hint is lost, e.g. after a reset), a uniform spatial grid
over the centreline points finds the nearest point from the 3x3 cells around the query.
Vectorised queries use the grid for all points at once. No query scans the whole track,
except for points hundreds of metres away from every part of the road.

The centreline is a polyline of chords ``spacing`` long with a unit normal at each point.
A point is projected onto a chord next to its nearest vertex along the normal interpolated
between the chord's end normals (on a circle all those lines meet at the centre, so the
foot point is exact on circles and straights); the lateral offset adds the arc's sagitta
at the foot, so it measures the distance from the arc, not from the chord.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rgdagger.datasets.track import Track

_TWO_PI = 2.0 * math.pi
_NEIGHBOURS = np.array([(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)], dtype=np.int64)
_MAX_WALK = 64
"""Vertices a hinted query may walk before the hint counts as lost."""
_MAX_RINGS = 64
"""Grid rings searched around a far-away query before falling back to a full scan."""


def wrap_angle(angle: float) -> float:
    """Angle wrapped to (-pi, pi]."""
    return math.pi - (math.pi - angle) % _TWO_PI


def wrap_angles(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to (-pi, pi], elementwise."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), _TWO_PI)


@dataclass(frozen=True, slots=True)
class Projection:
    """A point (and heading) relative to the road."""

    index: int
    """Nearest centreline point (use it as the next query's hint)."""
    s: float
    """Arclength of the foot point on the centreline, metres."""
    lateral: float
    """Signed distance from the centreline, metres; > 0 is left of the driving direction."""
    road_heading: float
    """Direction of the road at the foot point, radians in (-pi, pi]."""
    heading_error: float
    """wrap(yaw - road_heading) in (-pi, pi]; NaN when no yaw was given."""
    boundary_distance: float
    """width/2 - |lateral|: distance to the nearer road edge, negative when off the road."""


@dataclass(frozen=True)
class Projections:
    """Vectorised :class:`Projection`: one array per field, each (M,)."""

    index: np.ndarray
    s: np.ndarray
    lateral: np.ndarray
    road_heading: np.ndarray
    heading_error: np.ndarray
    boundary_distance: np.ndarray

    def __len__(self) -> int:
        return len(self.s)

    def __getitem__(self, i: int) -> Projection:
        return Projection(
            int(self.index[i]),
            float(self.s[i]),
            float(self.lateral[i]),
            float(self.road_heading[i]),
            float(self.heading_error[i]),
            float(self.boundary_distance[i]),
        )


def _ring(k: int) -> list[tuple[int, int]]:
    """Cell offsets at Chebyshev distance exactly k."""
    if k == 0:
        return [(0, 0)]
    side = range(-k, k + 1)
    return [(dx, dy) for dx in side for dy in side if max(abs(dx), abs(dy)) == k]


class SpatialGrid:
    """Uniform grid over points: which points lie in the cells around a query point.

    Cells are stored CSR-style (point indices sorted by cell key) so that many queries
    are answered with two ``searchsorted`` calls; a dict serves single-cell lookups.
    """

    def __init__(self, points: np.ndarray, cell: float) -> None:
        pts = np.asarray(points, dtype=np.float64)
        if not cell > 0:
            raise ValueError(f"grid cell size must be positive, got {cell!r}")
        self.points = pts
        self.cell = float(cell)
        self.origin = pts.min(axis=0) - self.cell
        cells = np.floor((pts - self.origin) / self.cell).astype(np.int64)
        self.ny = int(cells[:, 1].max()) + 2
        self.nx = int(cells[:, 0].max()) + 2
        keys = cells[:, 0] * self.ny + cells[:, 1]
        self.order = np.argsort(keys, kind="stable")
        self.sorted_keys = keys[self.order]
        uniq, starts, counts = np.unique(self.sorted_keys, return_index=True, return_counts=True)
        self._cells = {
            int(k): self.order[a : a + n] for k, a, n in zip(uniq, starts, counts, strict=True)
        }

    def cell_of(self, xy: np.ndarray) -> np.ndarray:
        """(M, 2) integer cell coordinates of points."""
        return np.floor((np.asarray(xy, dtype=np.float64) - self.origin) / self.cell).astype(
            np.int64
        )

    def pairs(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Candidate (query, point) pairs from the 3x3 cells around each query.

        Returns ``(query_index, point_index, per_query_count)``; pairs are grouped by query
        in query order. Every point within ``cell`` of a query is among its candidates.
        """
        qc = self.cell_of(xy)
        nb = qc[:, None, :] + _NEIGHBOURS[None, :, :]
        keys = nb[..., 0] * self.ny + nb[..., 1]
        outside = (nb[..., 1] < 0) | (nb[..., 1] >= self.ny) | (nb[..., 0] < 0)
        keys = np.where(outside, -1, keys).ravel()
        lo = np.searchsorted(self.sorted_keys, keys, side="left")
        hi = np.searchsorted(self.sorted_keys, keys, side="right")
        cnt = hi - lo
        total = int(cnt.sum())
        slot = np.repeat(np.arange(len(keys)), cnt)
        within = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        point_index = self.order[lo[slot] + within]
        per_query = cnt.reshape(-1, len(_NEIGHBOURS)).sum(axis=1)
        return slot // len(_NEIGHBOURS), point_index, per_query

    def nearest_far(self, x: float, y: float) -> int:
        """Nearest point by searching rings of cells outwards (for queries off the road)."""
        cx = math.floor((x - self.origin[0]) / self.cell)
        cy = math.floor((y - self.origin[1]) / self.cell)
        best_i, best_d2 = -1, math.inf
        for k in range(_MAX_RINGS + 1):
            for dx, dy in _ring(k):
                if not 0 <= cy + dy < self.ny:
                    continue
                idx = self._cells.get((cx + dx) * self.ny + (cy + dy))
                if idx is None:
                    continue
                d2 = np.sum((self.points[idx] - (x, y)) ** 2, axis=1)
                j = int(np.argmin(d2))
                if d2[j] < best_d2:
                    best_i, best_d2 = int(idx[j]), float(d2[j])
            # every cell not yet searched is at least k cells away from the query's cell
            if best_i >= 0 and best_d2 <= (k * self.cell) ** 2:
                return best_i
        d2 = np.sum((self.points - (x, y)) ** 2, axis=1)
        return int(np.argmin(d2))


class TrackGeometry:
    """Geometry queries on one track (see the module docstring for how they stay local)."""

    def __init__(self, track: Track) -> None:
        self.track = track
        pts = track.points
        self.n = len(pts)
        self.spacing = float(track.spacing)
        self.half_width = track.width / 2.0
        self.heading_unwrapped = np.unwrap(track.heading)
        chord = np.diff(pts, axis=0)
        chord_len = np.hypot(chord[:, 0], chord[:, 1])
        self.chord_len = chord_len
        self.tangent = chord / chord_len[:, None]
        self.curvature = np.diff(self.heading_unwrapped) / chord_len
        """(N-1,) curvature of each chord, 1/m (> 0 turns left)."""
        self.normal = np.stack([-np.sin(track.heading), np.cos(track.heading)], axis=1)
        """(N, 2) unit left normals at the points."""
        self.grid = SpatialGrid(pts, cell=max(4.0, track.width + 2.0 * self.spacing))
        # Python lists for the scalar path: indexing them is much cheaper than numpy scalars.
        self._x = pts[:, 0].tolist()
        self._y = pts[:, 1].tolist()
        self._h = self.heading_unwrapped.tolist()
        self._tx = self.tangent[:, 0].tolist()
        self._ty = self.tangent[:, 1].tolist()
        self._cl = chord_len.tolist()
        self._k = self.curvature.tolist()
        self._nx = self.normal[:, 0].tolist()
        self._ny = self.normal[:, 1].tolist()
        self._lost_d2 = self.grid.cell**2

    # ----------------------------------------------------------------------------- single

    def project(
        self, x: float, y: float, hint: int | None = None, yaw: float | None = None
    ) -> Projection:
        """Project one point; ``hint`` is the previous index, ``yaw`` gives heading_error."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"project: point must be finite, got ({x!r}, {y!r})")
        i = self._walk(x, y, hint) if hint is not None else -1
        if i < 0:
            i = self._nearest_grid(x, y)
        return self._refine(x, y, i, yaw)

    def _walk(self, x: float, y: float, hint: int) -> int:
        """Hill-climb along the centreline from ``hint``; -1 when the hint is lost."""
        px, py, last = self._x, self._y, self.n - 1
        i = min(max(int(hint), 0), last)
        d = (px[i] - x) ** 2 + (py[i] - y) ** 2
        steps = 0
        for direction in (1, -1):
            while 0 <= i + direction <= last:
                j = i + direction
                dj = (px[j] - x) ** 2 + (py[j] - y) ** 2
                if dj >= d:
                    break
                i, d = j, dj
                steps += 1
                if steps > _MAX_WALK:
                    return -1
        return i if d <= self._lost_d2 else -1

    def _nearest_grid(self, x: float, y: float) -> int:
        return int(self._nearest_many(np.array([[x, y]], dtype=np.float64))[0])

    def _refine(self, x: float, y: float, i: int, yaw: float | None) -> Projection:
        """Foot point on a chord next to vertex i, along the interpolated road normal."""
        last_seg = self.n - 2
        # Two candidate chords; the second wins only if its foot point misses by less.
        j, j1 = max(i - 1, 0), min(i, last_seg)
        t, t1 = self._foot_t(x, y, j), self._foot_t(x, y, j1)
        if max(0.0, -t1, t1 - 1.0) < max(0.0, -t, t - 1.0):
            j, t = j1, t1
        t = min(max(t, 0.0), 1.0)
        nx0, ny0 = self._nx[j], self._ny[j]
        nx = nx0 + t * (self._nx[j + 1] - nx0)
        ny = ny0 + t * (self._ny[j + 1] - ny0)
        norm = math.hypot(nx, ny)
        nx, ny = nx / norm, ny / norm
        cl = self._cl[j]
        px = self._x[j] + t * cl * self._tx[j]
        py = self._y[j] + t * cl * self._ty[j]
        lateral = (x - px) * nx + (y - py) * ny + self._k[j] * cl * cl * t * (1.0 - t) * 0.5
        road = math.atan2(-nx, ny)
        s = j * self.spacing + t * cl
        herr = math.nan if yaw is None else wrap_angle(yaw - road)
        return Projection(j + (t >= 0.5), s, lateral, road, herr, self.half_width - abs(lateral))

    def _foot_t(self, x: float, y: float, j: int) -> float:
        """Chord parameter t where the line from the query along the interpolated normal
        ``(1-t) n_j + t n_j+1`` meets chord j (a quadratic; exact on circles and lines)."""
        wx, wy = x - self._x[j], y - self._y[j]
        cl = self._cl[j]
        ex, ey = cl * self._tx[j], cl * self._ty[j]
        n0x, n0y = self._nx[j], self._ny[j]
        mx, my = self._nx[j + 1] - n0x, self._ny[j + 1] - n0y
        a = -(ex * my - ey * mx)
        b = (wx * my - wy * mx) - (ex * n0y - ey * n0x)
        c = wx * n0y - wy * n0x
        disc = b * b - 4.0 * a * c
        if disc < 0.0 or b == 0.0:
            return -c / b if b else 0.0
        return -2.0 * c / (b + math.copysign(math.sqrt(disc), b))

    # ------------------------------------------------------------------------- vectorised

    def project_many(self, xy: np.ndarray, yaw: np.ndarray | None = None) -> Projections:
        """Project (M, 2) points at once; ``yaw`` (M,) gives heading_error (else NaN)."""
        q = np.asarray(xy, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 2:
            raise ValueError(f"project_many: xy must be (M, 2), got {q.shape}")
        if not np.isfinite(q).all():
            raise ValueError("project_many: xy contains NaN or infinite values")
        m = len(q)
        if m == 0:
            e = np.empty(0)
            return Projections(np.empty(0, np.int64), e, e, e, e, e)
        i = self._nearest_many(q)
        last_seg = self.n - 2
        # Two candidate chords per point; the second wins where its foot point misses by less.
        j0, j1 = np.maximum(i - 1, 0), np.minimum(i, last_seg)
        t0, t1 = self._foot_t_many(q, j0), self._foot_t_many(q, j1)
        miss0 = np.maximum(0.0, np.maximum(-t0, t0 - 1.0))
        take = np.maximum(0.0, np.maximum(-t1, t1 - 1.0)) < miss0
        j, t = np.where(take, j1, j0), np.clip(np.where(take, t1, t0), 0.0, 1.0)
        n = self.normal[j] + t[:, None] * (self.normal[j + 1] - self.normal[j])
        n /= np.hypot(n[:, 0], n[:, 1])[:, None]
        cl = self.chord_len[j]
        foot = self.track.points[j] + (t * cl)[:, None] * self.tangent[j]
        lateral = (
            np.einsum("ij,ij->i", q - foot, n) + self.curvature[j] * cl * cl * t * (1.0 - t) * 0.5
        )
        road = np.arctan2(-n[:, 0], n[:, 1])
        s = j * self.spacing + t * cl
        if yaw is None:
            herr = np.full(m, np.nan)
        else:
            yaw = np.asarray(yaw, dtype=np.float64)
            if yaw.shape != (m,):
                raise ValueError(f"project_many: yaw must be ({m},), got {yaw.shape}")
            herr = wrap_angles(yaw - road)
        index = j + (t >= 0.5)
        return Projections(index, s, lateral, road, herr, self.half_width - np.abs(lateral))

    def _foot_t_many(self, q: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`_foot_t`."""
        w = q - self.track.points[j]
        e = self.tangent[j] * self.chord_len[j][:, None]
        n0 = self.normal[j]
        m = self.normal[j + 1] - n0

        def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
            return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

        a, b, c = -cross(e, m), cross(w, m) - cross(e, n0), cross(w, n0)
        disc = b * b - 4.0 * a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            quad = -2.0 * c / (b + np.copysign(np.sqrt(np.maximum(disc, 0.0)), b))
            lin = np.where(b != 0.0, -c / b, 0.0)
        return np.where((disc >= 0.0) & (b != 0.0), quad, lin)

    def _nearest_many(self, q: np.ndarray) -> np.ndarray:
        """Index of the nearest centreline point for each query (grid, then ring search)."""
        qi, pi, per_query = self.grid.pairs(q)
        out = np.full(len(q), -1, dtype=np.int64)
        has = per_query > 0
        if qi.size:
            diff = self.track.points[pi] - q[qi]
            d2 = np.einsum("ij,ij->i", diff, diff)
            starts = (np.cumsum(per_query) - per_query)[has]
            mins = np.minimum.reduceat(d2, starts)
            pos = np.where(d2 == np.repeat(mins, per_query[has]), np.arange(len(d2)), len(d2))
            first = np.minimum.reduceat(pos, starts)
            out[has] = pi[first]
            # a candidate farther than one cell may hide a nearer point outside the 3x3 block
            far = np.flatnonzero(has)[mins > self.grid.cell**2]
            out[far] = -1
        for k in np.flatnonzero(out < 0):
            out[k] = self.grid.nearest_far(float(q[k, 0]), float(q[k, 1]))
        return out

    # ------------------------------------------------------------------------- along road

    def point_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) on the centreline at arclength ``s`` (clamped to the road)."""
        f = min(max(s / self.spacing, 0.0), self.n - 1.0)
        j = min(int(f), self.n - 2)
        t = f - j
        x = self._x[j] + t * (self._x[j + 1] - self._x[j])
        y = self._y[j] + t * (self._y[j + 1] - self._y[j])
        h0 = self._h[j]
        return x, y, wrap_angle(h0 + t * (self._h[j + 1] - h0))

    def points_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised :meth:`point_at`: ((M, 2) points, (M,) headings)."""
        f = np.clip(np.asarray(s, dtype=np.float64) / self.spacing, 0.0, self.n - 1.0)
        j = np.minimum(f.astype(np.int64), self.n - 2)
        t = (f - j)[:, None]
        pts = self.track.points
        xy = pts[j] + t * (pts[j + 1] - pts[j])
        h0 = self.heading_unwrapped[j]
        return xy, wrap_angles(h0 + t[:, 0] * (self.heading_unwrapped[j + 1] - h0))


def far_clearance(
    points: np.ndarray, spacing: float, window_m: float, radius_m: float, sample_m: float = 1.0
) -> float:
    """Least distance between centreline samples more than ``window_m`` apart along the road.

    Only pairs closer than ``radius_m`` are examined (a grid of ``radius_m`` cells finds
    them); returns ``inf`` when there are none. Samples are ``sample_m`` apart, so the
    polylines' true distance is at least the result minus ``sample_m``.
    """
    stride = max(1, round(sample_m / spacing))
    sub = np.asarray(points, dtype=np.float64)[::stride]
    if len(sub) < 2:
        return math.inf
    grid = SpatialGrid(sub, cell=radius_m)
    qi, pi, _ = grid.pairs(sub)
    far = (pi - qi) * (stride * spacing) > window_m
    qi, pi = qi[far], pi[far]
    if not qi.size:
        return math.inf
    diff = sub[pi] - sub[qi]
    d = np.sqrt(np.einsum("ij,ij->i", diff, diff).min())
    return float(d) if d < radius_m else math.inf
