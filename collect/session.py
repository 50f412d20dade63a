"""One collection or test drive, from config to a finished MCAP log.

What an iteration drives (thesis 3.2-3.4): iteration 0 the base track with the expert alone;
iteration N >= 1 the training tracks with the previous novice and a decision rule; a test
drive the held-out test tracks with the novice alone (the expert only labels).
"""

from __future__ import annotations

import dataclasses
import math
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from tqdm import tqdm

from rgdagger.algorithms import BASE
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import Expert, make_expert
from rgdagger.collect.rollout import DriveObserver, DriveSummary, NoviceLike, drive
from rgdagger.collect.rule_types import Rule
from rgdagger.collect.rules import NoviceOnly, check_novice, make_rule
from rgdagger.collect.themes import get_theme
from rgdagger.collect.tracks import make_track
from rgdagger.collect.world import OwnTracks, SimWorld, World
from rgdagger.config import Config, config_dict
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.records import DriveEvent, RunMetadata, TrackInfo
from rgdagger.datasets.track import Track, TrackKind
from rgdagger.errors import CheckpointError, ConfigError
from rgdagger.threads import apply_threads, process_threads

DriveKind = Literal["train", "test"]


def rule_rng(
    seed: int, algorithm: str, iteration: int, kind: DriveKind = "train"
) -> np.random.Generator:
    """The decision rule's random stream of one drive; offline re-scoring rebuilds it."""
    code = zlib.crc32(f"{algorithm}/{kind}".encode())
    return np.random.default_rng(np.random.SeedSequence([seed, code, iteration, 1]))


def expert_rng(
    seed: int, algorithm: str, iteration: int, kind: DriveKind = "train"
) -> np.random.Generator:
    """The (simulated) expert's random stream of one drive (noise of a simulated human)."""
    code = zlib.crc32(f"{algorithm}/{kind}".encode())
    return np.random.default_rng(np.random.SeedSequence([seed, code, iteration, 2]))


def iteration_tracks(cfg: Config, iteration: int) -> list[tuple[Track, float]]:
    """(track, drive seconds) of a collection iteration.

    Iteration 0: the base track. Iteration N >= 1: the training tracks, the same ones every
    iteration as in the thesis (Fig. 3.2), unless ``tracks.fresh_each_iteration``.
    """
    if not isinstance(iteration, int) or iteration < 0:
        raise ConfigError(f"iteration must be an integer >= 0, got {iteration!r}")
    t = cfg.tracks
    if iteration == 0:
        return [(make_track("base", 0, t.base_seconds, cfg.sim, t, cfg.seed), t.base_seconds)]
    first = (iteration - 1) * t.train_tracks if t.fresh_each_iteration else 0
    return [
        (make_track("train", first + k, t.train_seconds, cfg.sim, t, cfg.seed), t.train_seconds)
        for k in range(t.train_tracks)
    ]


def held_out_tracks(cfg: Config) -> list[tuple[Track, float]]:
    """(track, drive seconds) of the held-out test drive."""
    t = cfg.tracks
    return [
        (make_track("test", k, t.test_seconds, cfg.sim, t, cfg.seed), t.test_seconds)
        for k in range(t.test_tracks)
    ]


@dataclass(frozen=True)
class DriveJob:
    """What to drive: an algorithm's iteration (collection) or a model's test drive."""

    algorithm: str
    iteration: int
    kind: DriveKind = "train"
    novice: Path | None = None
    """The novice checkpoint (``X.safetensors``)."""
    policy: NoviceSource | None = None
    """Any other :class:`NoviceSource` (an outside policy), instead of ``novice``."""

    def novice_source(self) -> NoviceSource | None:
        """Where the drive's novice comes from: ``policy``, else the checkpoint, else none."""
        if self.policy is not None:
            return self.policy
        return None if self.novice is None else CheckpointSource(Path(self.novice))

    def rule(self, cfg: Config) -> Rule:
        """The decision rule: the expert alone at iteration 0, the novice alone in a test."""
        if self.kind == "test":
            return NoviceOnly()
        if self.iteration == 0:
            return make_rule("bc", cfg.rules)
        return make_rule(self.algorithm, cfg.rules)

    @property
    def logged_algorithm(self) -> str:
        """Algorithm name in the log's metadata (iteration 0 collections are ``BASE``)."""
        if self.kind == "train" and self.iteration == 0:
            return BASE
        return self.algorithm


class LiveObserver(DriveObserver, Protocol):
    """A drive's observer that also sees the drive begin and end and every event the log gets
    (``--rerun``: ``rgdagger.view.live.LiveView``, made by the command that drives)."""

    def begin_drive(self, metadata: RunMetadata, path: Path, log_cfg: LogConfig) -> None: ...

    def event(self, event: DriveEvent) -> None: ...

    def end_drive(self, complete: bool) -> None: ...


WorldFactory = Callable[[Config, list[tuple[Track, float]], "Camera | None"], Iterable[World]]
"""(config, planned (track, seconds) pairs, camera) -> the worlds to drive, one per track."""


def sim_worlds(
    cfg: Config, tracks: list[tuple[Track, float]], camera: Camera | None = None
) -> Iterator[SimWorld]:
    """The built-in simulator on each planned track (one camera shared by all)."""
    camera = camera or Camera(cfg.camera)
    for track, seconds in tracks:
        yield SimWorld(track, cfg.sim, cfg.signals, camera, seconds)


class NoviceSource(Protocol):
    """Where a drive's novice comes from: our checkpoint (:class:`CheckpointSource`) or an
    outside policy (``rgdagger.evaluate.outside.OutsidePolicy``, ``--policy``)."""

    @property
    def checkpoint(self) -> Path | None:
        """The checkpoint the log attaches (its sha256 goes into the metadata), or None."""
        ...

    def load(self) -> NoviceLike:
        """The novice, loaded and checked (before any file of the drive is made)."""
        ...


@dataclass(frozen=True)
class CheckpointSource:
    """A novice checkpoint file (``X.safetensors`` + ``X.json``)."""

    path: Path

    @property
    def checkpoint(self) -> Path:
        return self.path

    def load(self) -> NoviceLike:
        from rgdagger.train.novice import load_novice  # torch: only drives with a novice

        if not self.path.exists():
            raise CheckpointError(f"{self.path}: novice checkpoint not found")
        return load_novice(self.path)

    def __str__(self) -> str:
        return str(self.path)


def run_drive(
    cfg: Config,
    job: DriveJob,
    out: str | Path,
    *,
    progress: bool = True,
    expert: Expert | None = None,
    camera: Camera | None = None,
    pace: Callable[[float], None] | None = None,
    worlds: WorldFactory | None = None,
    rule_wrapper: Callable[[Rule], Rule] | None = None,
    live: LiveObserver | None = None,
    clock: Callable[[], float] = time.time,
) -> DriveSummary:
    """Drive ``job`` and write its log to ``out`` (``out.partial`` until complete).

    Hooks for the doors beyond the built-in simulator: ``expert`` replaces the configured
    one (a live human, a remote expert), ``pace`` is called once per step (real-time pacing),
    ``worlds`` builds the worlds to drive from the planned tracks (an outside simulator;
    default: :class:`SimWorld`); a factory that offers roads of its own
    (:class:`~rgdagger.collect.world.OwnTracks`, e.g. a simulator's map) is given those
    instead, and they are what the log records (see :func:`drive_plan`); ``rule_wrapper``
    wraps the rule (e.g. a human's take-over key).
    ``live`` watches the drive as it goes (``--rerun``); the log is written as without it.
    ``clock`` is the wall clock of the log's wall-time fields.
    """
    if Path(out).is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the log's file name (e.g. drive.mcap)")
    if job.kind == "train" and job.iteration >= 1 and job.novice is None:
        raise ConfigError(
            f"iteration {job.iteration} of {job.algorithm!r} needs the previous novice: "
            f"pass --novice CHECKPOINT"
        )
    if job.kind == "test" and job.novice_source() is None:
        raise ConfigError("a test drive needs a novice: pass --novice CHECKPOINT")
    rule = job.rule(cfg)
    if rule_wrapper is not None:
        rule = rule_wrapper(rule)
    source = job.novice_source()
    novice = source.load() if source is not None else None
    threads = apply_threads(process_threads())  # after the novice: torch is loaded by then
    if novice is not None:
        members = int(getattr(novice, "members", 1))
        check_novice(
            rule,
            has_novice=True,
            has_variance=members > 1,
            has_p_unsafe=bool(getattr(novice, "has_safety", False)),
            where=str(source),
        )
    elif rule.needs_novice:
        check_novice(rule, has_novice=False, has_variance=False, has_p_unsafe=False)
    tracks = drive_plan(cfg, job, worlds)
    expert = expert if expert is not None else make_expert(cfg.expert, cfg.sim)
    meta = RunMetadata(
        algorithm=job.logged_algorithm,
        iteration=job.iteration,
        seed=cfg.seed,
        dt=cfg.sim.dt,
        config=config_dict(cfg),
        tracks=tuple(TrackInfo.of(t) for t, _ in tracks),
        kind=job.kind,
        threads=str(threads),
    )
    total = sum(max(1, round(sec / cfg.sim.dt)) for _, sec in tracks)
    bar = _progress(total, f"{job.kind} {job.logged_algorithm} iter {job.iteration}", progress)
    out = Path(out)
    for name in cfg.tracks.themes:  # a config error found once driving has begun would
        get_theme(name)  # leave a .partial behind: look the drive's names up first
    world_iter = (worlds or sim_worlds)(cfg, tracks, camera)  # fails before any file is made
    writer = LogWriter(
        out, meta, cfg.log, novice=source.checkpoint if source else None, clock=clock,
        on_event=live.event if live is not None else None,
    )  # fmt: skip
    if live is not None:
        live.begin_drive(writer.metadata, out, cfg.log)
    try:
        summary = drive(
            world_iter,
            dt=cfg.sim.dt,
            rule=rule,
            expert=expert,
            novice=novice,
            iteration=job.iteration,
            rng=rule_rng(cfg.seed, job.logged_algorithm, job.iteration, job.kind),
            expert_rng=expert_rng(cfg.seed, job.logged_algorithm, job.iteration, job.kind),
            writer=writer,
            on_step=bar,
            clock=clock,
            pace=pace,
            observer=live,
        )
    except BaseException:
        writer.abort()
        if live is not None:
            live.end_drive(complete=False)
        raise
    finally:
        bar.close()
    writer.close()
    if live is not None:
        live.end_drive(complete=True)
    return summary


def track_kind(job: DriveJob) -> TrackKind:
    """The kind of the roads ``job`` drives: test, base (iteration 0) or train."""
    if job.kind == "test":
        return "test"
    return "base" if job.iteration == 0 else "train"


def planned_seconds(cfg: Config, kind: TrackKind) -> float:
    """The config's drive time of one track of ``kind``."""
    t = cfg.tracks
    return {"base": t.base_seconds, "train": t.train_seconds, "test": t.test_seconds}[kind]


def drive_plan(
    cfg: Config, job: DriveJob, worlds: WorldFactory | None = None
) -> list[tuple[Track, float]]:
    """(track, seconds) of what ``job`` drives: the world factory's own roads when it offers
    them (:class:`~rgdagger.collect.world.OwnTracks`), else the toolkit's plan (the held-out
    test tracks, or the iteration's). A world's road keeps its id, seed, geometry and theme;
    it takes the drive's kind (the log's index tells test drives from training drives by
    it), and a road without seconds of its own drives the config's time for that kind."""
    if isinstance(worlds, OwnTracks):
        kind = track_kind(job)
        own = worlds.own_tracks(kind, planned_seconds(cfg, kind))
        if own is not None:
            return _checked_own_tracks(own, kind)
    return held_out_tracks(cfg) if job.kind == "test" else iteration_tracks(cfg, job.iteration)


def _checked_own_tracks(own, kind: TrackKind) -> list[tuple[Track, float]]:
    plan = list(own)
    if not plan:
        raise ConfigError("the world offers its own tracks but the list is empty")
    out = []
    for i, item in enumerate(plan):
        if not (isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], Track)):
            raise ConfigError(f"own track {i}: expected (Track, seconds), got {item!r}")
        track, seconds = item
        if isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
            raise ConfigError(f"own track {i} ({track.track_id}): seconds must be a number")
        if not (math.isfinite(seconds) and seconds > 0):
            raise ConfigError(
                f"own track {i} ({track.track_id}): seconds must be positive, got {seconds!r}"
            )
        if track.kind != kind:
            track = dataclasses.replace(track, kind=kind)
        out.append((track, float(seconds)))
    return out


class OwnTrackSim:
    """A world factory: the built-in simulator on roads of your own instead of planned ones
    (``run_drive(cfg, job, out, worlds=OwnTrackSim([(road, seconds), ...]))``; a bare Track
    drives the config's seconds for the drive's kind)."""

    def __init__(self, tracks: Iterable[Track | tuple[Track, float]]) -> None:
        self.tracks = list(tracks)

    def own_tracks(self, kind: TrackKind, seconds: float) -> list[tuple[Track, float]]:
        return [t if isinstance(t, tuple) else (t, seconds) for t in self.tracks]

    def __call__(
        self, cfg: Config, tracks: list[tuple[Track, float]], camera: Camera | None = None
    ) -> Iterator[SimWorld]:
        return sim_worlds(cfg, tracks, camera)


class _progress:
    """A tqdm bar with the live expert share and falls (quiet when disabled or not a TTY)."""

    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self._bar = tqdm(
            total=total,
            desc=desc,
            unit="step",
            disable=not enabled,
            dynamic_ncols=True,
            leave=False,
        )
        self._n = 0

    def __call__(self, summary: DriveSummary) -> None:
        self._n += 1
        if self._n % 25 == 0:
            self._bar.update(25)
            self._bar.set_postfix(
                expert=f"{summary.expert_steps / max(summary.steps, 1):.0%}",
                falls=summary.falls,
                refresh=False,
            )

    def close(self) -> None:
        self._bar.update(self._n % 25)
        self._bar.close()
