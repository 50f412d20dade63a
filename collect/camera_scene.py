"""One track as a camera draws it, made once per track and camera (:class:`Scene`).

The theme's textures under the track's lighting, a 360-degree sky panorama with clouds and a
skyline, the distance haze of the ground rows, the colours of the markings, the road's offset
polylines (edges, edge lines, kerbs) and the strips between them, the centre-line dashes, and
the roadside objects (:mod:`rgdagger.collect.camera_roadside`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from rgdagger.collect import themes as th
from rgdagger.collect.camera_clip import PolyLayout, poly_layout
from rgdagger.collect.camera_roadside import KERB_W, Buildings, Poles
from rgdagger.collect.camera_view import ViewGeometry, texture_atlas
from rgdagger.config.collect import CameraConfig
from rgdagger.datasets.track import Track

_EDGE_LINE_W = 0.12  # width of the white edge lines, metres
_EDGE_LINE_IN = 0.08  # distance of the edge lines inside the road edge
_CENTRE_W = 0.10
_DASH_ON, _DASH_PERIOD = 3.0, 7.5


def _offset_lines(track: Track, offsets: list[float]) -> np.ndarray:
    """(N, K, 2) centreline offset to the left by each of ``offsets`` (metres)."""
    normals = track.normals
    return np.stack([track.points + normals * o for o in offsets], axis=1)


def _rgb(colour: np.ndarray) -> tuple[int, int, int]:
    r, g, b = (round(float(c)) for c in colour)
    return r, g, b


def _window_offsets(spacing: float, reach_m: float) -> np.ndarray:
    """Sorted index offsets from the nearest point: every point within 12 m, every metre to
    30 m, every 2 m beyond (distant road is a few pixels; fewer vertices, same picture)."""
    out = []
    for lo, hi, step in ((0.0, 12.0, spacing), (12.0, 30.0, 1.0), (30.0, reach_m, 2.0)):
        stride = max(1, round(step / spacing))
        a, b = math.ceil(lo / spacing), math.floor(hi / spacing)
        out.append(np.arange(a, b + 1, stride))
    pos = np.unique(np.concatenate(out))
    return np.concatenate([-pos[:0:-1], pos]).astype(np.int64)


def _panorama(
    view: ViewGeometry, theme: th.Theme, light: th.Lighting, seed: int, haze: np.ndarray
) -> np.ndarray:
    """The 360-degree sky of a track (seeded by it): gradient, sun glow, clouds and a skyline
    half lost in the ``haze`` colour, widened by ``view.sky_pad`` wrapped columns."""
    rng = np.random.default_rng([seed & 0xFFFFFFFFFFFF, 0x534B59])
    hp, wp, k = view.pano_h, view.pano_w, view.pano_k
    elev = view.elev_max - (np.arange(hp) + 0.5) / k  # per row
    az = np.arange(wp) / k
    tz = np.clip(elev / 0.45, 0.0, 1.0) ** 0.6
    zen, hor = light.apply(theme.sky_zenith), light.apply(theme.sky_horizon)
    sky = hor[None, :] + (zen - hor)[None, :] * tz[:, None]  # (hp, 3)
    img = np.broadcast_to(sky[:, None, :], (hp, wp, 3)).astype(np.float32)
    # Sun glow near the horizon in the sun's direction.
    d_az = np.angle(np.exp(1j * (az - light.sun_azimuth)))
    glow = np.exp(-(d_az[None, :] ** 2) / 0.5) * np.exp(-np.maximum(elev, 0) / 0.3)[:, None]
    img += (glow * 40.0 * light.brightness)[..., None]
    # Clouds: periodic noise, more of them when shadows are strong.
    coarse, fine = th.periodic_noise(rng, 256, 8), th.periodic_noise(rng, 256, 24)
    noise: np.ndarray = coarse * 0.7 + fine * 0.3
    noise = cv2.resize(noise, (wp, 256), interpolation=cv2.INTER_LINEAR)
    rows = np.clip(((elev - elev.min()) / 0.6 * 255).astype(int), 0, 255)
    cover = 0.72 - 0.5 * light.shadow_strength
    cloud = np.clip((noise[rows] - cover) / 0.15, 0, 1) * np.clip(elev / 0.04, 0, 1)[:, None]
    white = light.apply((245, 245, 248))
    img += (white - img) * (0.85 * cloud)[..., None]
    # Skyline: distant trees / blocks / dunes, half lost in the haze.
    prof = theme.skyline(rng, wp)
    skyline = light.apply(theme.skyline_colour) * 0.6 + haze * 0.4
    below = elev[:, None] < prof[None, :]
    img[below] = skyline
    img[elev < 0] = haze
    img = np.concatenate([img, img[:, : view.sky_pad]], axis=1)
    return np.ascontiguousarray(np.clip(img, 0, 255).astype(np.uint8))


class Scene:
    """One track as this camera draws it: lit textures, sky, haze, road geometry, objects."""

    def __init__(self, track: Track, view: ViewGeometry, cfg: CameraConfig) -> None:
        self.track = track
        self.theme = theme = th.get_theme(track.theme)
        self.light = light = th.lighting_for(track.seed, theme)
        self.last_index = 0
        self._look(view, theme, light)
        self.marking = _rgb(light.apply(theme.marking))
        self.centre = (
            _rgb(light.apply(theme.centre_line))
            if theme.centre_line is not None and cfg.markings_center
            else None
        )
        road = theme.roadside if cfg.roadside_objects else th.RoadsideObjects()
        self.kerb = _rgb(light.apply(road.kerb_colour)) if road.kerb_colour else None
        self._road_lines(track, view)
        self._layouts: dict[int, PolyLayout] = {}
        self._gathers: dict[int, tuple[np.ndarray, list[tuple[int, int]]]] = {}
        self._dashes(track)
        self.poles = Poles.place(track, road, light)
        self.buildings = Buildings.place(track, road, light)

    def _look(self, view: ViewGeometry, theme: th.Theme, light: th.Lighting) -> None:
        """Textures under the track's light, the haze colour, the sky and the ground's fog."""
        tex = th.theme_textures(theme.name)
        self.terrain = [
            th.light_texture(g, sh, light) for g, sh in zip(tex.ground, tex.shadow, strict=True)
        ]
        self.asphalt = [
            th.light_texture(a, sh, light) for a, sh in zip(tex.asphalt, tex.shadow, strict=True)
        ]
        self.atlas: np.ndarray | None = None
        """Nearest-neighbour cameras: every level of both textures in one image (the levels
        above are then views into it), sampled in one lookup per frame."""
        if view.nearest:
            self.atlas = texture_atlas(self.terrain, self.asphalt)
            size, n = th.TEXTURE_SIZE, th.MIP_LEVELS
            tiles = [self.atlas[:, i * size : (i + 1) * size] for i in range(2 * n)]
            self.terrain, self.asphalt = tiles[:n], tiles[n:]
        self.tile_m = th.TEXTURE_SIZE * th.TEXEL_M
        self.haze = light.apply(theme.sky_horizon) * 0.85 + 0.15 * 255 * light.brightness
        self.haze = np.clip(self.haze, 0, 255)
        self.haze_list = [float(c) for c in self.haze]
        self.pano = _panorama(view, theme, light, self.track.seed, self.haze)
        w = view.haze_weight(light.haze)[:, None, None]
        n_ground = view.height - view.r_ground
        self.fog_mul = np.ascontiguousarray(
            np.broadcast_to(np.rint((1.0 - w) * 255), (n_ground, view.width, 3)), np.uint8
        )
        self.fog_add = np.ascontiguousarray(
            np.broadcast_to(np.rint(w * self.haze), (n_ground, view.width, 3)), np.uint8
        )

    # --- road layout

    def _road_lines(self, track: Track, view: ViewGeometry) -> None:
        """The offset polylines of the road and the strips (polygons between two of them) by
        role: the road, the two edge lines, the two thin (1 px) edge lines that keep distant
        markings visible, and the kerbs."""
        half = track.width / 2
        offs = [
            half,
            -half,
            half - _EDGE_LINE_IN,
            half - _EDGE_LINE_IN - _EDGE_LINE_W,
            -half + _EDGE_LINE_IN + _EDGE_LINE_W,
            -half + _EDGE_LINE_IN,
            half - _EDGE_LINE_IN - _EDGE_LINE_W / 2,
            -half + _EDGE_LINE_IN + _EDGE_LINE_W / 2,
        ]
        if self.kerb is not None:
            offs += [half + KERB_W, -half - KERB_W]
        self.lines = _offset_lines(track, offs)  # (N, K, 2)
        self.n_lines = len(offs)
        self.window_offsets = _window_offsets(track.spacing, 1.25 * view.view + 6.0 + track.width)
        self.window_offset_list = self.window_offsets.tolist()  # for bisect (cheaper per frame)
        self.strips = [(0, 1), (2, 3), (4, 5), (6, 6), (7, 7)]
        self.roles = ["road", "line", "line", "thin", "thin"]
        if self.kerb is not None:
            self.strips += [(8, 9)]  # kerb-to-kerb, drawn under the road
            self.roles += ["kerb"]

    def layout(self, n: int) -> PolyLayout:
        """The strips as polygons over a window of ``n`` points (for the general clipper)."""
        cached = self._layouts.get(n)
        if cached is not None:
            return cached
        idx = np.arange(n) * self.n_lines  # flat (n * K) vertex index of each line's point
        polys = [np.concatenate([idx + a, (idx + b)[::-1]]) for a, b in self.strips]
        out = poly_layout(polys)
        if len(self._layouts) > 8:
            self._layouts.clear()
        self._layouts[n] = out
        return out

    def strip_gather(self, m: int) -> tuple[np.ndarray, list[tuple[int, int]]]:
        """The strips as polygons over ``m`` projected window points (K per point, row by
        row): one gather index into those points and each strip's (start, end) in it."""
        cached = self._gathers.get(m)
        if cached is not None:
            return cached
        idx = np.arange(m) * self.n_lines
        polys = [np.concatenate([idx + a, (idx + b)[::-1]]) for a, b in self.strips]
        ends = np.cumsum([len(p) for p in polys]).tolist()
        out = np.concatenate(polys), list(zip([0, *ends[:-1]], ends, strict=True))
        if len(self._gathers) > 16:
            self._gathers.clear()
        self._gathers[m] = out
        return out

    def _dashes(self, track: Track) -> None:
        """The centre-line dashes: their first centreline index and their corners."""
        self.dash_start = np.zeros(0, np.int64)
        self.dash_ends = np.zeros((0, 2, 2, 2))
        self.dash_start_list: list[int] = []
        """The first centreline index of each dash, for bisect (cheaper per frame)."""
        self.dash_corners = np.zeros((0, 2))
        """``dash_ends`` flat, (D * 4, 2): dash ``d``'s corners are rows ``4d:4d + 4``."""
        if self.centre is None:
            return
        step = max(1, round(_DASH_PERIOD / track.spacing))
        on = max(2, round(_DASH_ON / track.spacing))
        starts = np.arange(0, len(track.points) - on, step)
        if len(starts) == 0:
            return
        ids = np.stack([starts, starts + on], axis=1)  # (D, 2): start and end of each dash
        pts, nrm = track.points[ids], track.normals[ids]
        hw = _CENTRE_W / 2
        self.dash_ends = np.stack([pts + nrm * hw, pts - nrm * hw], axis=1)  # (D, side, end, 2)
        self.dash_start = starts
        self.dash_start_list = starts.tolist()
        self.dash_corners = self.dash_ends.reshape(-1, 2)
