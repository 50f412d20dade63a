"""Experts: who labels and drives when the decision rule hands over control.

- :class:`PurePursuitExpert`: the AI expert. It sees the privileged state (true pose and
  road) and steers the rear axle along the circle through a centreline point
  ``lookahead_m`` ahead: curvature ``2 * y_target / d^2`` in the car's frame.
- :class:`SimulatedHuman`: wraps an expert with the human effects the thesis discusses
  (section 3.5): a takeover reaction delay (after ``in_control`` turns true the previously
  applied steering is kept until ``reaction_delay_s`` has passed), Gaussian steering
  noise and a first-order actuator lag. Seeded by the generator passed to ``reset``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from rgdagger.collect.geometry import Projection, TrackGeometry
from rgdagger.collect.vehicle import VehicleState
from rgdagger.config.collect import ExpertConfig, SimConfig
from rgdagger.datasets.track import Track


@dataclass(frozen=True, slots=True)
class ExpertView:
    """What an expert may look at: the privileged state of the simulator."""

    track: Track
    """The road being driven."""
    geometry: TrackGeometry
    """Geometry queries on that road."""
    state: VehicleState
    """The car's true pose."""
    projection: Projection
    """The car relative to the road."""
    time: float
    """Simulation time of this step, seconds since the track started."""
    applied_steer: float = 0.0
    """Steering applied to the car at the previous step (by whoever drove)."""


@runtime_checkable
class Expert(Protocol):
    """An expert steering policy."""

    def reset(self, track: Track, rng: np.random.Generator) -> None:
        """Start a new track; ``rng`` seeds any randomness of the expert."""

    def act(self, view: ExpertView, in_control: bool) -> float:
        """Steering in [-1, 1] for this step; ``in_control``: the expert's action is applied."""


def _clip(value: float) -> float:
    return -1.0 if value < -1.0 else 1.0 if value > 1.0 else value


class PurePursuitExpert:
    """Pure pursuit on the centreline from the true pose (never falls at the default speed)."""

    def __init__(self, sim: SimConfig, cfg: ExpertConfig) -> None:
        self.wheelbase = sim.wheelbase_m
        self.max_steer = sim.max_steer_rad
        self.lookahead = cfg.lookahead_m

    def reset(self, track: Track, rng: np.random.Generator) -> None:
        """Pure pursuit keeps no state and draws no random numbers."""

    def act(self, view: ExpertView, in_control: bool) -> float:
        st = view.state
        tx, ty, _ = view.geometry.point_at(view.projection.s + self.lookahead)
        dx, dy = tx - st.x, ty - st.y
        c, s = math.cos(st.yaw), math.sin(st.yaw)
        ahead, left = dx * c + dy * s, dy * c - dx * s
        d2 = dx * dx + dy * dy
        if d2 < 1e-9:  # at the very end of the road
            return 0.0
        if ahead <= 0.0:  # target behind: turn towards it as hard as possible
            return 1.0 if left >= 0.0 else -1.0
        delta = math.atan(2.0 * left / d2 * self.wheelbase)
        return _clip(delta / self.max_steer)


class SimulatedHuman:
    """An expert with a takeover reaction delay, Gaussian steering noise and actuator lag."""

    def __init__(self, base: Expert, cfg: ExpertConfig, dt: float) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"control period dt must be positive, got {dt!r}")
        self.base = base
        self.delay = cfg.reaction_delay_s
        self.noise_std = cfg.noise_std
        self.tau = cfg.lag_tau_s
        self.dt = dt
        self._rng = np.random.default_rng(0)
        self._reset_state()

    def _reset_state(self) -> None:
        self._output: float | None = None
        self._last_time: float | None = None
        self._last_in_control = False
        self._takeover_time = -math.inf

    def reset(self, track: Track, rng: np.random.Generator) -> None:
        self.base.reset(track, rng)
        self._rng = rng
        self._reset_state()

    def act(self, view: ExpertView, in_control: bool) -> float:
        """One action per step; a repeated call at the same time returns the same action."""
        if self._output is not None and view.time == self._last_time:
            return self._output
        target = self.base.act(view, in_control)
        if self.noise_std > 0.0:
            target += float(self._rng.normal(0.0, self.noise_std))
        last = self._last_time
        consecutive = last is not None and abs(view.time - last - self.dt) < 0.5 * self.dt
        if in_control and not (consecutive and self._last_in_control):
            self._takeover_time = view.time
        self._last_in_control = in_control
        self._last_time = view.time
        if in_control and view.time - self._takeover_time < self.delay - 1e-9:
            # not reacted yet: the stick stays where the car's steering was
            self._output = _clip(view.applied_steer)
            return self._output
        if self._output is None or self.tau == 0.0:
            self._output = target
        else:
            elapsed = self.dt if last is None else max(view.time - last, self.dt)
            self._output += (1.0 - math.exp(-elapsed / self.tau)) * (target - self._output)
        self._output = _clip(self._output)
        return self._output


EXPERTS: dict[str, Callable[[ExpertConfig, SimConfig], Expert]] = {
    "ai": lambda cfg, sim: PurePursuitExpert(sim, cfg),
    "human": lambda cfg, sim: SimulatedHuman(PurePursuitExpert(sim, cfg), cfg, sim.dt),
}
"""Expert kinds by ``expert.kind``."""


def make_expert(cfg: ExpertConfig, sim: SimConfig) -> Expert:
    """The expert ``cfg.kind`` names."""
    try:
        factory = EXPERTS[cfg.kind]
    except KeyError:
        raise ValueError(f"expert.kind {cfg.kind!r} is not one of {sorted(EXPERTS)}") from None
    return factory(cfg, sim)
