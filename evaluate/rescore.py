"""Offline re-scoring: what another rule, or another novice, would have done on logged drives.

Two questions, answered from logs alone:

- ``rescore_rule``: apply any decision rule with any hyperparameters to the logged states
  and report the expert time and switches it would have had (counted as
  ``rgdagger.datasets.control`` defines them; ``logged_control`` counts the log's own).
  Needs an expert label at every step the rule queries, so BC, Vanilla, Ensemble and test
  logs work for every rule. With the drive's own rule, settings and seed, it reproduces the
  logged controller sequence (the rule's random stream is rebuilt from the seed).
- ``novice_error``: any checkpoint (or the one attached to the log) on the logged frames
  against the expert's labels.

The car's path is not re-simulated: a re-scored rule sees the states the logged drive
visited, which is what the thesis's expert-time comparison is about.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import polars as pl

from rgdagger import configlib
from rgdagger.algorithms import ALGORITHMS
from rgdagger.collect.rule_arrays import replay_arrays
from rgdagger.collect.rule_types import Rule, RuleInputError, StepArrays
from rgdagger.config.collect import RulesConfig
from rgdagger.datasets.control import (
    ExpertTime,
    Switches,
    control_switches,
    expert_time,
    track_starts,
)
from rgdagger.errors import ConfigError, DataError


@dataclass(frozen=True)
class RescoreResult:
    """A rule re-applied to one log."""

    steps: int
    t_full: float
    t_limited: float
    switches: int
    labels: int
    agreement: float
    """Share of steps where the re-scored controller equals the logged one."""
    controls: np.ndarray
    """(steps,) bool: the re-scored rule gives the expert control."""


def _track_and_step(steps: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return steps["track_index"].to_numpy(), steps["step"].to_numpy()


def logged_control(steps: pl.DataFrame, dt: float) -> tuple[ExpertTime, Switches]:
    """Expert time and control switches of one log's steps as driven (the reader's
    ``steps_frame()``), by the same definitions as a re-scored rule's."""
    track, step = _track_and_step(steps)
    expert = (steps["controller"] == "expert").to_numpy()
    queried = steps["expert_queried"].fill_null(False).to_numpy()
    return expert_time(expert, queried, dt), control_switches(expert, track, step)


def _drives_with(variant: str) -> str:
    names = [a.title for a in ALGORITHMS.values() if a.variant == variant]
    return ", ".join(names)


NOVICE_INPUTS: tuple[tuple[str, str, str, str], ...] = (
    ("needs_novice", "novice_mean", "the novice's steering",
     "a drive with a novice: iteration >= 1 or a test drive"),
    ("needs_novice_variance", "novice_var", "the novice's variance",
     f"drives with an ensemble novice ({_drives_with('ensemble')})"),
    ("needs_novice_p_unsafe", "novice_p_unsafe", "the novice's P(unsafe)",
     f"drives with a safety-head novice ({_drives_with('safe')})"),
)  # fmt: skip
"""What a rule may read of the novice: (the rule's flag, the step column, in words, which
logs have it)."""


def missing_inputs(rule: Rule, arrays: StepArrays) -> list[str]:
    """What ``rule`` needs that the logged steps lack, one phrase each (the column, how many
    steps lack it, which drives log it); empty when the rule can be replayed on them."""
    out = []
    for flag, column, words, source in NOVICE_INPUTS:
        if not getattr(rule, flag):
            continue
        values = getattr(arrays, column)
        bad = ~np.isfinite(values)
        if bad.any():
            out.append(
                f"{words} ({column}) at every step, which {int(bad.sum())} of {len(values)} "
                f"steps lack (it is logged by {source})"
            )
    return out


def rescore_rule(
    steps: pl.DataFrame, rule: Rule, iteration: int, rng: np.random.Generator | None,
    dt: float, *, z: np.ndarray | None = None, where: str = "log",
) -> RescoreResult:  # fmt: skip
    """Apply ``rule`` to one log's steps (the reader's ``steps_frame()``)."""
    if steps.height == 0:
        raise DataError(f"{where}: no steps to re-score")
    track, step = _track_and_step(steps)
    starts = track_starts(track, step)
    arrays = StepArrays.from_columns(steps, iteration)
    missing = missing_inputs(rule, arrays)
    if missing:
        raise DataError(
            f"{where}: rule {rule.name!r} cannot be re-scored on this log: it needs "
            + "; and ".join(missing)
        )
    try:
        out = replay_arrays(
            rule, arrays, steps["expert_steer"].to_numpy(), rng, z=z, track_starts=starts
        )
    except RuleInputError as exc:
        raise DataError(
            f"{where}: rule {rule.name!r} cannot be applied to this log: {exc}"
        ) from None
    except DataError as exc:
        raise DataError(
            f"{where}: {exc}; re-scoring needs the expert's label wherever the rule queries it "
            f"(BC, Vanilla, Ensemble and test drives query it at every step)"
        ) from None
    controls = out.expert_controls.astype(bool)
    logged = (steps["controller"] == "expert").to_numpy()
    time = expert_time(controls, out.expert_queried, dt)
    return RescoreResult(
        steps=steps.height,
        t_full=time.t_full,
        t_limited=time.t_limited,
        switches=control_switches(controls, track, step).total,
        labels=int(out.labels_kept.sum()),
        agreement=float(np.mean(controls == logged)),
        controls=controls,
    )


def novice_error(predicted: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """MSE and MAE of predictions against the expert labels (NaN labels skipped)."""
    predicted = np.asarray(predicted, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.float64)
    ok = ~np.isnan(labels)
    if not ok.any():
        raise DataError("no step of these logs has an expert label to compare against")
    err = predicted[ok] - labels[ok]
    return {"labelled": int(ok.sum()), "mse": float(np.mean(err**2)),
            "mae": float(np.mean(np.abs(err)))}  # fmt: skip


def logged_rules(config: Mapping[str, Any], where: str = "log") -> RulesConfig:
    """The ``[rules]`` a drive ran with, from its log's metadata (the resolved config).

    A calibrated drive's thresholds are set before the drive and constant through it, so the
    metadata's config holds the threshold in force at every step; with the drive's own seed
    they reproduce its controller sequence (``rescore --rules logged``)."""
    rules = config.get("rules")
    if not isinstance(rules, Mapping):
        raise ConfigError(f"{where}: the log's metadata has no [rules] config")
    return configlib.from_dict(RulesConfig, rules, where=f"{where}: rules")
