"""The rule interface: what a decision rule reads, what it returns, and the :class:`Rule` base.

Per step a rule reads a :class:`RuleContext` (the step's signals, the novice's outputs, who
controlled the previous step) and returns a :class:`Decision` (who controls, whether the expert
was queried, its steering, the :class:`RuleInputs` it compared). Over logged steps it reads the
same inputs as columns, :class:`StepArrays`, and returns :data:`RuleArrays`. The rules
themselves are in ``rgdagger.collect.rules``; replaying one over logged columns is
``rgdagger.collect.rule_arrays``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, Literal, Protocol, TypeVar

import numpy as np

from rgdagger.algorithms import Algorithm, LabelSteps, NoviceVariant
from rgdagger.config.collect import RulesConfig
from rgdagger.errors import DataError, RgDaggerError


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


V = TypeVar("V")


class _FromWrapped(Generic[V]):
    """A class-level :class:`Rule` attribute that a :class:`WrappedRule` reads from its rule."""

    def __set_name__(self, owner: type, attr: str) -> None:
        self.attr = attr

    def __get__(self, obj: WrappedRule | None, owner: type | None = None) -> V:
        if obj is None:
            raise AttributeError(f"{self.attr}: read from the rule a WrappedRule wraps")
        return getattr(obj.rule, self.attr)


class WrappedRule(Rule):
    """A rule on top of another (the live human's take-over key, the bridge's control tap): it
    is what the wrapped rule is (spec, novice needs, draws) and decides as it does unless the
    subclass says otherwise; ``decide_arrays`` re-scores the wrapped rule."""

    spec = _FromWrapped[Algorithm]()
    name = _FromWrapped[str]()
    title = _FromWrapped[str]()
    variant = _FromWrapped[NoviceVariant]()
    label_steps = _FromWrapped[LabelSteps]()
    needs_novice = _FromWrapped[bool]()
    needs_novice_variance = _FromWrapped[bool]()
    needs_novice_p_unsafe = _FromWrapped[bool]()
    draws_per_step = _FromWrapped[int]()

    def __init__(self, rule: Rule) -> None:
        self.rule = rule

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        return self.rule.decide(ctx, query_expert, rng)

    def decide_arrays(
        self, steps: StepArrays, expert: np.ndarray, z: np.ndarray, starts: np.ndarray
    ) -> RuleArrays:
        return self.rule.decide_arrays(steps, expert, z, starts)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.rule!r})"


# ------------------------------------------------------- the same inputs as logged columns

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
            arrays[name] = float_column(columns[name])
        n = len(arrays["lateral_offset"])
        p_name = next((c for c in ("novice_p_unsafe", "rule_safety") if c in columns), None)
        arrays["novice_p_unsafe"] = (
            float_column(columns[p_name]) if p_name is not None else np.full(n, _NAN)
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


def float_column(values: Any) -> np.ndarray:
    """A column (list with None, numpy array, polars Series) as float64, None/null -> NaN."""
    if isinstance(values, np.ndarray):
        return values.astype(np.float64, copy=False)
    try:
        return np.asarray(values, dtype=np.float64)
    except TypeError:  # a list with None
        return np.array([_NAN if v is None else v for v in values], dtype=np.float64)
