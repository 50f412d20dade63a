"""Offline re-scoring: a rule's decisions over logged step columns, vectorised.

What another rule or other hyperparameters would have decided on the logged states (no
re-simulation): :func:`replay_arrays` over step-record columns (:class:`StepArrays`), through
each rule's vectorised :meth:`Rule.decide_arrays`, which gives the decisions ``decide`` gives
step by step with ``expert_in_control`` threaded from them (the tests pin the two together with
a scalar reference replay, ``tests/rule_replay.py``). The result is an
:class:`ArrayDecisions`. Expert time and control switches are counted by
``rgdagger.datasets.control``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rgdagger.collect.rule_types import (
    Decision,
    Rule,
    RuleInputError,
    RuleInputs,
    StepArrays,
    float_column,
)
from rgdagger.errors import DataError

_NAN = float("nan")


@dataclass(frozen=True)
class ArrayDecisions:
    """A rule's decisions over logged steps, one entry per step (NaN: the rule has no value)."""

    expert_controls: np.ndarray
    expert_queried: np.ndarray
    expert_steer: np.ndarray
    labels_kept: np.ndarray
    z: np.ndarray
    beta: np.ndarray
    discrepancy: np.ndarray
    doubt: np.ndarray
    p: np.ndarray
    safety: np.ndarray

    def __len__(self) -> int:
        return len(self.expert_controls)

    def decisions(self) -> list[Decision]:
        """The same decisions as :class:`Decision` objects (what ``decide`` gives per step)."""

        def opt(a: np.ndarray) -> list[float | None]:
            return [None if math.isnan(v) else v for v in a.tolist()]

        inputs = zip(*(opt(getattr(self, f)) for f in _INPUT_NAMES), strict=True)
        return [
            Decision(c, q, None if math.isnan(s) else s, RuleInputs(*i))
            for c, q, s, i in zip(
                self.expert_controls.tolist(),
                self.expert_queried.tolist(),
                self.expert_steer.tolist(),
                inputs,
                strict=True,
            )
        ]


_INPUT_NAMES = ("z", "beta", "discrepancy", "doubt", "p", "safety")


def first_bad(bad: np.ndarray) -> int | None:
    """The index of the first True in ``bad``, or None (the step an error message names)."""
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def _check_novice_columns(rule: Rule, steps: StepArrays) -> None:
    checks = [
        (rule.needs_novice, "novice_mean", np.isfinite(steps.novice_mean)),
        (rule.needs_novice_variance, "novice_var", steps.novice_var >= 0.0),
        (rule.needs_novice_p_unsafe, "novice_p_unsafe",
         (steps.novice_p_unsafe >= 0.0) & (steps.novice_p_unsafe <= 1.0)),
    ]  # fmt: skip
    for needed, name, ok in checks:
        i = first_bad(~ok) if needed else None
        if i is not None:
            raise RuleInputError(
                f"step {i}: rule {rule.name!r} needs {name} at every step, got "
                f"{getattr(steps, name)[i]!r}"
            )


def replay_arrays(
    rule: Rule,
    steps: StepArrays,
    expert_steer: Sequence[float | None] | np.ndarray,
    rng: np.random.Generator | None = None,
    *,
    z: Sequence[float] | np.ndarray | None = None,
    track_starts: Sequence[bool] | np.ndarray | None = None,
) -> ArrayDecisions:
    """``rule`` applied to logged steps: its decisions, from columns instead of objects.

    The same decisions as ``rule.decide`` step by step, with ``expert_in_control`` threaded
    from the replayed decisions (reset at step 0 and at ``track_starts``), not taken from the
    log. Draws: ``z`` if given (e.g. the logged rule_z column), else
    ``rng.random(len(steps))``, which yields the same values as that many scalar draws, so a
    seed reproduces the collection loop exactly. A NaN expert label raises DataError only at
    a step where the rule queries the expert.
    """
    n = len(steps)
    expert = float_column(expert_steer)
    if len(expert) != n:
        raise DataError(f"replay: {n} steps but {len(expert)} expert actions")
    starts = np.zeros(n, dtype=bool)
    if track_starts is not None:
        starts = np.asarray(track_starts, dtype=bool).copy()
        if len(starts) != n:
            raise DataError(f"replay: {n} steps but {len(starts)} track starts")
    if n:
        starts[0] = True
    draws = np.full(n, _NAN)
    if rule.draws_per_step:
        if z is not None:
            draws = float_column(z)
            if len(draws) != n:
                raise DataError(f"replay: {n} steps but {len(draws)} logged z values")
            if np.isnan(draws).any():
                raise DataError(f"replay: logged z is missing at step {first_bad(np.isnan(draws))}")
        elif rng is not None:
            draws = rng.random(n)
        else:
            raise ValueError(f"rule {rule.name!r} draws z: pass rng or z")
    _check_novice_columns(rule, steps)
    controls, queried, inputs = rule.decide_arrays(steps, expert, draws, starts)
    i = first_bad(queried & np.isnan(expert))
    if i is not None:
        raise DataError(
            f"step {i} has no logged expert label, but rule {rule.name!r} queries the expert there"
        )
    i = first_bad(queried & ~((expert >= -1.0) & (expert <= 1.0)))
    if i is not None:
        raise RuleInputError(f"step {i}: the expert's steering must be in [-1, 1], got {expert[i]}")
    none = np.full(n, _NAN)
    return ArrayDecisions(
        expert_controls=controls,
        expert_queried=queried,
        expert_steer=np.where(queried, expert, _NAN),
        labels_kept=queried.copy() if rule.label_steps == "queried" else controls.copy(),
        **{name: inputs.get(name, none) for name in _INPUT_NAMES},
    )
