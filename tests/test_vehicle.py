"""Kinematic bicycle against the analytic circle radius L / tan(delta)."""

from __future__ import annotations

import math

import pytest

from rgdagger.collect.vehicle import VehicleState, bicycle_step, check_steer, wheel_angle
from rgdagger.config.collect import SimConfig

SIM = SimConfig()


@pytest.mark.parametrize("steer", [0.25, 0.5, 1.0, -0.7])
def test_constant_steering_drives_the_analytic_circle(steer):
    delta = math.radians(SIM.max_steer_deg) * steer
    radius = SIM.wheelbase_m / math.tan(delta)  # signed: > 0 turns left
    state = VehicleState(3.0, -2.0, 0.4, SIM.speed_ms)
    cx, cy = 3.0 - radius * math.sin(0.4), -2.0 + radius * math.cos(0.4)
    for k in range(1, 60):
        state = bicycle_step(state, steer, SIM)
        assert math.hypot(state.x - cx, state.y - cy) == pytest.approx(abs(radius), abs=1e-9)
        expected_yaw = 0.4 + k * SIM.speed_ms * SIM.dt / radius
        assert math.remainder(state.yaw - expected_yaw, 2 * math.pi) == pytest.approx(0, abs=1e-9)
        assert -math.pi < state.yaw <= math.pi


def test_straight_and_speed():
    assert SIM.speed_ms == pytest.approx(20 / 3.6) and SIM.dt == 0.2
    s = bicycle_step(VehicleState(0.0, 0.0, math.pi / 2, SIM.speed_ms), 0.0, SIM)
    assert (s.x, s.y, s.yaw) == pytest.approx((0.0, SIM.speed_ms * 0.2, math.pi / 2))
    assert s.speed == SIM.speed_ms


def test_substeps_do_not_change_the_path_and_mirror_symmetry():
    one, ten = SimConfig(substeps=1), SimConfig(substeps=10)
    a = b = VehicleState(0.0, 0.0, 0.0, 5.0)
    for steer in (0.3, -0.8, 1.0, 0.0, -1.0):
        a, b = bicycle_step(a, steer, one), bicycle_step(b, steer, ten)
    assert (a.x, a.y, a.yaw) == pytest.approx((b.x, b.y, b.yaw), abs=1e-9)
    left = bicycle_step(VehicleState(0, 0, 0, 5.0), 0.6, SIM)
    right = bicycle_step(VehicleState(0, 0, 0, 5.0), -0.6, SIM)
    assert (left.x, left.y, left.yaw) == pytest.approx((right.x, -right.y, -right.yaw))


def test_wheel_angle_mapping():
    assert wheel_angle(1.0, SIM) == pytest.approx(math.radians(30))
    assert wheel_angle(-0.5, SIM) == pytest.approx(-math.radians(15))
    assert SIM.min_turn_radius_m == pytest.approx(2.7 / math.tan(math.radians(30)))


@pytest.mark.parametrize("bad", [1.5, -1.01, float("nan"), float("inf"), "left", None])
def test_bad_steering_names_the_value(bad):
    with pytest.raises(ValueError, match=f"got {bad!r}".replace("(", r"\(")):
        bicycle_step(VehicleState(0, 0, 0, 5.0), bad, SIM)
    with pytest.raises(ValueError, match=r"steering"):
        check_steer(bad)


def test_sim_config_errors_name_the_value():
    with pytest.raises(ValueError, match=r"sim.road_width_m = 1.5 m is too narrow"):
        SimConfig(road_width_m=1.5)
    with pytest.raises(ValueError, match=r"sim.substeps must be an integer >= 1, got 0"):
        SimConfig(substeps=0)
    with pytest.raises(ValueError, match=r"sim.control_hz must be a positive number, got -5"):
        SimConfig(control_hz=-5)
