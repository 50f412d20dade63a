"""Themes and per-track lighting: registry, errors, determinism, periodic textures."""

from __future__ import annotations

import numpy as np
import pytest

from rgdagger.collect import themes
from rgdagger.collect.themes import THEMES, get_theme, lighting_for
from rgdagger.errors import ConfigError


def test_registry_has_the_three_themes():
    assert {"fields", "city", "desert"} <= set(THEMES)
    for name, theme in THEMES.items():
        assert get_theme(name) is theme and theme.name == name


def test_unknown_theme_names_it_and_the_known_ones():
    with pytest.raises(ConfigError) as err:
        get_theme("jungle")
    text = str(err.value)
    assert "'jungle'" in text
    for name in THEMES:
        assert name in text


def test_city_has_roadside_objects_and_fields_has_no_buildings():
    assert THEMES["city"].roadside.buildings and THEMES["city"].roadside.kerb_colour
    assert not THEMES["fields"].roadside.buildings


def test_lighting_is_deterministic_per_seed_and_varies():
    assert lighting_for(42) == lighting_for(42)
    lights = [lighting_for(s) for s in range(50)]
    bright = np.array([li.brightness for li in lights])
    assert bright.min() >= 0.72 - 1e-9 and bright.max() <= 1.18 + 1e-9
    assert bright.std() > 0.05
    assert len({round(li.warmth, 6) for li in lights}) == 50
    assert all(0.0 <= li.shadow_strength <= 0.5 for li in lights)


def test_warm_light_is_redder_than_cool_light():
    warm = themes.Lighting(1.0, 1.0, 0.0, 1.0, 0.0, (0.0, 0.0))
    cool = themes.Lighting(1.0, -1.0, 0.0, 1.0, 0.0, (0.0, 0.0))
    grey = (128, 128, 128)
    assert warm.apply(grey)[0] > warm.apply(grey)[2]
    assert cool.apply(grey)[2] > cool.apply(grey)[0]


def test_periodic_noise_tiles_seamlessly():
    rng = np.random.default_rng(0)
    noise = themes.periodic_noise(rng, 128, 8)
    assert noise.shape == (128, 128)
    wrap_jump = np.abs(noise[0] - noise[-1]).mean()
    inner_jump = np.abs(np.diff(noise, axis=0)).mean()
    assert wrap_jump < 3 * inner_jump
    one_d = themes.periodic_noise_1d(rng, 500, 10)
    assert abs(one_d[0] - one_d[-1]) < 3 * np.abs(np.diff(one_d)).mean() + 1e-6


def test_theme_textures_are_cached_read_only_and_distinct():
    a = themes.theme_textures("fields")
    assert themes.theme_textures("fields") is a
    assert len(a.ground) == themes.MIP_LEVELS and a.ground[0].shape == (512, 512, 3)
    assert not a.ground[0].flags.writeable
    desert = themes.theme_textures("desert")
    assert np.abs(a.ground[0].mean((0, 1)) - desert.ground[0].mean((0, 1))).sum() > 40
    # Coarser levels are smoother (lower texel-to-texel variation) but keep the mean.
    g = a.ground
    assert (
        np.abs(np.diff(g[3].astype(int), axis=1)).mean()
        < np.abs(np.diff(g[0].astype(int), axis=1)).mean()
    )
    assert abs(float(g[3].mean()) - float(g[0].mean())) < 3


def test_light_texture_applies_gain_and_shadow():
    base = np.full((4, 4, 3), 100, np.uint8)
    shadow = np.zeros((4, 4, 3), np.uint8)
    shadow[0] = 255
    light = themes.Lighting(1.2, 0.0, 0.5, 1.0, 0.0, (0.0, 0.0))
    lit = themes.light_texture(base, shadow, light)
    assert abs(int(lit[1, 0, 1]) - 120) <= 1  # brightness only
    assert abs(int(lit[0, 0, 1]) - 60) <= 1  # half-strength shadow on top
