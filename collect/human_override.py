"""The decision rule with the live human's take-over key on top (HG-DAgger style).

``LiveSession.wrap_rule`` (``rgdagger.collect.human``) wraps the drive's rule in a
:class:`HumanOverride`: while the take-over key is held (or latched) the human drives whatever
the rule says; the rule still decides every step, so its draws and logged inputs are those of a
drive without a human.
"""

from __future__ import annotations

from collections.abc import Callable

from rgdagger.collect.human_input import HumanInput
from rgdagger.collect.rule_types import Decision, Rule, RuleContext, UniformSource, WrappedRule

__all__ = ["DecisionHook", "HumanOverride"]

DecisionHook = Callable[[RuleContext, Decision, Decision, bool], None]
"""Called once per step with (ctx, the wrapped rule's decision, the decision applied, whether
the take-over key forced it): the live session's window, alert and counts."""


class HumanOverride(WrappedRule):
    """A rule wrapped with the human's take-over key (HG-DAgger style).

    While the key is held or latched: ``Decision(True, True, human steer, inputs of the wrapped
    rule)``; otherwise the wrapped rule's decision. The wrapped rule decides every step either
    way, so its draws and logged inputs are those of a drive without a human.
    """

    def __init__(self, rule: Rule, human: HumanInput, on_decision: DecisionHook) -> None:
        super().__init__(rule)
        self._human = human
        self._on_decision = on_decision

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """The wrapped rule's decision, overridden while the human holds the take-over key."""
        inner = self.rule.decide(ctx, query_expert, rng)
        human = float(query_expert())  # the human watches every step; the loop caches it
        forced = self._human.takeover
        decision = Decision(True, True, human, inner.inputs) if forced else inner
        self._on_decision(ctx, inner, decision, forced)
        return decision

    def decide_arrays(self, steps, expert, z, starts):
        raise NotImplementedError(
            "a human's take-over key is not in the log's inputs: re-score the wrapped rule"
        )
