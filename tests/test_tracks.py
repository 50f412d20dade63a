"""Procedural tracks: seed streams, determinism, length, curvature bound, clearance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect.geometry import far_clearance
from rgdagger.collect.tracks import (
    KIND_CODE,
    SPACING_M,
    drive_seconds,
    make_track,
    track_length_m,
    track_seed,
)
from rgdagger.config.collect import SimConfig, TracksConfig

SIM = SimConfig()
TRACKS = TracksConfig()


def curvature(track) -> np.ndarray:
    return np.diff(np.unwrap(track.heading)) / track.spacing


def test_seed_streams_are_disjoint_and_stable():
    seeds = {k: [track_seed(k, i, 0) for i in range(2000)] for k in KIND_CODE}
    all_seeds = [s for v in seeds.values() for s in v]
    assert len(set(all_seeds)) == len(all_seeds)
    assert not set(seeds["test"]) & set(seeds["train"])
    assert track_seed("train", 3, 0) == track_seed("train", 3, 0)
    assert track_seed("train", 3, 0) != track_seed("train", 3, 1)
    assert all(0 <= s < 2**63 for s in all_seeds)


def test_test_track_is_not_a_training_track():
    test = make_track("test", 0, 60, SIM, TRACKS, 0)
    for i in range(10):
        train = make_track("train", i, 60, SIM, TRACKS, 0)
        assert train.seed != test.seed and train.track_id != test.track_id
        n = min(len(train.points), len(test.points))
        assert np.abs(train.points[:n] - test.points[:n]).max() > 5.0


def test_same_seed_same_track_and_prefix_property():
    a = make_track("base", 2, 120, SIM, TRACKS, 7)
    b = make_track("base", 2, 120, SIM, TRACKS, 7)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.heading, b.heading)
    assert (a.track_id, a.seed, a.theme, a.kind) == (b.track_id, b.seed, b.theme, b.kind)
    assert not np.array_equal(a.points, make_track("base", 2, 120, SIM, TRACKS, 8).points)
    longer = make_track("base", 2, 300, SIM, TRACKS, 7)
    assert np.allclose(longer.points[: len(a.points)], a.points, atol=1e-9)
    assert a.track_id.startswith("base-0002-")


def test_length_spacing_and_heading():
    for kind in KIND_CODE:
        seconds = drive_seconds(kind, TRACKS) if kind == "train" else 45.0
        tr = make_track(kind, 1, seconds, SIM, TRACKS, 0)
        assert tr.length >= track_length_m(seconds, SIM, TRACKS) - 1e-9
        assert tr.length < track_length_m(seconds, SIM, TRACKS) + SPACING_M
        assert tr.spacing == SPACING_M and tr.width == SIM.road_width_m
        step = np.diff(tr.points, axis=0)
        assert np.allclose(np.hypot(step[:, 0], step[:, 1]), SPACING_M, atol=1e-9)
        chord_heading = np.arctan2(step[:, 1], step[:, 0])
        mid = np.unwrap(tr.heading)
        mid = 0.5 * (mid[:-1] + mid[1:])
        err = (chord_heading - mid + np.pi) % (2 * np.pi) - np.pi
        assert np.abs(err).max() < 1e-3
        assert np.all(np.abs(tr.heading) <= np.pi)


def test_drive_seconds_and_length_from_drive_time():
    assert drive_seconds("base", TRACKS) == 1200.0
    assert drive_seconds("train", TRACKS) == 30.0
    assert drive_seconds("test", TRACKS) == 900.0
    # 1200 s at 20 km/h is 6666.7 m, plus the end margin
    assert track_length_m(1200, SIM, TRACKS) == pytest.approx(1200 * 20 / 3.6 + 100.0)


@pytest.mark.parametrize("min_radius", [12.0, 15.0, 40.0])
def test_curvature_is_bounded_everywhere(min_radius):
    sim = SimConfig(min_radius_m=min_radius)
    worst = 0.0
    for kind in KIND_CODE:
        for i in range(12):
            tr = make_track(kind, i, 300 if i else 1200, sim, TRACKS, 0)
            worst = max(worst, np.abs(curvature(tr)).max())
    assert worst <= 1.0 / min_radius
    assert worst > 0.5 / min_radius  # the generator does use sharp curves


def test_far_clearance_matches_brute_force():
    # a hairpin: out along y=0, a half circle of radius 6, back along y=12
    arc = np.linspace(-np.pi / 2, np.pi / 2, 38)
    pts = np.concatenate(
        [
            np.stack([np.arange(0, 100, 0.5), np.zeros(200)], 1),
            np.stack([100 + 6 * np.cos(arc), 6 + 6 * np.sin(arc)], 1),
            np.stack([np.arange(100, 0, -0.5), np.full(200, 12.0)], 1),
        ]
    )
    got = far_clearance(pts, 0.5, window_m=40.0, radius_m=30.0, sample_m=0.5)
    idx = np.arange(len(pts))
    d = np.hypot(*(pts[:, None, :] - pts[None, :, :]).transpose(2, 0, 1))
    far = np.abs(idx[:, None] - idx[None, :]) * 0.5 > 40.0
    assert got == pytest.approx(d[far].min())
    assert got == pytest.approx(12.0, abs=0.01)
    assert far_clearance(pts, 0.5, window_m=40.0, radius_m=10.0) == math.inf


def test_roads_keep_clear_of_themselves():
    """Grid check: parts of a road far apart along it stay clearance_m apart (many seeds)."""
    worst = math.inf
    for kind in KIND_CODE:
        for i in range(15):
            tr = make_track(kind, i, 1200 if i < 2 else 240, SIM, TRACKS, 3)
            c = far_clearance(
                tr.points, tr.spacing, TRACKS.clearance_window_m, radius_m=25.0, sample_m=0.5
            )
            worst = min(worst, c)
    assert worst >= TRACKS.clearance_m


def test_themes_come_from_config_and_seed():
    themes = {make_track("train", i, 10, SIM, TRACKS, 0).theme for i in range(30)}
    assert themes == set(TRACKS.themes)
    only_city = TracksConfig(themes=("city",))
    assert make_track("train", 5, 10, SIM, only_city, 0).theme == "city"


@pytest.mark.parametrize("duration", [0, -5.0, float("nan"), float("inf"), "30"])
def test_bad_duration_names_the_value(duration):
    with pytest.raises(ValueError, match=r"drive duration .* got"):
        make_track("train", 0, duration, SIM, TRACKS, 0)


def test_bad_kind_index_seed():
    with pytest.raises(ValueError, match=r"'val' is not one of"):
        make_track("val", 0, 30, SIM, TRACKS, 0)
    with pytest.raises(ValueError, match=r"track index .* got -1"):
        track_seed("train", -1, 0)
    with pytest.raises(ValueError, match=r"seed .* got -3"):
        track_seed("train", 0, -3)


def test_config_validation_names_the_key():
    with pytest.raises(ValueError, match=r"tracks.max_deviation_deg .* 95"):
        TracksConfig(max_deviation_deg=95)
    with pytest.raises(ValueError, match=r"tracks.piece_min_m"):
        TracksConfig(piece_min_m=200, piece_max_m=100)
    with pytest.raises(ValueError, match=r"tracks.clearance_m"):
        TracksConfig(clearance_m=0)
    with pytest.raises(ValueError, match=r"sim.min_radius_m = 3 m is tighter"):
        SimConfig(min_radius_m=3)
