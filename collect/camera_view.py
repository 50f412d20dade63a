"""The camera's view geometry: what a camera config fixes, whatever the track or the pose.

Made once per camera (:class:`ViewGeometry`): for every ground pixel its forward/lateral
offset on the ground plane (a pitched pinhole looking at a flat world), the texture detail
level of each image row (a mip level chosen from the pixel footprint, so distant ground does
not shimmer), and for every sky pixel its azimuth/elevation as panorama coordinates. Used per
frame: the ground and sky lookups (``cv2.remap`` through those maps) and the projection of
camera-frame points to the fixed-point pixel coordinates OpenCV's polygon fill takes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from rgdagger.collect import themes as th
from rgdagger.config.collect import CameraConfig

SHIFT = 4
"""Fixed-point fraction bits of the polygon vertices handed to OpenCV."""
ONE = 1 << SHIFT

ROAD_COLUMNS = th.MIP_LEVELS * th.TEXTURE_SIZE
"""Column of a texture atlas where the road surface's levels start (after the ground's)."""
_INV_TILE = np.float32(1.0 / th.TEXTURE_SIZE)  # a power of two: exact scaling


def texture_atlas(ground: list[np.ndarray], road: list[np.ndarray]) -> np.ndarray:
    """(S, 2 * MIP_LEVELS * S, 3) uint8: every detail level of the ground texture side by
    side, then every level of the road surface, so one nearest-neighbour lookup samples any
    ground pixel from its level of either texture (see :meth:`ViewGeometry.sample_atlas`)."""
    return np.ascontiguousarray(np.concatenate([*ground, *road], axis=1))


def to_camera(
    xy: np.ndarray, x: float, y: float, c: float, s: float
) -> tuple[np.ndarray, np.ndarray]:
    """World points (..., 2) -> (forward, left) metres from a car at (x, y) facing (c, s)
    (the cosine and sine of its yaw)."""
    dx, dy = xy[..., 0] - x, xy[..., 1] - y
    return dx * c + dy * s, dy * c - dx * s


@dataclass(frozen=True)
class Band:
    """Image rows (relative to the first ground row) sampled from one texture detail level."""

    level: int
    r0: int
    r1: int


def _detail_bands(t: np.ndarray, dist_f: np.ndarray, f: float) -> list[Band]:
    """The ground rows grouped by texture detail level: the level of a row from its pixel
    footprint (``t`` ray length, ``dist_f`` forward distance), never finer towards the horizon."""
    lateral_fp = t / f
    depth_fp = np.abs(np.gradient(dist_f)) if len(dist_f) > 1 else lateral_fp
    footprint = np.sqrt(lateral_fp * np.maximum(depth_fp, lateral_fp))
    level = np.clip(np.round(np.log2(footprint / th.TEXEL_M + 1e-9)), 0, th.MIP_LEVELS - 1)
    level = np.maximum.accumulate(level[::-1])[::-1].astype(int)  # monotone to the horizon
    bands: list[Band] = []
    start = 0
    for i in range(1, len(level) + 1):
        if i == len(level) or level[i] != level[start]:
            bands.append(Band(int(level[start]), start, i))
            start = i
    return bands


class ViewGeometry:
    """Everything about the camera that does not depend on the track or the pose."""

    def __init__(self, cfg: CameraConfig) -> None:
        w, h = cfg.width, cfg.height
        self.width, self.height = w, h
        self.f = (w / 2) / math.tan(math.radians(cfg.fov_deg) / 2)
        self.cx, self.cy = w / 2, h / 2
        pitch = math.radians(cfg.pitch_deg)
        self.sp, self.cp = math.sin(pitch), math.cos(pitch)
        self.cam_h = cfg.mount_height_m
        self.view = cfg.view_distance_m
        self.far = 4.0 * cfg.view_distance_m
        u = (np.arange(w) + 0.5 - self.cx) / self.f
        v = (np.arange(h) + 0.5 - self.cy) / self.f
        down = self.sp + v * self.cp  # downward component of each row's ray
        fwd_dir = self.cp - v * self.sp
        ground = down > 1e-6
        self.r_ground = int(np.argmax(ground)) if ground.any() else h
        self.horizon_row = self.cy - self.f * math.tan(pitch)
        self._ground_rows(u, down, fwd_dir)
        self._sky_rows(u, down, fwd_dir)
        self.interp = {
            "auto": cv2.INTER_NEAREST if w < 320 else cv2.INTER_LINEAR,
            "nearest": cv2.INTER_NEAREST,
            "linear": cv2.INTER_LINEAR,
        }[cfg.texture_filter]
        self.nearest = self.interp == cv2.INTER_NEAREST
        """Textures are sampled nearest-neighbour: one atlas lookup per frame (sample_atlas)."""

    def _ground_rows(self, u: np.ndarray, down: np.ndarray, fwd_dir: np.ndarray) -> None:
        """Ground rows: distances along the ground plane, in texels, and their detail bands."""
        w, h = self.width, self.height
        rows = slice(self.r_ground, h)
        t = self.cam_h / down[rows]
        dist_f = t * fwd_dir[rows]  # true forward distance of each ground row
        scale = np.minimum(1.0, self.far / dist_f)
        self.row_forward = dist_f  # unclamped, for haze
        fwd = dist_f * scale
        left = -(t * scale)[:, None] * u[None, :]
        self.f_bottom = float(dist_f[-1]) if len(dist_f) else self.far
        self.f_near = 0.9 * self.f_bottom  # ground behind this line is below the frame
        self.bands = _detail_bands(t, dist_f, self.f)
        self.ground_fwd = (fwd / th.TEXEL_M).astype(np.float32)[:, None]  # texels
        self.ground_left = np.ascontiguousarray(left / th.TEXEL_M, dtype=np.float32)
        n_ground = h - self.r_ground
        self.map_x = np.empty((n_ground, w), np.float32)
        self.map_y = np.empty((n_ground, w), np.float32)
        self.atlas_x = np.empty((n_ground, w), np.float32)
        self.atlas_y = np.empty((n_ground, w), np.float32)
        self._tiles = np.empty((n_ground, w), np.float32)
        self.level_x = np.zeros((n_ground, 1), np.float32)
        """Atlas column where each ground row's detail level starts."""
        for band in self.bands:
            self.level_x[band.r0 : band.r1] = band.level * th.TEXTURE_SIZE

    def _sky_rows(self, u: np.ndarray, down: np.ndarray, fwd_dir: np.ndarray) -> None:
        """Sky rows: azimuth/elevation of each pixel, as panorama pixel coordinates."""
        w = self.width
        self.pano_k = self.f  # panorama pixels per radian
        self.pano_w = max(16, round(2 * math.pi * self.pano_k))
        sky = slice(0, self.r_ground)
        fw = np.broadcast_to(fwd_dir[sky, None], (self.r_ground, w))
        lf = np.broadcast_to(-u[None, :], (self.r_ground, w))
        up = -np.broadcast_to(down[sky, None], (self.r_ground, w))
        az = np.arctan2(lf, fw)
        elev = np.arctan2(up, np.hypot(fw, lf))
        if self.r_ground > 0:
            self.elev_min = float(elev.min()) - 2 / self.pano_k
            self.elev_max = float(elev.max()) + 2 / self.pano_k
        else:
            self.elev_min, self.elev_max = 0.0, 0.1
        self.pano_h = max(2, math.ceil((self.elev_max - self.elev_min) * self.pano_k) + 2)
        az_px = az * self.pano_k
        self.az_min_px = float(az_px.min()) if az.size else 0.0
        self.sky_pad = math.ceil(float(az_px.max() - az_px.min())) + 4 if az.size else 4
        # Panorama columns sampled: (yaw mod 2pi) * k + (az - az_min) * k, inside the
        # panorama widened by sky_pad wrapped columns, so no border handling is needed.
        self.sky_x0 = (az_px - (az_px.min() if az.size else 0.0)).astype(np.float32)
        self.sky_y = ((self.elev_max - elev) * self.pano_k).astype(np.float32)  # row 0 = top
        self.sky_x = np.empty_like(self.sky_x0)

    # --- the haze law and projection

    def haze_weight(self, haze: float) -> np.ndarray:
        """(ground rows,) haze weight in [0, 1]: grows with distance, 1 past the road's end."""
        d = self.row_forward / self.view
        near = haze * np.minimum(d, 1.0) ** 1.5
        far = np.clip((d - 1.0) / 0.6, 0.0, 1.0)
        return np.clip(near + (1.0 - near) * far, 0.0, 1.0)

    def project_ground(self, fwd: np.ndarray, left: np.ndarray) -> np.ndarray:
        """Ground points (camera frame, metres, (N,)) -> (N, 2) int32 fixed-point pixel
        coordinates. (In-place steps and a rounding straight into the int32 result: the
        same arithmetic as the plain expressions, fewer temporary arrays.)"""
        z = fwd * self.cp
        z += self.cam_h * self.sp
        inv = np.divide(self.f, z, out=z)
        pts = np.empty((len(fwd), 2), np.int32)
        u = left * inv
        np.subtract(self.cx - 0.5, u, out=u)
        u *= ONE
        np.rint(u, out=pts[:, 0], casting="unsafe")
        r = fwd * self.sp
        np.subtract(self.cam_h * self.cp, r, out=r)
        r *= inv
        r += self.cy - 0.5
        r *= ONE
        np.rint(r, out=pts[:, 1], casting="unsafe")
        return pts

    def project_points(self, fwd: np.ndarray, left: np.ndarray, height: np.ndarray) -> np.ndarray:
        """Points ``height`` metres above the ground (camera frame, any shape) -> int32
        fixed-point pixel coordinates (..., 2)."""
        rel = self.cam_h - height
        z = fwd * self.cp + rel * self.sp
        inv = self.f / z
        pts = np.empty((*fwd.shape, 2), np.int32)
        pts[..., 0] = np.rint((self.cx - 0.5 - left * inv) * ONE)
        pts[..., 1] = np.rint((self.cy - 0.5 + (rel * self.cp - fwd * self.sp) * inv) * ONE)
        return pts

    # --- per-frame lookups

    def sample_sky(self, pano: np.ndarray, yaw: float, out: np.ndarray) -> None:
        """The sky rows of ``out`` looked up in a track's panorama by the car's yaw."""
        if self.r_ground == 0:
            return
        np.add(self.sky_x0, (yaw * self.pano_k + self.az_min_px) % self.pano_w, out=self.sky_x)
        cv2.remap(
            pano,
            self.sky_x,
            self.sky_y,
            cv2.INTER_LINEAR,
            dst=out[: self.r_ground],
            borderMode=cv2.BORDER_REPLICATE,
        )

    def ground_maps(
        self, x: float, y: float, c: float, s: float, offset: tuple[float, float], tile_m: float
    ) -> None:
        """Texture coordinates of every ground pixel: the precomputed ground-plane offsets
        rotated by the yaw and shifted by the car's position (plus the track's texture
        ``offset``, modulo the texture tile of ``tile_m`` metres)."""
        ox = ((x + offset[0]) % tile_m) / th.TEXEL_M
        oy = ((y + offset[1]) % tile_m) / th.TEXEL_M
        np.multiply(self.ground_left, -s, out=self.map_x)
        self.map_x += self.ground_fwd * c + ox
        np.multiply(self.ground_left, c, out=self.map_y)
        self.map_y += self.ground_fwd * s + oy

    def sample_atlas(self, atlas: np.ndarray, road: np.ndarray | None, dst: np.ndarray) -> None:
        """Every ground pixel of ``dst`` in one lookup of a :func:`texture_atlas` through the
        ground maps (nearest-neighbour only): the ground texture, or the road surface where
        the (ground rows) mask ``road`` is set.

        The same texels as :meth:`sample_ground` of each texture, one remap per detail band
        with BORDER_WRAP: each coordinate is rounded as remap rounds it (half to even), wrapped
        into the tile (``r - S * floor(r / S)``, exact in float32 for these integers) and moved
        to its level's (and texture's) columns, so every lookup lands inside the atlas and
        remap takes its fast in-range path.
        """
        for src, dst_map, level in ((self.map_x, self.atlas_x, self.level_x),
                                    (self.map_y, self.atlas_y, None)):  # fmt: skip
            np.rint(src, out=dst_map)
            tiles = np.multiply(dst_map, _INV_TILE, out=self._tiles)
            np.floor(tiles, out=tiles)
            tiles *= th.TEXTURE_SIZE
            dst_map -= tiles
            if level is not None:
                dst_map += level
        if road is not None:
            cv2.add(self.atlas_x, ROAD_COLUMNS, dst=self.atlas_x, mask=road)
        cv2.remap(atlas, self.atlas_x, self.atlas_y, cv2.INTER_NEAREST, dst=dst)

    def sample_ground(self, levels: list[np.ndarray], dst: np.ndarray, first_row: int = 0) -> None:
        """Sample a texture (one remap per detail band) through the ground maps into ``dst``
        (the ground rows) from ``first_row`` on."""
        for band in self.bands:
            r0 = max(band.r0, first_row)
            if r0 >= band.r1:
                continue
            r1 = band.r1
            cv2.remap(
                levels[band.level],
                self.map_x[r0:r1],
                self.map_y[r0:r1],
                self.interp,
                dst=dst[r0:r1],
                borderMode=cv2.BORDER_WRAP,
            )
