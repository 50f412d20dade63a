"""The simulator as a Gymnasium environment, for other libraries (imitation, stable-baselines3).

    import gymnasium as gym
    import rgdagger.collect.gym_env  # registers the id
    env = gym.make("rgdagger/Driving-v0", kind="train", duration_s=30)

Observation: the driver view, uint8 (66, 200, 3) RGB. Action: steering in [-1, 1].
Reward: metres of road progress per metre driven (1 on a perfect lap), minus 10 per fall.
Falls do not terminate (the car is put back on the road, as in the thesis); the episode is
truncated when the drive time is used or the road ends. ``info`` carries the signals, the
fall flag and the AI expert's action for the current observation (``expert_action``), so
DAgger-style libraries can query it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import make_expert
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import drive_seconds, make_track
from rgdagger.config import Config
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.datasets.track import TrackKind

ENV_ID = "rgdagger/Driving-v0"
FALL_PENALTY = 10.0


class DrivingEnv(gym.Env):
    """Constant-speed, steering-only driving on seeded procedural roads."""

    # An instance attribute on gym.Env (not a ClassVar), so it is declared as the base does.
    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 5}  # noqa: RUF012

    def __init__(
        self,
        config: Config | None = None,
        kind: TrackKind = "train",
        track_index: int | None = None,
        duration_s: float | None = None,
        render_mode: str | None = None,
    ) -> None:
        self.cfg = config or Config()
        if kind not in ("base", "train", "test"):
            raise ValueError(f"kind must be 'base', 'train' or 'test', got {kind!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.kind = kind
        self.track_index = track_index
        self.duration_s = duration_s or drive_seconds(kind, self.cfg.tracks)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, INPUT_SHAPE, np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._camera = Camera(self.cfg.camera)
        self._expert = make_expert(self.cfg.expert, self.cfg.sim)
        self._sim: Simulator | None = None
        self._frame: np.ndarray | None = None

    def _running(self) -> Simulator:
        """The drive in progress (``reset`` starts one)."""
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        return self._sim

    def _observe(self) -> np.ndarray:
        sim = self._running()
        st = sim.state
        self._frame = self._camera.render(sim.track, st.x, st.y, st.yaw, hint=sim.projection.index)
        return np.ascontiguousarray(self._camera.to_network_input(self._frame))

    def _info(self, fall: bool) -> dict[str, Any]:
        sim = self._running()
        sig = sim.signals
        return {
            "signal_lane": sig.signal_lane,
            "signal_orient": sig.signal_orient,
            "boundary_distance": sig.boundary_distance,
            "lateral_offset": sig.lateral_offset,
            "heading_error": sig.heading_error,
            "fall": fall,
            "expert_action": np.array([self._expert.act(sim.expert_view(), True)], np.float32),
            "track_id": sim.track.track_id,
            "time": sim.time,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new drive; the track is ``options['track_index']``, the constructor's, or drawn."""
        super().reset(seed=seed)
        options = options or {}
        index = options.get("track_index", self.track_index)
        if index is None:
            index = int(self.np_random.integers(0, 1_000_000))
        master = self.cfg.seed if seed is None else int(seed)
        track = make_track(
            self.kind, int(index), self.duration_s, self.cfg.sim, self.cfg.tracks, master
        )
        self._sim = Simulator(track, self.cfg.sim, self.cfg.signals, duration_s=self.duration_s)
        self._sim.reset()
        self._expert.reset(track, np.random.default_rng(self.np_random.integers(2**32)))
        return self._observe(), self._info(False)

    def step(self, action):
        """Apply the steering; reward is progress minus the fall penalty."""
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        steer = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        s_before = self._sim.projection.s
        out = self._sim.step(steer)
        driven = self.cfg.sim.speed_ms * self.cfg.sim.dt
        reward = (out.projection.s - s_before) / driven - FALL_PENALTY * out.fall
        return self._observe(), float(reward), False, bool(out.done), self._info(out.fall)

    def render(self):
        """The last driver-view frame at the camera's size (rgb_array mode)."""
        if self.render_mode == "rgb_array":
            return None if self._frame is None else self._frame.copy()
        return None


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent)."""
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="rgdagger.collect.gym_env:DrivingEnv")


register_envs()
