"""The one config of a run: every stage's section, read from TOML with ``--set`` overrides.

A command reads the sections it needs; every output records the whole resolved config, so
any file can be traced to the settings and seed that made it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rgdagger import configlib
from rgdagger.collect.camera_config import CameraConfig
from rgdagger.collect.config import ExpertConfig, SignalsConfig, SimConfig, TracksConfig
from rgdagger.collect.rules_config import RulesConfig
from rgdagger.datasets.config import LogConfig
from rgdagger.train.config import TrainConfig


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
    train: TrainConfig = field(default_factory=TrainConfig)
    """Novice training."""


def load_config(
    path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> Config:
    """Built-in defaults, then ``path`` (TOML), then ``--set`` overrides."""
    return configlib.load(Config, path, overrides)


def config_dict(cfg: Config) -> dict[str, Any]:
    """The resolved config as plain data (for metadata records and JSON cards)."""
    return configlib.to_dict(cfg)
