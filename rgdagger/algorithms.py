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


ALGORITHMS: dict[str, Algorithm] = {
    a.name: a
    for a in (
        Algorithm("bc", "Behavior Cloning", label_steps="queried"),
        Algorithm("vanilla", "Vanilla DAgger", label_steps="queried"),
        Algorithm("ensemble", "Ensemble DAgger", variant="ensemble"),
        Algorithm("rg", "RG-DAgger"),
        Algorithm("safe", "SafeDAgger", variant="safe"),
        Algorithm("hg", "HG-DAgger"),
        Algorithm("rg_doubt", "RG-DAgger + doubt", variant="ensemble"),
    )
}
"""Every algorithm, in display order."""

TEST_DRIVE = Algorithm("test", "Test drive", label_steps="queried")
"""Held-out test drives: the novice always drives, the expert labels every step."""

BASE = "base"
"""The expert-only iteration 0 (D0 and pi_0), shared by every algorithm of a seed."""
