"""Decision rules: per control step, who drives, whether the expert is asked, which labels count.

A rule is a small frozen object (thesis 2.5, 3.1; beyond it SafeDAgger, HG-DAgger and the
thesis's future work, RG-DAgger with doubt). ``rule.decide(ctx, query_expert, rng)`` takes the
step's :class:`RuleContext`, a callable that asks the expert for its steering and a source of
uniform draws, and returns a :class:`Decision`: whether the expert controls (t_full), whether it
was queried (t_limited), its steering when queried, and the :class:`RuleInputs` it used.

Contracts every rule keeps:

- ``query_expert`` is called at most once per step and only when the rule needs the expert's
  action; ``Decision.expert_queried`` says exactly whether it was called. When the expert
  controls it was queried (its action is the one applied).
- Random draws, in this fixed order: the rules that use ``z`` (vanilla, rg, rg_doubt) draw
  exactly one ``z = rng.random()`` per step, every step, whatever the signals say, before the
  expert is queried; the others (bc, ensemble, safe, hg) draw nothing. The same seed thus gives
  the same decisions, and a logged run is reproduced offline from the same seed, or exactly from
  its logged ``rule_z`` column. Give the rule a Generator of its own (not shared with the
  expert's noise), or the streams interleave.
- Comparisons: "z ≤ p" counts only for p > 0, so a probability of 0 never hands control over,
  and one of 1 always does (``Generator.random`` draws from [0, 1)). Thresholds on
  discrepancy, variance and P(unsafe) are strict: at exactly τ, χ or the threshold the novice
  keeps control (thesis Algorithm 3: the novice drives when τ̂ ≤ τ and χ̂ ≤ χ).
- Which steps become training labels: ``rule.label_steps`` is ``"queried"`` (bc, vanilla:
  every step, all labelled by the expert) or ``"expert_controlled"`` (the others);
  ``rule.keeps_label(decision)`` applies it.

What a rule is lives on it: ``Rule.spec``, its entry in :data:`rgdagger.algorithms.ALGORITHMS`,
gives its ``name``, display ``title``, novice ``variant`` and ``label_steps``.

Offline re-scoring runs each rule's vectorised :meth:`Rule.decide_arrays` through
``rgdagger.collect.rule_arrays.replay_arrays``; the scalar and column forms of each comparison
sit side by side here. The interface (:class:`Rule`, :class:`RuleContext`, :class:`Decision`,
...) is ``rgdagger.collect.rule_types``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from rgdagger.algorithms import ALGORITHMS, TEST_DRIVE, Algorithm, split_variant
from rgdagger.collect.rule_arrays import first_bad
from rgdagger.collect.rule_types import (
    NO_INPUTS,
    Decision,
    Rule,
    RuleArrays,
    RuleContext,
    RuleInputError,
    RuleInputs,
    SignalsLike,
    StepArrays,
    UniformSource,
)
from rgdagger.config.collect import RulesConfig
from rgdagger.errors import ConfigError


def _ask(query_expert: Callable[[], float]) -> float:
    steer = float(query_expert())
    if not -1.0 <= steer <= 1.0:
        raise RuleInputError(f"the expert's steering must be in [-1, 1], got {steer!r}")
    return steer


def _hits(z: float, p: float) -> bool:
    """Bernoulli event "z ≤ p", never for p = 0."""
    return p > 0.0 and z <= p


def _probability(name: str, value: float) -> float:
    if not 0.0 <= value <= 1.0:
        raise RuleInputError(f"signals.{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


def _finite(name: str, value: float) -> float:
    if not math.isfinite(value):
        raise RuleInputError(f"signals.{name} must be finite, got {value!r}")
    return float(value)


# the same checks over columns (decide_arrays), beside their per-step twins


def _hits_arrays(z: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (p > 0.0) & (z <= p)


def _probability_column(steps: StepArrays, name: str) -> np.ndarray:
    arr = getattr(steps, name)
    i = first_bad(~((arr >= 0.0) & (arr <= 1.0)))
    if i is not None:
        raise RuleInputError(f"step {i}: signals.{name} must be in [0, 1], got {arr[i]!r}")
    return arr


def _finite_column(steps: StepArrays, name: str) -> np.ndarray:
    arr = getattr(steps, name)
    i = first_bad(~np.isfinite(arr))
    if i is not None:
        raise RuleInputError(f"step {i}: signals.{name} must be finite, got {arr[i]!r}")
    return arr


@dataclass(frozen=True, slots=True)
class BehaviorCloning(Rule):
    """The expert drives everything; every step is labelled."""

    spec: ClassVar[Algorithm] = ALGORITHMS["bc"]
    needs_novice: ClassVar[bool] = False

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Expert in control, queried; no draws."""
        return Decision(True, True, _ask(query_expert), NO_INPUTS)

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        ones = np.ones(len(steps), dtype=bool)
        return ones, ones, {}


@dataclass(frozen=True, slots=True)
class VanillaDAgger(Rule):
    """Thesis Algorithm 2: the expert drives when z ≤ β_i = λ^i β0; queried every step."""

    beta0: float = 0.75
    lam: float = 0.91
    spec: ClassVar[Algorithm] = ALGORITHMS["vanilla"]
    draws_per_step: ClassVar[int] = 1

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> VanillaDAgger:
        return cls(beta0=cfg.beta0, lam=cfg.lam)

    def beta(self, iteration: int) -> float:
        """β_i = λ^i β0."""
        return self.lam**iteration * self.beta0

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Draw z, query the expert, expert controls when z ≤ β_i (β_i > 0)."""
        self._mean(ctx)
        beta = self.beta(ctx.iteration)
        z = float(rng.random())
        steer = _ask(query_expert)
        return Decision(_hits(z, beta), True, steer, RuleInputs(z=z, beta=beta))

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        beta = self.lam ** steps.iteration.astype(np.float64) * self.beta0
        return _hits_arrays(z, beta), np.ones(len(steps), dtype=bool), {"z": z, "beta": beta}


@dataclass(frozen=True, slots=True)
class EnsembleDAgger(Rule):
    """Thesis Algorithm 3: the expert drives when ‖mean − a_exp‖² > τ or variance > χ."""

    tau: float = 0.8
    chi: float = 0.02
    spec: ClassVar[Algorithm] = ALGORITHMS["ensemble"]
    needs_novice_variance: ClassVar[bool] = True

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> EnsembleDAgger:
        return cls(tau=cfg.tau, chi=cfg.chi)

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Query the expert (every step), compare discrepancy and doubt; no draws."""
        mean = self._mean(ctx)
        var = self._var(ctx)
        steer = _ask(query_expert)
        diff = mean - steer
        discrepancy = diff * diff  # not ** 2: the same rounding as the vectorised path
        controls = discrepancy > self.tau or var > self.chi
        return Decision(controls, True, steer, RuleInputs(discrepancy=discrepancy, doubt=var))

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        diff = steps.novice_mean - expert
        discrepancy = diff * diff
        var = steps.novice_var
        controls = (discrepancy > self.tau) | (var > self.chi)
        queried = np.ones(len(steps), dtype=bool)
        return controls, queried, {"discrepancy": discrepancy, "doubt": var}


def _rg_probability(signals: SignalsLike, scale: float = 1.0) -> float:
    """min(1, scale · max(signalLane, signalOrient)); scale 1 gives the larger signal as is."""
    lane = _probability("signal_lane", signals.signal_lane)
    orient = _probability("signal_orient", signals.signal_orient)
    p = lane if lane >= orient else orient
    return p if scale == 1.0 else min(1.0, scale * p)


def _rg_probability_arrays(steps: StepArrays, scale: float = 1.0) -> np.ndarray:
    lane = _probability_column(steps, "signal_lane")
    orient = _probability_column(steps, "signal_orient")
    p = np.maximum(lane, orient)
    return p if scale == 1.0 else np.minimum(1.0, scale * p)


@dataclass(frozen=True, slots=True)
class RGDAgger(Rule):
    """Thesis Algorithm 4: the expert drives when z ≤ signalLane or z ≤ signalOrient.

    "z ≤ a or z ≤ b" is "z ≤ max(a, b)", logged as ``p``. The expert is queried only then.
    ``scale`` (``rules.rg_scale``) scales both probability tables at once, clipped at 1:
    p = min(1, scale · max(a, b)), the one knob an expert-time budget sets (1: the tables).
    """

    scale: float = 1.0
    spec: ClassVar[Algorithm] = ALGORITHMS["rg"]
    draws_per_step: ClassVar[int] = 1

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> RGDAgger:
        return cls(scale=cfg.rg_scale)

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Draw z (every step), hand control over when z ≤ p (p > 0)."""
        self._mean(ctx)
        p = _rg_probability(ctx.signals, self.scale)
        z = float(rng.random())
        if _hits(z, p):
            return Decision(True, True, _ask(query_expert), RuleInputs(z=z, p=p))
        return Decision(False, False, None, RuleInputs(z=z, p=p))

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        p = _rg_probability_arrays(steps, self.scale)
        controls = _hits_arrays(z, p)
        return controls, controls, {"z": z, "p": p}


@dataclass(frozen=True, slots=True)
class SafeDAgger(Rule):
    """SafeDAgger (Zhang & Cho): a safety classifier's P(unsafe) > threshold hands control over.

    The classifier predicts whether the novice would deviate from the expert beyond τ, so the
    expert is queried only when it takes over.
    """

    threshold: float = 0.5
    spec: ClassVar[Algorithm] = ALGORITHMS["safe"]
    needs_novice_p_unsafe: ClassVar[bool] = True

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> SafeDAgger:
        return cls(threshold=cfg.safe_threshold)

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Expert controls (and is queried) when P(unsafe) > threshold; no draws."""
        self._mean(ctx)
        if ctx.novice_p_unsafe is None:
            raise RuleInputError(
                f"rule 'safe' needs the safety classifier's P(unsafe) (novice_p_unsafe is None "
                f"at iteration {ctx.iteration}); train the novice with a safety head"
            )
        p_unsafe = float(ctx.novice_p_unsafe)
        if p_unsafe > self.threshold:
            return Decision(True, True, _ask(query_expert), RuleInputs(safety=p_unsafe))
        return Decision(False, False, None, RuleInputs(safety=p_unsafe))

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        controls = steps.novice_p_unsafe > self.threshold
        return controls, controls, {"safety": steps.novice_p_unsafe}


@dataclass(frozen=True, slots=True)
class HGDAgger(Rule):
    """HG-DAgger (Kelly et al.): the expert gates itself, with hysteresis.

    From novice control the expert takes over when |lateral offset| > offset_m or
    |heading error| > heading_deg; in control it hands back once both are below
    ``release`` × their thresholds (strictly). Queried only while in control.
    """

    offset_m: float = 0.9
    heading_deg: float = 25.0
    release: float = 0.5
    heading_rad: float = field(init=False, repr=False)
    spec: ClassVar[Algorithm] = ALGORITHMS["hg"]

    def __post_init__(self) -> None:
        object.__setattr__(self, "heading_rad", math.radians(self.heading_deg))

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> HGDAgger:
        return cls(offset_m=cfg.hg_offset_m, heading_deg=cfg.hg_heading_deg, release=cfg.hg_release)

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Take over / hand back on the geometry, given who controlled the previous step."""
        self._mean(ctx)
        offset = abs(_finite("lateral_offset", ctx.signals.lateral_offset))
        heading = abs(_finite("heading_error", ctx.signals.heading_error))
        if ctx.expert_in_control:
            recovered = (
                offset < self.release * self.offset_m and heading < self.release * self.heading_rad
            )
            controls = not recovered
        else:
            controls = offset > self.offset_m or heading > self.heading_rad
        if controls:
            return Decision(True, True, _ask(query_expert), NO_INPUTS)
        return Decision(False, False, None, NO_INPUTS)

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        offset = np.abs(_finite_column(steps, "lateral_offset"))
        heading = np.abs(_finite_column(steps, "heading_error"))
        takeover = (offset > self.offset_m) | (heading > self.heading_rad)
        stays = ~(
            (offset < self.release * self.offset_m) & (heading < self.release * self.heading_rad)
        )
        state = False
        out = []
        for take, keep, start in zip(
            takeover.tolist(), stays.tolist(), starts.tolist(), strict=True
        ):
            state = keep if (state and not start) else take
            out.append(state)
        controls = np.array(out, dtype=bool)
        return controls, controls, {}


@dataclass(frozen=True, slots=True)
class RGDoubtDAgger(Rule):
    """RG-DAgger with doubt (the thesis's future work, chapter 6).

    p = max(signalLane, signalOrient) is scaled by the novice's unfamiliarity with the state,
    ``f = max(floor, min(1, var / doubt_scale))``, and the expert drives when z ≤ p·f
    (p with RG-DAgger's ``scale``: min(1, scale · max(signals))). A state
    the novice has learned (low variance) stops handing control over. A missing variance is an
    error, not a silent fall-back to plain RG: use ``rg`` for a single network.
    """

    doubt_scale: float = 0.02
    floor: float = 0.0
    scale: float = 1.0
    spec: ClassVar[Algorithm] = ALGORITHMS["rg_doubt"]
    needs_novice_variance: ClassVar[bool] = True
    draws_per_step: ClassVar[int] = 1

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> RGDoubtDAgger:
        return cls(doubt_scale=cfg.doubt_scale, floor=cfg.doubt_floor, scale=cfg.rg_scale)

    def familiarity_factor(self, var: float) -> float:
        """f = max(floor, min(1, var / doubt_scale))."""
        return max(self.floor, min(1.0, var / self.doubt_scale))

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Draw z (every step), hand control over when z ≤ p·f (p·f > 0)."""
        self._mean(ctx)
        var = self._var(ctx)
        p = _rg_probability(ctx.signals, self.scale) * self.familiarity_factor(var)
        z = float(rng.random())
        inputs = RuleInputs(z=z, doubt=var, p=p)
        if _hits(z, p):
            return Decision(True, True, _ask(query_expert), inputs)
        return Decision(False, False, None, inputs)

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        var = steps.novice_var
        factor = np.maximum(self.floor, np.minimum(1.0, var / self.doubt_scale))
        p = _rg_probability_arrays(steps, self.scale) * factor
        controls = _hits_arrays(z, p)
        return controls, controls, {"z": z, "doubt": var, "p": p}


@dataclass(frozen=True, slots=True)
class NoviceOnly(Rule):
    """Test drives: the novice always drives; the expert is queried every step for labels only."""

    spec: ClassVar[Algorithm] = TEST_DRIVE

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Novice in control, expert queried; no draws."""
        self._mean(ctx)
        return Decision(False, True, _ask(query_expert), NO_INPUTS)

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        n = len(steps)
        return np.zeros(n, dtype=bool), np.ones(n, dtype=bool), {}


RULES: dict[str, type[Rule]] = {
    cls.name: cls
    for cls in (
        BehaviorCloning,
        VanillaDAgger,
        EnsembleDAgger,
        RGDAgger,
        SafeDAgger,
        HGDAgger,
        RGDoubtDAgger,
    )
}
"""Rule name (the config's / ``--algo`` value) -> class."""


def make_rule(name: str, cfg: RulesConfig | None = None) -> Rule:
    """The rule called ``name`` with its hyperparameters from ``cfg`` (defaults: Table 3.1).

    A budget variant's name (``ensemble@10``) gives its algorithm's rule: the variant's
    thresholds come from its config (the calibration's ``[rules]`` fragment), not its name."""
    try:
        cls = RULES[split_variant(name)[0] if isinstance(name, str) else name]
    except (KeyError, TypeError):
        raise ConfigError(
            f"unknown decision rule {name!r}; known rules: {', '.join(RULES)}"
        ) from None
    return cls.from_config(cfg if cfg is not None else RulesConfig())


def check_novice(
    rule: Rule, *, has_novice: bool, has_variance: bool, has_p_unsafe: bool, where: str = "novice"
) -> None:
    """Raise ConfigError, before driving, when the novice lacks an output the rule needs."""
    missing = []
    if rule.needs_novice and not has_novice:
        missing.append("a novice (iterations >= 1 need --novice CHECKPOINT)")
    if rule.needs_novice_variance and not has_variance:
        missing.append("a variance (an ensemble or an MC-dropout novice)")
    if rule.needs_novice_p_unsafe and not has_p_unsafe:
        missing.append("a safety classifier's P(unsafe)")
    if missing:
        raise ConfigError(f"{where}: rule {rule.name!r} needs {' and '.join(missing)}")
