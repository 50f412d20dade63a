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

Offline re-scoring (what another rule or other hyperparameters would have decided on the
logged states; no re-simulation): :func:`replay_arrays` over step-record columns
(:class:`StepArrays`), through each rule's vectorised :meth:`Rule.decide_arrays`, which gives
the decisions ``decide`` gives step by step with ``expert_in_control`` threaded from them (the
tests pin the two together with a scalar reference replay, ``tests/rule_replay.py``).
Expert time and control switches are counted by ``rgdagger.datasets.control``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol

import numpy as np

from rgdagger.algorithms import ALGORITHMS, TEST_DRIVE, Algorithm, LabelSteps, NoviceVariant
from rgdagger.config.collect import RulesConfig
from rgdagger.errors import ConfigError, DataError, RgDaggerError


class RuleInputError(RgDaggerError, ValueError):
    """A step's inputs do not fit the rule: NaN, out of range, or a needed novice output missing."""


class SignalsLike(Protocol):
    """What a rule reads of the step's safety signals (``rgdagger.collect.signals.Signals``)."""

    @property
    def boundary_distance(self) -> float: ...
    @property
    def lateral_offset(self) -> float: ...
    @property
    def heading_error(self) -> float: ...
    @property
    def signal_lane(self) -> float: ...
    @property
    def signal_orient(self) -> float: ...


class StepColumnSource(Protocol):
    """Step-record columns by name: a polars frame, or a dict of lists or arrays."""

    def __contains__(self, name: str, /) -> bool: ...
    def __getitem__(self, name: str, /) -> Any: ...


class UniformSource(Protocol):
    """Source of z ~ U(0, 1): a ``numpy.random.Generator``, or logged draws handed back."""

    def random(self) -> float: ...


def _check_optional(name: str, value: float | None, low: float, high: float) -> None:
    if value is not None and not (math.isfinite(value) and low <= value <= high):
        raise RuleInputError(
            f"{name} must be finite and in [{low}, {high}] (or None), got {value!r}"
        )


@dataclass(frozen=True, slots=True)
class RuleContext:
    """Everything a rule may look at for one control step (no images, no I/O)."""

    iteration: int
    """DAgger iteration i (0: the base drive)."""
    signals: SignalsLike
    """The step's safety signals and the geometry they come from (heading error in rad)."""
    novice_mean: float | None = None
    """The novice's steering (ensemble mean); None when there is no novice (iteration 0)."""
    novice_var: float | None = None
    """Variance of the novice's steering (ensembles, MC dropout); None when it has none."""
    novice_p_unsafe: float | None = None
    """SafeDAgger: the safety classifier's probability that the novice deviates beyond τ."""
    expert_in_control: bool = False
    """Who controlled at the previous step (False at a track's first step); HG's hysteresis."""

    def __post_init__(self) -> None:
        if isinstance(self.iteration, bool) or not isinstance(self.iteration, (int, np.integer)):
            raise RuleInputError(f"iteration must be an integer, got {self.iteration!r}")
        if self.iteration < 0:
            raise RuleInputError(f"iteration must be >= 0, got {self.iteration}")
        _check_optional("novice_mean", self.novice_mean, -math.inf, math.inf)
        _check_optional("novice_var", self.novice_var, 0.0, math.inf)
        _check_optional("novice_p_unsafe", self.novice_p_unsafe, 0.0, 1.0)


@dataclass(frozen=True, slots=True)
class RuleInputs:
    """The numbers a rule compared (logged as the step record's ``rule_*`` fields)."""

    z: float | None = None
    """The uniform draw (vanilla, rg, rg_doubt)."""
    beta: float | None = None
    """Vanilla: β_i = λ^i β0."""
    discrepancy: float | None = None
    """Ensemble: ‖mean − a_exp‖²."""
    doubt: float | None = None
    """Ensemble, rg_doubt: the novice's variance."""
    p: float | None = None
    """rg: max(signalLane, signalOrient); rg_doubt: that times the familiarity factor."""
    safety: float | None = None
    """Safe: the classifier's P(unsafe)."""

    def as_record(self) -> dict[str, float | None]:
        """The step record's field names: rule_z, rule_beta, ..., rule_safety."""
        return {
            "rule_z": self.z,
            "rule_beta": self.beta,
            "rule_discrepancy": self.discrepancy,
            "rule_doubt": self.doubt,
            "rule_p": self.p,
            "rule_safety": self.safety,
        }


NO_INPUTS = RuleInputs()


@dataclass(frozen=True, slots=True)
class Decision:
    """Who drives this step and what the rule knew."""

    expert_controls: bool
    """The expert's action is applied (t_full)."""
    expert_queried: bool
    """The expert was asked for its action (t_limited); always true when it controls."""
    expert_steer: float | None
    """The expert's steering when queried, else None (never 0 as a stand-in)."""
    inputs: RuleInputs = NO_INPUTS
    """The numbers the rule compared."""

    def __post_init__(self) -> None:
        if self.expert_queried != (self.expert_steer is not None):
            raise ValueError("expert_steer must be given exactly when the expert was queried")
        if self.expert_controls and not self.expert_queried:
            raise ValueError("the expert cannot control without being queried")

    @property
    def t_full(self) -> bool:
        """This step counts towards the expert's full-control time."""
        return self.expert_controls

    @property
    def t_limited(self) -> bool:
        """This step counts towards the expert's limited-control (queried) time."""
        return self.expert_queried

    @property
    def controller(self) -> Literal["expert", "novice"]:
        """The step record's ``controller`` value."""
        return "expert" if self.expert_controls else "novice"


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


RuleArrays = tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]
"""What :meth:`Rule.decide_arrays` returns: (expert controls, expert queried, inputs by
:class:`RuleInputs` field name), one entry per step."""


class Rule(ABC):
    """Base of the decision rules: what the rule is (its ``spec``), what the collection loop
    validates the novice against, and the two ways of deciding (per step, vectorised).

    A concrete rule sets ``spec``, its entry in :data:`rgdagger.algorithms.ALGORITHMS` (or
    :data:`~rgdagger.algorithms.TEST_DRIVE`); ``name``, ``title``, ``variant`` and
    ``label_steps`` are read from it when the class is made.
    """

    __slots__ = ()
    spec: ClassVar[Algorithm]
    """The algorithm this rule decides for: name, display title, novice variant, labels."""
    name: ClassVar[str]
    """The config's and ``--algo``'s value (``spec.name``)."""
    title: ClassVar[str]
    """Display name in tables and plots (``spec.title``)."""
    variant: ClassVar[NoviceVariant]
    """The novice it drives with: single, ensemble or safe (``spec.variant``)."""
    label_steps: ClassVar[LabelSteps] = "expert_controlled"
    """Which steps become training labels: all queried ones, or only the expert-controlled
    (``spec.label_steps``; a rule without a spec, e.g. a test's, keeps the expert's)."""
    needs_novice: ClassVar[bool] = True
    """The novice drives at some steps, so every step needs its mean."""
    needs_novice_variance: ClassVar[bool] = False
    """Needs ``novice_var`` (an ensemble or MC-dropout novice)."""
    needs_novice_p_unsafe: ClassVar[bool] = False
    """Needs ``novice_p_unsafe`` (a novice with a safety classifier)."""
    draws_per_step: ClassVar[int] = 0
    """Uniform draws taken from the rng at every step."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        spec = cls.__dict__.get("spec")
        if isinstance(spec, Algorithm):  # a wrapper (the live human's) reads its rule's instead
            cls.name, cls.title = spec.name, spec.title
            cls.variant, cls.label_steps = spec.variant, spec.label_steps

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> Rule:
        """The rule with its hyperparameters from the ``[rules]`` config section."""
        return cls()

    @abstractmethod
    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Who controls this step; calls ``query_expert`` at most once."""

    @abstractmethod
    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        """:meth:`decide` over logged steps at once, with the same decisions.

        ``expert``: the expert's logged steering per step (NaN where it was not queried),
        ``z``: the step's uniform draw (NaN for rules that draw none), ``starts``: the
        first step of each track (True at step 0). Returns (controls, queried, inputs by
        :class:`RuleInputs` field name). Call it through :func:`replay_arrays`, which checks
        the columns and the labels the rule needs.
        """

    def keeps_label(self, decision: Decision) -> bool:
        """Whether this step's expert label goes into the training data."""
        if self.label_steps == "queried":
            return decision.expert_queried
        return decision.expert_controls

    def _mean(self, ctx: RuleContext) -> float:
        if ctx.novice_mean is None:
            raise RuleInputError(
                f"rule {self.name!r} needs the novice's steering at every step "
                f"(iteration {ctx.iteration}: novice_mean is None)"
            )
        return float(ctx.novice_mean)

    def _var(self, ctx: RuleContext) -> float:
        if ctx.novice_var is None:
            raise RuleInputError(
                f"rule {self.name!r} needs the novice's variance (an ensemble or MC-dropout "
                f"novice); novice_var is None at iteration {ctx.iteration}"
            )
        return float(ctx.novice_var)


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


def _rg_probability(signals: SignalsLike) -> float:
    lane = _probability("signal_lane", signals.signal_lane)
    orient = _probability("signal_orient", signals.signal_orient)
    return lane if lane >= orient else orient


@dataclass(frozen=True, slots=True)
class RGDAgger(Rule):
    """Thesis Algorithm 4: the expert drives when z ≤ signalLane or z ≤ signalOrient.

    "z ≤ a or z ≤ b" is "z ≤ max(a, b)", logged as ``p``. The expert is queried only then.
    """

    spec: ClassVar[Algorithm] = ALGORITHMS["rg"]
    draws_per_step: ClassVar[int] = 1

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Draw z (every step), hand control over when z ≤ p (p > 0)."""
        self._mean(ctx)
        p = _rg_probability(ctx.signals)
        z = float(rng.random())
        if _hits(z, p):
            return Decision(True, True, _ask(query_expert), RuleInputs(z=z, p=p))
        return Decision(False, False, None, RuleInputs(z=z, p=p))

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        p = _rg_probability_arrays(steps)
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
    ``f = max(floor, min(1, var / doubt_scale))``, and the expert drives when z ≤ p·f. A state
    the novice has learned (low variance) stops handing control over. A missing variance is an
    error, not a silent fall-back to plain RG: use ``rg`` for a single network.
    """

    doubt_scale: float = 0.02
    floor: float = 0.0
    spec: ClassVar[Algorithm] = ALGORITHMS["rg_doubt"]
    needs_novice_variance: ClassVar[bool] = True
    draws_per_step: ClassVar[int] = 1

    @classmethod
    def from_config(cls, cfg: RulesConfig) -> RGDoubtDAgger:
        return cls(doubt_scale=cfg.doubt_scale, floor=cfg.doubt_floor)

    def familiarity_factor(self, var: float) -> float:
        """f = max(floor, min(1, var / doubt_scale))."""
        return max(self.floor, min(1.0, var / self.doubt_scale))

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        """Draw z (every step), hand control over when z ≤ p·f (p·f > 0)."""
        self._mean(ctx)
        var = self._var(ctx)
        p = _rg_probability(ctx.signals) * self.familiarity_factor(var)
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
        p = _rg_probability_arrays(steps) * factor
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
    """The rule called ``name`` with its hyperparameters from ``cfg`` (defaults: Table 3.1)."""
    try:
        cls = RULES[name]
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


# ---------------------------------------------------------------- vectorised re-scoring

_NAN = float("nan")


@dataclass(frozen=True)
class StepArrays:
    """Logged steps as float64 columns (NaN = missing), for vectorised re-scoring."""

    iteration: np.ndarray
    lateral_offset: np.ndarray
    heading_error: np.ndarray
    signal_lane: np.ndarray
    signal_orient: np.ndarray
    novice_mean: np.ndarray
    novice_var: np.ndarray
    novice_p_unsafe: np.ndarray

    def __len__(self) -> int:
        return len(self.iteration)

    @classmethod
    def from_columns(cls, columns: StepColumnSource, iteration: int | Sequence[int]) -> StepArrays:
        """From step-record columns (a polars frame or dict of lists; null/None -> NaN).

        novice_p_unsafe is read from ``novice_p_unsafe`` or else ``rule_safety``; absent: NaN.
        """
        names = ("lateral_offset", "heading_error", "signal_lane", "signal_orient",
                 "novice_mean", "novice_var")  # fmt: skip
        arrays: dict[str, np.ndarray] = {}
        for name in names:
            if name not in columns:
                raise DataError(f"replay: the steps lack column {name!r}")
            arrays[name] = _float_column(columns[name])
        n = len(arrays["lateral_offset"])
        p_name = next((c for c in ("novice_p_unsafe", "rule_safety") if c in columns), None)
        arrays["novice_p_unsafe"] = (
            _float_column(columns[p_name]) if p_name is not None else np.full(n, _NAN)
        )
        if isinstance(iteration, int):
            arrays["iteration"] = np.full(n, iteration, dtype=np.int64)
        else:
            arrays["iteration"] = np.asarray(iteration, dtype=np.int64)
        if any(len(a) != n for a in arrays.values()):
            raise DataError("replay: step columns differ in length")
        if n and arrays["iteration"].min() < 0:
            raise RuleInputError("replay: iteration must be >= 0")
        return cls(**arrays)


def _float_column(values: Any) -> np.ndarray:
    """A column (list with None, numpy array, polars Series) as float64, None/null -> NaN."""
    if isinstance(values, np.ndarray):
        return values.astype(np.float64, copy=False)
    try:
        return np.asarray(values, dtype=np.float64)
    except TypeError:  # a list with None
        return np.array([_NAN if v is None else v for v in values], dtype=np.float64)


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


def _hits_arrays(z: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (p > 0.0) & (z <= p)


def _first_bad(bad: np.ndarray) -> int | None:
    idx = np.flatnonzero(bad)
    return int(idx[0]) if idx.size else None


def _probability_column(steps: StepArrays, name: str) -> np.ndarray:
    arr = getattr(steps, name)
    i = _first_bad(~((arr >= 0.0) & (arr <= 1.0)))
    if i is not None:
        raise RuleInputError(f"step {i}: signals.{name} must be in [0, 1], got {arr[i]!r}")
    return arr


def _finite_column(steps: StepArrays, name: str) -> np.ndarray:
    arr = getattr(steps, name)
    i = _first_bad(~np.isfinite(arr))
    if i is not None:
        raise RuleInputError(f"step {i}: signals.{name} must be finite, got {arr[i]!r}")
    return arr


def _rg_probability_arrays(steps: StepArrays) -> np.ndarray:
    lane = _probability_column(steps, "signal_lane")
    orient = _probability_column(steps, "signal_orient")
    return np.maximum(lane, orient)


def _check_novice_columns(rule: Rule, steps: StepArrays) -> None:
    checks = [
        (rule.needs_novice, "novice_mean", np.isfinite(steps.novice_mean)),
        (rule.needs_novice_variance, "novice_var", steps.novice_var >= 0.0),
        (rule.needs_novice_p_unsafe, "novice_p_unsafe",
         (steps.novice_p_unsafe >= 0.0) & (steps.novice_p_unsafe <= 1.0)),
    ]  # fmt: skip
    for needed, name, ok in checks:
        i = _first_bad(~ok) if needed else None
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
    expert = _float_column(expert_steer)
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
            draws = _float_column(z)
            if len(draws) != n:
                raise DataError(f"replay: {n} steps but {len(draws)} logged z values")
            if np.isnan(draws).any():
                raise DataError(
                    f"replay: logged z is missing at step {_first_bad(np.isnan(draws))}"
                )
        elif rng is not None:
            draws = rng.random(n)
        else:
            raise ValueError(f"rule {rule.name!r} draws z: pass rng or z")
    _check_novice_columns(rule, steps)
    controls, queried, inputs = rule.decide_arrays(steps, expert, draws, starts)
    i = _first_bad(queried & np.isnan(expert))
    if i is not None:
        raise DataError(
            f"step {i} has no logged expert label, but rule {rule.name!r} queries the expert there"
        )
    i = _first_bad(queried & ~((expert >= -1.0) & (expert <= 1.0)))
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
