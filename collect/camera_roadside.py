"""The roadside objects the camera draws: posts and building blocks beside the road.

Placed once per track from the theme's :class:`~rgdagger.collect.themes.RoadsideObjects`
(seeded by the track, so the same track always has the same objects) and kept sorted by the
centreline index they stand at, so a frame draws only those beside its window of road: posts
as anti-aliased lines, buildings as the walls turned towards the camera, far to near, each
under the sun and the haze at its distance. (Kerbs are strips of the road itself, drawn with
it; only their width lives here.)
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from rgdagger.collect import themes as th
from rgdagger.collect.camera_view import ONE, SHIFT, ViewGeometry
from rgdagger.datasets.track import Track

KERB_W = 0.25
"""Width of a kerb beside the road edge, metres."""
POLE_W = 0.12
"""Width of a post, metres."""


def fogged(
    colour: Sequence[float], dist: float, view_m: float, haze: float, haze_rgb: Sequence[float]
) -> tuple[int, int, int]:
    """A colour seen through the haze at ``dist`` metres (same law as the ground): ``haze``
    the track's haze strength, ``haze_rgb`` its colour, ``view_m`` the view distance."""
    d = dist / view_m
    near = haze * min(d, 1.0) ** 1.5
    w = near + (1 - near) * min(max((d - 1.0) / 0.6, 0.0), 1.0)
    hz = haze_rgb
    return (
        round(colour[0] * (1 - w) + hz[0] * w),
        round(colour[1] * (1 - w) + hz[1] * w),
        round(colour[2] * (1 - w) + hz[2] * w),
    )


# --------------------------------------------------------------------------- posts


@dataclass(frozen=True)
class Poles:
    """Posts beside the road, alternating sides, every ``pole_spacing_m`` of the theme."""

    anchor: list[int]
    """Centreline index of each post, ascending."""
    xy: list[list[float]]
    """World position of each post, metres."""
    colour: list[float]
    """The post colour under the track's light."""
    height: float

    @classmethod
    def place(cls, track: Track, road: th.RoadsideObjects, light: th.Lighting) -> Poles | None:
        """The track's posts, or None when its theme has none."""
        if road.pole_colour is None:
            return None
        step = max(1, round(road.pole_spacing_m / track.spacing))
        anchors = np.arange(step // 2, len(track.points), step)
        if len(anchors) == 0:
            return None
        side = np.where(np.arange(len(anchors)) % 2 == 0, 1.0, -1.0)  # alternate sides
        off = (track.width / 2 + road.pole_offset_m) * side
        xy = track.points[anchors] + track.normals[anchors] * off[:, None]
        return cls(
            anchors.tolist(),
            xy.tolist(),
            [float(c) for c in light.apply(road.pole_colour)],
            road.pole_height_m,
        )

    def draw(
        self,
        v: ViewGeometry,
        haze: float,
        haze_rgb: Sequence[float],
        pose: tuple[float, float, float, float],
        i0: int,
        i1: int,
        out: np.ndarray,
    ) -> None:
        """The posts beside centreline points ``i0:i1`` seen from ``pose`` (x, y, cos yaw,
        sin yaw): a handful per frame, so plain Python arithmetic."""
        x, y, c, s = pose
        a, b = bisect.bisect_left(self.anchor, i0), bisect.bisect_left(self.anchor, i1)
        h, hp, cp, sp, f = v.cam_h, v.cam_h - self.height, v.cp, v.sp, v.f
        spread = v.width / v.f
        drawn = []
        for j in range(a, b):
            px, py = self.xy[j]
            dx, dy = px - x, py - y
            fw, lf = dx * c + dy * s, dy * c - dx * s
            z0, z1 = fw * cp + h * sp, fw * cp + hp * sp
            if fw < 0.5 or z1 < 0.05 or abs(lf) > fw * spread + 1.0:
                continue
            drawn.append((fw, lf, z0, z1))
        for fw, lf, z0, z1 in sorted(drawn, reverse=True):
            p0 = (
                round((v.cx - 0.5 - f * lf / z0) * ONE),
                round((v.cy - 0.5 + f * (h * cp - fw * sp) / z0) * ONE),
            )
            p1 = (
                round((v.cx - 0.5 - f * lf / z1) * ONE),
                round((v.cy - 0.5 + f * (hp * cp - fw * sp) / z1) * ONE),
            )
            thick = max(1, round(f * POLE_W / z0))
            col = fogged(self.colour, fw, v.view, haze, haze_rgb)
            cv2.line(out, p0, p1, col, thick, cv2.LINE_AA, SHIFT)


# --------------------------------------------------------------------------- buildings


def _far_from_road(track: Track, samples: np.ndarray, clearance: float) -> np.ndarray:
    """(B,) whether every sample point of each building (B, S, 2) keeps ``clearance`` metres
    from the centreline, via a distance transform of the road rasterised once."""
    lo = track.points.min(axis=0) - 40.0
    hi = track.points.max(axis=0) + 40.0
    res = max(0.5, float((hi - lo).max()) / 2048.0)
    shape = (math.ceil((hi[1] - lo[1]) / res) + 1, math.ceil((hi[0] - lo[0]) / res) + 1)
    raster = np.full(shape, 255, np.uint8)
    pix = np.rint((track.points - lo) / res).astype(np.int32)
    cv2.polylines(raster, [pix.reshape(-1, 1, 2)], False, 0, 1)
    dist = cv2.distanceTransform(raster, cv2.DIST_L2, 5) * res
    sp = np.rint((samples - lo) / res).astype(int)
    sp[..., 0] = np.clip(sp[..., 0], 0, shape[1] - 1)
    sp[..., 1] = np.clip(sp[..., 1], 0, shape[0] - 1)
    return (dist[sp[..., 1], sp[..., 0]] > clearance + 1.5 * res).all(axis=1)


def _building_lots(
    track: Track, road: th.RoadsideObjects
) -> tuple[list[np.ndarray], list[int], list[float], list[th.RGB]]:
    """Building blocks drawn along both sides of the road (seeded by the track): footprints
    (4, 2) counter-clockwise, centreline index, height and colour of each."""
    rng = np.random.default_rng([track.seed & 0xFFFFFFFFFFFF, 0x424C44])
    boxes, anchors, heights, colours = [], [], [], []
    half = track.width / 2
    for side in (1.0, -1.0):
        s = float(rng.uniform(0, 10))
        while s < track.length:
            length = rng.uniform(8.0, 20.0)
            mid = s + length / 2
            i = min(int(mid / track.spacing), len(track.points) - 1)
            if rng.random() < 0.85:
                setback = half + KERB_W + rng.uniform(2.5, 6.0)
                depth = rng.uniform(6.0, 14.0)
                p, hdg = track.points[i], track.heading[i]
                t = np.array([math.cos(hdg), math.sin(hdg)])
                n = np.array([-t[1], t[0]]) * side
                a, b = -length / 2, length / 2
                c0, c1 = setback, setback + depth
                quad = np.array(
                    [
                        p + t * a + n * c0,
                        p + t * b + n * c0,
                        p + t * b + n * c1,
                        p + t * a + n * c1,
                    ]
                )
                if side < 0:  # keep the corners counter-clockwise
                    quad = quad[::-1]
                boxes.append(quad)
                anchors.append(i)
                heights.append(rng.uniform(4.0, 16.0))
                colours.append(road.building_colours[rng.integers(len(road.building_colours))])
            s += length + rng.uniform(1.0, 8.0)
    return boxes, anchors, heights, colours


@dataclass(frozen=True)
class _WallView:
    """What one camera's view fixes about every wall corner (see :meth:`Buildings.walls_for`),
    as Python lists: a frame sees a handful of walls, so they are projected in plain Python."""

    f_cut: list[float]
    """Per corner: forward distance where the wall's top passes behind the camera."""
    z_rel: list[list[float]]
    """Per corner: the depth term (camera height - vertex height) * sin(pitch) of the
    wall quad's four vertices (start, end at the ground; end, start on top)."""
    y_rel: list[list[float]]
    """The same times cos(pitch), for the image row."""


class Buildings:
    """Building blocks beside the road, sorted by the centreline index they stand at.

    Everything that does not depend on the pose is laid out once per track (per wall
    corner, flat: corner ``4 * block + k`` starts wall ``k``): corners, outward normals,
    lit facade colours, and per camera the wall quads' fixed projection terms, so a frame
    costs a few dozen whole-array operations however many blocks are near.
    """

    def __init__(
        self,
        quad: np.ndarray,
        anchor: np.ndarray,
        height: np.ndarray,
        colour: np.ndarray,
        normal: np.ndarray,
        shade: np.ndarray,
        spacing: float,
    ) -> None:
        self.quad = quad
        """(B, 4, 2) world footprints, counter-clockwise."""
        self.anchor = anchor
        """(B,) centreline index of each block, ascending."""
        self.height = height
        self.colour = colour
        """(B, 3) facade colour under the track's light."""
        self.normal = normal
        """(B, 4, 2) outward normal of each wall."""
        self.shade = shade
        """(B, 4) sunlight on each wall."""
        self.spacing = spacing
        """The track's centreline spacing."""
        self._anchors = anchor.tolist()
        self._pad = int(25.0 / spacing)
        self._qx, self._qy = np.ascontiguousarray(quad[..., 0]), np.ascontiguousarray(quad[..., 1])
        self._nx = np.ascontiguousarray(normal[..., 0])
        self._ny = np.ascontiguousarray(normal[..., 1])
        self._wall_colour = (colour[:, None, :] * shade[:, :, None]).reshape(-1, 3).tolist()
        """Per corner: the lit colour of the wall it starts."""
        self._views: dict[tuple[float, float, float], _WallView] = {}

    @classmethod
    def place(cls, track: Track, road: th.RoadsideObjects, light: th.Lighting) -> Buildings | None:
        """The track's buildings (none closer to the road than its kerb and a metre), or None."""
        if not road.buildings or not road.building_colours:
            return None
        boxes, anchors, heights, colours = _building_lots(track, road)
        if not boxes:
            return None
        quads = np.array(boxes)
        samples = np.concatenate(
            [quads, (quads + np.roll(quads, -1, axis=1)) / 2, quads.mean(axis=1, keepdims=True)],
            axis=1,
        )
        ok = _far_from_road(track, samples, track.width / 2 + KERB_W + 1.0)
        if not ok.any():
            return None
        order = np.argsort(np.array(anchors)[ok], kind="stable")
        quad = quads[ok][order]
        sun = np.array([math.cos(light.sun_azimuth), math.sin(light.sun_azimuth)])
        edge = np.roll(quad, -1, axis=1) - quad
        normal = np.stack([edge[..., 1], -edge[..., 0]], axis=-1)  # outward
        unit = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
        return cls(
            quad=quad,
            anchor=np.array(anchors)[ok][order],
            height=np.array(heights)[ok][order],
            colour=np.array([light.apply(c) for c in colours])[ok][order],
            normal=normal,
            shade=0.62 + 0.38 * np.clip(unit @ sun, 0.0, 1.0),  # (B, 4) per wall
            spacing=track.spacing,
        )

    def walls_for(self, v: ViewGeometry) -> _WallView:
        """The pose-independent projection terms of every wall for view ``v`` (cached)."""
        key = (v.cam_h, v.sp, v.cp)
        cached = self._views.get(key)
        if cached is not None:
            return cached
        hgt = np.repeat(self.height, 4)  # per corner: its block's height
        # Where a wall's top would pass behind the camera (a wall that close to the side is
        # outside the field of view when the car is on the road).
        f_cut = (0.05 - (v.cam_h - hgt) * v.sp) / v.cp + 0.05
        rel = np.zeros((len(hgt), 4))
        rel[:, 2:] = hgt[:, None]
        rel = v.cam_h - rel  # camera height above each quad vertex
        out = _WallView(f_cut.tolist(), (rel * v.sp).tolist(), (rel * v.cp).tolist())
        if len(self._views) > 4:
            self._views.clear()
        self._views[key] = out
        return out

    def draw(
        self,
        v: ViewGeometry,
        haze: float,
        haze_rgb: Sequence[float],
        pose: tuple[float, float, float, float],
        i0: int,
        i1: int,
        out: np.ndarray,
    ) -> None:
        """The blocks beside centreline points ``i0:i1`` (and 25 m more) seen from ``pose``
        (x, y, cos yaw, sin yaw): the walls turned towards the camera, far to near (painter's)."""
        x, y, c, s = pose
        a = bisect.bisect_left(self._anchors, i0 - self._pad)
        b = bisect.bisect_left(self._anchors, i1 + self._pad)
        if b <= a:
            return
        dx, dy = self._qx[a:b] - x, self._qy[a:b] - y  # (m, 4) corners from the car
        fwd, left = dx * c + dy * s, dy * c - dx * s
        dist = np.add.reduce(np.hypot(fwd, left), axis=1) / 4.0  # mean corner distance
        facing = self._nx[a:b] * dx + self._ny[a:b] * dy < 0  # (m, 4) walls seen from outside
        facing &= ((np.maximum.reduce(fwd, axis=1) > 0.5) & (dist < 1.3 * v.view))[:, None]
        w = np.flatnonzero(facing).tolist()  # local corner index = the wall it starts
        if not w:
            return
        walls = self.walls_for(v)
        fw, lf, dists = fwd.ravel().tolist(), left.ravel().tolist(), dist.tolist()
        k0 = 4 * a
        seen = []
        for k in w:
            wall = _wall_quad(k, k0 + k, fw, lf, walls)
            if wall is not None:
                seen.append((dists[k >> 2], k0 + k, wall))
        seen.sort(key=_farther_first)  # far to near; stable: a block's walls keep their order
        for dw, g, (f, lt) in seen:
            pts = _project_wall(v, f, lt, walls.z_rel[g], walls.y_rel[g])
            col = fogged(self._wall_colour[g], dw, v.view, haze, haze_rgb)
            cv2.fillConvexPoly(out, pts, col, cv2.LINE_AA, SHIFT)


def _farther_first(wall: tuple) -> float:
    return -wall[0]


def _wall_quad(
    k: int, g: int, fw: list[float], lf: list[float], walls: _WallView
) -> tuple[tuple[float, float], tuple[float, float]] | None:
    """The footprint ends (forward, left) of the wall starting at local corner ``k`` (global
    ``g``), cut where its top passes behind the camera; None when all of it is behind."""
    j = k - 3 if k % 4 == 3 else k + 1  # the wall's other corner
    f0, f1, l0, l1 = fw[k], fw[j], lf[k], lf[j]
    cut = walls.f_cut[g]
    ahead0, ahead1 = f0 >= cut, f1 >= cut
    if not (ahead0 or ahead1):
        return None
    if ahead0 != ahead1:  # move the end behind the cut onto it, along the wall
        t = (cut - f0) / (f1 - f0)
        l_hit = l0 + t * (l1 - l0)
        if ahead0:
            f1, l1 = cut, l_hit
        else:
            f0, l0 = cut, l_hit
    return (f0, f1), (l0, l1)


def _project_wall(
    v: ViewGeometry,
    f: tuple[float, float],
    lt: tuple[float, float],
    z_rel: list[float],
    y_rel: list[float],
) -> np.ndarray:
    """(4, 2) int32 fixed-point screen quad of a wall from its footprint ends: start, end at
    the ground, end, start on top (the arithmetic of :meth:`ViewGeometry.project_points`)."""
    pts = []
    for fq, lq, zr, yr in zip(
        (f[0], f[1], f[1], f[0]), (lt[0], lt[1], lt[1], lt[0]), z_rel, y_rel, strict=True
    ):
        inv = v.f / (fq * v.cp + zr)
        pts.append(
            (
                round((v.cx - 0.5 - lq * inv) * ONE),
                round((v.cy - 0.5 + (yr - fq * v.sp) * inv) * ONE),
            )
        )
    return np.array(pts, np.int32)
