"""The simulator as a Gymnasium environment, for other libraries (imitation, stable-baselines3).

    import gymnasium as gym
    import rgdagger  # registers the id (cheaply: no torch, no OpenCV)
    env = gym.make("rgdagger/Driving-v0", kind="train", duration_s=30)
    # in a fresh process (a subprocess vector env): gym.make("rgdagger:rgdagger/Driving-v0")

Observation: the driver view, uint8 (66, 200, 3) RGB. Action: steering in [-1, 1].
Reward: metres of road progress per metre driven (1 on a perfect lap), minus 10 per fall.
Falls do not terminate (the car is put back on the road, as in the thesis); the episode is
truncated when the drive time is used or the road ends. ``info`` carries the signals, the
fall flag and the AI expert's action for the current observation (``expert_action``), so
DAgger-style libraries can query it.

Which road: ``reset(seed=s)`` seeds the env's random stream, which draws the track (an index
of the env's ``kind`` under the config's master seed) and the expert's noise, so a seed picks
the road. ``options={"track_index": k}`` picks track ``k`` instead and ``options={"kind":
"test"}`` another kind for that episode. The held-out test track that ``rgdagger-evaluate
drive`` drives is ``gym.make(ID, kind="test")`` + ``reset(options={"track_index": 0})``
(``tracks.test_tracks`` of them: indexes 0 .. test_tracks - 1), at the config's seed.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rgdagger import GYM_ENV_ID, register_gym_env
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import make_expert
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import KIND_CODE, drive_seconds, make_track
from rgdagger.config import Config
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.datasets.track import Track, TrackKind

ENV_ID = GYM_ENV_ID
FALL_PENALTY = 10.0
_TRACK_DRAWS = 1_000_000
"""A drawn track is one of this many of its kind."""
_OPTIONS = frozenset({"track_index", "kind"})


def _check_kind(kind: object) -> TrackKind:
    if kind not in KIND_CODE:
        raise ValueError(f"kind must be 'base', 'train' or 'test', got {kind!r}")
    return kind  # type: ignore[return-value]


class DrivingEnv(gym.Env):
    """Constant-speed, steering-only driving on seeded procedural roads.

    ``kind``: which family of roads (``base``, ``train``, ``test``: the held-out ones);
    ``track_index``: always this track (None: drawn from the seed); ``duration_s``: the drive
    time (None: the config's for the kind); ``render_mode``: None or ``"rgb_array"`` (the
    camera frame); ``gym.make(..., render_mode="human")`` shows those frames in a pygame
    window through Gymnasium's HumanRendering (the ``human`` extra).
    """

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
        self.kind = _check_kind(kind)
        if render_mode == "human":
            raise ValueError(
                "render_mode='human': the env draws no window itself; "
                "gym.make('rgdagger/Driving-v0', render_mode='human') shows its rgb_array "
                "frames in a pygame window (pip install 'rgdagger[human]'), or watch a drive "
                "with rgdagger-evaluate drive --rerun"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.track_index = track_index
        self._duration_s = duration_s
        self.duration_s = duration_s or drive_seconds(kind, self.cfg.tracks)
        self.render_mode = render_mode
        self.observation_space = spaces.Box(0, 255, INPUT_SHAPE, np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._camera = Camera(self.cfg.camera)
        self._net = (self.cfg.camera.height, self.cfg.camera.width, 3) == INPUT_SHAPE
        self._expert = make_expert(self.cfg.expert, self.cfg.sim)
        self._driven = self.cfg.sim.speed_ms * self.cfg.sim.dt
        self._sim: Simulator | None = None
        self._frame: np.ndarray | None = None
        self._expert_action: np.ndarray | None = None

    @property
    def track(self) -> Track:
        """The road of the episode in progress (``reset`` draws it)."""
        return self._running().track

    def expert_action(self) -> np.ndarray:
        """The AI expert's action (1,) float32 for the last observation: the same value as
        that step's ``info["expert_action"]``, computed once per step (a simulated human's
        state advances once), for SB3's ``env_method`` (``rgdagger.collect.sb3.ExpertPolicy``)."""
        self._running()
        assert self._expert_action is not None  # reset and step set it
        return self._expert_action.copy()

    def _running(self) -> Simulator:
        """The drive in progress (``reset`` starts one)."""
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        return self._sim

    def _observe(self, sim: Simulator) -> np.ndarray:
        st = sim.state
        frame = self._camera.render(sim.track, st.x, st.y, st.yaw, hint=sim.projection.index)
        self._frame = frame  # a new array each step: observations may be kept
        return frame if self._net else np.ascontiguousarray(self._camera.to_network_input(frame))

    def _info(self, sim: Simulator, fall: bool) -> dict[str, Any]:
        sig = sim.signals
        action = np.empty(1, np.float32)
        action[0] = self._expert.act(sim.expert_view(), True)
        self._expert_action = action
        return {
            "signal_lane": sig.signal_lane,
            "signal_orient": sig.signal_orient,
            "boundary_distance": sig.boundary_distance,
            "lateral_offset": sig.lateral_offset,
            "heading_error": sig.heading_error,
            "fall": fall,
            "expert_action": action,
            "track_id": sim.track.track_id,
            "time": sim.time,
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """A new drive. The road: ``options['track_index']``, else the constructor's, else
        drawn from the env's random stream (``seed`` seeds it); of ``options['kind']``, else
        the constructor's kind; at the config's master seed."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - _OPTIONS
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: {sorted(_OPTIONS)}")
        kind = _check_kind(options.get("kind", self.kind))
        index = options.get("track_index", self.track_index)
        if index is None:
            index = int(self.np_random.integers(0, _TRACK_DRAWS))
        duration = self._duration_s or drive_seconds(kind, self.cfg.tracks)
        track = make_track(kind, index, duration, self.cfg.sim, self.cfg.tracks, self.cfg.seed)
        sim = self._sim = Simulator(track, self.cfg.sim, self.cfg.signals, duration_s=duration)
        sim.reset()
        self._expert.reset(track, np.random.default_rng(self.np_random.integers(2**32)))
        return self._observe(sim), self._info(sim, False)

    def step(self, action):
        """Apply the steering; reward is progress minus the fall penalty."""
        sim = self._sim
        if sim is None:
            raise RuntimeError("call reset() before step()")
        steer = float(action[0] if isinstance(action, np.ndarray) and action.ndim == 1 else
                      np.asarray(action, dtype=np.float64).reshape(-1)[0])  # fmt: skip
        s_before = sim.projection.s
        out = sim.step(steer)
        reward = (out.projection.s - s_before) / self._driven - FALL_PENALTY * out.fall
        return self._observe(sim), float(reward), False, bool(out.done), self._info(sim, out.fall)

    def render(self):
        """The last driver-view frame at the camera's size (rgb_array mode)."""
        if self.render_mode == "rgb_array":
            return None if self._frame is None else self._frame.copy()
        return None


def register_envs() -> None:
    """Register :data:`ENV_ID` with Gymnasium (idempotent; ``import rgdagger`` already does)."""
    register_gym_env(gym)


register_envs()
