"""The algorithms compared, as data: name, display title, novice variant, label policy.

Pure data in the shared layer because three stages need it and none may import the other:
the config validates ``experiment.algorithms`` against it, the aggregator
(``rgdagger.datasets.select``) keeps each algorithm's labels by its policy, and the decision
rules (``rgdagger.collect.rules``) carry their own entry as ``Rule.spec``. The order here is
the order tables and plots list the algorithms in.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

LabelSteps = Literal["queried", "expert_controlled"]
"""Which steps become training labels: every step the expert was asked (``queried``), or only
those it controlled (``expert_controlled``)."""

NoviceVariant = Literal["single", "ensemble", "safe"]
"""The novice an algorithm drives with: one network, an ensemble, or one with a safety head."""


@dataclass(frozen=True)
class Algorithm:
    """One algorithm (decision rule) as the rest of the toolkit sees it."""

    name: str
    """The config's and ``--algo``'s value; the runs folder's name."""
    title: str
    """Display name in tables and plots."""
    variant: NoviceVariant = "single"
    """The novice it needs."""
    label_steps: LabelSteps = "expert_controlled"
    """Which of its steps become training labels."""
    rule_inputs: tuple[str, ...] = ()
    """The numbers its rule compares and logs (``RuleInputs`` field names: ``z``, ``beta``,
    ``discrepancy``, ``doubt``, ``p``, ``safety``; the log's ``rule_<name>`` columns). The
    replay shows exactly these; the rule's ``decide_arrays`` returns exactly these (a test
    holds the two together)."""


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("bc", "Behavior Cloning", label_steps="queried"),
        Algorithm("vanilla", "Vanilla DAgger", label_steps="queried", rule_inputs=("z", "beta")),
        Algorithm(
            "ensemble", "Ensemble DAgger", variant="ensemble", rule_inputs=("discrepancy", "doubt")
        ),
        Algorithm("rg", "RG-DAgger", rule_inputs=("z", "p")),
        Algorithm("safe", "SafeDAgger", variant="safe", rule_inputs=("safety",)),
        Algorithm("hg", "HG-DAgger"),
        Algorithm(
            "rg_doubt", "RG-DAgger + doubt", variant="ensemble", rule_inputs=("z", "doubt", "p")
        ),
    )
}
"""Every algorithm, in display order."""

TEST_DRIVE = Algorithm("test", "Test drive", label_steps="queried")
"""Held-out test drives: the novice always drives, the expert labels every step."""

BASE = "base"
"""The expert-only iteration 0 (D0 and pi_0), shared by every algorithm of a seed."""

CALIBRATED: tuple[str, ...] = ("vanilla", "ensemble", "rg", "safe", "rg_doubt")
"""Algorithms with a threshold that an expert-time budget can set (``rgdagger-evaluate
calibrate``, ``rules.target_rate``, ``experiment.budgets``). Behavior Cloning has none (the
expert always drives) and HG-DAgger's gate is the expert's own judgement, not a rule's."""

VARIANT_SEP = "@"
"""``ensemble@10``: Ensemble DAgger calibrated to 10% expert time, a variant of its own."""


def budget_variant(algorithm: str, budget: float) -> str:
    """The variant name of ``algorithm`` at ``budget`` (a fraction): ``ensemble@10`` for 0.1.

    The budget is spelled in percent without a ``%`` sign, because the name is also the runs
    folder, and ``%`` in a make target makes a pattern rule."""
    percent = f"{budget * 100:.6g}"
    return f"{algorithm}{VARIANT_SEP}{percent}"


def split_variant(name: str) -> tuple[str, float | None]:
    """(algorithm, budget fraction or None) of a name: ``ensemble@10`` -> (ensemble, 0.1)."""
    base, sep, percent = name.partition(VARIANT_SEP)
    if not sep:
        return name, None
    try:
        return base, float(percent) / 100.0
    except ValueError:
        return name, None


def algorithm_of(name: str) -> Algorithm | None:
    """The algorithm of a name or a budget variant (its title gains " @10%"); None if unknown."""
    base, budget = split_variant(name)
    spec = ALGORITHMS.get(base)
    if spec is None or budget is None:
        return spec
    return Algorithm(
        name, f"{spec.title} @{budget * 100:.6g}%", spec.variant, spec.label_steps, spec.rule_inputs
    )
