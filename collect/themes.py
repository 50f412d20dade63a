"""Visual themes of the driver view and per-track lighting.

A theme is a small immutable description (colours, which roadside objects exist) plus a
procedural ground texture. Textures are periodic (they tile seamlessly) and are generated
once per process per theme; a track varies them with its own lighting (brightness, colour
temperature, cloud-shadow strength, haze) and a random texture offset, all drawn from the
track's seed, so the novice has to learn the road and not a colour.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from rgdagger.errors import ConfigError

RGB = tuple[int, int, int]

TEXTURE_SIZE = 512
"""Texels per side of every ground texture (power of two; the textures tile)."""
TEXEL_M = 0.1
"""Metres per texel at full resolution: a texture tile spans TEXTURE_SIZE * TEXEL_M metres."""


# --------------------------------------------------------------------------- noise helpers


def periodic_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise in [0, 1] that tiles with period ``size`` (``cells`` bumps per side)."""
    grid = rng.random((cells, cells), dtype=np.float32)
    pad = 3
    tiled = np.pad(grid, pad, mode="wrap")
    scale = size / cells
    big = cv2.resize(
        tiled,
        (round(tiled.shape[1] * scale), round(tiled.shape[0] * scale)),
        interpolation=cv2.INTER_CUBIC,
    )
    off = round(pad * scale)
    return big[off : off + size, off : off + size]


def fbm(rng: np.random.Generator, size: int, base_cells: int, octaves: int) -> np.ndarray:
    """Fractal (multi-octave) periodic noise normalised to [0, 1]."""
    acc = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        cells = min(base_cells * 2**k, size)
        acc += amp * periodic_noise(rng, size, cells)
        total += amp
        amp *= 0.5
    acc /= total
    lo, hi = float(acc.min()), float(acc.max())
    return (acc - lo) / max(hi - lo, 1e-6)


def periodic_noise_1d(rng: np.random.Generator, n: int, cells: int, octaves: int = 1) -> np.ndarray:
    """1-D smooth periodic noise in [0, 1] over ``n`` samples (for horizon profiles)."""
    acc = np.zeros(n, np.float32)
    amp, total = 1.0, 0.0
    for k in range(octaves):
        c = min(cells * 2**k, n)
        knots = rng.random(c).astype(np.float32)
        pos = np.arange(n, dtype=np.float32) * (c / n)
        i0 = np.floor(pos).astype(int)
        t = pos - i0
        t = t * t * (3 - 2 * t)
        acc += amp * (knots[i0 % c] * (1 - t) + knots[(i0 + 1) % c] * t)
        total += amp
        amp *= 0.5
    acc /= total
    lo, hi = float(acc.min()), float(acc.max())
    return (acc - lo) / max(hi - lo, 1e-6)


def _stripes(size: int, period_texels: float, angle: float) -> np.ndarray:
    """Periodic sinusoidal stripes in [0, 1]; the direction is snapped so that they tile."""
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    kx = round(size / period_texels * np.cos(angle))
    ky = round(size / period_texels * np.sin(angle))
    return 0.5 + 0.5 * np.sin(2 * np.pi * (kx * xs + ky * ys) / size)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of two colour images (or colours) by t in [0, 1]."""
    return a + (b - a) * t[..., None]


def _colour(c: RGB) -> np.ndarray:
    return np.asarray(c, np.float32)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- ground textures


def fields_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Green fields: patches of crops in several greens/yellows with furrows and grass noise."""
    crops = np.array(
        [(74, 122, 48), (104, 140, 56), (140, 150, 70), (60, 98, 42), (118, 112, 62)],
        np.float32,
    )
    patch = periodic_noise(rng, size, 6)
    warp = fbm(rng, size, 8, 3)
    idx = np.clip(((patch * 0.8 + warp * 0.2) * len(crops)).astype(int), 0, len(crops) - 1)
    img = crops[idx]
    furrows = _stripes(size, 9.0, rng.uniform(0, np.pi))
    img *= (0.88 + 0.12 * furrows)[..., None]
    grass = fbm(rng, size, 64, 3)
    img *= (0.82 + 0.36 * grass)[..., None]
    return _to_u8(img)


def city_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """City: light grey paving slabs with joints, darker stains and patched areas."""
    base = _colour((150, 148, 144))
    img = np.broadcast_to(base, (size, size, 3)).copy()
    stains = fbm(rng, size, 8, 4)
    img *= (0.78 + 0.3 * stains)[..., None]
    ys, xs = np.mgrid[0:size, 0:size]
    slab = round(2.0 / TEXEL_M)  # 2 m slabs
    joints = ((xs % slab) < 1) | ((ys % slab) < 1)
    img[joints] *= 0.72
    patches = periodic_noise(rng, size, 5) > 0.72
    img[patches] = img[patches] * 0.75 + _colour((96, 98, 100)) * 0.25
    grit = rng.normal(0.0, 6.0, (size, size, 1)).astype(np.float32)
    return _to_u8(img + grit)


def desert_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """Desert: warm sand with wind ripples, dune shading and scattered dark pebbles."""
    light, dark = _colour((222, 190, 140)), _colour((176, 138, 92))
    dunes = fbm(rng, size, 4, 3)
    img = _mix(
        np.broadcast_to(dark, (size, size, 3)), np.broadcast_to(light, (size, size, 3)), dunes
    )
    ripples = _stripes(size, 6.0, rng.uniform(0, np.pi))
    warp = fbm(rng, size, 16, 2)
    img *= (0.92 + 0.08 * ripples * warp)[..., None]
    fine = fbm(rng, size, 128, 2)
    img *= (0.93 + 0.14 * fine)[..., None]
    pebbles = rng.random((size, size)) > 0.996
    pebbles = cv2.dilate(pebbles.astype(np.uint8), np.ones((2, 2), np.uint8)).astype(bool)
    img[pebbles] *= 0.55
    return _to_u8(img)


def asphalt_texture(rng: np.random.Generator, size: int, colour: RGB) -> np.ndarray:
    """Road surface: the theme's asphalt colour with fine grain and faint repair patches."""
    img = np.broadcast_to(_colour(colour), (size, size, 3)).copy()
    grain: np.ndarray = rng.normal(0.0, 1.0, (size, size)).astype(np.float32)
    grain = cv2.GaussianBlur(grain, (0, 0), 0.7, borderType=cv2.BORDER_REFLECT)
    wear = fbm(rng, size, 16, 3)
    img *= (0.9 + 0.2 * wear + 0.06 * grain)[..., None]
    return _to_u8(img)


def cloud_shadows(rng: np.random.Generator, size: int) -> np.ndarray:
    """Soft blobs in [0, 1] (1 = fully shadowed) that tile with the ground textures."""
    field = fbm(rng, size, 3, 3)
    return np.clip((field - 0.55) / 0.15, 0.0, 1.0).astype(np.float32)


# --------------------------------------------------------------------------- skylines


def tree_skyline(rng: np.random.Generator, n: int) -> np.ndarray:
    """Horizon profile (radians above the horizon) of distant tree lines and hills."""
    hills = periodic_noise_1d(rng, n, 6, 2)
    trees = periodic_noise_1d(rng, n, 180, 2)
    return (0.004 + 0.02 * hills + 0.012 * trees).astype(np.float32)


def city_skyline(rng: np.random.Generator, n: int) -> np.ndarray:
    """Horizon profile of distant building blocks: flat tops of random widths and heights."""
    prof = np.zeros(n, np.float32)
    i = 0
    while i < n:
        w = int(rng.integers(max(2, n // 160), max(3, n // 40)))
        prof[i : i + w] = rng.uniform(0.01, 0.07) if rng.random() < 0.8 else 0.004
        i += w
    return prof


def dune_skyline(rng: np.random.Generator, n: int) -> np.ndarray:
    """Horizon profile of low dunes and a few flat-topped mesas."""
    dunes = periodic_noise_1d(rng, n, 5, 2)
    prof = 0.003 + 0.012 * dunes
    mesas = np.clip((periodic_noise_1d(rng, n, 9) - 0.7) * 8.0, 0.0, 1.0)
    return (prof + 0.03 * mesas).astype(np.float32)


# --------------------------------------------------------------------------- themes


@dataclass(frozen=True)
class RoadsideObjects:
    """Simple shapes along the road: kerbs, vertical poles and building blocks."""

    kerb_colour: RGB | None = None
    """Colour of a 0.25 m kerb strip outside each road edge; None: no kerb."""
    pole_colour: RGB | None = None
    """Colour of vertical posts beside the road; None: no posts."""
    pole_spacing_m: float = 20.0
    """Distance between posts along each side."""
    pole_height_m: float = 1.2
    """Post height."""
    pole_offset_m: float = 0.8
    """Distance of the posts outside the road edge."""
    buildings: bool = False
    """Whether building blocks line the road."""
    building_colours: tuple[RGB, ...] = ()
    """Facade colours the blocks are drawn in."""


@dataclass(frozen=True)
class Theme:
    """How a track looks: sky, ground, road surface, markings and roadside objects."""

    name: str
    """Registry name."""
    sky_zenith: RGB
    """Sky colour straight up (before lighting)."""
    sky_horizon: RGB
    """Sky colour at the horizon; also the colour of distance haze."""
    skyline_colour: RGB
    """Colour of the distant horizon profile (trees, city blocks, dunes)."""
    ground: Callable[[np.random.Generator, int], np.ndarray]
    """Makes the periodic ground texture (rng, size) -> (size, size, 3) uint8 RGB."""
    skyline: Callable[[np.random.Generator, int], np.ndarray]
    """Makes the horizon profile over 360 degrees of azimuth, radians above the horizon."""
    asphalt: RGB = (62, 62, 64)
    """Road surface colour."""
    marking: RGB = (235, 235, 230)
    """Edge-line colour."""
    centre_line: RGB | None = None
    """Colour of a dashed centre line; None: no centre line."""
    roadside: RoadsideObjects = RoadsideObjects()
    """Kerbs, posts and buildings."""
    base_brightness: float = 1.0
    """Theme-level brightness factor, multiplied with the track's lighting."""


THEMES: dict[str, Theme] = {
    "fields": Theme(
        name="fields",
        sky_zenith=(70, 120, 200),
        sky_horizon=(178, 204, 228),
        skyline_colour=(58, 84, 58),
        ground=fields_texture,
        skyline=tree_skyline,
        asphalt=(64, 64, 66),
        roadside=RoadsideObjects(pole_colour=(235, 235, 225), pole_spacing_m=25.0),
    ),
    "city": Theme(
        name="city",
        sky_zenith=(96, 130, 180),
        sky_horizon=(186, 196, 206),
        skyline_colour=(110, 114, 126),
        ground=city_texture,
        skyline=city_skyline,
        asphalt=(52, 53, 56),
        centre_line=(235, 235, 230),
        roadside=RoadsideObjects(
            kerb_colour=(196, 194, 188),
            pole_colour=(70, 72, 76),
            pole_spacing_m=18.0,
            pole_height_m=4.5,
            pole_offset_m=0.6,
            buildings=True,
            building_colours=(
                (168, 120, 96),
                (190, 182, 166),
                (120, 124, 132),
                (150, 150, 140),
                (176, 150, 110),
            ),
        ),
        base_brightness=0.95,
    ),
    "desert": Theme(
        name="desert",
        sky_zenith=(60, 110, 190),
        sky_horizon=(214, 206, 190),
        skyline_colour=(170, 128, 96),
        ground=desert_texture,
        skyline=dune_skyline,
        asphalt=(80, 76, 74),
        centre_line=(236, 196, 60),
        roadside=RoadsideObjects(
            pole_colour=(240, 240, 240), pole_spacing_m=30.0, pole_height_m=1.0, pole_offset_m=1.0
        ),
        base_brightness=1.08,
    ),
}
"""Every theme by name; a track's ``theme`` must be one of these."""


def get_theme(name: str) -> Theme:
    """The theme called ``name``; ConfigError naming it and the known themes otherwise."""
    try:
        return THEMES[name]
    except (KeyError, TypeError):
        known = ", ".join(sorted(THEMES))
        raise ConfigError(f"unknown theme {name!r} (known themes: {known})") from None


THEME_CODES = {name: i + 1 for i, name in enumerate(sorted(THEMES))}


MIP_LEVELS = 5
"""Detail levels of every texture: level L is box-filtered over 2**L texels (kept full size)."""


def blurred_levels(img: np.ndarray, levels: int = MIP_LEVELS) -> list[np.ndarray]:
    """Level L = the periodic image averaged over 2**L x 2**L texel blocks and smoothly
    upsampled back to full size (so every level is sampled with the same coordinates)."""
    size = img.shape[0]
    out = [np.ascontiguousarray(img)]
    small = img
    for lv in range(1, levels):
        small = cv2.resize(
            small, (small.shape[1] // 2, small.shape[0] // 2), interpolation=cv2.INTER_AREA
        )
        factor = 2**lv
        padded = np.pad(small, [(2, 2), (2, 2)] + [(0, 0)] * (img.ndim - 2), mode="wrap")
        big = cv2.resize(
            padded,
            (padded.shape[1] * factor, padded.shape[0] * factor),
            interpolation=cv2.INTER_LINEAR,
        )
        # Linear upsampling places texel centres at (i + 0.5) * factor - 0.5.
        off = 2 * factor
        out.append(np.ascontiguousarray(big[off : off + size, off : off + size]))
    return out


@dataclass(frozen=True)
class ThemeTextures:
    """A theme's base textures at every detail level (read-only, shared by all tracks)."""

    ground: list[np.ndarray]
    """(S, S, 3) uint8 ground texture per level."""
    asphalt: list[np.ndarray]
    """(S, S, 3) uint8 road-surface texture per level."""
    shadow: list[np.ndarray]
    """(S, S, 3) uint8 cloud-shadow amount per level (0 none .. 255 full), 3 equal channels."""


@functools.cache
def theme_textures(name: str) -> ThemeTextures:
    """The base textures of a theme, made once per process from a fixed per-theme seed.

    A track varies them only through its lighting and texture offset, which keeps track
    set-up cheap (no texture synthesis per track).
    """
    theme = get_theme(name)
    rng = np.random.default_rng([0x52474441, THEME_CODES[name]])
    ground = theme.ground(rng, TEXTURE_SIZE)
    asphalt = asphalt_texture(rng, TEXTURE_SIZE, theme.asphalt)
    shadow = np.rint(cloud_shadows(rng, TEXTURE_SIZE) * 255).astype(np.uint8)
    shadow3 = np.ascontiguousarray(np.repeat(shadow[..., None], 3, axis=2))
    tex = ThemeTextures(blurred_levels(ground), blurred_levels(asphalt), blurred_levels(shadow3))
    for levels in (tex.ground, tex.asphalt, tex.shadow):
        for arr in levels:
            arr.setflags(write=False)
    return tex


def light_texture(base: np.ndarray, shadow: np.ndarray, light: Lighting) -> np.ndarray:
    """``base`` under ``light``: per-channel gain times the cloud-shadow darkening (uint8)."""
    s = np.arange(256, dtype=np.float32) / 255.0
    factor = (1.0 - light.shadow_strength * s)[:, None] * light.gains[None, :]  # (256, 3)
    lut = np.clip(np.rint(factor * 128.0), 0, 255).astype(np.uint8).reshape(256, 1, 3)
    mult = cv2.LUT(shadow, lut)
    return cv2.multiply(base, mult, scale=1.0 / 128.0)


# --------------------------------------------------------------------------- lighting


@dataclass(frozen=True)
class Lighting:
    """One track's light: deterministic from the track's seed."""

    brightness: float
    """Overall gain on every colour (about 0.7 to 1.2)."""
    warmth: float
    """Colour temperature in [-1, 1]: negative is cool/blue, positive warm/orange."""
    shadow_strength: float
    """How dark cloud shadows are (0 = none); more shadows come with more clouds."""
    haze: float
    """Scale of distance haze in (0, 1]."""
    sun_azimuth: float
    """Sun direction in the world frame, radians (shades building faces)."""
    texture_offset: tuple[float, float]
    """World offset of the ground texture, metres, so tracks of one theme differ."""

    @property
    def gains(self) -> np.ndarray:
        """Per-channel RGB gain combining brightness and colour temperature."""
        t = self.warmth
        return self.brightness * np.array(
            [1.0 + 0.12 * t, 1.0 + 0.02 * t, 1.0 - 0.14 * t], np.float32
        )

    def apply(self, colour: RGB | np.ndarray) -> np.ndarray:
        """A colour under this light (float32 RGB, clipped to 0..255)."""
        return np.clip(np.asarray(colour, np.float32) * self.gains, 0, 255)


def lighting_for(seed: int, theme: Theme | None = None) -> Lighting:
    """The lighting of the track with ``seed`` (the same seed always gives the same light)."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFFFFFF, 0x4C494748])
    base = theme.base_brightness if theme is not None else 1.0
    tile = TEXTURE_SIZE * TEXEL_M
    return Lighting(
        brightness=float(base * rng.uniform(0.72, 1.18)),
        warmth=float(rng.uniform(-1.0, 1.0)),
        shadow_strength=float(rng.uniform(0.0, 0.5)),
        haze=float(rng.uniform(0.55, 1.0)),
        sun_azimuth=float(rng.uniform(-np.pi, np.pi)),
        texture_offset=(float(rng.uniform(0, tile)), float(rng.uniform(0, tile))),
    )
