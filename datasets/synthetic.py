"""Synthetic drives: seeded tracks, step records and frames without the simulator.

For tests and benchmarks of everything that reads logs (index, select, build, evaluate): the
records exercise every field (None and not-None optionals, both controllers, falls), and the
same seed gives the same drive.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.datasets.records import (
    DriveEvent,
    NoviceCheckpoint,
    RunMetadata,
    StepRecord,
    TrackInfo,
)
from rgdagger.datasets.track import Track


def arc_track(index: int, seed: int, n_points: int = 120, width: float = 3.1) -> Track:
    """A gentle arc (radius from the seed), uniformly sampled every 0.5 m."""
    rng = np.random.default_rng([seed, index])
    radius = float(rng.uniform(40.0, 80.0)) * (1 if index % 2 == 0 else -1)
    s = np.arange(n_points) * 0.5
    theta = s / radius
    points = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], axis=1)
    heading = theta.copy()
    return Track(f"train-{seed:03d}{index:03d}", "train", seed * 1000 + index, points, heading,
                 width, ("fields", "city", "desert")[index % 3])  # fmt: skip


def synthetic_frame(step: int, shape: tuple[int, int] = INPUT_SHAPE[:2]) -> np.ndarray:
    """An RGB frame whose content depends on the step (a sky/road gradient with a stripe)."""
    h, w = shape
    frame = np.empty((h, w, 3), np.uint8)
    rows = np.linspace(0, 255, h, dtype=np.float32)[:, None]
    cols = np.linspace(0, 255, w, dtype=np.float32)[None, :]
    frame[..., 0] = rows.astype(np.uint8)
    frame[..., 1] = ((cols + step * 7) % 256).astype(np.uint8)
    frame[..., 2] = 90
    x0 = (step * 5) % max(w - 8, 1)
    frame[h // 2 :, x0 : x0 + 8] = (250, 250, 250)
    return frame


def synthetic_steps(
    tracks: list[Track], steps_per_track: int, dt: float = 0.2, seed: int = 0,
    wall_clock: Callable[[], float] | None = None, iteration: int = 1,
) -> Iterator[StepRecord]:  # fmt: skip
    """Step records over ``tracks`` laid end to end; every optional field is sometimes None."""
    rng = np.random.default_rng(seed)
    step = 0
    for ti, track in enumerate(tracks):
        controller = "novice"
        for k in range(steps_per_track):
            if rng.random() < 0.2:
                controller = "expert" if controller == "novice" else "novice"
            queried = controller == "expert" or rng.random() < 0.3
            expert = float(np.clip(rng.normal(0, 0.3), -1, 1)) if queried else None
            novice = float(np.clip(rng.normal(0, 0.3), -1, 1)) if iteration > 0 else None
            var = float(rng.uniform(0, 0.05)) if iteration > 0 and step % 3 else None
            applied = expert if controller == "expert" and expert is not None else (novice or 0.0)
            lateral = float(rng.normal(0, 0.5))
            i = min(k * 2, len(track.points) - 1)
            yield StepRecord(
                track_index=ti, track_id=track.track_id, step=step, track_step=k,
                sim_time=round(step * dt, 9), controller=controller,  # type: ignore[arg-type]  # expert/novice
                expert_queried=queried, expert_steer=expert, novice_mean=novice,
                novice_var=var, applied_steer=float(applied),
                novice_p_unsafe=float(rng.uniform()) if iteration > 0 and k % 2 else None,
                boundary_distance=track.width / 2 - abs(lateral), lateral_offset=lateral,
                heading_error=float(rng.normal(0, 0.2)), signal_lane=float(rng.uniform()),
                signal_orient=float(rng.choice([0.0, 0.4, 0.5, 1.0])),
                rule_z=float(rng.uniform()) if k % 7 != 6 else None,
                rule_beta=0.75 * 0.91**iteration if k % 2 else None,
                rule_discrepancy=(expert - novice) ** 2 if expert is not None and novice is not None
                else None,
                rule_doubt=var, rule_p=float(rng.uniform()) if k % 4 else None,
                rule_safety=None if k % 5 else float(rng.uniform()),
                x=float(track.points[i, 0]), y=float(track.points[i, 1]),
                yaw=float(track.heading[i] + rng.normal(0, 0.05)), speed=20 / 3.6,
                fall=bool(k % 11 == 7 or rng.random() < 0.03),
                wall_time=wall_clock() if wall_clock else 1.7e9 + step * dt,
            )  # fmt: skip
            step += 1


def fake_checkpoint(seed: int = 0, n_bytes: int = 256) -> NoviceCheckpoint:
    """Stand-in novice checkpoint bytes (not a loadable network)."""
    rng = np.random.default_rng(seed)
    return NoviceCheckpoint(rng.bytes(n_bytes), b'{"arch": "pilotnet-slim", "seed": %d}' % seed)


def write_synthetic_log(
    path: str | os.PathLike, *, n_tracks: int = 2, steps_per_track: int = 20,
    frame_shape: tuple[int, int] = INPUT_SHAPE[:2], seed: int = 0, iteration: int = 1,
    cfg: LogConfig | None = None, clock: Callable[[], float] = lambda: 1.7e9,
    algorithm: str = "rg", frame_chunks: bool = True, step_table: bool = True,
) -> Path:  # fmt: skip
    """Write a complete synthetic log; returns its path (``frame_chunks=False``: the schema-1.0
    layout, frames inside the step chunks; ``step_table=False``: the 1.1 layout, no table)."""
    dt = 0.2
    tracks = [arc_track(i, seed) for i in range(n_tracks)]
    meta = RunMetadata(
        algorithm=algorithm, iteration=iteration, seed=seed, dt=dt,
        config={"seed": seed, "log": {"chunk_seconds": (cfg or LogConfig()).chunk_seconds}},
        tracks=tuple(TrackInfo.of(t) for t in tracks),
    )  # fmt: skip
    novice = fake_checkpoint(seed) if iteration > 0 else None
    records = synthetic_steps(tracks, steps_per_track, dt, seed, iteration=iteration)
    with LogWriter(path, meta, cfg, novice=novice, clock=clock, frame_chunks=frame_chunks,
                   step_table=step_table) as log:  # fmt: skip
        for ti, track in enumerate(tracks):
            log.begin_track(track, ti, round(ti * steps_per_track * dt, 9))
            for _ in range(steps_per_track):
                rec = next(records)
                log.write_step(rec, synthetic_frame(rec.step, frame_shape))
                if rec.fall:
                    log.write_event(DriveEvent("reset", rec.sim_time, ti, rec.step, "centreline"))
            log.end_track(rec.sim_time + dt * 0.5)
    return Path(path)
