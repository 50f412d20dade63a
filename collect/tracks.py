"""Seeded procedural roads: smooth, curvature-bounded, never crossing or nearing themselves.

How a road is made (all vectorised, a 6.7 km road in a few milliseconds):

- The road has an overall direction ``axis`` (uniform per track) and, along it, a heading
  deviation ``phi(s)`` that moves between random knots ``phi_j`` in
  ``[-max_deviation, +max_deviation]`` with a cosine ease, ``phi = phi_j + (phi_j+1 -
  phi_j) * (1 - cos(pi t)) / 2`` on piece ``j`` of length ``l_j``. Some pieces keep the
  previous heading (straights).
- Curvature is ``dphi/ds``; its largest value on a piece is ``|dphi_j| * pi / (2 l_j)``, so
  each piece is made at least ``|dphi_j| * pi / (2 kappa_max)`` long with ``kappa_max =
  0.9 / min_radius``: the radius is never below ``min_radius`` (curvature is continuous,
  zero at the knots).
- Because ``|phi| < 90 deg``, every metre driven moves the road at least
  ``cos(max_deviation)`` metres along ``axis``: the road is the graph of a function in the
  axis frame and cannot cross itself. A grid check of the clearance between parts far
  apart along the road (``clearance_m`` beyond ``clearance_window_m``) guards the rest; a
  road that fails it is redrawn from the next attempt's seed.
- Points are the integral of the heading at chord midpoints, so consecutive points are
  exactly ``spacing`` apart.

Knots are drawn in fixed-size blocks, so a shorter road of the same seed is a prefix of a
longer one. Seeds come from ``SeedSequence([master_seed, KIND_CODE[kind], index])``: the base,
training and test tracks are separate streams and a test track is never a training track.
"""

from __future__ import annotations

import math

import numpy as np

from rgdagger.collect.geometry import far_clearance, wrap_angles
from rgdagger.config.collect import SimConfig, TracksConfig
from rgdagger.datasets.track import Track, TrackKind

KIND_CODE: dict[str, int] = {"base": 0, "train": 1, "test": 2}
"""Seed-stream code of each track kind."""
SPACING_M = 0.5
"""Distance between centreline points."""
CURVATURE_BUDGET = 0.9
"""Generated curvature stays below this fraction of 1/min_radius (slack for sampling)."""
LEAD_IN_M = 30.0
"""Straight road at the start, so the car starts facing a straight road."""
_BLOCK = 64
_MAX_ATTEMPTS = 20


def _check_kind(kind: str) -> None:
    if kind not in KIND_CODE:
        raise ValueError(f"track kind {kind!r} is not one of {sorted(KIND_CODE)}")


def _check_nonnegative_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    return int(value)


def track_seed(kind: TrackKind, index: int, master_seed: int) -> int:
    """The 63-bit seed of track ``index`` of ``kind`` under ``master_seed``."""
    _check_kind(kind)
    index = _check_nonnegative_int("track index", index)
    master_seed = _check_nonnegative_int("seed", master_seed)
    ss = np.random.SeedSequence([master_seed, KIND_CODE[kind], index])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def drive_seconds(kind: TrackKind, tracks: TracksConfig) -> float:
    """The drive time of a track of ``kind`` (base, train or test) under ``tracks``."""
    _check_kind(kind)
    return {
        "base": tracks.base_seconds,
        "train": tracks.train_seconds,
        "test": tracks.test_seconds,
    }[kind]


def track_length_m(duration_s: float, sim: SimConfig, tracks: TracksConfig) -> float:
    """Road length for a drive of ``duration_s``: distance driven plus ``end_margin_m``.

    The car's progress along the centreline is about its speed (a little more on the
    inside of curves); the margin covers that and the view ahead at the end of the drive,
    so the drive time runs out before the road does.
    """
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and duration_s > 0):
        raise ValueError(f"drive duration must be a positive number of seconds, got {duration_s!r}")
    return sim.speed_ms * duration_s + tracks.end_margin_m


def _knots(
    rng: np.random.Generator, length: float, sim: SimConfig, tracks: TracksConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Knot positions S (K+1,) from 0 past ``length`` and heading deviations phi (K+1,)."""
    dev = math.radians(tracks.max_deviation_deg)
    kappa_max = CURVATURE_BUDGET / sim.min_radius_m
    phi0 = rng.uniform(-0.5 * dev, 0.5 * dev)
    targets, straights, pieces = [], [], []
    while True:
        targets.append(rng.uniform(-dev, dev, _BLOCK))
        straights.append(rng.random(_BLOCK) < tracks.straight_prob)
        pieces.append(rng.uniform(tracks.piece_min_m, tracks.piece_max_m, _BLOCK))
        target = np.concatenate(targets)
        straight = np.concatenate(straights)
        # a straight piece keeps the heading of the last knot that was not straight
        src = np.where(straight, -1, np.arange(len(target)))
        src = np.maximum.accumulate(src)
        phi = np.concatenate([[phi0, phi0], np.where(src < 0, phi0, target[np.maximum(src, 0)])])
        dphi = np.abs(np.diff(phi))
        piece = np.concatenate([[LEAD_IN_M], np.concatenate(pieces)])
        piece = np.maximum(piece, dphi * math.pi / (2.0 * kappa_max))
        knots_s = np.concatenate([[0.0], np.cumsum(piece)])
        if knots_s[-1] > length:
            return knots_s, phi


def _deviation(s: np.ndarray, knots_s: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Cosine-eased heading deviation at arclengths ``s``."""
    j = np.clip(np.searchsorted(knots_s, s, side="right") - 1, 0, len(knots_s) - 2)
    t = (s - knots_s[j]) / (knots_s[j + 1] - knots_s[j])
    return phi[j] + (phi[j + 1] - phi[j]) * (0.5 - 0.5 * np.cos(np.pi * t))


def centreline(
    rng: np.random.Generator,
    length: float,
    sim: SimConfig,
    tracks: TracksConfig,
    spacing: float = SPACING_M,
) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 2), heading (N,)) of a road at least ``length`` metres long, from ``rng``."""
    axis = rng.uniform(-math.pi, math.pi)
    knots_s, phi = _knots(rng, length, sim, tracks)
    n_seg = math.ceil(length / spacing)
    s = np.arange(n_seg + 1) * spacing
    heading = axis + _deviation(s, knots_s, phi)
    mid = axis + _deviation(s[:-1] + 0.5 * spacing, knots_s, phi)
    points = np.zeros((n_seg + 1, 2))
    np.cumsum(spacing * np.cos(mid), out=points[1:, 0])
    np.cumsum(spacing * np.sin(mid), out=points[1:, 1])
    return points, wrap_angles(heading)


def make_track(
    kind: TrackKind,
    index: int,
    duration_s: float,
    sim: SimConfig,
    tracks: TracksConfig,
    master_seed: int,
) -> Track:
    """Track ``index`` of ``kind``, long enough for a drive of ``duration_s`` seconds."""
    seed = track_seed(kind, index, master_seed)
    length = track_length_m(duration_s, sim, tracks)
    theme_rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    theme = tracks.themes[int(theme_rng.integers(len(tracks.themes)))]
    for attempt in range(_MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0, attempt]))
        points, heading = centreline(rng, length, sim, tracks)
        clear = far_clearance(
            points, SPACING_M, tracks.clearance_window_m, radius_m=tracks.clearance_m + 1.0
        )
        if clear >= tracks.clearance_m + 1.0:
            return Track(
                f"{kind}-{index:04d}-{seed & 0xFFFFFFFF:08x}",
                kind,
                seed,
                points,
                heading,
                sim.road_width_m,
                theme,
                SPACING_M,
            )
    raise RuntimeError(
        f"could not generate a {kind} track {index} with {tracks.clearance_m} m clearance in "
        f"{_MAX_ATTEMPTS} attempts; lower tracks.max_deviation_deg or tracks.clearance_m"
    )
