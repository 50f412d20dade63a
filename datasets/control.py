"""Who controlled, counted one way: control switches and expert time over a run of steps.

The one definition of each, for whatever counts them: the collection loop's summary, the log
writer's ``takeover``/``handback`` events, the metrics, the offline re-scoring and the
aggregator's takeover context use it. Pure numpy, no I/O; part of the log contract
(``rgdagger.datasets``) because every stage may import it and it imports no stage.

Tracks. Steps come in file order, one per control step, each with its track (the log's
``track_index``, or any key that changes where a track does) and its step number. A step
starts a new track when it is the first step, when its track differs from the previous step's,
or when its step number is not the previous one plus one (a gap: steps lost from a damaged
log, or the next file's steps).

Control switches. A *takeover* is a step the expert controls after a step of the same track
the novice controlled; a *handback* is a step the novice controls after a step of the same
track the expert controlled. A track's first step is never a switch, whoever drives it (an
expert-driven start, e.g. Behavior Cloning, is no takeover), and neither is a change across a
gap. Switches = takeovers + handbacks.

Expert time (thesis 3.7). ``t_full`` (t_fullControl): ``dt`` times the steps the expert
controlled. ``t_limited`` (t_limitedControl): ``dt`` times the steps the expert was queried,
with or without control; a step the expert controlled counts as queried (its action was
applied), whatever the query flag says.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike


def _column(values: ArrayLike, name: str, n: int | None = None, dtype=None) -> np.ndarray:
    arr = np.asarray(values, dtype=dtype)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one value per step (1-D), got shape {arr.shape}")
    if n is not None and len(arr) != n:
        raise ValueError(f"{name} has {len(arr)} values for {n} steps")
    return arr


def track_starts(track: ArrayLike, step: ArrayLike) -> np.ndarray:
    """(steps,) bool: the steps that start a new track (see the module docstring).

    True at the first step, where ``track`` changes and where ``step`` is not the previous
    step number plus one.
    """
    tracks = _column(track, "track")
    steps = _column(step, "step", len(tracks), np.int64)
    starts = np.ones(len(tracks), dtype=bool)
    if len(tracks) > 1:
        starts[1:] = (tracks[1:] != tracks[:-1]) | (steps[1:] - steps[:-1] != 1)
    return starts


@dataclass(frozen=True)
class Switches:
    """Control switches per step (from :func:`control_switches`)."""

    starts: np.ndarray
    """(steps,) bool: the step starts a track (never a switch)."""
    takeover: np.ndarray
    """(steps,) bool: novice -> expert at this step, within a track."""
    handback: np.ndarray
    """(steps,) bool: expert -> novice at this step, within a track."""

    @property
    def takeovers(self) -> int:
        return int(np.count_nonzero(self.takeover))

    @property
    def handbacks(self) -> int:
        return int(np.count_nonzero(self.handback))

    @property
    def total(self) -> int:
        """Takeovers plus handbacks."""
        return self.takeovers + self.handbacks


def control_switches(expert: ArrayLike, track: ArrayLike, step: ArrayLike) -> Switches:
    """Takeovers and handbacks of a run of steps: THE definition of a control switch.

    ``expert[i]``: the expert controlled step ``i``; ``track`` and ``step`` as for
    :func:`track_starts`. A switch is a change of controller from the previous step within
    one track: a new track starts at a change of ``track`` or at a gap in the step numbers, and
    a track's first step is never a switch.
    """
    controls = _column(expert, "expert", dtype=bool)
    starts = track_starts(_column(track, "track", len(controls)), step)
    switch = np.zeros(len(controls), dtype=bool)
    if len(controls) > 1:
        switch[1:] = controls[1:] != controls[:-1]
    switch &= ~starts
    return Switches(starts, switch & controls, switch & ~controls)


def switch_between(
    before: tuple[bool, Hashable, int], after: tuple[bool, Hashable, int]
) -> Literal["takeover", "handback"] | None:
    """The switch at step ``after`` that follows step ``before``, each (expert controlled,
    track, step number): :func:`control_switches` of the two steps, for one step at a time
    (the log writer's events), without building arrays. Tested against it on every case."""
    (expert_before, track_before, step_before), (expert, track, step) = before, after
    if expert == expert_before or track != track_before or step - step_before != 1:
        return None
    return "takeover" if expert else "handback"


@dataclass(frozen=True)
class ExpertTime:
    """The expert's share of a run of steps (from :func:`expert_time`)."""

    full: np.ndarray
    """(steps,) bool: the step counts towards t_full (the expert controlled)."""
    limited: np.ndarray
    """(steps,) bool: the step counts towards t_limited (queried or controlled)."""
    dt: float
    """Control period, s (the times' unit)."""

    @property
    def steps(self) -> int:
        return len(self.full)

    @property
    def expert_steps(self) -> int:
        """Steps the expert controlled."""
        return int(np.count_nonzero(self.full))

    @property
    def queried_steps(self) -> int:
        """Steps the expert was queried (every expert-controlled step among them)."""
        return int(np.count_nonzero(self.limited))

    @property
    def t_full(self) -> float:
        """Seconds the expert had control."""
        return self.expert_steps * self.dt

    @property
    def t_limited(self) -> float:
        """Seconds the expert was queried, with or without control."""
        return self.queried_steps * self.dt


def expert_time(expert: ArrayLike, queried: ArrayLike, dt: float = 1.0) -> ExpertTime:
    """t_full and t_limited of a run of steps: THE definition of expert time.

    ``expert[i]``: the expert controlled step ``i``; ``queried[i]``: it was asked for its
    action there. t_full = dt x expert steps; t_limited = dt x steps where it was queried or
    controlled. ``dt`` is the control period in s (1: the times in steps); where it varies
    from step to step, sum it over the ``full`` and ``limited`` masks.
    """
    full = _column(expert, "expert", dtype=bool)
    limited = _column(queried, "queried", len(full), bool) | full
    return ExpertTime(full, limited, float(dt))
