"""Config sections of collection: vehicle, tracks, camera, safety signals, expert, decision rules.

Defaults are the thesis's (chapter 3, Table 3.1) where it gives a value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal


def _positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class SimConfig:
    """The car and the road: a kinematic bicycle at constant speed on a procedural road."""

    speed_kmh: float = 20.0
    """Constant forward speed (the thesis: 20 km/h)."""
    control_hz: float = 5.0
    """Control (and camera/log) rate; the thesis tested its rule at 5 Hz."""
    substeps: int = 10
    """Physics sub-steps per control step."""
    wheelbase_m: float = 2.7
    """Distance between the axles of the bicycle model."""
    max_steer_deg: float = 30.0
    """Wheel angle at steering = ±1."""
    car_width_m: float = 1.8
    """Car width; the road must be wider than this."""
    road_width_m: float = 3.1
    """Road width (the thesis's roadWidth = 3.1 m)."""
    min_radius_m: float = 15.0
    """Smallest curve radius a generated road may have (at least 12 m)."""

    def __post_init__(self) -> None:
        for name in (
            "speed_kmh",
            "control_hz",
            "wheelbase_m",
            "max_steer_deg",
            "car_width_m",
            "road_width_m",
            "min_radius_m",
        ):
            _positive(f"sim.{name}", getattr(self, name))
        if not isinstance(self.substeps, int) or self.substeps < 1:
            raise ValueError(f"sim.substeps must be an integer >= 1, got {self.substeps!r}")
        if self.road_width_m <= self.car_width_m:
            raise ValueError(
                f"sim.road_width_m = {self.road_width_m} m is too narrow for a car "
                f"{self.car_width_m} m wide"
            )
        if self.max_steer_deg >= 90:
            raise ValueError(f"sim.max_steer_deg must be below 90, got {self.max_steer_deg}")
        if self.min_turn_radius_m >= self.min_radius_m:
            raise ValueError(
                f"sim.min_radius_m = {self.min_radius_m} m is tighter than the car can turn "
                f"(wheelbase_m / tan(max_steer_deg) = {self.min_turn_radius_m:.2f} m)"
            )

    @property
    def speed_ms(self) -> float:
        """Speed in metres per second."""
        return self.speed_kmh / 3.6

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return 1.0 / self.control_hz

    @property
    def max_steer_rad(self) -> float:
        """Wheel angle at steering = ±1, radians."""
        return math.radians(self.max_steer_deg)

    @property
    def min_turn_radius_m(self) -> float:
        """Tightest circle the rear axle can drive: wheelbase / tan(max wheel angle)."""
        return self.wheelbase_m / math.tan(self.max_steer_rad)


@dataclass(frozen=True)
class TracksConfig:
    """Which roads are driven: one base track, N training tracks per iteration, test tracks."""

    base_seconds: float = 1200.0
    """Drive time of the base track (iteration 0, expert only)."""
    train_tracks: int = 10
    """Training tracks per DAgger iteration."""
    train_seconds: float = 30.0
    """Drive time of each training track."""
    test_tracks: int = 1
    """Held-out test tracks."""
    test_seconds: float = 900.0
    """Drive time of each test track."""
    themes: tuple[str, ...] = ("fields", "city", "desert")
    """Visual themes a track's seed picks from."""
    fresh_each_iteration: bool = False
    """Draw new training tracks every iteration (the thesis drove the same ten each time)."""
    max_deviation_deg: float = 75.0
    """Largest angle between the road and its overall direction; below 90 the road always
    makes progress along that direction, so it can never turn back and cross itself."""
    piece_min_m: float = 25.0
    """Shortest road piece between two heading knots (longer where a sharp turn needs it)."""
    piece_max_m: float = 150.0
    """Longest road piece between two heading knots."""
    straight_prob: float = 0.25
    """Chance that a road piece keeps the previous heading (a straight)."""
    clearance_m: float = 20.0
    """Least distance between parts of the road that are far apart along it."""
    clearance_window_m: float = 60.0
    """Parts of the road closer than this along the road are neighbours, not 'far apart'."""
    end_margin_m: float = 100.0
    """Road beyond the distance driven in the drive time, so the road never ends first."""

    def __post_init__(self) -> None:
        for name in (
            "base_seconds",
            "train_seconds",
            "test_seconds",
            "piece_min_m",
            "piece_max_m",
            "clearance_m",
            "clearance_window_m",
        ):
            _positive(f"tracks.{name}", getattr(self, name))
        if not 0.0 < self.max_deviation_deg < 90.0:
            raise ValueError(
                f"tracks.max_deviation_deg must be in (0, 90), got {self.max_deviation_deg!r}"
            )
        if self.piece_min_m > self.piece_max_m:
            raise ValueError(
                f"tracks.piece_min_m = {self.piece_min_m} exceeds piece_max_m = {self.piece_max_m}"
            )
        if not 0.0 <= self.straight_prob < 1.0:
            raise ValueError(f"tracks.straight_prob must be in [0, 1), got {self.straight_prob!r}")
        if not (math.isfinite(self.end_margin_m) and self.end_margin_m >= 0):
            raise ValueError(f"tracks.end_margin_m must be >= 0, got {self.end_margin_m!r}")
        for name in ("train_tracks", "test_tracks"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"tracks.{name} must be an integer >= 1, got {value!r}")
        if not self.themes:
            raise ValueError("tracks.themes must name at least one theme")


@dataclass(frozen=True)
class SignalsConfig:
    """RG-DAgger's safety signals (Table 3.1): lane layers and heading-error bins."""

    lane_probs: tuple[float, ...] = (1.0, 1.0, 1.0, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)
    """probLane, innermost layer first; layer k sits at (k+1)·span/len(lane_probs)."""
    lane_span: Literal["half_width", "width"] = "half_width"
    """What the layers span: 'half_width' (centreline to edge, so a centred car gets the
    outermost probability, 0.1) or 'width' (the thesis's literal roadWidth/10 spacing, which
    puts a centred car on a 3.1 m road at layer 5, P = 0.6; see the README)."""
    orient_edges_deg: tuple[float, ...] = (25.0, 45.0, 55.0)
    """Lower edges of the heading-error bins, ascending (below the first: probability 0)."""
    orient_probs: tuple[float, ...] = (0.4, 0.5, 1.0)
    """Probability for each heading-error bin."""

    def __post_init__(self) -> None:
        if not self.lane_probs:
            raise ValueError("signals.lane_probs must not be empty")
        for name in ("lane_probs", "orient_probs"):
            for p in getattr(self, name):
                if not 0.0 <= p <= 1.0:
                    raise ValueError(f"signals.{name}: {p} is not a probability in [0, 1]")
        if len(self.orient_edges_deg) != len(self.orient_probs):
            raise ValueError("signals.orient_edges_deg and orient_probs must have equal length")
        if list(self.orient_edges_deg) != sorted(self.orient_edges_deg):
            raise ValueError("signals.orient_edges_deg must be ascending")
        for edge in self.orient_edges_deg:
            if not 0.0 <= edge <= 180.0:
                raise ValueError(f"signals.orient_edges_deg: {edge} is not an angle in [0, 180]")


@dataclass(frozen=True)
class ExpertConfig:
    """Who the expert is: the AI expert, or a simulated human wrapped around it."""

    kind: Literal["ai", "human"] = "ai"
    """'ai' (pure pursuit on the centreline) or 'human' (AI plus reaction delay, noise, lag)."""
    lookahead_m: float = 5.0
    """Pure-pursuit lookahead distance."""
    reaction_delay_s: float = 0.3
    """Simulated human: time from a takeover until the human's own steering applies."""
    noise_std: float = 0.05
    """Simulated human: std of Gaussian steering noise (in steering units)."""
    lag_tau_s: float = 0.15
    """Simulated human: time constant of the first-order actuator lag."""
    live_autostart: bool = False
    """``--expert live``: start driving at once instead of waiting for ENTER in the window
    (``rgdagger-collect --autostart``; a headless or unattended drive, e.g. under Xvfb)."""

    def __post_init__(self) -> None:
        _positive("expert.lookahead_m", self.lookahead_m)
        for name in ("reaction_delay_s", "noise_std", "lag_tau_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"expert.{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class CameraConfig:
    """A forward pinhole camera; frames are rendered at (height, width) on the CPU."""

    width: int = 200
    """Rendered width in pixels (the network takes 200)."""
    height: int = 66
    """Rendered height in pixels (the network takes 66)."""
    fov_deg: float = 70.0
    """Horizontal field of view."""
    mount_height_m: float = 1.3
    """Camera height above the road."""
    pitch_deg: float = 8.0
    """Downward tilt of the camera."""
    view_distance_m: float = 60.0
    """How far ahead road is drawn; distance haze hides the road's end there."""
    texture_filter: Literal["auto", "nearest", "linear"] = "auto"
    """Ground texture sampling: 'auto' is nearest below 320 px width (fast) and linear above."""
    markings_center: bool = True
    """Draw the dashed centre line where the theme has one."""
    roadside_objects: bool = True
    """Draw the theme's kerbs, posts and buildings."""

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 16 <= v <= 4096:
                raise ValueError(f"camera.{name} must be an integer in [16, 4096], got {v!r}")
        if not 10.0 <= self.fov_deg <= 150.0:
            raise ValueError(f"camera.fov_deg must be in [10, 150], got {self.fov_deg}")
        if self.mount_height_m <= 0 or self.view_distance_m <= 0:
            raise ValueError("camera.mount_height_m and view_distance_m must be positive")
        if not 0.5 <= self.pitch_deg <= 45.0:
            raise ValueError(f"camera.pitch_deg must be in [0.5, 45], got {self.pitch_deg}")
        half_v = math.degrees(
            math.atan(math.tan(math.radians(self.fov_deg / 2)) * self.height / self.width)
        )
        if self.pitch_deg + half_v >= 89.0:
            raise ValueError(
                f"camera.pitch_deg = {self.pitch_deg} with a vertical half-FOV of {half_v:.1f} "
                "deg looks straight down"
            )


@dataclass(frozen=True)
class RulesConfig:
    """Hyperparameters of every decision rule; a rule reads only its own."""

    beta0: float = 0.75
    """Vanilla DAgger: β0, the expert's share at iteration 0."""
    lam: float = 0.91
    """Vanilla DAgger: decay, β_i = λ^i β0 (0.91 reproduces the thesis's t_full of 1387 s)."""
    tau: float = 0.8
    """Ensemble/Safe DAgger: discrepancy threshold on ‖mean − a_exp‖²."""
    chi: float = 0.02
    """Ensemble DAgger: doubt threshold on the ensemble variance."""
    hg_offset_m: float = 0.9
    """HG-DAgger: the expert takes over when |lateral offset| exceeds this."""
    hg_heading_deg: float = 25.0
    """HG-DAgger: ... or when |heading error| exceeds this."""
    hg_release: float = 0.5
    """HG-DAgger: hands back when both are below this fraction of their thresholds."""
    safe_threshold: float = 0.5
    """SafeDAgger: expert drives when the classifier's P(unsafe) exceeds this."""
    doubt_scale: float = 0.02
    """RG-doubt: variance at which the RG probability is left unscaled (familiar below)."""
    doubt_floor: float = 0.0
    """RG-doubt: smallest familiarity factor; the share of the RG probability kept even in the
    most familiar states (0: a state the novice is sure of never hands control over)."""
    rg_scale: float = 1.0
    """RG-DAgger and RG-doubt: one scale on the probLane/probOrient tables, p = min(1, rg_scale ·
    max(signalLane, signalOrient)); the tables' shape is kept. 1: the tables as they are
    (``rgdagger-evaluate calibrate`` sets it for an expert-time budget)."""
    target_rate: float = 0.0
    """Expert-time budget: the share of each drive's steps the expert should control. When
    above 0, the experiment calibrates the rule's threshold before every iteration i >= 1 from
    the previous drive (a calibration target, ``calib.toml``); 0: the thresholds above as set."""

    def __post_init__(self) -> None:
        for name in ("beta0", "lam", "hg_release", "safe_threshold", "doubt_floor"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise ValueError(f"rules.{name} must be in [0, 1], got {v!r}")
        if not (math.isfinite(self.target_rate) and 0.0 <= self.target_rate < 1.0):
            raise ValueError(f"rules.target_rate must be in [0, 1), got {self.target_rate!r}")
        for name in ("tau", "chi", "hg_offset_m", "hg_heading_deg", "doubt_scale", "rg_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"rules.{name} must be positive, got {v!r}")
