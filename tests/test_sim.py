"""The simulator: reset, stepping, falls and put-back, drive end, determinism, bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect.experts import make_expert
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import make_track
from rgdagger.config.collect import ExpertConfig, SignalsConfig, SimConfig, TracksConfig
from rgdagger.datasets.track import Track

SIM, SIGNALS, TRACKS = SimConfig(), SignalsConfig(), TracksConfig()


def straight(length: float = 200.0, width: float = 3.1) -> Track:
    n = int(length / 0.5) + 1
    pts = np.stack([np.arange(n) * 0.5, np.zeros(n)], 1)
    return Track("straight", "train", 0, pts, np.zeros(n), width, "fields")


def test_reset_puts_the_car_on_the_centreline():
    track = make_track("train", 0, 30, SIM, TRACKS, 0)
    sim = Simulator(track, SIM, SIGNALS, 30)
    obs = sim.reset()
    assert (obs.state.x, obs.state.y, obs.state.yaw) == (0.0, 0.0, track.heading[0])
    assert obs.state.speed == SIM.speed_ms and obs.time == 0.0 and obs.step_index == 0
    assert obs.projection.lateral == 0.0 and obs.projection.heading_error == 0.0
    assert obs.signals.boundary_distance == 3.1 / 2
    assert obs.signals.signal_lane == 0.1 and obs.signals.signal_orient == 0.0
    later = sim.reset(start_s=50.0)
    assert later.projection.s == 50.0 and later.projection.index == 100


def test_drive_ends_when_the_time_is_used():
    sim = Simulator(make_track("train", 1, 30, SIM, TRACKS, 0), SIM, SIGNALS, 30)
    sim.reset()
    outs = [sim.step(0.0) for _ in range(150)]
    assert [o.done for o in outs].count(True) == 1 and outs[-1].done
    assert outs[-1].done_reason == "time" and outs[-1].step_index == 150
    assert outs[-1].time == 150 * 0.2 and sim.time == outs[-1].time
    assert outs[10].time == 11 * 0.2  # time is step * dt, no accumulated drift
    with pytest.raises(RuntimeError, match=r"drive is over"):
        sim.step(0.0)
    sim.reset()
    assert not sim.done and sim.step(0.0).step_index == 1


def test_drive_ends_when_the_road_ends():
    sim = Simulator(straight(20.0), SIM, SIGNALS)  # no drive time: until the road ends
    sim.reset()
    outs = []
    while not sim.done:
        outs.append(sim.step(0.0))
    # 20 m at 20/3.6 m/s * 0.2 s = 1.11 m per step: the 18th step passes the end
    assert len(outs) == 18 and outs[-1].done_reason == "road_end"
    assert outs[-1].projection.s == pytest.approx(20.0)


def test_fall_puts_the_car_back_parallel_at_the_nearest_point():
    sim = Simulator(straight(), SIM, SIGNALS, 60)
    sim.reset()
    radius = SIM.wheelbase_m / math.tan(math.radians(30))
    per_step = SIM.speed_ms * SIM.dt / radius
    outs = [sim.step(1.0) for _ in range(5)]
    # full left lock: y = R (1 - cos(k phi)) = 0.13, 0.52, 1.14, 1.96 m: the 4th step leaves
    assert [o.fall for o in outs] == [False, False, False, True, False]
    for k in range(3):
        assert outs[k].state.y == pytest.approx(radius * (1 - math.cos((k + 1) * per_step)))
    fell = outs[3]
    x_off, y_off = radius * math.sin(4 * per_step), radius * (1 - math.cos(4 * per_step))
    assert (fell.fall_state.x, fell.fall_state.y) == pytest.approx((x_off, y_off))
    assert fell.fall_projection.boundary_distance == pytest.approx(1.55 - y_off)
    assert fell.fall_projection.boundary_distance < 0
    assert (fell.state.x, fell.state.y, fell.state.yaw) == pytest.approx((x_off, 0.0, 0.0))
    assert fell.projection.lateral == 0.0 and fell.projection.heading_error == 0.0
    assert fell.signals.boundary_distance == 1.55 and fell.signals.signal_orient == 0.0
    assert fell.steer == 1.0 and not fell.done
    # and drives on from there
    assert outs[4].state.x == pytest.approx(x_off + radius * math.sin(per_step))
    assert outs[4].fall_state is None and outs[4].fall_projection is None


def test_signals_follow_the_pose():
    sim = Simulator(straight(), SIM, SIGNALS, 60)
    sim.reset()
    out = sim.step(0.6)
    assert out.signals.lateral_offset == out.projection.lateral > 0
    assert out.signals.heading_error == pytest.approx(out.state.yaw)
    assert out.signals.boundary_distance == pytest.approx(1.55 - out.state.y)


def test_same_seed_same_trajectory():
    def run(rng_seed: int) -> np.ndarray:
        track = make_track("test", 2, 40, SIM, TRACKS, 9)
        sim = Simulator(track, SIM, SIGNALS, 40)
        expert = make_expert(ExpertConfig(kind="human", noise_std=0.2), SIM)
        sim.reset()
        expert.reset(track, np.random.default_rng(rng_seed))
        rows = []
        while not sim.done:
            o = sim.step(expert.act(sim.expert_view(), True))
            rows.append((o.state.x, o.state.y, o.state.yaw, o.signals.signal_lane, o.steer))
        return np.array(rows)

    a, b, c = run(1), run(1), run(2)
    assert a.shape == (200, 5) and np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_expert_view_carries_the_privileged_state():
    track = straight()
    sim = Simulator(track, SIM, SIGNALS, 10)
    sim.reset()
    sim.step(0.3)
    view = sim.expert_view()
    assert view.track is track and view.geometry is sim.geometry
    assert view.state == sim.state and view.projection == sim.projection
    assert view.time == pytest.approx(0.2) and view.applied_steer == 0.3


@pytest.mark.parametrize("bad", [1.0001, -2, float("nan"), "x"])
def test_bad_steering_names_the_value(bad):
    sim = Simulator(straight(), SIM, SIGNALS, 10)
    sim.reset()
    with pytest.raises(ValueError, match=f"got {bad!r}"):
        sim.step(bad)
    assert sim.step_index == 0  # nothing happened


def test_bad_setup_names_the_value():
    with pytest.raises(ValueError, match=r"positive number of seconds, got 0"):
        Simulator(straight(), SIM, SIGNALS, 0)
    with pytest.raises(ValueError, match=r"got -3"):
        Simulator(straight(), SIM, SIGNALS, -3)
    with pytest.raises(ValueError, match=r"1.5 m wide, too narrow for a car 1.8 m wide"):
        Simulator(straight(width=1.5), SIM, SIGNALS, 10)
    sim = Simulator(straight(), SIM, SIGNALS, 10)
    with pytest.raises(RuntimeError, match=r"reset"):
        sim.step(0.0)
    with pytest.raises(ValueError, match=r"start_s must be in"):
        sim.reset(start_s=500.0)
