"""The renderer draws exactly the pixels of the renderer before the speed-up of #18.

The frames below (every theme, the network's 66x200 nearest-neighbour camera and the thesis'
480x640 linear one, poses on and off the road, facing along, across and against it) were
rendered by commit 2e77f0b and their SHA-256 stored here; any changed pixel fails. The
hashes hold for the pinned numpy/OpenCV of constraints.txt: after an upgrade that changes
OpenCV's rasterisation, re-derive them from 2e77f0b (``frame_digests`` there) before
trusting a failure. The atlas lookup is also checked against the per-band lookups directly.
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from rgdagger.collect.camera import Camera
from rgdagger.collect.tracks import make_track
from rgdagger.config.collect import CameraConfig, SimConfig, TracksConfig
from rgdagger.datasets.track import Track

THEMES = ("fields", "city", "desert")

BASE_DIGESTS = {  # frame_digests() at commit 2e77f0b
    "fields 66x200": "63672ac93caf5a284e6b57197e4b214963ab9638ffc1773457ec4f2e2614138c",
    "fields 480x640": "9ce91709d0eb0d6e882b74bb13e70ac584f534220a393bf67042f048dbb7c10d",
    "city 66x200": "59623f401a8d861984ded821b3c4df2a94111e76c11e5b576248aa3252167679",
    "city 480x640": "187bbbb48b573793628bb6044b3614edb735e50f43ab715abea317ac6026e8b6",
    "desert 66x200": "64a26b6fd25f412ff2247468e8d5daa01f3892db22677881b49096422b812e11",
    "desert 480x640": "9cbaa5962ea051be878b01eaa6ef7fe61f12e2fda4e5c3cf481dce4671a08300",
}


def poses(track: Track, count: int) -> list[tuple[float, float, float]]:
    """Seeded poses along the track: lateral offsets and heading errors of every size
    (past the road edge, across it, backwards), and the two ends of the road."""
    rng = np.random.default_rng(7)
    n = len(track.points)
    out = []
    for k in range(count):
        i = int(rng.integers(0, n))
        lateral = float(rng.normal(0.0, 1.2 if k % 3 else 4.0))
        x, y = track.points[i] + track.normals[i] * lateral
        err = float(rng.normal(0.0, 0.15)) if k % 4 else float(rng.uniform(-math.pi, math.pi))
        out.append((float(x), float(y), float(track.heading[i]) + err))
    for i in (0, n - 1):
        out.append((float(track.points[i, 0]), float(track.points[i, 1]), float(track.heading[i])))
    return out


def frame_digests() -> dict[str, str]:
    """SHA-256 of the frames of every theme and camera size (run at 2e77f0b to re-derive)."""
    sim = SimConfig()
    out = {}
    for theme in THEMES:
        track = make_track("test", 3, 120.0, sim, TracksConfig(themes=(theme,)), 0)
        for (h, w), count in (((66, 200), 40), ((480, 640), 4)):
            cam = Camera(CameraConfig(height=h, width=w))
            digest = hashlib.sha256()
            for x, y, yaw in poses(track, count):
                digest.update(cam.render(track, x, y, yaw).tobytes())
            out[f"{theme} {h}x{w}"] = digest.hexdigest()
    return out


def test_frames_are_the_base_renderers():
    got = frame_digests()
    changed = sorted(k for k in BASE_DIGESTS if got[k] != BASE_DIGESTS[k])
    assert set(got) == set(BASE_DIGESTS)
    assert not changed, f"frames differ from the renderer of 2e77f0b: {changed}"


@pytest.mark.parametrize("theme", THEMES)
def test_atlas_lookup_matches_the_per_band_lookups(theme):
    """One atlas remap = each texture's per-band remaps with BORDER_WRAP, road under the mask."""
    track = make_track("test", 1, 60.0, SimConfig(), TracksConfig(themes=(theme,)), 0)
    cam = Camera(CameraConfig())
    sc, v = cam.scene(track), cam._view
    assert v.nearest and sc.atlas is not None
    rng = np.random.default_rng(3)
    n_ground = v.height - v.r_ground
    for _ in range(20):
        i = int(rng.integers(0, len(track.points)))
        x, y = track.points[i] + rng.normal(0.0, 30.0, 2)  # far from the tile's origin too
        yaw = float(rng.uniform(-math.pi, math.pi))
        v.ground_maps(float(x), float(y), math.cos(yaw), math.sin(yaw), sc.light.texture_offset,
                      sc.tile_m)  # fmt: skip
        road = (rng.random((n_ground, v.width)) < 0.4).astype(np.uint8) * 255
        got = np.empty((n_ground, v.width, 3), np.uint8)
        v.sample_atlas(sc.atlas, road, got)
        ground = np.empty_like(got)
        asphalt = np.empty_like(got)
        v.sample_ground(sc.terrain, ground)
        v.sample_ground(sc.asphalt, asphalt)
        want = np.where(road[..., None] > 0, asphalt, ground)
        np.testing.assert_array_equal(got, want)
        v.sample_atlas(sc.atlas, None, got)
        np.testing.assert_array_equal(got, ground)


def test_dashes_are_cut_at_the_near_line_in_place():
    """By hand: a dash ahead is kept as it is; a dash whose sides cross the near line has
    each side's end behind moved onto the line, along the side; a dash behind is dropped
    (and moved onto the line, so it projects to finite points)."""
    cam = Camera(CameraConfig())
    near = cam._view.f_near
    # (dash, side, end): start and end of each side
    fwd = np.array([[[near + 1, near + 4]] * 2,
                    [[near - 1, near + 1], [near - 2, near + 2]],
                    [[near - 3, near - 2]] * 2])  # fmt: skip
    left = np.array([[[0.5, 0.5], [-0.5, -0.5]], [[0.0, 2.0], [1.0, 3.0]], [[4.0, 4.0]] * 2])
    f, lt = fwd.copy(), left.copy()
    kept = cam._road.cut_dashes(f, lt)
    assert isinstance(kept, np.ndarray) and kept.tolist() == [True, True, False]
    np.testing.assert_array_equal(f[0], fwd[0])
    np.testing.assert_array_equal(lt[0], left[0])
    assert f[1].tolist() == [[near, near + 1], [near, near + 2]]
    np.testing.assert_allclose(lt[1], [[1.0, 2.0], [2.0, 3.0]])  # halfway / a quarter along
    assert (f[2] == near).all()
    f, lt = fwd[:1].copy(), left[:1].copy()
    assert cam._road.cut_dashes(f, lt) is True
    f, lt = fwd[2:].copy(), left[2:].copy()
    assert cam._road.cut_dashes(f, lt) is None and (f == near).all()


def test_a_wall_is_projected_as_project_points_does():
    """The walls' plain-Python projection gives the very integers of the view's numpy one,
    and a wall crossing the cut keeps only the part ahead of it."""
    from rgdagger.collect import camera_roadside as rs

    v = Camera(CameraConfig())._view
    rng = np.random.default_rng(5)
    for _ in range(200):
        f = (float(rng.uniform(1.0, 80.0)), float(rng.uniform(1.0, 80.0)))
        lt = (float(rng.uniform(-40.0, 40.0)), float(rng.uniform(-40.0, 40.0)))
        h = float(rng.uniform(4.0, 16.0))
        rel = [v.cam_h, v.cam_h, v.cam_h - h, v.cam_h - h]
        got = rs._project_wall(v, f, lt, [r * v.sp for r in rel], [r * v.cp for r in rel])
        want = v.project_points(np.array([f[0], f[1], f[1], f[0]]),
                                np.array([lt[0], lt[1], lt[1], lt[0]]),
                                np.array([0.0, 0.0, h, h]))  # fmt: skip
        np.testing.assert_array_equal(got, want)
    walls = rs._WallView(f_cut=[2.0] * 8, z_rel=[], y_rel=[])
    fw, lf = [1.0, 5.0, 5.0, 1.0, 0.0, 0.5, 0.5, 0.0], [0.0, 3.0, 3.0, 0.0, 0, 0, 0, 0]
    assert rs._wall_quad(0, 0, fw, lf, walls) == ((2.0, 5.0), (0.75, 3.0))
    assert rs._wall_quad(1, 1, fw, lf, walls) == ((5.0, 5.0), (3.0, 3.0))
    assert rs._wall_quad(4, 4, fw, lf, walls) is None  # both ends behind the cut
