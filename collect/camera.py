"""The driver-view camera: a forward pinhole view of the road, rendered on the CPU.

Rendering is split into work done once and work done per frame, so a 66x200 frame costs a
fraction of a millisecond on one core:

- once per camera: for every ground pixel its forward/lateral offset on the ground plane
  (a pitched pinhole looking at a flat world), the texture detail level of each image row
  (a mip level chosen from the pixel footprint, so distant ground does not shimmer), and
  for every sky pixel its azimuth/elevation;
- once per track: the theme's textures under the track's lighting, a 360-degree sky
  panorama with clouds and a skyline, distance haze, and the road's offset polylines
  (edges, edge lines, kerbs), centre-line dashes, posts and buildings;
- per frame: rotate/translate the precomputed ground offsets into texture coordinates and
  look the ground up with ``cv2.remap``; look the sky up by yaw; project the part of the
  road near the car (a window of centreline points around the nearest index, never the
  whole track) and fill it with ``cv2.fillPoly``; draw markings, posts and buildings.

Frames are RGB uint8 (H, W, 3). ``to_network_input`` turns a larger frame (the thesis
logged 480x640) into the network's 66x200 with the same framing as a direct 66x200 render.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import cv2
import numpy as np

from rgdagger.collect.camera_clip import clip
from rgdagger.collect.camera_scene import Scene
from rgdagger.collect.camera_view import SHIFT, ViewGeometry, to_camera
from rgdagger.config.collect import CameraConfig
from rgdagger.datasets.network_input import network_crop, to_network_input
from rgdagger.datasets.track import Track

_SCENES_CACHED = 3


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


# --------------------------------------------------------------------------- the camera


class Camera:
    """Renders the driver view of a track from a pose; keeps per-track scenes cached."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self._view = ViewGeometry(cfg)
        self._scenes: OrderedDict[int, Scene] = OrderedDict()
        self._mask = np.zeros((cfg.height, cfg.width), np.uint8)
        self._asphalt = np.zeros((cfg.height - self._view.r_ground, cfg.width, 3), np.uint8)
        self.crop = network_crop(cfg.height, cfg.width)
        """(top, bottom, left, right) pixel box that ``to_network_input`` resizes to 66x200."""

    # --- scenes and the nearest road point

    def scene(self, track: Track) -> Scene:
        """The cached per-track scene (textures under the track's lighting, road geometry)."""
        key = id(track)
        sc = self._scenes.get(key)
        if sc is not None and sc.track is track:
            self._scenes.move_to_end(key)
            return sc
        sc = Scene(track, self._view, self.cfg)
        self._scenes[key] = sc
        while len(self._scenes) > _SCENES_CACHED:
            self._scenes.popitem(last=False)
        return sc

    def nearest_index(self, track: Track, x: float, y: float, hint: int | None = None) -> int:
        """Index of the centreline point nearest (x, y): a local search around ``hint`` (or
        the last frame's index), falling back to the whole track only when the car jumped."""
        sc = self.scene(track)
        pts = track.points
        n = len(pts)
        start = sc.last_index if hint is None else min(max(int(hint), 0), n - 1)
        lo, hi = max(0, start - 48), min(n, start + 49)
        d = (pts[lo:hi, 0] - x) ** 2 + (pts[lo:hi, 1] - y) ** 2
        k = int(np.argmin(d))
        at_edge = (k == 0 and lo > 0) or (k == hi - lo - 1 and hi < n)
        if at_edge or d[k] > (3.0 * track.width + 2.0) ** 2:
            d_all = (pts[:, 0] - x) ** 2 + (pts[:, 1] - y) ** 2
            idx = int(np.argmin(d_all))
        else:
            idx = lo + k
        sc.last_index = idx
        return idx

    # --- rendering

    def render(
        self,
        track: Track,
        x: float,
        y: float,
        yaw: float,
        out: np.ndarray | None = None,
        hint: int | None = None,
    ) -> np.ndarray:
        """The driver view from (x, y) looking along ``yaw`` (radians, world frame).

        ``out`` (H, W, 3) uint8 C-contiguous is filled in place when given; ``hint`` is an
        index near the car (e.g. the simulator's projection index) to skip the search.
        """
        v = self._view
        shape = (v.height, v.width, 3)
        if out is None:
            out = np.empty(shape, np.uint8)
        elif out.shape != shape or out.dtype != np.uint8 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous uint8 array of shape {shape}")
        sc = self.scene(track)
        x, y, yaw = float(x), float(y), float(yaw)
        cy, sy = math.cos(yaw), math.sin(yaw)
        idx = self.nearest_index(track, x, y, hint)

        v.sample_sky(sc.pano, yaw, out)
        ground = out[v.r_ground :]
        v.ground_maps(x, y, cy, sy, sc.light.texture_offset, sc.tile_m)
        v.sample_ground(sc.terrain, ground)
        sel = self._window(sc, idx, yaw)
        i0, i1 = int(sel[0]), int(sel[-1]) + 1
        self._road(sc, x, y, cy, sy, sel, i0, i1, out, ground)
        cv2.multiply(ground, sc.fog_mul, dst=ground, scale=1.0 / 255.0)
        cv2.add(ground, sc.fog_add, dst=ground)
        if sc.poles is not None:
            sc.poles.draw(v, sc.light.haze, sc.haze_list, (x, y, cy, sy), i0, i1, out)
        if sc.buildings is not None:
            sc.buildings.draw(v, sc.light.haze, sc.haze, (x, y, cy, sy), i0, i1, out)
        return out

    def _window(self, sc: Scene, idx: int, yaw: float) -> np.ndarray:
        """Indices of the centreline points worth drawing, ahead of the car along the way it
        faces: every point near the car, sparser further away (never the whole track)."""
        track = sc.track
        err = _wrap(yaw - float(track.heading[idx]))
        reach = 1.25 * self._view.view
        margin = 6.0 + track.width
        ahead = (margin + reach * max(math.cos(err), 0.0)) / track.spacing
        behind = (margin + reach * max(-math.cos(err), 0.0)) / track.spacing
        n = len(track.points)
        offs = sc.window_offsets
        lo = int(np.searchsorted(offs, max(-behind, -idx), side="left"))
        hi = int(np.searchsorted(offs, min(ahead, n - 1 - idx), side="right"))
        sel = idx + offs[lo:hi]
        if len(sel) < 2:
            sel = np.array([max(0, idx - 1), min(n - 1, max(idx, 1))])
        return sel

    def _road_polygons(
        self, sc: Scene, fwd: np.ndarray, left: np.ndarray
    ) -> dict[str, list[np.ndarray]]:
        """Projected, near-clipped road/marking/kerb polygons by role from the window's
        offset polylines (n, K) in camera coordinates.

        Fast path: along each polyline the points go from behind the near line to in front
        of it at most once (the usual case), so each polyline is clipped by one interpolated
        point. Otherwise every polygon goes through the general clipper.
        """
        v = self._view
        n, k = fwd.shape
        roles = sc.roles
        polys: dict[str, list[np.ndarray]] = {"road": [], "line": [], "thin": [], "kerb": []}
        valid = fwd >= v.f_near
        if n > 1 and not (valid[1:] >= valid[:-1]).all():
            layout = sc.layout(n)
            flat = np.stack([fwd.ravel()[layout.gather], left.ravel()[layout.gather]], axis=1)
            verts, counts = clip(flat, flat[:, 0] - v.f_near, layout)
            pts = v.project_ground(verts[:, 0], verts[:, 1])
            starts = np.concatenate([[0], np.cumsum(counts)])
            for role, a, b in zip(roles, starts[:-1], starts[1:], strict=True):
                if b - a >= 3:
                    polys[role].append(pts[a:b])
            return polys
        first = np.argmax(valid, axis=0)  # first point in front of the near line, per line
        alive = valid[-1]
        f_cut, l_cut = np.where(valid, fwd, v.f_near), left
        cut = np.flatnonzero(alive & (first > 0))
        if cut.size:  # move the last point behind the line onto it, along the polyline
            a = first[cut]
            f0, f1 = fwd[a - 1, cut], fwd[a, cut]
            t = (v.f_near - f0) / (f1 - f0)
            l_cut = left.copy()
            l_cut[a - 1, cut] = left[a - 1, cut] + t * (left[a, cut] - left[a - 1, cut])
        pts = v.project_ground(f_cut.ravel(), l_cut.ravel()).reshape(n, k, 2)
        begin = np.maximum(first - 1, 0)
        lines = [pts[begin[j] :, j] if alive[j] else None for j in range(k)]
        for role, (ja, jb) in zip(roles, sc.strips, strict=True):
            la, lb = lines[ja], lines[jb]
            if la is None or lb is None:
                continue
            poly = np.concatenate([la, lb[::-1]])
            if len(poly) >= 3:
                polys[role].append(poly)
        return polys

    def _road(
        self,
        sc: Scene,
        x: float,
        y: float,
        c: float,
        s: float,
        sel: np.ndarray,
        i0: int,
        i1: int,
        out: np.ndarray,
        ground: np.ndarray,
    ) -> None:
        v = self._view
        fwd, left = to_camera(sc.lines[sel], x, y, c, s)
        polys = self._road_polygons(sc, fwd, left)
        if polys["kerb"]:
            assert sc.kerb is not None  # kerb polygons are only made when the road has kerbs
            cv2.fillPoly(out, polys["kerb"], sc.kerb, cv2.LINE_AA, SHIFT)
        mask = self._mask
        mask.fill(0)
        if polys["road"]:
            cv2.fillPoly(mask, polys["road"], 255, cv2.LINE_8, SHIFT)
            top = min(int(p[:, 1].min()) for p in polys["road"]) >> SHIFT
            v.sample_ground(sc.asphalt, self._asphalt, max(0, top - v.r_ground))
            cv2.copyTo(self._asphalt, mask[v.r_ground :], ground)
        if polys["line"]:
            cv2.fillPoly(out, polys["line"], sc.marking, cv2.LINE_AA, SHIFT)
            cv2.polylines(out, polys["thin"], True, sc.marking, 1, cv2.LINE_AA, SHIFT)
        if sc.centre is not None and len(sc.dash_start):
            a, b = np.searchsorted(sc.dash_start, [i0, i1])
            if b > a:
                dashes = self._dash_polygons(sc, x, y, c, s, a, b)
                if dashes is not None:
                    # The stub wants a sequence of polygons; cv2 takes an (m, 4, 2) array as one.
                    cv2.fillPoly(out, dashes, sc.centre, cv2.LINE_AA, SHIFT)  # type: ignore[call-overload]

    def _dash_polygons(
        self, sc: Scene, x: float, y: float, c: float, s: float, a: int, b: int
    ) -> np.ndarray | None:
        """Centre-line dashes (m, 4, 2) int32, each side cut at the near line."""
        v = self._view
        fwd, left = to_camera(sc.dash_ends[a:b], x, y, c, s)  # (m, 2 sides, 2 ends)
        ahead = fwd >= v.f_near
        keep = ahead.any(axis=(1, 2))
        if not keep.any():
            return None
        fwd, left, ahead = fwd[keep], left[keep], ahead[keep]
        part = ahead[..., 0] != ahead[..., 1]  # (m, 2) side crossing the near line
        if part.any():
            f0, f1 = fwd[..., 0], fwd[..., 1]
            t = np.where(part, (v.f_near - f0) / np.where(part, f1 - f0, 1.0), 0.0)
            behind = ~ahead & part[..., None]
            lcut = left[..., 0] + t * (left[..., 1] - left[..., 0])
            fwd = np.where(behind, v.f_near, fwd)
            left = np.where(behind, lcut[..., None], left)
            fwd = np.maximum(fwd, v.f_near)
        # vertex order: left start, left end, right end, right start
        pts = v.project_ground(fwd.ravel(), left.ravel()).reshape(-1, 2, 2, 2)
        return np.ascontiguousarray(
            np.stack([pts[:, 0, 0], pts[:, 0, 1], pts[:, 1, 1], pts[:, 1, 0]], axis=1)
        )

    def road_mask(self) -> np.ndarray:
        """(H, W) uint8 copy of the last frame's road-surface mask (255 = road), for tests
        and labels; markings and objects drawn over the road are not subtracted."""
        return self._mask.copy()

    # --- network input

    def to_network_input(self, frame: np.ndarray) -> np.ndarray:
        """A frame of this camera as the network's (66, 200, 3) uint8 input (crop + resize)."""
        return to_network_input(frame, self.crop)
