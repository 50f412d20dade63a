"""Gymnasium's CarRacing-v3 as a :class:`~rgdagger.collect.world.World`: a peer simulator.

The collection loop, the rules, the experts and the log run unchanged on a simulator nobody
here wrote (``rgdagger-collect --world carracing``). Needs the optional extra
``gymnasium[box2d]`` (Box2D; pygame-ce draws its frames, headless, no window).

Conventions (read this before comparing numbers with the built-in simulator):

- Units: CarRacing's Box2D units are taken as metres (scale 1). Its car is 5 x 2.4 units,
  about a real car's size in metres; its road is ``2 * TRACK_WIDTH`` = 13.33 m wide.
- Pose: the state's (x, y) is the car's centre (the hull body's origin, midway between the
  axles); falls and signals are measured there. The hull's forward axis is its local +y, so
  our yaw (driving direction) is ``hull.angle + pi/2``; a tile's ``beta`` likewise gives the
  road direction ``beta + pi/2``.
- Steering: ours, in [-1, 1], > 0 turns left. A command means the path curvature our
  bicycle model would drive with it (``tan(steer * sim.max_steer_rad) / sim.wheelbase_m``),
  so the pure-pursuit expert and the novice's labels mean the same turn in both worlds. It
  becomes the wheel angle ``atan(curvature * 3.24 m)`` (CarRacing's wheelbase), capped at
  its lock of 0.4 rad (reached at |steer| ~= 0.65 with the default sim config). CarRacing's
  own ``action[0]`` is the negated wheel angle (its ``step`` calls ``car.steer(-action[0])``:
  ``action[0] < 0`` turns left), so a positive steer here is a negative ``action[0]`` there.
- Speed: constant, ``sim.speed_kmh``: the car starts and is put back at that speed, and a
  small P-controller on gas/brake holds it every physics frame.
- Time: CarRacing runs its physics at 50 FPS; one control step (``sim.dt``) repeats the
  steering for ``50 / sim.control_hz`` frames (10 at 5 Hz). ``control_hz`` must divide 50.
  Physics frames are stepped directly (``car.step`` + ``world.Step``, what its ``step``
  does), so the frame is rendered once per control step, not once per frame, and
  CarRacing's own lap/playfield termination and reward play no part: the drive ends when its
  time is used.
- Road: the closed loop of ``env.unwrapped.track`` becomes an open :class:`Track` (centreline
  smoothed and resampled every ``spacing`` metres) that runs round the loop as many times as
  the drive needs, one lap before the start included (so driving backwards from the start
  stays on the road); projections pass the previous index as the hint, so the lap nearest
  along the road is used and the lap wrap-around is seamless.
- Falls: when the car's centre leaves the road (``|lateral| > width / 2``) the step is a
  fall; the car (hull and wheels) is put back on the centreline at the nearest point,
  parallel to the road, at the target speed, and drives on.
- Frames: :meth:`CarRacingWorld.render` returns CarRacing's 96x96 observation without its
  bottom indicator bar (speed, steering and gyro bars would show the novice the action it
  must predict), i.e. its top 84 rows, resized to the novice's (66, 200, 3). The log keeps
  exactly that frame, so a training set built from the log holds what the novice saw while
  driving; :meth:`~CarRacingWorld.network_input` passes it through. The raw 96x96 frame is
  kept as :attr:`CarRacingWorld.observation`. The view starts at CarRacing's full zoom (its
  one-second zoom-in animation is skipped).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from rgdagger.collect.experts import ExpertView
from rgdagger.collect.geometry import Projection, TrackGeometry, wrap_angle
from rgdagger.collect.signals import Signals, compute_signals
from rgdagger.collect.sim import DriveReadout, Observation, StepOutcome
from rgdagger.collect.vehicle import VehicleState, check_steer
from rgdagger.config import Config
from rgdagger.config.collect import SimConfig
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.datasets.track import Track, TrackKind
from rgdagger.errors import ConfigError

ENV_ID = "CarRacing-v3"
FPS = 50
"""CarRacing's physics frames per second."""
ROAD_WIDTH = 2 * 40 / 6.0
"""CarRacing's road width, ``2 * TRACK_WIDTH`` (its units, taken as metres)."""
WHEELBASE = (80 + 82) * 0.02
"""Front to rear axle of CarRacing's car (wheel anchors at local y = +1.6 and -1.64)."""
STEER_LOCK = 0.4
"""CarRacing's largest wheel angle, radians (the wheel joints' limits)."""
BAR_ROWS = 12
"""Rows of the 96x96 observation taken by the indicator bar at the bottom (5/40 of it)."""
THEME = "carracing"
"""The theme name of a CarRacing track (a label: its look is CarRacing's own)."""
_HALF_PI = 0.5 * math.pi


def _require_box2d():
    """gymnasium, once Box2D is known to import; ConfigError naming the extra otherwise."""
    try:  # lazy: Box2D is the optional extra, probed only when a CarRacing world is made
        import Box2D  # noqa: F401
        import gymnasium as gym
    except ImportError as exc:  # pragma: no cover - depends on the environment
        hint = "pip install 'gymnasium[box2d]' (the extra rgdagger[carracing])"
        raise ConfigError(f"the CarRacing world needs Box2D: {hint}; {exc}") from exc
    return gym


# --------------------------------------------------------------------------- pure geometry


def frames_per_step(control_hz: float) -> int:
    """Physics frames per control step; ValueError unless ``control_hz`` divides 50 FPS."""
    frames = FPS / control_hz
    n = round(frames)
    if n < 1 or abs(frames - n) > 1e-9:
        raise ValueError(
            f"sim.control_hz = {control_hz} must divide CarRacing's {FPS} FPS "
            f"(e.g. 5, 10, 25, 50) so each control step is a whole number of frames"
        )
    return n


def wheel_angle(steer: float, sim: SimConfig) -> float:
    """CarRacing wheel angle (radians, > 0 turns left) driving the path curvature that
    ``steer`` gives our bicycle model under ``sim``, capped at CarRacing's lock."""
    curvature = math.tan(check_steer(steer) * sim.max_steer_rad) / sim.wheelbase_m
    angle = math.atan(curvature * WHEELBASE)
    return min(STEER_LOCK, max(-STEER_LOCK, angle))


def closed_curve(xy: np.ndarray, step: float = 0.25, smooth_m: float = 1.75) -> np.ndarray:
    """A closed polyline (its last point joins its first) as a smooth closed curve.

    The polyline is resampled every ``step`` metres (closing segment included), then
    smoothed with a circular Gaussian of ``smooth_m`` metres (CarRacing's points turn by up
    to 0.31 rad each; the smoothing turns those kinks into a curve, moving points by about
    ``smooth_m**2 / (2 * radius)``, a decimetre on its tightest bends). Returns (M, 2)
    points about ``step`` apart, without repeating the first point at the end.
    """
    pts = np.asarray(xy, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise ValueError(f"a closed centreline needs (N>=3, 2) points, got {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("the centreline contains NaN or infinite points")
    loop = np.vstack([pts, pts[:1]])
    seg = np.hypot(*np.diff(loop, axis=0).T)
    if (seg <= 0).any():
        raise ValueError("the centreline repeats a point (zero-length segment)")
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(8, math.ceil(s[-1] / step))
    q = np.arange(n) * (s[-1] / n)
    dense = np.stack([np.interp(q, s, loop[:, 0]), np.interp(q, s, loop[:, 1])], axis=1)
    if smooth_m <= 0:
        return dense
    sigma = smooth_m / (s[-1] / n)
    radius = min(math.ceil(4 * sigma), (n - 1) // 2)
    k = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    k /= k.sum()
    padded = np.concatenate([dense[-radius:], dense, dense[:radius]]) if radius else dense
    return np.stack([np.convolve(padded[:, c], k, mode="valid") for c in (0, 1)], axis=1)


def sample_loop(
    curve: np.ndarray, s: np.ndarray, half: float = 0.25
) -> tuple[np.ndarray, np.ndarray, float]:
    """Points and headings at arclengths ``s`` round a closed ``curve`` (taken mod its length).

    Headings are the direction of the chord from ``s - half`` to ``s + half``. Returns
    ``(points (M, 2), heading (M,), lap length)``.
    """
    loop = np.vstack([curve, curve[:1]])
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(loop, axis=0).T))])
    lap = float(cum[-1])

    def at(q: np.ndarray) -> np.ndarray:
        q = np.mod(q, lap)
        return np.stack([np.interp(q, cum, loop[:, 0]), np.interp(q, cum, loop[:, 1])], axis=1)

    s = np.asarray(s, dtype=np.float64)
    d = at(s + half) - at(s - half)
    return at(s), np.arctan2(d[:, 1], d[:, 0]), lap


@dataclass(frozen=True)
class LoopTrack:
    """A closed CarRacing loop unrolled into an open :class:`Track`."""

    track: Track
    """The open road: ``laps`` times round the loop, from one lap before the start."""
    lap_length: float
    """Length of one lap of the (smoothed) centreline, metres."""
    start_s: float
    """Arclength on ``track`` of the loop's first point, where the car starts."""

    @property
    def laps(self) -> float:
        """Laps of the loop the open road covers."""
        return self.track.length / self.lap_length


def track_from_tiles(
    tiles,
    *,
    min_length_m: float,
    track_id: str,
    kind: TrackKind,
    seed: int,
    spacing: float = 0.5,
    width: float = ROAD_WIDTH,
    laps_before: int = 1,
) -> LoopTrack:
    """CarRacing's ``track`` tiles ``[(alpha, beta, x, y), ...]`` (a closed loop) as a
    :class:`LoopTrack` whose road reaches at least ``min_length_m`` beyond the start.

    The road starts ``laps_before`` laps before the loop's first point (the car's start) and
    runs on for whole laps until ``min_length_m`` is covered; points are ``spacing`` apart
    everywhere, across the lap joins too.
    """
    arr = np.asarray(tiles, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"expected (N, 4) tiles (alpha, beta, x, y), got {arr.shape}")
    if not (math.isfinite(min_length_m) and min_length_m > 0):
        raise ValueError(f"min_length_m must be positive, got {min_length_m!r}")
    if not (math.isfinite(spacing) and spacing > 0):
        raise ValueError(f"spacing must be positive, got {spacing!r}")
    if not isinstance(laps_before, int) or laps_before < 0:
        raise ValueError(f"laps_before must be an integer >= 0, got {laps_before!r}")
    curve = closed_curve(arr[:, 2:4], step=min(0.25, spacing / 2))
    _, _, lap = sample_loop(curve, np.zeros(1))
    laps_after = math.ceil(min_length_m / lap)
    start_s = laps_before * lap
    n = math.floor((laps_before + laps_after) * lap / spacing) + 1
    s = np.arange(n) * spacing - start_s  # arclength relative to the loop's first point
    points, heading, _ = sample_loop(curve, s, half=spacing / 2)
    track = Track(track_id, kind, int(seed), points, heading, float(width), THEME, spacing)
    return LoopTrack(track, lap, start_s)


@dataclass(frozen=True)
class SpeedHold:
    """Gas/brake from the speed error (target - forward speed, m/s), once per physics frame.

    There is no drag in CarRacing, so gas alone only ever speeds up: a gentle brake beyond a
    small dead band brings an overshoot back (its brake is strong: 15 rad/s of wheel spin per
    frame at full brake, so its gain is a tenth of the gas gain). The defaults hold 20 km/h
    to within about 0.1 m/s (2 %) while the expert drives.
    """

    gas_gain: float = 0.5
    """Gas per m/s below the target (CarRacing clips gas to [0, 1])."""
    brake_gain: float = 0.05
    """Brake per m/s above the target (beyond the dead band)."""
    dead_band: float = 0.05
    """Overshoot (m/s) tolerated before braking."""
    max_brake: float = 0.5
    """Brake cap (0.9 and above would lock the wheels)."""

    def __call__(self, error: float) -> tuple[float, float]:
        """(gas, brake) for ``error`` = target - speed."""
        if error > 0.0:
            return min(1.0, self.gas_gain * error), 0.0
        if error < -self.dead_band:
            return 0.0, min(self.max_brake, -self.brake_gain * error)
        return 0.0, 0.0


# --------------------------------------------------------------------------- the world


class CarRacingWorld(DriveReadout):
    """One CarRacing-v3 episode (track from ``seed``) driven for ``duration_s`` seconds.

    Implements the :class:`~rgdagger.collect.world.World` protocol; see the module docstring
    for units, signs and frames. ``track_id`` and ``kind`` name the road in the log (pass
    the planned track's: the log writer checks the id against its metadata); ``cfg`` is the run's
    :class:`~rgdagger.config.Config` (sim: speed, control rate, steering scale; signals;
    tracks.end_margin_m: road beyond the distance the drive needs).
    """

    def __init__(
        self,
        seed: int,
        duration_s: float,
        cfg: Config,
        *,
        track_id: str | None = None,
        kind: TrackKind = "train",
        spacing: float = 0.5,
        speed_hold: SpeedHold | None = None,
    ) -> None:
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        if not (
            isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0
        ):
            raise ValueError(f"drive duration must be positive seconds, got {duration_s!r}")
        gym = _require_box2d()
        self.seed = int(seed)
        self.duration_s = float(duration_s)
        self.cfg = cfg
        self.sim: SimConfig = cfg.sim
        self.dt = self.sim.dt
        self.frames = frames_per_step(self.sim.control_hz)
        self.target_speed = self.sim.speed_ms
        self.speed_hold = speed_hold or SpeedHold()
        self._max_steps = math.ceil(self.duration_s / self.dt - 1e-9)
        self.env = gym.make(ENV_ID, render_mode="state_pixels")
        self._u = self.env.unwrapped
        self._new_episode()
        need = 1.2 * self.target_speed * self.duration_s + cfg.tracks.end_margin_m
        self.loop = track_from_tiles(
            self._u.track,
            min_length_m=need,
            track_id=track_id or f"carracing-{self.seed}",
            kind=kind,
            seed=self.seed,
            spacing=spacing,
        )
        self.track = self.loop.track
        self.geometry = TrackGeometry(self.track)
        self._half_width = self.track.width / 2.0
        self._end_s = self.track.length - 1e-6
        self._fresh = True
        self._frame = np.empty(INPUT_SHAPE, np.uint8)
        self.observation: np.ndarray | None = None
        """CarRacing's last 96x96 RGB frame (indicator bar included), set by render()."""
        self._state: VehicleState | None = None
        self._projection: Projection | None = None
        self._signals: Signals | None = None
        self._step = 0
        self._done = False
        self._applied = 0.0

    # ------------------------------------------------------------------------- episode

    def _new_episode(self) -> None:
        self.env.reset(seed=self.seed)
        self._u.t = max(self._u.t, 1.0)  # render at full zoom from the first frame

    def reset(self) -> Observation:
        """Start the drive: the car on the centreline at the loop's start, at speed."""
        if not self._fresh:
            self._new_episode()
        self._fresh = False
        s = self.loop.start_s
        self._place(s)
        self._projection = self._on_centreline(s)
        self._state = self._read_state()
        self._signals = compute_signals(self._projection, self.track.width, self.cfg.signals)
        self._step = 0
        self._done = False
        self._applied = 0.0
        return Observation(self._state, self._projection, self._signals, 0.0, 0)

    def close(self) -> None:
        """Release the environment (its Box2D world)."""
        self.env.close()

    # ------------------------------------------------------------------------- control

    def step(self, steer: float) -> StepOutcome:
        """Apply ``steer`` (in [-1, 1], > 0 left) for one control period at constant speed."""
        if self._state is None or self._projection is None:  # reset() sets both
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the drive is over (done); call reset() to drive again")
        steer = check_steer(steer)
        angle = wheel_angle(steer, self.sim)
        u, car = self._u, self._u.car
        hull, world = car.hull, self._u.world
        frame_dt = 1.0 / FPS
        v_target, hold = self.target_speed, self.speed_hold
        for _ in range(self.frames):
            fx, fy = hull.GetWorldVector((0.0, 1.0))
            vx, vy = hull.linearVelocity
            gas, brake = hold(v_target - (fx * vx + fy * vy))
            car.steer(angle)
            car.gas(gas)
            car.brake(brake)
            car.step(frame_dt)
            world.Step(frame_dt, 6 * 30, 2 * 30)
            u.t += frame_dt
        state = self._read_state()
        proj = self.geometry.project(state.x, state.y, self._projection.index, state.yaw)
        fall_state = fall_proj = None
        if proj.boundary_distance < 0.0:
            fall_state, fall_proj = state, proj
            self._place(proj.s)
            proj = self._on_centreline(proj.s)
            state = self._read_state()
        sig = compute_signals(proj, self.track.width, self.cfg.signals)
        return self._commit(state, proj, sig, steer, fall_state, fall_proj)

    def put_back(self, s: float) -> None:
        """Put the car on the centreline at arclength ``s``, parallel to the road, at the
        target speed (what a fall does; public so a test can force one)."""
        self._place(s)
        self._projection = self._on_centreline(s)
        self._state = self._read_state()
        self._signals = compute_signals(self._projection, self.track.width, self.cfg.signals)

    def _place(self, s: float) -> None:
        """Move hull and wheels (Box2D transforms and velocities) to the centreline at ``s``."""
        x, y, heading = self.geometry.point_at(s)
        angle = heading - _HALF_PI
        c, si = math.cos(angle), math.sin(angle)
        v = self.target_speed
        vel = (-si * v, c * v)  # forward = local +y
        car = self._u.car
        car.hull.transform = ((x, y), angle)
        car.hull.linearVelocity = vel
        car.hull.angularVelocity = 0.0
        car.hull.awake = True
        for w in car.wheels:
            ax, ay = w.joint.GetLocalAnchorA()
            w.transform = ((x + c * ax - si * ay, y + si * ax + c * ay), angle)
            w.linearVelocity = vel
            w.angularVelocity = 0.0
            w.omega = v / w.wheel_rad
            w.steer = 0.0
            w.gas = 0.0
            w.brake = 0.0
            w.awake = True

    def _read_state(self) -> VehicleState:
        hull = self._u.car.hull
        x, y = hull.position
        fx, fy = hull.GetWorldVector((0.0, 1.0))
        vx, vy = hull.linearVelocity
        return VehicleState(
            float(x), float(y), wrap_angle(hull.angle + _HALF_PI), float(fx * vx + fy * vy)
        )

    def _on_centreline(self, s: float) -> Projection:
        index = min(round(s / self.track.spacing), len(self.track.points) - 1)
        _, _, heading = self.geometry.point_at(s)
        return Projection(index, s, 0.0, heading, 0.0, self._half_width)

    # ------------------------------------------------------------------------- frames

    def render(self) -> np.ndarray:
        """The novice's view now: CarRacing's frame above its indicator bar, (66, 200, 3)."""
        obs = self._u.render()
        self.observation = obs
        return carracing_network_input(obs, out=self._frame)

    def network_input(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` (from :meth:`render`, or a raw 96x96 observation) as (66, 200, 3)."""
        return carracing_network_input(frame)

    # ------------------------------------------------------------------------- reading

    def expert_view(self) -> ExpertView:
        """The privileged state an expert acts on now."""
        return ExpertView(
            self.track, self.geometry, self.state, self.projection, self.time, self._applied
        )


def carracing_network_input(frame: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """A CarRacing frame as the novice's (66, 200, 3): a 96x96 observation loses its
    indicator bar (bottom 12 rows) and is resized; a (66, 200, 3) frame passes through."""
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    if frame.shape[:2] == INPUT_SHAPE[:2]:
        return frame
    if frame.shape[:2] != (96, 96):
        raise ValueError(
            f"expected CarRacing's 96x96 observation or a {INPUT_SHAPE} frame, got {frame.shape}"
        )
    return cv2.resize(
        frame[: 96 - BAR_ROWS],
        (INPUT_SHAPE[1], INPUT_SHAPE[0]),
        dst=out,
        interpolation=cv2.INTER_LINEAR,
    )


def carracing_worlds(
    cfg: Config, tracks: list[tuple[Track, float]], camera: object | None = None
) -> Iterator[CarRacingWorld]:
    """A :data:`~rgdagger.collect.session.WorldFactory`: one CarRacing episode per planned
    (track, seconds), seeded by the planned track's seed and named by its id; the planned
    geometry and ``camera`` are not used (CarRacing has its own road and view). A missing
    Box2D fails here, on the call, not on the first world. Each world's environment is
    closed when the next one is asked for (or the iteration stops)."""
    _require_box2d()
    plan = list(tracks)

    def worlds() -> Iterator[CarRacingWorld]:
        for planned, seconds in plan:
            world = CarRacingWorld(
                planned.seed, seconds, cfg, track_id=planned.track_id, kind=planned.kind
            )
            try:
                yield world
            finally:
                world.close()

    return worlds()
