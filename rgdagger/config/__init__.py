"""The one config of a run: every stage's section, read from TOML with ``--set`` overrides.

The sections live in this shared package (``collect``, ``datasets``, ``train``), not in the
stages, so that every stage and the experiment planner read one schema without importing each
other (docs/ARCHITECTURE.md). A command reads the sections it needs; every output records the
whole resolved config, so any file can be traced to the settings and seed that made it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rgdagger import configlib
from rgdagger.algorithms import ALGORITHMS
from rgdagger.config.collect import (
    CameraConfig,
    ExpertConfig,
    RulesConfig,
    SignalsConfig,
    SimConfig,
    TracksConfig,
)
from rgdagger.config.datasets import BuildConfig, LogConfig, SelectConfig
from rgdagger.config.train import TrainConfig


@dataclass(frozen=True)
class ExperimentConfig:
    """The experiment `make experiment` runs: algorithms x iterations x seeds."""

    algorithms: tuple[str, ...] = ("bc", "vanilla", "ensemble", "rg")
    """Algorithms to compare (decision-rule names)."""
    iterations: int = 10
    """DAgger iterations after the base iteration 0."""
    seeds: tuple[int, ...] = ()
    """Master seeds: the whole experiment runs once per seed (empty: just the top-level seed)."""
    ensemble_members: int = 10
    """Members of the ensemble novice (Ensemble DAgger, RG-doubt) and bootstrap draws."""
    runs_dir: str = "runs"
    """Where runs go: <runs_dir>/<config file stem>/seed_<s>/..."""
    budgets: tuple[float, ...] = ()
    """Expert-time budgets (shares of the drive time, e.g. [0.05, 0.1, 0.2]): every calibrated
    algorithm (vanilla, ensemble, rg, safe, rg_doubt) also runs at each budget as a variant of
    its own, ``<algo>@<percent>`` (ensemble@10), its thresholds set before every iteration from
    the previous drive (see rules.target_rate)."""
    member_tasks: bool = True
    """Train an ensemble's members as separate tasks (one per member, then a merge), so the
    executors run them in parallel: the same weights, bit for bit, as one process training
    them one after another (the CPU path). false: one task trains every member (on a GPU the
    batched path, all members in one network, is faster)."""
    fork_server: bool = True
    """make's recipes fork each command from one warm interpreter per run (its imports of
    torch and the like paid once: rgdagger.experiment.forkserver) instead of starting a fresh
    Python for each; the same outputs either way. false: a fresh process per command."""

    def __post_init__(self) -> None:
        unknown = [a for a in self.algorithms if a not in ALGORITHMS]
        if unknown or not self.algorithms:
            raise ValueError(
                f"experiment.algorithms: unknown {unknown} (known: {', '.join(ALGORITHMS)})"
            )
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ValueError(f"experiment.iterations must be >= 0, got {self.iterations!r}")
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"experiment.seeds must be distinct: {self.seeds}")
        for b in self.budgets:
            if not (isinstance(b, (int, float)) and 0.0 < b < 1.0):
                raise ValueError(f"experiment.budgets: {b!r} is not a share in (0, 1)")
        if len(set(self.budgets)) != len(self.budgets):
            raise ValueError(f"experiment.budgets must be distinct: {self.budgets}")
        if not isinstance(self.ensemble_members, int) or self.ensemble_members < 2:
            raise ValueError("experiment.ensemble_members must be an integer >= 2")


@dataclass(frozen=True)
class Config:
    """Everything a run needs; defaults are the thesis protocol."""

    seed: int = 0
    """Master seed: tracks, rules' random draws, training."""
    sim: SimConfig = field(default_factory=SimConfig)
    """Vehicle and road."""
    tracks: TracksConfig = field(default_factory=TracksConfig)
    """Which tracks are driven."""
    camera: CameraConfig = field(default_factory=CameraConfig)
    """Driver-view camera."""
    signals: SignalsConfig = field(default_factory=SignalsConfig)
    """RG-DAgger safety signals."""
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    """The expert."""
    rules: RulesConfig = field(default_factory=RulesConfig)
    """Decision-rule hyperparameters."""
    log: LogConfig = field(default_factory=LogConfig)
    """MCAP logging."""
    select: SelectConfig = field(default_factory=SelectConfig)
    """User filters on top of each algorithm's named selection (datasets build)."""
    build: BuildConfig = field(default_factory=BuildConfig)
    """How training sets are built (bootstrap parts, decoding threads)."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Novice training."""
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    """What `make experiment` runs."""

    @property
    def seeds(self) -> tuple[int, ...]:
        """The seeds an experiment runs: experiment.seeds, or the top-level seed alone."""
        return self.experiment.seeds or (self.seed,)


def load_config(
    path: configlib.ConfigPaths = None, overrides: list[str] | tuple[str, ...] = ()
) -> Config:
    """Built-in defaults, then ``path`` (TOML; several files merge in order), then ``--set``
    overrides."""
    return configlib.load(Config, path, overrides)


def config_dict(cfg: Config) -> dict[str, Any]:
    """The resolved config as plain data (for metadata records and JSON cards)."""
    return configlib.to_dict(cfg)
