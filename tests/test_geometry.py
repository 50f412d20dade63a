"""Geometry queries against analytic straights and circles; local (hinted) and grid paths."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect.geometry import TrackGeometry, wrap_angle, wrap_angles
from rgdagger.collect.tracks import make_track
from rgdagger.config.collect import SimConfig, TracksConfig
from rgdagger.datasets.track import Track

WIDTH = 3.1


def straight(angle: float = 0.3, length: float = 200.0, origin=(10.0, -5.0)) -> Track:
    s = np.arange(0.0, length + 1e-9, 0.5)
    d = np.array([math.cos(angle), math.sin(angle)])
    pts = np.asarray(origin) + s[:, None] * d
    return Track("straight", "train", 0, pts, np.full(len(s), angle), WIDTH, "fields")


def circle(radius: float = 20.0, turns: float = 0.9, left: bool = True) -> Track:
    """Counter-clockwise (left) or clockwise circle starting at the origin heading +x."""
    dth = 2.0 * math.asin(0.25 / radius)  # chords exactly 0.5 m
    ang = np.arange(int(turns * 2 * math.pi / dth)) * dth
    sign = 1.0 if left else -1.0
    pts = np.stack([radius * np.sin(ang), sign * (radius - radius * np.cos(ang))], axis=1)
    return Track("circle", "train", 0, pts, wrap_angles(sign * ang), WIDTH, "fields")


def test_straight_hand_computed():
    angle = 0.3
    g = TrackGeometry(straight(angle))
    d, n = (
        np.array([math.cos(angle), math.sin(angle)]),
        np.array([-math.sin(angle), math.cos(angle)]),
    )
    x, y = np.array([10.0, -5.0]) + 50.25 * d + 1.2 * n  # 50.25 m along, 1.2 m left
    p = g.project(x, y, yaw=angle + 0.5)
    assert p.s == pytest.approx(50.25, abs=1e-9)
    assert p.lateral == pytest.approx(1.2, abs=1e-9)
    assert p.road_heading == pytest.approx(angle, abs=1e-12)
    assert p.heading_error == pytest.approx(0.5, abs=1e-12)
    assert p.boundary_distance == pytest.approx(WIDTH / 2 - 1.2, abs=1e-9)
    assert p.index in (100, 101)
    q = g.project(*(np.array([10.0, -5.0]) + 80 * d - 2.0 * n))  # right of the road, off it
    assert q.lateral == pytest.approx(-2.0, abs=1e-9)
    assert (
        q.boundary_distance == pytest.approx(WIDTH / 2 - 2.0, abs=1e-9) and q.boundary_distance < 0
    )
    assert math.isnan(q.heading_error)  # no yaw given


@pytest.mark.parametrize("left", [True, False])
def test_circle_exact(left):
    radius = 20.0
    tr = circle(radius, left=left)
    g = TrackGeometry(tr)
    rng = np.random.default_rng(1)
    ang = rng.uniform(0.2, 5.0, 500)
    off = rng.uniform(-3.0, 3.0, 500)  # lateral offset, > 0 left of the road
    sign = 1.0 if left else -1.0
    r = radius - sign * off  # left of a left turn is towards the centre
    q = np.stack([r * np.sin(ang), sign * (radius - r * np.cos(ang))], axis=1)
    yaw = wrap_angles(sign * ang + 0.2)
    p = g.project_many(q, yaw=yaw)
    assert np.abs(p.lateral - off).max() < 1e-6
    assert np.abs(wrap_angles(p.road_heading - sign * ang)).max() < 1e-9
    assert np.abs(p.heading_error - 0.2).max() < 1e-9
    dth = 2.0 * math.asin(0.25 / radius)
    assert np.abs(p.s - ang / dth * 0.5).max() < 1e-4  # s counts 0.5 m per point
    assert np.allclose(p.boundary_distance, WIDTH / 2 - np.abs(off))
    single = [g.project(*q[i], yaw=yaw[i]) for i in range(40)]
    assert np.allclose([s.lateral for s in single], p.lateral[:40], atol=1e-12)
    assert np.allclose([s.s for s in single], p.s[:40], atol=1e-12)


def test_hinted_walk_is_local(monkeypatch):
    """Along a drive the hinted query never falls back to the grid (no global search)."""
    tr = make_track("test", 0, 120, SimConfig(), TracksConfig(), 0)
    g = TrackGeometry(tr)
    calls = []
    original = g._nearest_grid
    monkeypatch.setattr(g, "_nearest_grid", lambda x, y: calls.append(1) or original(x, y))
    path = tr.points[::3] + tr.normals[::3] * 1.0
    p = g.project(*path[0])
    assert len(calls) == 1  # no hint: grid
    for xy in path[1:]:
        p = g.project(*xy, hint=p.index)
        assert p.lateral == pytest.approx(1.0, abs=1e-3)
    assert len(calls) == 1
    # a lost hint (far along the road) falls back to the grid and still finds the point
    q = g.project(*path[5], hint=len(tr.points) - 1)
    assert q.index == pytest.approx(15, abs=1) and len(calls) == 2


def test_single_and_vectorised_agree_with_brute_force():
    tr = make_track("base", 4, 200, SimConfig(), TracksConfig(), 0)
    g = TrackGeometry(tr)
    rng = np.random.default_rng(2)
    idx = rng.integers(0, len(tr.points), 400)
    q = tr.points[idx] + rng.normal(0, 1.5, (400, 2))
    q = np.concatenate([q, [[5000.0, 5000.0], [-300.0, 40.0]]])  # far from the road too
    p = g.project_many(q, yaw=np.full(len(q), 0.4))
    brute = np.argmin(((q[:, None, :] - tr.points[None]) ** 2).sum(-1), axis=1)
    assert np.all(np.abs(p.index - brute) <= 1)
    for i in range(0, len(q), 7):
        one = g.project(*q[i], yaw=0.4)
        assert one.index == p.index[i]
        for name in ("s", "lateral", "road_heading", "heading_error", "boundary_distance"):
            assert getattr(one, name) == pytest.approx(getattr(p[i], name), abs=1e-9)


def test_far_queries_use_the_ring_search_and_stay_exact():
    tr = make_track("train", 3, 30, SimConfig(), TracksConfig(), 0)
    g = TrackGeometry(tr)
    k = np.array([40, 150, 300])
    q = tr.points[k] + 30.0 * tr.normals[k]  # 30 m to the left: beyond the 3x3 cells
    p = g.project_many(q)
    brute = np.argmin(((q[:, None, :] - tr.points[None]) ** 2).sum(-1), axis=1)
    assert np.all(np.abs(p.index - brute) <= 1)
    for i in range(3):
        assert g.project(*q[i]).index == p.index[i]


def test_heading_error_wraps_to_half_open_interval():
    g = TrackGeometry(straight(0.0))
    assert g.project(50.0, -5.0, yaw=math.pi).heading_error == pytest.approx(math.pi)
    assert g.project(50.0, -5.0, yaw=-math.pi).heading_error == pytest.approx(math.pi)
    assert g.project(50.0, -5.0, yaw=3 * math.pi / 2).heading_error == pytest.approx(-math.pi / 2)
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(math.pi) == math.pi
    assert wrap_angle(0.0) == 0.0
    w = wrap_angles(np.array([-math.pi, 3 * math.pi, -0.1, 7.0]))
    assert np.allclose(w, [math.pi, math.pi, -0.1, 7.0 - 2 * math.pi])


def test_ends_and_point_at():
    tr = straight(0.0, length=100.0, origin=(0.0, 0.0))
    g = TrackGeometry(tr)
    assert g.project(-3.0, 0.5).s == 0.0
    end = g.project(104.0, -0.5)
    assert end.s == pytest.approx(100.0) and end.lateral == pytest.approx(-0.5)
    assert g.point_at(12.25) == pytest.approx((12.25, 0.0, 0.0))
    assert g.point_at(-5.0)[:2] == pytest.approx((0.0, 0.0))
    assert g.point_at(1e6)[:2] == pytest.approx((100.0, 0.0))
    xy, h = g.points_at(np.array([0.0, 33.3, 100.0]))
    assert np.allclose(xy, [[0, 0], [33.3, 0], [100, 0]]) and np.allclose(h, 0)
    c = TrackGeometry(circle(20.0))
    x, y, h = c.point_at(10.0)
    assert math.hypot(x, y - 20.0) == pytest.approx(20.0, abs=2e-4)


def test_project_many_bad_input():
    g = TrackGeometry(straight())
    with pytest.raises(ValueError, match=r"must be \(M, 2\), got \(3,\)"):
        g.project_many(np.zeros(3))
    with pytest.raises(ValueError, match=r"NaN"):
        g.project_many(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValueError, match=r"yaw must be \(1,\)"):
        g.project_many(np.zeros((1, 2)), yaw=np.zeros(2))
    assert len(g.project_many(np.zeros((0, 2)))) == 0
    with pytest.raises(ValueError, match=r"point must be finite, got \(nan, 1.0\)"):
        g.project(float("nan"), 1.0)
