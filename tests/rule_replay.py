"""The scalar reference replay: a decision rule applied step by step to logged steps.

Test support (and the per-step baseline ``bench/bench_rules.py`` times): the package re-scores
with the vectorised ``rgdagger.collect.rule_arrays.replay_arrays``; the tests pin it to this loop
over ``Rule.decide``, which threads ``expert_in_control`` from the replayed decisions the way
the collection loop does. Counts go through ``rgdagger.datasets.control``, the one definition
of expert time and control switches.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from rgdagger.collect.rule_types import Decision, Rule, RuleContext, UniformSource
from rgdagger.datasets.control import ExpertTime, Switches, control_switches, expert_time
from rgdagger.errors import DataError


@dataclass(frozen=True, slots=True)
class LoggedSignals:
    """Signals read back from a log (same fields as ``Signals``), for offline re-scoring."""

    boundary_distance: float
    lateral_offset: float
    heading_error: float
    signal_lane: float
    signal_orient: float


class ReplayedDraws:
    """A :class:`UniformSource` handing back logged z values in order (exact re-scoring)."""

    __slots__ = ("_i", "_values")

    def __init__(self, values: Sequence[float]) -> None:
        self._values = [float(v) for v in values]
        self._i = 0

    def random(self) -> float:
        if self._i >= len(self._values):
            raise DataError(f"ran out of logged z values after {len(self._values)} draws")
        z = self._values[self._i]
        self._i += 1
        return z

    @property
    def used(self) -> int:
        """Draws handed out so far."""
        return self._i


class LoggedExpert:
    """query_expert for replay: the logged label of the current step."""

    __slots__ = ("label", "step")

    def __init__(self) -> None:
        self.label: float | None = None
        self.step = 0

    def __call__(self) -> float:
        if self.label is None:
            raise DataError(
                f"step {self.step} has no logged expert label, but the rule queries the expert "
                "there; re-score a log whose expert was queried at every step (bc, vanilla, "
                "ensemble)"
            )
        return self.label


def replay_rule(
    rule: Rule,
    contexts: Sequence[RuleContext],
    expert_actions: Sequence[float | None],
    rng: UniformSource,
    track_starts: Sequence[bool] | None = None,
) -> list[Decision]:
    """What ``rule`` would have decided on logged steps (offline re-scoring).

    The states are the logged ones (no re-simulation). ``expert_in_control`` is threaded from
    the replayed decisions themselves (reset to False at step 0 and at ``track_starts``), not
    taken from the log. A step whose label is None raises DataError only if the rule queries
    the expert there.
    """
    if len(expert_actions) != len(contexts):
        raise DataError(f"replay: {len(contexts)} steps but {len(expert_actions)} expert actions")
    if track_starts is not None and len(track_starts) != len(contexts):
        raise DataError(f"replay: {len(contexts)} steps but {len(track_starts)} track starts")
    expert = LoggedExpert()
    decisions: list[Decision] = []
    in_control = False
    for i, ctx in enumerate(contexts):
        if i == 0 or (track_starts is not None and track_starts[i]):
            in_control = False
        if ctx.expert_in_control != in_control:
            ctx = replace(ctx, expert_in_control=in_control)
        label = expert_actions[i]
        expert.label = None if label is None else float(label)
        expert.step = i
        decision = rule.decide(ctx, expert, rng)
        in_control = decision.expert_controls
        decisions.append(decision)
    return decisions


def contexts_from_columns(
    columns: Mapping[str, Sequence[float | None]], iteration: int | Sequence[int]
) -> list[RuleContext]:
    """RuleContexts from step-record columns (a polars frame or a dict of lists).

    Reads boundary_distance, lateral_offset, heading_error, signal_lane, signal_orient,
    novice_mean, novice_var and novice_p_unsafe (the step record's field 29; where a table
    lacks it, a SafeDAgger log's rule_safety, the same P(unsafe)); ``iteration`` is one
    value or a column. ``expert_in_control`` is left False: :func:`replay_rule` threads it.
    """
    names = (
        "boundary_distance",
        "lateral_offset",
        "heading_error",
        "signal_lane",
        "signal_orient",
        "novice_mean",
        "novice_var",
    )
    try:
        cols = [list(columns[n]) for n in names]
    except KeyError as exc:
        raise DataError(f"replay: the steps lack column {exc.args[0]!r}") from None
    n = len(cols[0])
    # The step record's novice_p_unsafe (field 29) when present; columns without it (a frame
    # cut to the rule's inputs, an older table) fall back to a SafeDAgger log's rule_safety.
    p_name = next((c for c in ("novice_p_unsafe", "rule_safety") if c in columns), None)
    p_unsafe = list(columns[p_name]) if p_name is not None else [None] * n
    iters = [iteration] * n if isinstance(iteration, int) else list(iteration)
    if any(len(c) != n for c in (*cols, p_unsafe, iters)):
        raise DataError("replay: step columns differ in length")
    return [
        RuleContext(
            iteration=int(it),
            signals=LoggedSignals(bd, lat, head, lane, orient),
            novice_mean=mean,
            novice_var=var,
            novice_p_unsafe=pu,
        )
        for (bd, lat, head, lane, orient, mean, var), pu, it in zip(
            zip(*cols, strict=True), p_unsafe, iters, strict=True
        )
    ]


@dataclass(frozen=True)
class ExpertTally:
    """Counts over a run of decisions: expert time, kept labels and control switches."""

    time: ExpertTime
    switches: Switches
    label_steps: int
    """Steps whose expert label the rule keeps."""

    @property
    def steps(self) -> int:
        return self.time.steps

    @property
    def expert_steps(self) -> int:
        return self.time.expert_steps

    @property
    def queried_steps(self) -> int:
        return self.time.queried_steps

    @property
    def takeovers(self) -> int:
        return self.switches.takeovers

    @property
    def handbacks(self) -> int:
        return self.switches.handbacks

    @property
    def t_full(self) -> float:
        return self.time.t_full

    @property
    def t_limited(self) -> float:
        return self.time.t_limited


def tally(
    rule: Rule,
    decisions: Sequence[Decision],
    dt: float,
    track_starts: Sequence[bool] | None = None,
) -> ExpertTally:
    """Expert time, kept labels and switches; a track's first step is never a switch."""
    n = len(decisions)
    starts = np.zeros(n, dtype=bool) if track_starts is None else np.asarray(track_starts, bool)
    track = np.cumsum(starts)  # one id per track; the steps are consecutive
    expert = [d.expert_controls for d in decisions]
    return ExpertTally(
        time=expert_time(expert, [d.expert_queried for d in decisions], dt),
        switches=control_switches(expert, track, np.arange(n)),
        label_steps=sum(rule.keeps_label(d) for d in decisions),
    )
