"""The driver-view camera: a forward pinhole view of the road, rendered on the CPU.

Rendering is split into work done once and work done per frame, so a 66x200 frame costs a
fraction of a millisecond on one core:

- once per camera (:mod:`~rgdagger.collect.camera_view`): for every ground pixel its
  forward/lateral offset on the ground plane (a pitched pinhole looking at a flat world), the
  texture detail level of each image row (a mip level chosen from the pixel footprint, so
  distant ground does not shimmer), and for every sky pixel its azimuth/elevation;
- once per track (:mod:`~rgdagger.collect.camera_scene`): the theme's textures under the
  track's lighting, a 360-degree sky panorama with clouds and a skyline, distance haze, and
  the road's offset polylines (edges, edge lines, kerbs), centre-line dashes, and the posts and
  buildings (:mod:`~rgdagger.collect.camera_roadside`);
- per frame: rotate/translate the precomputed ground offsets into texture coordinates and
  look the ground up with ``cv2.remap``; look the sky up by yaw; project the part of the
  road near the car (a window of centreline points around the nearest index, never the
  whole track), clip it at the near line (:mod:`~rgdagger.collect.camera_clip`) and fill it
  with ``cv2.fillPoly`` (:mod:`~rgdagger.collect.camera_road`); draw markings, posts and
  buildings.

Frames are RGB uint8 (H, W, 3). ``to_network_input`` turns a larger frame (the thesis
logged 480x640) into the network's 66x200 with the same framing as a direct 66x200 render.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import cv2
import numpy as np

from rgdagger.collect.camera_road import RoadPainter
from rgdagger.collect.camera_scene import Scene
from rgdagger.collect.camera_view import ViewGeometry
from rgdagger.config.collect import CameraConfig
from rgdagger.datasets.network_input import network_crop, to_network_input
from rgdagger.datasets.track import Track

_SCENES_CACHED = 3


class Camera:
    """Renders the driver view of a track from a pose; keeps per-track scenes cached."""

    def __init__(self, cfg: CameraConfig) -> None:
        self.cfg = cfg
        self._view = ViewGeometry(cfg)
        self._scenes: OrderedDict[int, Scene] = OrderedDict()
        self._road = RoadPainter(self._view)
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
        sel = self._road.window(sc, idx, yaw)
        pose = (x, y, cy, sy)
        self._road.draw(sc, pose, sel, out, ground)
        cv2.multiply(ground, sc.fog_mul, dst=ground, scale=1.0 / 255.0)
        cv2.add(ground, sc.fog_add, dst=ground)
        i0, i1 = int(sel[0]), int(sel[-1]) + 1
        if sc.poles is not None:
            sc.poles.draw(v, sc.light.haze, sc.haze_list, pose, i0, i1, out)
        if sc.buildings is not None:
            sc.buildings.draw(v, sc.light.haze, sc.haze_list, pose, i0, i1, out)
        return out

    def _window(self, sc: Scene, idx: int, yaw: float) -> np.ndarray:
        """The window of centreline points drawn around index ``idx`` (see RoadPainter)."""
        return self._road.window(sc, idx, yaw)

    def road_mask(self) -> np.ndarray:
        """(H, W) uint8 copy of the last frame's road-surface mask (255 = road), for tests
        and labels; markings and objects drawn over the road are not subtracted."""
        return self._road.mask.copy()

    # --- network input

    def to_network_input(self, frame: np.ndarray) -> np.ndarray:
        """A frame of this camera as the network's (66, 200, 3) uint8 input (crop + resize)."""
        return to_network_input(frame, self.crop)
