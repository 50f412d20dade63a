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


def fog_weight(dist: float, view_m: float, haze: float) -> float:
    """The weight of the haze colour at ``dist`` metres (same law as the ground): ``haze`` the
    track's haze strength, ``view_m`` the view distance."""
    d = dist / view_m
    near = haze * min(d, 1.0) ** 1.5
    return near + (1 - near) * min(max((d - 1.0) / 0.6, 0.0), 1.0)


def hazed(colour: Sequence[float], w: float, haze_rgb: Sequence[float]) -> tuple[int, int, int]:
    """``colour`` seen through haze of weight ``w`` (:func:`fog_weight`) and colour
    ``haze_rgb``, rounded to 8-bit channels."""
    keep = 1 - w
    return (
        round(colour[0] * keep + haze_rgb[0] * w),
        round(colour[1] * keep + haze_rgb[1] * w),
        round(colour[2] * keep + haze_rgb[2] * w),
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
        if b <= a:
            return
        h, hp, cp, sp, f = v.cam_h, v.cam_h - self.height, v.cp, v.sp, v.f
        hsp, hpsp = h * sp, hp * sp
        spread = v.width / v.f
        drawn = []
        for px, py in self.xy[a:b]:
            dx, dy = px - x, py - y
            fw, lf = dx * c + dy * s, dy * c - dx * s
            fc = fw * cp
            z0, z1 = fc + hsp, fc + hpsp
            if fw < 0.5 or z1 < 0.05 or abs(lf) > fw * spread + 1.0:
                continue
            drawn.append((fw, lf, z0, z1))
        if not drawn:
            return
        if len(drawn) > 1:
            drawn.sort(reverse=True)
        # The expressions of the projection with their pose-free parts taken out (the same
        # values: each was computed first, left to right, in the full expressions).
        cx, cy, hcp, hpcp, thick_f = v.cx - 0.5, v.cy - 0.5, h * cp, hp * cp, f * POLE_W
        colour, view = self.colour, v.view
        for fw, lf, z0, z1 in drawn:
            fl, fs = f * lf, fw * sp
            p0 = (round((cx - fl / z0) * ONE), round((cy + f * (hcp - fs) / z0) * ONE))
            p1 = (round((cx - fl / z1) * ONE), round((cy + f * (hpcp - fs) / z1) * ONE))
            thick = max(1, round(thick_f / z0))
            col = hazed(colour, fog_weight(fw, view, haze), haze_rgb)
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
    lit facade colours, and per camera the wall quads' fixed projection terms. A frame sees
    a handful of blocks (about four at 66x200 in the city), too few for numpy's per-call
    cost to pay: they are culled, cut and projected in plain Python, with the float64
    expressions the earlier whole-array version computed, element by element.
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
        self._corners = [tuple(c) for c in quad.reshape(len(quad), 8).tolist()]
        """Per block: its corners (x0, y0, ..., x3, y3) as Python floats."""
        self._normals = [tuple(c) for c in normal.reshape(len(normal), 8).tolist()]
        """Per block: its walls' outward normals (nx0, ny0, ..., nx3, ny3)."""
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
        (x, y, cos yaw, sin yaw): the walls turned towards the camera, far to near (painter's),
        each block's fog computed once for its walls."""
        x, y, c, s = pose
        a = bisect.bisect_left(self._anchors, i0 - self._pad)
        b = bisect.bisect_left(self._anchors, i1 + self._pad)
        if b <= a:
            return
        walls = self.walls_for(v)
        reach = 1.3 * v.view
        seen = []
        for blk in range(a, b):
            # The corners from the car (the float64 arithmetic numpy would do, element by
            # element; abs(complex) is C's hypot, as numpy's hypot is).
            x0, y0, x1, y1, x2, y2, x3, y3 = self._corners[blk]
            dx0, dy0, dx1, dy1 = x0 - x, y0 - y, x1 - x, y1 - y
            dx2, dy2, dx3, dy3 = x2 - x, y2 - y, x3 - x, y3 - y
            fw = [dx0 * c + dy0 * s, dx1 * c + dy1 * s, dx2 * c + dy2 * s, dx3 * c + dy3 * s]
            if not max(fw) > 0.5:
                continue
            lf = [dy0 * c - dx0 * s, dy1 * c - dx1 * s, dy2 * c - dx2 * s, dy3 * c - dx3 * s]
            dist = (
                abs(complex(fw[0], lf[0]))
                + abs(complex(fw[1], lf[1]))
                + abs(complex(fw[2], lf[2]))
                + abs(complex(fw[3], lf[3]))
            ) / 4.0  # mean corner distance
            if not dist < reach:
                continue
            nx0, ny0, nx1, ny1, nx2, ny2, nx3, ny3 = self._normals[blk]
            k0 = 4 * blk
            quads = []
            for k, facing in enumerate(
                (
                    nx0 * dx0 + ny0 * dy0 < 0,
                    nx1 * dx1 + ny1 * dy1 < 0,
                    nx2 * dx2 + ny2 * dy2 < 0,
                    nx3 * dx3 + ny3 * dy3 < 0,
                )
            ):  # the walls seen from outside
                if facing:
                    wall = _wall_quad(k, k0 + k, fw, lf, walls)
                    if wall is not None:
                        quads.append((k0 + k, wall))
            if quads:
                seen.append((dist, quads))
        # Far to near; stable: blocks as far keep their order, a block's walls theirs.
        seen.sort(key=_farther_first)
        for dist, quads in seen:
            wt = fog_weight(dist, v.view, haze)
            for g, (f, lt) in quads:
                pts = _project_wall(v, f, lt, walls.z_rel[g], walls.y_rel[g])
                col = hazed(self._wall_colour[g], wt, haze_rgb)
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
    f0, f1 = f
    l0, l1 = lt
    z0, z1, z2, z3 = z_rel
    y0, y1, y2, y3 = y_rel
    cp, sp, fl, cx, cy = v.cp, v.sp, v.f, v.cx - 0.5, v.cy - 0.5
    c0, c1, s0, s1 = f0 * cp, f1 * cp, f0 * sp, f1 * sp
    i0, i1, i2, i3 = fl / (c0 + z0), fl / (c1 + z1), fl / (c1 + z2), fl / (c0 + z3)
    return np.array(
        [
            (round((cx - l0 * i0) * ONE), round((cy + (y0 - s0) * i0) * ONE)),
            (round((cx - l1 * i1) * ONE), round((cy + (y1 - s1) * i1) * ONE)),
            (round((cx - l1 * i2) * ONE), round((cy + (y2 - s1) * i2) * ONE)),
            (round((cx - l0 * i3) * ONE), round((cy + (y3 - s0) * i3) * ONE)),
        ],
        np.int32,
    )
