"""The driving simulator: one car on one track, stepped at the control rate.

``step(steer)`` moves the car one control period, projects it on the road and computes the
safety signals. When the car's reference point leaves the road (``|lateral| > width/2``)
the step is a fall: the car is put back on the centreline at the nearest point, parallel
to the road, and drives on. A drive is done when its drive time is used or the road ends.
No rendering here: the camera reads the returned state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from rgdagger.collect.experts import ExpertView
from rgdagger.collect.geometry import Projection, TrackGeometry
from rgdagger.collect.signals import Signals, compute_signals
from rgdagger.collect.vehicle import VehicleState, bicycle_step, check_steer
from rgdagger.config.collect import SignalsConfig, SimConfig
from rgdagger.datasets.track import Track

DoneReason = Literal["time", "road_end"]


@dataclass(frozen=True, slots=True)
class Observation:
    """The simulator's state after ``reset``."""

    state: VehicleState
    projection: Projection
    signals: Signals
    time: float
    step_index: int


@dataclass(frozen=True, slots=True)
class StepOutcome:
    """What one control step did."""

    state: VehicleState
    """The car after the step (after the put-back when it fell)."""
    projection: Projection
    """``state`` relative to the road."""
    signals: Signals
    """Safety signals of ``state``."""
    fall: bool
    """This step left the road; the car was put back on the centreline."""
    done: bool
    """The drive time is used or the road has ended."""
    time: float
    """Simulation time after the step, seconds since reset."""
    step_index: int
    """Steps taken since reset (1 after the first step)."""
    steer: float
    """The steering that was applied."""
    fall_state: VehicleState | None = None
    """Where the car was when it left the road (None without a fall)."""
    fall_projection: Projection | None = None
    """``fall_state`` relative to the road (negative boundary distance)."""
    done_reason: DoneReason | None = None
    """Why the drive ended: 'time' or 'road_end' (None while it goes on)."""


def done_reason(step: int, max_steps: float, s: float, end_s: float) -> DoneReason | None:
    """Why a drive ends after ``step`` steps at arclength ``s``: its time, the road's end, or
    not yet (None)."""
    if step >= max_steps:
        return "time"
    if s >= end_s:
        return "road_end"
    return None


class DriveReadout:
    """What a drive shows of itself now (shared by the simulator and outside worlds): set
    ``_state``, ``_projection``, ``_signals``, ``_step``, ``_done`` and ``dt``."""

    _state: VehicleState | None
    _projection: Projection | None
    _signals: Signals | None
    _step: int
    _done: bool
    _applied: float
    _max_steps: float
    _end_s: float
    dt: float

    def _commit(
        self, state: VehicleState, proj: Projection, sig: Signals, steer: float,
        fall_state: VehicleState | None, fall_proj: Projection | None,
    ) -> StepOutcome:  # fmt: skip
        """Make one control step's result the drive's state and report it."""
        self._step += 1
        self._state, self._projection, self._signals = state, proj, sig
        self._applied = steer
        reason = done_reason(self._step, self._max_steps, proj.s, self._end_s)
        self._done = reason is not None
        return StepOutcome(
            state, proj, sig, fall_state is not None, self._done, self.time, self._step, steer,
            fall_state, fall_proj, reason,
        )  # fmt: skip

    @property
    def state(self) -> VehicleState:
        """The car now."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    @property
    def projection(self) -> Projection:
        """The car relative to the road now."""
        if self._projection is None:
            raise RuntimeError("call reset() first")
        return self._projection

    @property
    def signals(self) -> Signals:
        """Safety signals now."""
        if self._signals is None:
            raise RuntimeError("call reset() first")
        return self._signals

    @property
    def time(self) -> float:
        """Seconds since reset (step count times the control period, no drift)."""
        return self._step * self.dt

    @property
    def step_index(self) -> int:
        """Steps taken since reset."""
        return self._step

    @property
    def done(self) -> bool:
        """The drive time is used or the road has ended."""
        return self._done


class Simulator(DriveReadout):
    """A drive on ``track``: ``reset()``, then ``step(steer)`` until ``done``."""

    def __init__(
        self, track: Track, sim: SimConfig, signals: SignalsConfig, duration_s: float | None = None
    ) -> None:
        """``duration_s``: drive time (None: until the road ends)."""
        if track.width <= sim.car_width_m:
            raise ValueError(
                f"track {track.track_id} is {track.width} m wide, too narrow for "
                f"a car {sim.car_width_m} m wide"
            )
        if duration_s is not None and not (
            isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0
        ):
            raise ValueError(
                f"drive duration must be a positive number of seconds, got {duration_s!r}"
            )
        self.track = track
        self.sim = sim
        self.signals_cfg = signals
        self.duration_s = duration_s
        self.geometry = TrackGeometry(track)
        self.dt = sim.dt
        self._half_width = track.width / 2.0
        self._end_s = track.length - 1e-6
        # a partial last control period still gets a step
        self._max_steps = math.inf if duration_s is None else math.ceil(duration_s / sim.dt - 1e-9)
        self._state: VehicleState | None = None
        self._projection: Projection | None = None
        self._signals: Signals | None = None
        self._step = 0
        self._done = False
        self._applied = 0.0

    # --------------------------------------------------------------------------- control

    def reset(self, start_s: float = 0.0) -> Observation:
        """Put the car on the centreline at ``start_s`` metres, facing along the road."""
        if not (math.isfinite(start_s) and 0.0 <= start_s < self.track.length):
            raise ValueError(f"start_s must be in [0, {self.track.length}), got {start_s!r}")
        x, y, heading = self.geometry.point_at(start_s)
        self._state = VehicleState(x, y, heading, self.sim.speed_ms)
        self._projection = self._on_centreline(start_s, heading)
        self._signals = compute_signals(self._projection, self.track.width, self.signals_cfg)
        self._step = 0
        self._done = False
        self._applied = 0.0
        return Observation(self._state, self._projection, self._signals, 0.0, 0)

    def step(self, steer: float) -> StepOutcome:
        """Apply ``steer`` (in [-1, 1]) for one control period."""
        if self._state is None or self._projection is None:  # reset() sets both
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the drive is over (done); call reset() to drive again")
        steer = check_steer(steer)
        state = bicycle_step(self._state, steer, self.sim)
        proj = self.geometry.project(state.x, state.y, self._projection.index, state.yaw)
        fall_state = fall_proj = None
        if proj.boundary_distance < 0.0:
            fall_state, fall_proj = state, proj
            x, y, heading = self.geometry.point_at(proj.s)
            state = VehicleState(x, y, heading, state.speed)
            proj = self._on_centreline(proj.s, heading)
        sig = compute_signals(proj, self.track.width, self.signals_cfg)
        return self._commit(state, proj, sig, steer, fall_state, fall_proj)

    def _on_centreline(self, s: float, heading: float) -> Projection:
        index = min(round(s / self.track.spacing), len(self.track.points) - 1)
        return Projection(index, s, 0.0, heading, 0.0, self._half_width)

    def expert_view(self) -> ExpertView:
        """The privileged state an expert acts on at the current step."""
        return ExpertView(
            self.track, self.geometry, self.state, self.projection, self.time, self._applied
        )
