"""The driver-view camera: shapes, determinism, and the road where the geometry puts it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect import camera_clip
from rgdagger.collect.camera import Camera
from rgdagger.config.collect import CameraConfig
from rgdagger.datasets.network_input import network_crop, to_network_input
from rgdagger.datasets.track import Track
from rgdagger.errors import ConfigError

SPACING = 0.5
WIDTH = 3.1


def straight(length: float = 200.0, theme: str = "fields", seed: int = 1) -> Track:
    n = int(length / SPACING) + 1
    pts = np.stack([np.arange(n) * SPACING, np.zeros(n)], axis=1)
    return Track(f"straight-{seed}", "test", seed, pts, np.zeros(n), WIDTH, theme, SPACING)


def from_curvature(kappa: np.ndarray, theme: str = "fields", seed: int = 1) -> Track:
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * SPACING)])
    pts = np.zeros((len(kappa), 2))
    pts[1:, 0] = np.cumsum(np.cos(heading[:-1]) * SPACING)
    pts[1:, 1] = np.cumsum(np.sin(heading[:-1]) * SPACING)
    return Track(f"curve-{seed}", "test", seed, pts, heading, WIDTH, theme, SPACING)


def circle(radius: float = 25.0, theme: str = "fields", seed: int = 2) -> Track:
    """A left-turning circle starting at the origin heading +x."""
    n = int(2 * math.pi * radius / SPACING)
    return from_curvature(np.full(n, 1.0 / radius), theme, seed)


def s_curve(theme: str = "fields", seed: int = 3) -> Track:
    k = np.concatenate(
        [np.zeros(40), np.full(100, 1 / 20), np.zeros(30), np.full(160, -1 / 20), np.zeros(200)]
    )
    return from_curvature(k, theme, seed)


@pytest.fixture(scope="module")
def cam() -> Camera:
    return Camera(CameraConfig())


def road_columns(mask: np.ndarray, row: int) -> np.ndarray:
    return np.flatnonzero(mask[row] > 0)


# --------------------------------------------------------------------------- basics


@pytest.mark.parametrize("size", [(66, 200), (96, 128)])
def test_shape_dtype_and_in_place_output(size):
    c = Camera(CameraConfig(height=size[0], width=size[1]))
    frame = c.render(straight(), 10.0, 0.0, 0.0)
    assert frame.shape == (*size, 3) and frame.dtype == np.uint8
    buf = np.zeros((*size, 3), np.uint8)
    again = c.render(straight(), 10.0, 0.0, 0.0, out=buf)
    assert again is buf
    with pytest.raises(ValueError, match="out must be"):
        c.render(straight(), 10.0, 0.0, 0.0, out=np.zeros((size[0], size[1] + 1, 3), np.uint8))


def test_large_thesis_size_and_network_input():
    big = Camera(CameraConfig(height=480, width=640))
    track = s_curve()
    frame = big.render(track, 5.0, 0.0, 0.0)
    assert frame.shape == (480, 640, 3)
    net = big.to_network_input(frame)
    assert net.shape == (66, 200, 3) and net.dtype == np.uint8
    # The derived crop is the 200:66 band around the optical centre, full width.
    top, bottom, left, right = network_crop(big.cfg.height, big.cfg.width)
    assert (left, right) == (0, 640)
    assert abs((bottom - top) - 640 * 66 / 200) <= 1 and abs((top + bottom) / 2 - 240) <= 1


def test_network_input_matches_a_direct_66x200_render():
    """Same pose: the road in the cropped/resized big frame is where a 66x200 camera sees it."""
    small, big = Camera(CameraConfig()), Camera(CameraConfig(height=480, width=640))
    track = s_curve()
    pose = (12.0, 0.4, 0.15)
    small.render(track, *pose)
    big.render(track, *pose)
    m_small = small.road_mask() > 0
    m_big = big.to_network_input(np.repeat(big.road_mask()[..., None], 3, axis=2))[..., 0] > 127
    iou = (m_small & m_big).sum() / (m_small | m_big).sum()
    assert iou > 0.85


def test_to_network_input_passthrough_and_bad_input():
    frame = np.zeros((66, 200, 3), np.uint8)
    assert to_network_input(frame) is frame
    assert to_network_input(np.zeros((132, 400, 3), np.uint8)).shape == (66, 200, 3)
    with pytest.raises(ValueError, match="uint8"):
        to_network_input(np.zeros((66, 200), np.uint8))


def test_deterministic_across_cameras_and_history():
    track = s_curve(theme="city", seed=11)
    a = Camera(CameraConfig()).render(track, 20.0, 1.0, 0.3)
    other = Camera(CameraConfig())
    for i in range(0, 300, 37):  # a different history: other poses first
        other.render(track, *track.points[i], float(track.heading[i]))
    b = other.render(track, 20.0, 1.0, 0.3)
    np.testing.assert_array_equal(a, b)
    same_track_again = s_curve(theme="city", seed=11)  # an equal but distinct Track object
    np.testing.assert_array_equal(a, Camera(CameraConfig()).render(same_track_again, 20, 1, 0.3))


def test_unknown_theme_is_a_config_error(cam):
    bad = Track("x", "test", 0, np.array([[0.0, 0], [1, 0]]), np.zeros(2), WIDTH, "moon")
    with pytest.raises(ConfigError, match=r"unknown theme 'moon'.*city, desert, fields"):
        cam.render(bad, 0.0, 0.0, 0.0)


# --------------------------------------------------------------------------- geometry


def test_centred_car_sees_a_centred_road_of_the_right_width(cam):
    cam.render(straight(), 20.0, 0.0, 0.0)
    mask = cam.road_mask()
    cols = road_columns(mask, 65)
    assert abs(cols.mean() - 99.5) <= 0.6
    # Pinhole prediction for the bottom row: width = 2 f (w/2) / z at that row.
    v = cam._view
    vv = (65 + 0.5 - 33) / v.f
    z = v.cam_h / (v.sp + vv * v.cp)
    expected = 2 * v.f * (WIDTH / 2) / z
    assert abs(len(cols) - expected) <= 2
    # Nothing above the horizon is road; the road narrows towards it.
    assert mask[: v.r_ground].max() == 0
    widths = [len(road_columns(mask, r)) for r in (64, 50, 35, 25)]
    assert widths == sorted(widths, reverse=True) and widths[-1] > 0


def test_road_pixels_look_like_asphalt(cam):
    frame = cam.render(straight(theme="fields"), 20.0, 0.0, 0.0).astype(int)
    centre, grass = frame[60, 95:105].mean(axis=0), frame[60, 2:12].mean(axis=0)
    assert abs(centre[0] - centre[2]) < 20  # grey
    assert grass[1] > grass[2] + 20  # green


def test_car_left_of_centre_sees_the_road_shifted_right(cam):
    track = straight()
    cam.render(track, 20.0, 0.0, 0.0)
    centred = road_columns(cam.road_mask(), 65).mean()
    cam.render(track, 20.0, 0.8, 0.0)  # y > 0 is left of a road heading +x
    shifted = road_columns(cam.road_mask(), 65).mean()
    assert shifted > centred + 10


def test_turning_left_moves_the_road_right(cam):
    track = straight()
    cam.render(track, 20.0, 0.0, 0.2)
    assert road_columns(cam.road_mask(), 40).mean() > 110


def test_left_curve_ahead_bends_left(cam):
    cam.render(circle(radius=25.0), 0.0, 0.0, 0.0)
    mask = cam.road_mask()
    near, far = road_columns(mask, 64).mean(), road_columns(mask, 24).mean()
    assert 99.5 - 14 < near < 99.5  # near the car: centred, already bending (3.4 m ahead)
    assert far < near - 15  # the road ahead is to the left


def test_right_curve_bends_right(cam):
    n = 400
    track = from_curvature(np.full(n, -1 / 25), seed=5)
    cam.render(track, 0.0, 0.0, 0.0)
    mask = cam.road_mask()
    assert road_columns(mask, 24).mean() > road_columns(mask, 64).mean() + 15


def test_awkward_poses_do_not_crash_and_stay_sane(cam):
    track = s_curve(theme="city")
    n = len(track.points)
    poses = [
        (20.0, 0.0, math.pi),  # facing backwards
        (20.0, 0.0, math.pi / 2),  # across the road
        (40.0, 30.0, 1.0),  # far off the road
        (*track.points[-1], float(track.heading[-1])),  # at the end of the road
        (*track.points[n // 2], float(track.heading[n // 2]) + 0.9),  # big heading error
    ]
    for x, y, yaw in poses:
        frame = cam.render(track, x, y, yaw)
        assert frame.shape == (66, 200, 3)
    backwards = straight()
    cam.render(backwards, 100.0, 0.0, math.pi)
    assert abs(road_columns(cam.road_mask(), 65).mean() - 99.5) <= 1  # the road behind


def test_nearest_index_is_local_and_recovers_from_jumps(cam):
    track = s_curve()
    for i in (10, 60, 200, 5, 400):  # 200 -> 5 is a jump: global fallback
        x, y = track.points[i] + track.normals[i] * 0.7
        assert cam.nearest_index(track, x, y) == i
    x, y = track.points[123]
    assert cam.nearest_index(track, x, y, hint=120) == 123


def test_window_is_bounded_by_the_view_not_the_track():
    c = Camera(CameraConfig())
    short, long_ = straight(200.0), straight(5000.0)
    n_short = len(c._window(c.scene(short), 100, 0.0))
    n_long = len(c._window(c.scene(long_), 5000, 0.0))
    assert n_short == n_long < 120


def test_clip_square_against_half_plane():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    layout = camera_clip.poly_layout([np.arange(4)])
    verts, counts = camera_clip.clip(square, square[:, 0] - 1.0, layout)  # keep x >= 1
    assert counts.tolist() == [4]
    np.testing.assert_allclose(sorted(map(tuple, verts)), [(1, 0), (1, 2), (2, 0), (2, 2)])
    all_in, counts = camera_clip.clip(square, square[:, 0] + 5.0, layout)
    assert all_in is square and counts.tolist() == [4]


# --------------------------------------------------------------------------- themes in frames


def test_themes_differ_in_colour_statistics(cam):
    means = {}
    for theme in ("fields", "city", "desert"):
        frame = cam.render(straight(theme=theme, seed=4), 20.0, 0.0, 0.0)
        means[theme] = frame[20:].reshape(-1, 3).mean(axis=0)
    fields, city, desert = means["fields"], means["city"], means["desert"]
    assert fields[1] > fields[0] and fields[1] > fields[2]  # green dominates
    assert desert[0] > desert[2] + 25  # sand is warm
    assert abs(city[0] - city[2]) < abs(desert[0] - desert[2])  # city is grey
    assert np.abs(fields - desert).sum() > 40


def test_lighting_varies_between_tracks(cam):
    a = cam.render(straight(seed=1), 20.0, 0.0, 0.0).astype(float)
    b = cam.render(straight(seed=2), 20.0, 0.0, 0.0).astype(float)
    assert np.abs(a - b).mean() > 3


def test_camera_config_validation():
    with pytest.raises(ValueError, match=r"camera\.pitch_deg"):
        CameraConfig(pitch_deg=80.0)
    with pytest.raises(ValueError, match=r"camera\.width"):
        CameraConfig(width=8)
