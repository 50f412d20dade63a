"""The car: a kinematic bicycle at constant speed, steered in [-1, 1].

The state's (x, y) is the midpoint of the rear axle, the car's reference point (falls and
signals are measured there). With the wheel angle ``delta`` held over a control period the
rear axle drives a circle of radius ``wheelbase / tan(delta)``; each of the ``substeps``
sub-steps advances along that arc exactly, so the result does not depend on the step size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rgdagger.collect.geometry import wrap_angle
from rgdagger.config.collect import SimConfig


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Pose and speed of the car."""

    x: float
    """Rear-axle midpoint, metres."""
    y: float
    """Rear-axle midpoint, metres."""
    yaw: float
    """Driving direction, radians in (-pi, pi]."""
    speed: float
    """Forward speed, m/s."""


def check_steer(steer: float) -> float:
    """``steer`` as a float in [-1, 1]; ValueError naming the value otherwise (NaN included)."""
    try:
        value = float(steer)
    except (TypeError, ValueError):
        raise ValueError(f"steering must be a number in [-1, 1], got {steer!r}") from None
    if not -1.0 <= value <= 1.0:  # also False for NaN
        raise ValueError(f"steering must be in [-1, 1], got {steer!r}")
    return value


def wheel_angle(steer: float, sim: SimConfig) -> float:
    """Wheel angle in radians for a steering command in [-1, 1]."""
    return check_steer(steer) * sim.max_steer_rad


def bicycle_step(state: VehicleState, steer: float, sim: SimConfig) -> VehicleState:
    """The state one control period (``sim.dt``) later, steering held at ``steer``."""
    curvature = math.tan(wheel_angle(steer, sim)) / sim.wheelbase_m
    h = state.speed * sim.dt / sim.substeps
    x, y, yaw = state.x, state.y, state.yaw
    if abs(curvature) < 1e-12:
        c, s = math.cos(yaw), math.sin(yaw)
        step = h * sim.substeps
        return VehicleState(x + step * c, y + step * s, yaw, state.speed)
    r = 1.0 / curvature
    dyaw = h * curvature
    for _ in range(sim.substeps):
        new_yaw = yaw + dyaw
        x += r * (math.sin(new_yaw) - math.sin(yaw))
        y -= r * (math.cos(new_yaw) - math.cos(yaw))
        yaw = new_yaw
    return VehicleState(x, y, wrap_angle(yaw), state.speed)
