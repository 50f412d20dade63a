"""Experts: the AI expert never falls; the simulated human's delay, noise and lag."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.collect.experts import (
    Expert,
    ExpertView,
    PurePursuitExpert,
    SimulatedHuman,
    make_expert,
)
from rgdagger.collect.geometry import TrackGeometry
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import drive_seconds, make_track
from rgdagger.collect.vehicle import VehicleState
from rgdagger.config.collect import ExpertConfig, SignalsConfig, SimConfig, TracksConfig
from rgdagger.datasets.track import Track

SIM, TRACKS, SIGNALS = SimConfig(), TracksConfig(), SignalsConfig()
SHORT_S = 60.0


def drive(track: Track, expert: Expert, seconds: float, start_s: float = 0.0, seed: int = 0):
    """Drive with the expert in control; (falls, max |lateral|, steps)."""
    sim = Simulator(track, SIM, SIGNALS, seconds)
    sim.reset(start_s)
    expert.reset(track, np.random.default_rng(seed))
    falls, worst, steps = 0, 0.0, 0
    while not sim.done:
        out = sim.step(expert.act(sim.expert_view(), True))
        falls += out.fall
        worst = max(worst, abs(out.projection.lateral))
        steps += 1
    return falls, worst, steps


@pytest.mark.parametrize("kind", ["base", "train", "test"])
def test_ai_expert_never_falls_on_50_seeds(kind):
    """Full-length roads; two full drives per kind, the rest 60 s from a random start."""
    expert = make_expert(ExpertConfig(), SIM)
    full = drive_seconds(kind, TRACKS)
    rng = np.random.default_rng(11)
    worst = 0.0
    for i in range(50):
        track = make_track(kind, i, full, SIM, TRACKS, 0)
        if kind == "train" or i < 2:
            seconds, start = full, 0.0
        else:
            seconds = SHORT_S
            start = rng.uniform(0.0, track.length - SIM.speed_ms * SHORT_S - TRACKS.end_margin_m)
        falls, lat, steps = drive(track, expert, seconds, start)
        assert falls == 0, f"{track.track_id} fell {falls} times"
        assert steps == round(seconds * SIM.control_hz)
        worst = max(worst, lat)
    assert worst < 0.3  # far from the 1.55 m to the edge


def test_simulated_human_with_defaults_stays_on_the_road():
    expert = make_expert(ExpertConfig(kind="human"), SIM)
    assert isinstance(expert, SimulatedHuman)
    for i in range(15):
        falls, lat, _ = drive(make_track("train", i, 30, SIM, TRACKS, 0), expert, 30, seed=i)
        assert falls == 0 and lat < 0.6


STRAIGHT = Track(
    "s",
    "train",
    0,
    np.stack([np.arange(0, 100.5, 0.5), np.zeros(201)], 1),
    np.zeros(201),
    3.1,
    "fields",
)
STRAIGHT_GEOMETRY = TrackGeometry(STRAIGHT)


def straight_view(y: float = 0.0, yaw: float = 0.0, time: float = 0.0, applied: float = 0.0):
    """The car at x = 20 m on a straight road along +x."""
    proj = STRAIGHT_GEOMETRY.project(20.0, y, yaw=yaw)
    state = VehicleState(20.0, y, yaw, SIM.speed_ms)
    return ExpertView(STRAIGHT, STRAIGHT_GEOMETRY, state, proj, time, applied)


def test_pure_pursuit_hand_computed():
    expert = PurePursuitExpert(SIM, ExpertConfig(lookahead_m=5.0))
    assert expert.act(straight_view(), True) == 0.0
    # 1 m left of the road, parallel: target 5 m ahead on the road, 1 m to the right
    delta = math.atan(2.0 * -1.0 / 26.0 * SIM.wheelbase_m)
    assert expert.act(straight_view(y=1.0), False) == pytest.approx(delta / math.radians(30))
    assert expert.act(straight_view(y=-1.0), True) == pytest.approx(-delta / math.radians(30))
    # facing backwards, target behind: full lock towards it, always within [-1, 1]
    assert expert.act(straight_view(y=0.5, yaw=math.pi), True) == 1.0
    assert expert.act(straight_view(y=-0.5, yaw=math.pi), True) == -1.0
    assert expert.act(straight_view(y=1.5, yaw=-1.2), True) == 1.0  # saturated


class Scripted:
    """A base expert that plays back fixed actions."""

    def __init__(self, actions):
        self.actions = list(actions)
        self.resets = 0

    def reset(self, track, rng):
        self.resets += 1

    def act(self, view, in_control):
        return self.actions.pop(0)


def human(actions, delay=0.3, noise=0.0, tau=0.0, seed=0):
    h = SimulatedHuman(
        Scripted(actions),
        ExpertConfig(kind="human", reaction_delay_s=delay, noise_std=noise, lag_tau_s=tau),
        SIM.dt,
    )
    h.reset(STRAIGHT, np.random.default_rng(seed))
    return h


def test_reaction_delay_holds_the_applied_steering_after_a_takeover():
    h = human([0.2] * 8, delay=0.3)
    out = [
        h.act(straight_view(time=0.0, applied=-0.4), False),  # queried, not in control
        h.act(straight_view(time=0.2, applied=-0.4), True),  # takeover: 0.0 s < 0.3 s
        h.act(straight_view(time=0.4, applied=-0.4), True),  # 0.2 s < 0.3 s
        h.act(straight_view(time=0.6, applied=-0.4), True),  # 0.4 s: reacted
        h.act(straight_view(time=0.8, applied=0.2), True),
        # not called at 1.0 s (novice drove): 1.2 s is a new takeover
        h.act(straight_view(time=1.2, applied=0.9), True),
        h.act(straight_view(time=1.4, applied=0.9), True),
        h.act(straight_view(time=1.6, applied=0.9), True),
    ]
    assert out == [0.2, -0.4, -0.4, 0.2, 0.2, 0.9, 0.9, 0.2]
    assert h.base.resets == 1
    h0 = human([0.2, 0.2], delay=0.0)
    assert h0.act(straight_view(time=0.0, applied=-0.4), True) == 0.2


def test_actuator_lag_is_first_order():
    h = human([0.0, 1.0, 1.0, 1.0], delay=0.0, tau=0.2)
    got = [h.act(straight_view(time=0.2 * k), True) for k in range(4)]
    a = 1.0 - math.exp(-0.2 / 0.2)
    assert got == pytest.approx([0.0, a, a + a * (1 - a), 1 - (1 - a) ** 3])
    # a repeated call in the same step returns the same action (no extra lag or noise)
    assert h.act(straight_view(time=0.2 * 3), True) == got[-1]


def test_noise_is_seeded_gaussian_and_clipped():
    a = human([0.0] * 2000, delay=0.0, noise=0.1, seed=5)
    b = human([0.0] * 2000, delay=0.0, noise=0.1, seed=5)
    c = human([0.0] * 2000, delay=0.0, noise=0.1, seed=6)
    xa = [a.act(straight_view(time=0.2 * k), True) for k in range(2000)]
    xb = [b.act(straight_view(time=0.2 * k), True) for k in range(2000)]
    xc = [c.act(straight_view(time=0.2 * k), True) for k in range(2000)]
    assert xa == xb and xa != xc
    assert np.std(xa) == pytest.approx(0.1, rel=0.08) and abs(np.mean(xa)) < 0.01
    d = human([1.0] * 300, delay=0.0, noise=0.5, seed=1)
    xd = [d.act(straight_view(time=0.2 * k), True) for k in range(300)]
    assert max(xd) == 1.0 and min(xd) >= -1.0


def test_make_expert_and_protocol():
    ai = make_expert(ExpertConfig(kind="ai"), SIM)
    assert isinstance(ai, PurePursuitExpert) and isinstance(ai, Expert)
    assert isinstance(make_expert(ExpertConfig(kind="human"), SIM).base, PurePursuitExpert)
    with pytest.raises(ValueError, match=r"expert.kind 'robot' is not one of"):
        make_expert(ExpertConfig(kind="robot"), SIM)
    with pytest.raises(ValueError, match=r"dt must be positive, got 0"):
        SimulatedHuman(ai, ExpertConfig(), 0)
    with pytest.raises(ValueError, match=r"expert.noise_std must be >= 0, got -0.1"):
        ExpertConfig(noise_std=-0.1)
