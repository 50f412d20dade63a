"""What the collection loop drives: a world that renders, steps and shows the expert its state.

The built-in :class:`SimWorld` is our simulator plus its camera. Other worlds (a remote
simulator over TCP, Gymnasium's CarRacing) implement the same few methods, and the loop,
the rules and the log do not change.

Two optional extras (each its own protocol, so a world without them is still a World):

- :class:`EncodedFrames`: ``encoded_frame()`` gives the frame as the JPEG bytes the world
  already has (a simulator's camera stream); the loop logs them as they are, without a
  decode and a re-encode, and decodes them (``render``) only when the novice needs pixels.
- :class:`OwnTracks`, on a world *factory*: the roads the world drives itself (a simulator's
  own map); ``run_drive`` then logs and drives those instead of planning tracks.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import ExpertView
from rgdagger.collect.sim import Observation, Simulator, StepOutcome
from rgdagger.config.collect import SignalsConfig, SimConfig
from rgdagger.datasets.network_input import INPUT_SHAPE, to_network_input
from rgdagger.datasets.track import Track, TrackKind


@runtime_checkable
class World(Protocol):
    """One track's drive, as the loop sees it."""

    track: Track
    """The road (logged to /map/road; its id and seed name the track)."""

    def reset(self) -> Observation:
        """Start the drive; the car's state, projection and signals."""
        ...

    def render(self) -> np.ndarray:
        """The driver view now, RGB uint8 (H, W, 3) at the world's camera size."""
        ...

    def network_input(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` as the novice's (66, 200, 3) input."""
        ...

    def step(self, steer: float) -> StepOutcome:
        """Apply the steering for one control period."""
        ...

    def expert_view(self) -> ExpertView:
        """The privileged state an expert acts on now."""
        ...


@runtime_checkable
class EncodedFrames(Protocol):
    """A world whose frames exist as JPEG bytes already (optional, beside :class:`World`)."""

    def encoded_frame(self) -> bytes | None:
        """The frame ``render()`` would give now, as the JPEG bytes the world has (logged as
        they are, after the cheap checks of ``rgdagger.collect.encoded_frames.check_jpeg``);
        None when it has none this step (the loop then renders and encodes as usual)."""
        ...


@runtime_checkable
class OwnTracks(Protocol):
    """A world factory (``run_drive(worlds=...)``) whose simulator drives roads of its own."""

    def own_tracks(self, kind: TrackKind, seconds: float) -> list[tuple[Track, float]] | None:
        """The (road, drive seconds) pairs of the drive, in order, or None to drive the
        toolkit's plan. ``kind`` is the drive's (base, train or test: the log records it
        for every road) and ``seconds`` the config's drive time of one such track (the
        default for a road that has none of its own)."""
        ...


class SimWorld:
    """Our simulator on ``track`` for ``duration_s``, seen through ``camera``."""

    def __init__(
        self,
        track: Track,
        sim: SimConfig,
        signals: SignalsConfig,
        camera: Camera,
        duration_s: float,
    ) -> None:
        self.track = track
        self.sim = Simulator(track, sim, signals, duration_s=duration_s)
        self.camera = camera
        self._buf = np.empty((camera.cfg.height, camera.cfg.width, 3), np.uint8)
        self._net = self._buf.shape == INPUT_SHAPE

    def reset(self) -> Observation:
        return self.sim.reset()

    def render(self) -> np.ndarray:
        st, proj = self.sim.state, self.sim.projection
        return self.camera.render(self.track, st.x, st.y, st.yaw, out=self._buf, hint=proj.index)

    def network_input(self, frame: np.ndarray) -> np.ndarray:
        return frame if self._net else self.camera.to_network_input(frame)

    def step(self, steer: float) -> StepOutcome:
        return self.sim.step(steer)

    def expert_view(self) -> ExpertView:
        return self.sim.expert_view()


def generic_network_input(frame: np.ndarray) -> np.ndarray:
    """Any frame as (66, 200, 3): the centred 200:66 band, resized (for outside worlds)."""
    return to_network_input(frame)
