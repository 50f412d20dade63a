"""Offline re-scoring: what another rule, or another novice, would have done on logged drives.

Two questions, answered from logs alone:

- ``rescore_rule``: apply any decision rule with any hyperparameters to the logged states
  and report the expert time and switches it would have had. Needs an expert label at every
  step the rule queries, so BC, Vanilla, Ensemble and test logs work for every rule. With the
  drive's own rule, settings and seed, it reproduces the logged controller sequence (the
  rule's random stream is rebuilt from the seed).
- ``novice_error``: any checkpoint (or the one attached to the log) on the logged frames
  against the expert's labels.

The car's path is not re-simulated: a re-scored rule sees the states the logged drive
visited, which is what the thesis's expert-time comparison is about.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from rgdagger.collect.rules import Rule, RuleInputError, StepArrays, replay_arrays
from rgdagger.errors import DataError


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


def switches_of(controls: np.ndarray, track_starts: np.ndarray) -> int:
    """Control changes between consecutive steps of one track."""
    if len(controls) < 2:
        return 0
    changed = controls[1:] != controls[:-1]
    return int(np.count_nonzero(changed & ~track_starts[1:]))


def track_starts_of(steps: pl.DataFrame) -> np.ndarray:
    """(steps,) bool: the first step of each track."""
    track = steps["track_index"].to_numpy()
    starts = np.ones(len(track), dtype=bool)
    starts[1:] = track[1:] != track[:-1]
    return starts


def rescore_rule(
    steps: pl.DataFrame, rule: Rule, iteration: int, rng: np.random.Generator | None,
    dt: float, *, z: np.ndarray | None = None, where: str = "log",
) -> RescoreResult:  # fmt: skip
    """Apply ``rule`` to one log's steps (the reader's ``steps_frame()``)."""
    if steps.height == 0:
        raise DataError(f"{where}: no steps to re-score")
    starts = track_starts_of(steps)
    arrays = StepArrays.from_columns(steps, iteration)
    try:
        out = replay_arrays(rule, arrays, steps["expert_steer"], rng, z=z, track_starts=starts)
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
    return RescoreResult(
        steps=steps.height,
        t_full=float(controls.sum() * dt),
        t_limited=float(out.expert_queried.sum() * dt),
        switches=switches_of(controls, starts),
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
