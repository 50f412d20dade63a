"""Decision rules: decision tables with edges, draw order, query counts, hysteresis, replay."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from rgdagger import configlib
from rgdagger.algorithms import ALGORITHMS, TEST_DRIVE
from rgdagger.collect.rule_arrays import replay_arrays
from rgdagger.collect.rule_types import (
    Decision,
    Rule,
    RuleContext,
    RuleInputError,
    RuleInputs,
    StepArrays,
    WrappedRule,
)
from rgdagger.collect.rules import (
    RULES,
    BehaviorCloning,
    EnsembleDAgger,
    HGDAgger,
    NoviceOnly,
    RGDAgger,
    RGDoubtDAgger,
    SafeDAgger,
    VanillaDAgger,
    check_novice,
    make_rule,
)
from rgdagger.config.collect import RulesConfig
from rgdagger.errors import ConfigError, DataError, RgDaggerError
from tests.rule_replay import (
    LoggedSignals,
    ReplayedDraws,
    contexts_from_columns,
    replay_rule,
    tally,
)


@dataclass(frozen=True)
class Sig:
    """Stand-in for rgdagger.collect.signals.Signals (same attribute names)."""

    boundary_distance: float = 1.0
    lateral_offset: float = 0.0
    heading_error: float = 0.0
    signal_lane: float = 0.0
    signal_orient: float = 0.0


class FixedDraws:
    """A stub rng: hands out the given z values in order and counts the draws."""

    def __init__(self, *values: float) -> None:
        self.values = list(values)
        self.calls = 0

    def random(self) -> float:
        z = self.values[self.calls]
        self.calls += 1
        return z


class NoDraws:
    """A stub rng for rules that must not draw."""

    def random(self) -> float:
        raise AssertionError("this rule must not draw from the rng")


class CountingExpert:
    """query_expert stand-in returning a fixed steering and counting calls."""

    def __init__(self, steer: float = 0.25) -> None:
        self.steer = steer
        self.calls = 0

    def __call__(self) -> float:
        self.calls += 1
        return self.steer


def ctx(iteration=1, mean=0.0, var=None, p_unsafe=None, in_control=False, **sig) -> RuleContext:
    return RuleContext(iteration, Sig(**sig), mean, var, p_unsafe, in_control)


def above(x: float) -> float:
    return math.nextafter(x, math.inf)


def below(x: float) -> float:
    return math.nextafter(x, -math.inf)


def check(decision: Decision, expert: CountingExpert, controls: bool, queried: bool) -> None:
    assert decision.expert_controls is controls
    assert decision.expert_queried is queried
    assert decision.t_full is controls and decision.t_limited is queried
    assert expert.calls == int(queried)
    assert decision.expert_steer == (expert.steer if queried else None)
    assert decision.controller == ("expert" if controls else "novice")


# ---------------------------------------------------------------- registry and config


def test_registry_names_and_make_rule_from_config():
    assert list(RULES) == ["bc", "vanilla", "ensemble", "rg", "safe", "hg", "rg_doubt"]
    cfg = RulesConfig(
        beta0=0.5,
        lam=0.8,
        tau=0.3,
        chi=0.05,
        hg_offset_m=0.7,
        hg_heading_deg=20.0,
        hg_release=0.4,
        safe_threshold=0.6,
        doubt_scale=0.1,
        doubt_floor=0.2,
    )
    assert make_rule("bc", cfg) == BehaviorCloning()
    assert make_rule("vanilla", cfg) == VanillaDAgger(beta0=0.5, lam=0.8)
    assert make_rule("ensemble", cfg) == EnsembleDAgger(tau=0.3, chi=0.05)
    assert make_rule("rg", cfg) == RGDAgger()
    assert make_rule("safe", cfg) == SafeDAgger(threshold=0.6)
    assert make_rule("hg", cfg) == HGDAgger(offset_m=0.7, heading_deg=20.0, release=0.4)
    assert make_rule("rg_doubt", cfg) == RGDoubtDAgger(doubt_scale=0.1, floor=0.2)
    assert make_rule("vanilla") == VanillaDAgger(beta0=0.75, lam=0.91)  # Table 3.1 defaults
    for name, cls in RULES.items():
        assert cls.name == name and isinstance(make_rule(name), cls)


def test_each_rule_carries_its_algorithm():
    assert list(RULES) == list(ALGORITHMS)
    for name, cls in RULES.items():
        spec = ALGORITHMS[name]
        assert cls.spec is spec and make_rule(name).spec is spec
        assert (cls.name, cls.title, cls.variant, cls.label_steps) == (
            spec.name, spec.title, spec.variant, spec.label_steps,
        )  # fmt: skip
    assert NoviceOnly.spec is TEST_DRIVE and NoviceOnly().label_steps == "queried"
    assert (RULES["ensemble"].variant, RULES["rg_doubt"].variant) == ("ensemble", "ensemble")
    assert (RULES["safe"].variant, RULES["rg"].variant) == ("safe", "single")


def test_a_wrapped_rule_is_its_rule_and_decides_as_it_does():
    inner = make_rule("rg_doubt")
    wrapped = WrappedRule(inner)
    for attr in ("spec", "name", "title", "variant", "label_steps", "needs_novice",
                 "needs_novice_variance", "needs_novice_p_unsafe", "draws_per_step"):  # fmt: skip
        assert getattr(wrapped, attr) == getattr(inner, attr), attr
    columns = random_columns(40, seed=7)
    steps = StepArrays.from_columns(columns, 2)
    labels, zs = [0.1] * 40, np.linspace(0.01, 0.99, 40)
    got = replay_arrays(wrapped, steps, labels, z=zs)
    want = replay_arrays(inner, steps, labels, z=zs)
    np.testing.assert_array_equal(got.expert_controls, want.expert_controls)
    assert got.expert_controls.any() and not got.expert_controls.all()


def test_rule_is_abstract_over_decide_and_decide_arrays():
    with pytest.raises(TypeError, match="abstract"):
        Rule()  # type: ignore[abstract]

    class OnlyScalar(Rule):
        spec = ALGORITHMS["rg"]

        def decide(self, ctx, query_expert, rng):
            return Decision(False, False, None)

    with pytest.raises(TypeError, match="decide_arrays"):
        OnlyScalar()  # type: ignore[abstract]


@pytest.mark.parametrize("name", ["dagger", "RG", "", None])
def test_unknown_rule_names_the_known_ones(name):
    with pytest.raises(ConfigError) as info:
        make_rule(name)
    message = str(info.value)
    assert repr(name) in message
    assert "bc, vanilla, ensemble, rg, safe, hg, rg_doubt" in message


def test_doubt_floor_config_is_validated():
    with pytest.raises(ValueError, match=r"rules\.doubt_floor"):
        RulesConfig(doubt_floor=1.5)
    with pytest.raises(ConfigError, match=r"rules\.doubt_floor"):
        configlib.from_dict(RulesConfig, {"doubt_floor": -0.1}, "rules")


def test_needs_attributes_and_label_policy():
    needs = {
        n: (
            c.needs_novice,
            c.needs_novice_variance,
            c.needs_novice_p_unsafe,
            c.draws_per_step,
            c.label_steps,
        )
        for n, c in RULES.items()
    }
    assert needs == {
        "bc": (False, False, False, 0, "queried"),
        "vanilla": (True, False, False, 1, "queried"),
        "ensemble": (True, True, False, 0, "expert_controlled"),
        "rg": (True, False, False, 1, "expert_controlled"),
        "safe": (True, False, True, 0, "expert_controlled"),
        "hg": (True, False, False, 0, "expert_controlled"),
        "rg_doubt": (True, True, False, 1, "expert_controlled"),
    }


def test_check_novice():
    check_novice(make_rule("bc"), has_novice=False, has_variance=False, has_p_unsafe=False)
    check_novice(make_rule("ensemble"), has_novice=True, has_variance=True, has_p_unsafe=False)
    with pytest.raises(ConfigError, match="'ensemble' needs a variance"):
        check_novice(make_rule("ensemble"), has_novice=True, has_variance=False, has_p_unsafe=False)
    with pytest.raises(ConfigError, match=r"model\.pt: rule 'vanilla' needs a novice"):
        check_novice(
            make_rule("vanilla"),
            has_novice=False,
            has_variance=False,
            has_p_unsafe=False,
            where="model.pt",
        )
    with pytest.raises(ConfigError, match="P\\(unsafe\\)"):
        check_novice(make_rule("safe"), has_novice=True, has_variance=True, has_p_unsafe=False)


# ---------------------------------------------------------------- decision tables


def test_bc_expert_drives_everything_without_draws():
    for c in (ctx(iteration=0, mean=None), ctx(mean=0.3, signal_lane=1.0)):
        expert = CountingExpert(-0.4)
        d = BehaviorCloning().decide(c, expert, NoDraws())
        check(d, expert, controls=True, queried=True)
        assert d.inputs == RuleInputs()
        assert BehaviorCloning().keeps_label(d)


def test_vanilla_beta_schedule_by_hand():
    rule = VanillaDAgger()
    assert rule.beta(0) == 0.75
    assert rule.beta(1) == pytest.approx(0.6825, abs=1e-15)
    assert rule.beta(3) == pytest.approx(0.91 * 0.91 * 0.91 * 0.75, abs=1e-15)
    assert rule.beta(3) == pytest.approx(0.56517825, abs=1e-15)
    assert rule.beta(10) == pytest.approx(0.2920620, abs=1e-7)
    # Σ_{i=1..10} β_i × 300 s ≈ the thesis's Vanilla t_full of 1387 s (Table 4.1).
    assert sum(rule.beta(i) for i in range(1, 11)) * 300 == pytest.approx(1389.1, abs=0.1)


B3 = VanillaDAgger().beta(3)


@pytest.mark.parametrize(
    ("rule", "iteration", "z", "controls"),
    [
        (VanillaDAgger(), 3, 0.0, True),
        (VanillaDAgger(), 3, 0.3, True),
        (VanillaDAgger(), 3, B3, True),  # z = β: expert (≤)
        (VanillaDAgger(), 3, above(B3), False),
        (VanillaDAgger(), 3, 0.9, False),
        (VanillaDAgger(), 0, 0.75, True),
        (VanillaDAgger(), 0, above(0.75), False),
        (VanillaDAgger(beta0=0.0), 0, 0.0, False),  # β = 0: never, even at z = 0
        (VanillaDAgger(beta0=1.0, lam=1.0), 7, below(1.0), True),
        (VanillaDAgger(beta0=1.0, lam=1.0), 7, 1.0, True),  # β = 1: always
    ],
)
def test_vanilla_table(rule, iteration, z, controls):
    expert = CountingExpert()
    draws = FixedDraws(z)
    d = rule.decide(ctx(iteration=iteration, mean=0.1), expert, draws)
    check(d, expert, controls=controls, queried=True)  # queried every step
    assert draws.calls == 1
    assert d.inputs == RuleInputs(z=z, beta=rule.beta(iteration))
    assert rule.keeps_label(d)  # every step is labelled


@pytest.mark.parametrize(
    ("rule", "mean", "steer", "var", "controls", "discrepancy"),
    [
        (EnsembleDAgger(), 0.1, 0.1, 0.0, False, 0.0),
        (EnsembleDAgger(), 0.5, -0.5, 0.0, True, 1.0),  # 1.0 > τ = 0.8
        (EnsembleDAgger(), 0.0, 0.5, 0.02, False, 0.25),  # variance = χ: novice
        (EnsembleDAgger(), 0.0, 0.5, above(0.02), True, 0.25),
        (EnsembleDAgger(), 0.0, 0.5, 0.5, True, 0.25),
        (EnsembleDAgger(tau=0.25), 0.5, 0.0, 0.0, False, 0.25),  # discrepancy = τ: novice
        (EnsembleDAgger(tau=below(0.25)), 0.5, 0.0, 0.0, True, 0.25),
        (EnsembleDAgger(tau=0.25), -0.5, 0.0, 0.02, False, 0.25),  # both at the edge
    ],
)
def test_ensemble_table(rule, mean, steer, var, controls, discrepancy):
    expert = CountingExpert(steer)
    d = rule.decide(ctx(mean=mean, var=var), expert, NoDraws())
    check(d, expert, controls=controls, queried=True)
    assert d.inputs == RuleInputs(discrepancy=discrepancy, doubt=var)
    assert rule.keeps_label(d) is controls  # only expert-controlled steps are labelled


@pytest.mark.parametrize(
    ("lane", "orient", "z", "controls"),
    [
        (0.0, 0.0, 0.0, False),  # both signals 0: never, even at z = 0
        (0.0, 0.0, 0.5, False),
        (1.0, 0.0, below(1.0), True),  # a signal of 1: always
        (1.0, 0.0, 1.0, True),
        (0.0, 1.0, below(1.0), True),
        (0.3, 0.0, 0.3, True),  # z = signal: expert (≤)
        (0.3, 0.0, above(0.3), False),
        (0.0, 0.4, 0.4, True),
        (0.0, 0.4, above(0.4), False),
        (0.3, 0.5, 0.45, True),  # orient alone reaches z
        (0.7, 0.4, 0.6, True),  # lane alone reaches z
        (0.7, 0.4, 0.71, False),
        (0.1, 0.0, 0.0, True),
    ],
)
def test_rg_table(lane, orient, z, controls):
    expert = CountingExpert()
    draws = FixedDraws(z)
    rule = RGDAgger()
    d = rule.decide(ctx(mean=0.2, signal_lane=lane, signal_orient=orient), expert, draws)
    check(d, expert, controls=controls, queried=controls)  # queried only when it hands over
    assert draws.calls == 1
    assert d.inputs == RuleInputs(z=z, p=max(lane, orient))
    assert rule.keeps_label(d) is controls


@pytest.mark.parametrize(
    ("p_unsafe", "controls"),
    [(0.0, False), (0.3, False), (0.5, False), (above(0.5), True), (0.9, True), (1.0, True)],
)
def test_safe_table(p_unsafe, controls):
    expert = CountingExpert()
    rule = SafeDAgger()
    d = rule.decide(ctx(mean=0.0, p_unsafe=p_unsafe), expert, NoDraws())
    check(d, expert, controls=controls, queried=controls)
    assert d.inputs == RuleInputs(safety=p_unsafe)


R = math.radians


@pytest.mark.parametrize(
    ("in_control", "offset", "heading", "controls"),
    [
        (False, 0.0, 0.0, False),
        (False, 0.9, 0.0, False),  # at the threshold: no takeover (>)
        (False, above(0.9), 0.0, True),
        (False, -1.2, 0.0, True),  # |offset|
        (False, 0.0, R(25.0), False),
        (False, 0.0, above(R(25.0)), True),
        (False, 0.0, -R(30.0), True),  # |heading error|
        (False, 0.5, R(20.0), False),
        (True, 0.5, 0.0, True),  # 0.5 > 0.45: stays in control
        (True, 0.45, 0.0, True),  # at the release threshold: stays (<)
        (True, below(0.45), 0.0, False),
        (True, 0.0, R(12.5), True),
        (True, 0.0, below(R(12.5)), False),
        (True, -0.2, -R(5.0), False),
        (True, 0.2, R(13.0), True),  # heading not yet recovered
        (True, 2.0, R(90.0), True),
    ],
)
def test_hg_table(in_control, offset, heading, controls):
    expert = CountingExpert()
    rule = HGDAgger()
    c = ctx(in_control=in_control, lateral_offset=offset, heading_error=heading)
    d = rule.decide(c, expert, NoDraws())
    check(d, expert, controls=controls, queried=controls)  # queried only while in control
    assert d.inputs == RuleInputs()


def test_hg_hysteresis_sequence():
    rule = HGDAgger()  # takeover at 0.9 m / 25°, hand back below 0.45 m and 12.5°
    steps = [  # (lateral offset m, heading error deg) -> expected controller
        ((0.0, 0.0), False),
        ((0.9, 0.0), False),
        ((0.91, 0.0), True),  # takeover
        ((0.6, 0.0), True),  # in the band: stays
        ((0.45, 0.0), True),
        ((0.44, 13.0), True),  # heading still above release
        ((0.44, 12.0), False),  # hand back
        ((0.6, 20.0), False),  # in the band: the novice keeps it
        ((0.0, -26.0), True),  # takeover on heading
        ((-0.3, -5.0), False),
    ]
    in_control = False
    expert = CountingExpert()
    for (offset, deg), want in steps:
        c = ctx(in_control=in_control, lateral_offset=offset, heading_error=R(deg))
        d = rule.decide(c, expert, NoDraws())
        assert d.expert_controls is want, (offset, deg)
        in_control = d.expert_controls
    assert expert.calls == sum(want for _, want in steps) == 5


def test_hg_release_one_hands_back_below_the_thresholds():
    rule = HGDAgger(release=1.0)
    d = rule.decide(ctx(in_control=True, lateral_offset=0.89), CountingExpert(), NoDraws())
    assert not d.expert_controls
    d = rule.decide(ctx(in_control=True, lateral_offset=0.9), CountingExpert(), NoDraws())
    assert d.expert_controls


@pytest.mark.parametrize(
    ("rule", "lane", "orient", "var", "z", "controls", "p"),
    [
        (RGDoubtDAgger(), 1.0, 0.0, 0.02, below(1.0), True, 1.0),  # var = scale: unscaled
        (RGDoubtDAgger(), 1.0, 0.0, 0.5, below(1.0), True, 1.0),  # factor capped at 1
        (RGDoubtDAgger(), 1.0, 0.0, 0.01, 0.5, True, 0.5),  # z = p': expert
        (RGDoubtDAgger(), 1.0, 0.0, 0.01, above(0.5), False, 0.5),
        (RGDoubtDAgger(), 0.0, 0.5, 0.005, 0.125, True, 0.125),
        (RGDoubtDAgger(), 0.0, 0.5, 0.005, 0.126, False, 0.125),
        (RGDoubtDAgger(), 1.0, 1.0, 0.0, 0.0, False, 0.0),  # fully familiar: never
        (RGDoubtDAgger(), 0.0, 0.0, 1.0, 0.0, False, 0.0),  # both signals 0: never
        (RGDoubtDAgger(floor=0.25), 1.0, 0.0, 0.0, 0.25, True, 0.25),  # floor keeps a share
        (RGDoubtDAgger(floor=0.25), 1.0, 0.0, 0.0, above(0.25), False, 0.25),
        (RGDoubtDAgger(doubt_scale=0.1), 0.8, 0.4, 0.05, 0.4, True, 0.4),
    ],
)
def test_rg_doubt_table(rule, lane, orient, var, z, controls, p):
    expert = CountingExpert()
    draws = FixedDraws(z)
    c = ctx(mean=0.0, var=var, signal_lane=lane, signal_orient=orient)
    d = rule.decide(c, expert, draws)
    check(d, expert, controls=controls, queried=controls)
    assert draws.calls == 1
    assert d.inputs.z == z and d.inputs.doubt == var
    assert d.inputs.p == pytest.approx(p, abs=1e-15)


def test_rg_doubt_without_variance_is_an_error():
    with pytest.raises(RuleInputError, match="'rg_doubt' needs the novice's variance"):
        RGDoubtDAgger().decide(ctx(signal_lane=1.0), CountingExpert(), FixedDraws(0.1))


# ---------------------------------------------------------------- draws, queries, seeds


def random_contexts(n: int, seed: int) -> list[RuleContext]:
    g = np.random.default_rng(seed)
    lanes = g.choice([0.0, 0.1, 0.5, 1.0], n)
    orients = g.choice([0.0, 0.4, 0.5, 1.0], n)
    return [
        RuleContext(
            iteration=int(g.integers(0, 11)),
            signals=Sig(
                boundary_distance=float(g.uniform(-0.2, 1.5)),
                lateral_offset=float(g.uniform(-1.6, 1.6)),
                heading_error=float(g.uniform(-1.0, 1.0)),
                signal_lane=float(lanes[i]),
                signal_orient=float(orients[i]),
            ),
            novice_mean=float(g.uniform(-1, 1)),
            novice_var=float(g.uniform(0, 0.05)),
            novice_p_unsafe=float(g.uniform()),
            expert_in_control=bool(g.integers(0, 2)),
        )
        for i in range(n)
    ]


@pytest.mark.parametrize("name", list(RULES))
def test_query_and_draw_counts_per_step(name):
    rule = make_rule(name)
    draws = FixedDraws(*np.random.default_rng(1).random(200))
    calls = 0
    for c in random_contexts(200, seed=2):
        expert = CountingExpert(0.3)
        d = rule.decide(c, expert, draws)
        assert expert.calls == int(d.expert_queried) <= 1
        assert not d.expert_controls or d.expert_queried
        calls += expert.calls
    assert draws.calls == 200 * rule.draws_per_step
    if name in ("bc", "vanilla", "ensemble"):
        assert calls == 200
    else:
        assert 0 < calls < 200


@pytest.mark.parametrize("name", list(RULES))
def test_same_seed_same_decisions_and_one_z_per_step(name):
    rule = make_rule(name)
    contexts = random_contexts(300, seed=3)
    runs = [
        [rule.decide(c, CountingExpert(0.1), np.random.default_rng(42)) for c in contexts]
        for _ in range(2)
    ]
    assert runs[0] == runs[1]
    rng = np.random.default_rng(7)
    zs = [rule.decide(c, CountingExpert(0.1), rng).inputs.z for c in contexts]
    if rule.draws_per_step:
        assert zs == list(np.random.default_rng(7).random(300))  # draw order: one z per step
    else:
        assert zs == [None] * 300


@pytest.mark.parametrize(("iteration", "beta"), [(0, 0.75), (3, 0.56517825), (10, 0.2920620)])
def test_vanilla_expert_share_matches_beta(iteration, beta):
    rule = VanillaDAgger()
    rng = np.random.default_rng(11)
    n = 20000
    share = np.mean(
        [rule.decide(ctx(iteration=iteration), lambda: 0.0, rng).expert_controls for _ in range(n)]
    )
    assert abs(share - beta) < 4 * math.sqrt(beta * (1 - beta) / n)


def test_rg_expert_share_matches_signal():
    rng = np.random.default_rng(12)
    n = 20000
    c = ctx(signal_lane=0.3, signal_orient=0.1)
    share = np.mean([RGDAgger().decide(c, lambda: 0.0, rng).expert_controls for _ in range(n)])
    assert abs(share - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)


# ---------------------------------------------------------------- bad inputs


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"novice_mean": math.nan}, "novice_mean"),
        ({"novice_mean": math.inf}, "novice_mean"),
        ({"novice_var": math.inf}, "novice_var"),
        ({"novice_var": -0.1}, "novice_var"),
        ({"novice_var": math.nan}, "novice_var"),
        ({"novice_p_unsafe": 1.5}, "novice_p_unsafe"),
        ({"iteration": -1}, "iteration must be >= 0"),
        ({"iteration": 1.0}, "iteration must be an integer"),
        ({"iteration": True}, "iteration must be an integer"),
    ],
)
def test_bad_context_values(kwargs, match):
    base = {"iteration": 1, "signals": Sig(), "novice_mean": 0.0}
    with pytest.raises(RuleInputError, match=match) as info:
        RuleContext(**{**base, **kwargs})
    assert isinstance(info.value, RgDaggerError) and isinstance(info.value, ValueError)


@pytest.mark.parametrize(
    ("name", "context", "match"),
    [
        ("ensemble", ctx(mean=0.1, var=None), "'ensemble' needs the novice's variance"),
        ("ensemble", ctx(mean=None, var=0.01), "'ensemble' needs the novice's steering"),
        ("vanilla", ctx(mean=None), "'vanilla' needs the novice's steering"),
        ("rg", ctx(mean=None), "'rg' needs the novice's steering"),
        ("hg", ctx(mean=None), "'hg' needs the novice's steering"),
        ("safe", ctx(mean=0.0, p_unsafe=None), "'safe' needs the safety classifier"),
        ("rg", ctx(signal_lane=math.nan), "signals.signal_lane"),
        ("rg", ctx(signal_orient=1.5), "signals.signal_orient"),
        ("rg_doubt", ctx(var=0.1, signal_lane=-0.1), "signals.signal_lane"),
        ("hg", ctx(lateral_offset=math.nan), "signals.lateral_offset"),
        ("hg", ctx(heading_error=math.inf), "signals.heading_error"),
    ],
)
def test_bad_step_inputs(name, context, match):
    with pytest.raises(RuleInputError, match=match):
        make_rule(name).decide(context, CountingExpert(), FixedDraws(0.5))


@pytest.mark.parametrize("steer", [math.nan, 1.5, -1.01])
def test_bad_expert_steering(steer):
    with pytest.raises(RuleInputError, match="expert's steering"):
        BehaviorCloning().decide(ctx(), CountingExpert(steer), NoDraws())


def test_decision_invariants():
    with pytest.raises(ValueError, match="exactly when"):
        Decision(False, True, None)
    with pytest.raises(ValueError, match="exactly when"):
        Decision(False, False, 0.0)
    with pytest.raises(ValueError, match="cannot control"):
        Decision(True, False, None)


def test_inputs_as_record():
    rec = RuleInputs(z=0.1, beta=0.5).as_record()
    assert rec == {
        "rule_z": 0.1,
        "rule_beta": 0.5,
        "rule_discrepancy": None,
        "rule_doubt": None,
        "rule_p": None,
        "rule_safety": None,
    }


# ---------------------------------------------------------------- offline re-scoring


def simulate_logged_run(rule, contexts, seed):
    """A collection loop in miniature: decisions plus the log's expert labels and z column."""
    rng = np.random.default_rng(seed)
    labels = [float(x) for x in np.random.default_rng(seed + 1).uniform(-1, 1, len(contexts))]
    decisions = []
    for c, label in zip(contexts, labels, strict=True):
        decisions.append(rule.decide(c, lambda label=label: label, rng))
    return decisions, labels


def test_replay_reproduces_a_logged_vanilla_run():
    contexts = random_contexts(120, seed=5)
    rule = VanillaDAgger()
    logged, labels = simulate_logged_run(rule, contexts, seed=9)
    assert replay_rule(rule, contexts, labels, np.random.default_rng(9)) == logged
    zs = [d.inputs.z for d in logged]
    draws = ReplayedDraws(zs)
    assert replay_rule(rule, contexts, labels, draws) == logged
    assert draws.used == 120
    # Another β on the same draws: the expert's share changes in the expected direction.
    lower = replay_rule(VanillaDAgger(beta0=0.3), contexts, labels, ReplayedDraws(zs))
    assert sum(d.expert_controls for d in lower) < sum(d.expert_controls for d in logged)
    assert all(d.expert_controls <= e.expert_controls for d, e in zip(lower, logged, strict=True))


def test_replay_threads_hg_control_and_resets_at_track_starts():
    offsets = [0.0, 1.0, 0.6, 0.6, 0.1, 1.0, 0.6]
    contexts = [ctx(lateral_offset=o, in_control=True) for o in offsets]  # logged flags ignored
    labels = [0.1] * len(offsets)
    got = [d.expert_controls for d in replay_rule(HGDAgger(), contexts, labels, NoDraws())]
    assert got == [False, True, True, True, False, True, True]
    starts = [True, False, False, True, False, False, False]
    got = [
        d.expert_controls
        for d in replay_rule(HGDAgger(), contexts, labels, NoDraws(), track_starts=starts)
    ]
    assert got == [False, True, True, False, False, True, True]


def test_replay_needs_labels_only_where_the_rule_queries():
    contexts = [ctx(signal_lane=0.0), ctx(signal_lane=1.0), ctx(signal_lane=0.0)]
    d = replay_rule(RGDAgger(), contexts, [None, 0.5, None], FixedDraws(0.2, 0.2, 0.2))
    assert [x.expert_steer for x in d] == [None, 0.5, None]
    with pytest.raises(DataError, match="step 1 has no logged expert label"):
        replay_rule(RGDAgger(), contexts, [0.1, None, 0.1], FixedDraws(0.2, 0.2, 0.2))
    with pytest.raises(DataError, match="3 steps but 2 expert actions"):
        replay_rule(RGDAgger(), contexts, [0.1, 0.1], FixedDraws(0.2, 0.2, 0.2))
    with pytest.raises(DataError, match="ran out of logged z values after 1 draws"):
        replay_rule(RGDAgger(), contexts, [0.1] * 3, ReplayedDraws([0.5]))


def test_contexts_from_columns():
    columns = {
        "boundary_distance": [1.0, 0.2],
        "lateral_offset": [0.55, -1.35],
        "heading_error": [0.0, 0.5],
        "signal_lane": [0.0, 1.0],
        "signal_orient": [0.0, 0.4],
        "novice_mean": [0.1, -0.2],
        "novice_var": [None, None],
        "rule_safety": [0.2, 0.9],
    }
    got = contexts_from_columns(columns, iteration=4)
    assert got[1] == RuleContext(4, LoggedSignals(0.2, -1.35, 0.5, 1.0, 0.4), -0.2, None, 0.9)
    decisions = replay_rule(SafeDAgger(), got, [0.0, 0.3], NoDraws())
    assert [d.expert_controls for d in decisions] == [False, True]
    assert [c.iteration for c in contexts_from_columns(columns, [1, 2])] == [1, 2]
    with pytest.raises(DataError, match="lack column 'signal_lane'"):
        contexts_from_columns({k: v for k, v in columns.items() if k != "signal_lane"}, 1)
    with pytest.raises(DataError, match="differ in length"):
        contexts_from_columns(columns, [1, 2, 3])


def test_tally_counts_time_labels_and_switches():
    e = Decision(True, True, 0.1)
    q = Decision(False, True, 0.1)
    n = Decision(False, False, None)
    decisions = [e, n, e, e, q, n, e, n]
    starts = [True, False, False, False, False, False, True, False]
    t = tally(EnsembleDAgger(), decisions, dt=0.2, track_starts=starts)
    assert (t.steps, t.expert_steps, t.queried_steps, t.label_steps) == (8, 4, 5, 4)
    assert (t.takeovers, t.handbacks) == (1, 3)  # the expert at step 6 starts a track
    assert t.t_full == pytest.approx(0.8) and t.t_limited == pytest.approx(1.0)
    assert tally(VanillaDAgger(), decisions, dt=0.2).label_steps == 5


def test_real_signals_type_fits():
    signals = pytest.importorskip("rgdagger.collect.signals")
    s = signals.Signals(
        boundary_distance=0.5,
        lateral_offset=1.05,
        heading_error=0.1,
        signal_lane=1.0,
        signal_orient=0.0,
    )
    d = RGDAgger().decide(RuleContext(1, s, 0.0), CountingExpert(), FixedDraws(0.9))
    assert d.expert_controls


# ---------------------------------------------------------------- vectorised re-scoring


def random_columns(n: int, seed: int) -> dict[str, list]:
    g = np.random.default_rng(seed)
    lat = g.uniform(-1.6, 1.6, n)
    return {
        "boundary_distance": list(1.55 - np.abs(lat)),
        "lateral_offset": list(lat),
        "heading_error": list(g.uniform(-0.8, 0.8, n)),
        "signal_lane": list(g.choice([0.0, 0.1, 0.5, 1.0], n)),
        "signal_orient": list(g.choice([0.0, 0.4, 0.5, 1.0], n)),
        "novice_mean": list(g.uniform(-1, 1, n)),
        "novice_var": list(g.uniform(0, 0.05, n)),
        "novice_p_unsafe": list(g.uniform(0, 1, n)),
    }


SCALED = RulesConfig(rg_scale=2.5)


@pytest.mark.parametrize(("name", "cfg"), [(n, None) for n in RULES] + [("rg", SCALED),
                                           ("rg_doubt", SCALED)])  # fmt: skip
def test_replay_arrays_matches_replay_rule(name, cfg):
    n = 400
    rule = make_rule(name, cfg)
    columns = random_columns(n, seed=21)
    iterations = list(np.random.default_rng(22).integers(0, 11, n))
    labels = list(np.random.default_rng(23).uniform(-1, 1, n))
    starts = list(np.random.default_rng(24).random(n) < 0.05)
    contexts = contexts_from_columns(columns, iterations)
    steps = StepArrays.from_columns(columns, iterations)
    want = replay_rule(rule, contexts, labels, np.random.default_rng(5), track_starts=starts)
    got = replay_arrays(rule, steps, labels, np.random.default_rng(5), track_starts=starts)
    assert got.decisions() == want
    assert list(got.labels_kept) == [rule.keeps_label(d) for d in want]
    zs = [d.inputs.z for d in want]
    if rule.draws_per_step:
        again = replay_arrays(rule, steps, labels, z=zs, track_starts=starts)
        assert again.decisions() == want


def test_replay_arrays_from_a_polars_frame_with_nulls():
    pl = pytest.importorskip("polars")
    columns = random_columns(6, seed=31)
    columns["novice_var"] = [None] * 6
    frame = pl.DataFrame({**columns, "expert_steer": [0.1, None, 0.2, None, None, 0.3]})
    frame = frame.with_columns(
        signal_lane=pl.Series([0.0, 0.0, 1.0, 0.0, 0.0, 1.0]), signal_orient=pl.Series([0.0] * 6)
    )
    steps = StepArrays.from_columns(frame, iteration=2)
    assert np.isnan(steps.novice_var).all()
    got = replay_arrays(RGDAgger(), steps, frame["expert_steer"], z=[0.5] * 6)
    assert got.expert_controls.tolist() == [False, False, True, False, False, True]
    assert np.array_equal(
        got.expert_steer, [np.nan, np.nan, 0.2, np.nan, np.nan, 0.3], equal_nan=True
    )
    with pytest.raises(RuleInputError, match="step 0: rule 'rg_doubt' needs novice_var"):
        replay_arrays(RGDoubtDAgger(), steps, frame["expert_steer"], z=[0.5] * 6)
    with pytest.raises(DataError, match="step 1 has no logged expert label"):
        replay_arrays(make_rule("vanilla"), steps, frame["expert_steer"], z=[0.5] * 6)


def test_replay_arrays_bad_inputs():
    columns = random_columns(5, seed=41)
    steps = StepArrays.from_columns(columns, 1)
    labels = [0.0] * 5
    with pytest.raises(ValueError, match="pass rng or z"):
        replay_arrays(RGDAgger(), steps, labels)
    with pytest.raises(DataError, match="5 steps but 4 logged z"):
        replay_arrays(RGDAgger(), steps, labels, z=[0.1] * 4)
    with pytest.raises(DataError, match="logged z is missing at step 2"):
        replay_arrays(RGDAgger(), steps, labels, z=[0.1, 0.1, None, 0.1, 0.1])
    with pytest.raises(DataError, match="5 steps but 3 expert"):
        replay_arrays(BehaviorCloning(), steps, [0.0] * 3)
    with pytest.raises(RuleInputError, match=r"step 3: the expert's steering"):
        replay_arrays(BehaviorCloning(), steps, [0.0, 0.0, 0.0, 2.0, 0.0])
    bad = {**columns, "signal_orient": [0.0, 0.0, 0.0, 0.0, 1.2]}
    with pytest.raises(RuleInputError, match=r"step 4: signals.signal_orient"):
        replay_arrays(RGDAgger(), StepArrays.from_columns(bad, 1), labels, z=[0.1] * 5)
    bad = {**columns, "novice_mean": [0.0, math.nan, 0.0, 0.0, 0.0]}
    with pytest.raises(RuleInputError, match="step 1: rule 'hg' needs novice_mean"):
        replay_arrays(HGDAgger(), StepArrays.from_columns(bad, 1), labels)
    bad = {**columns, "heading_error": [0.0, 0.0, math.inf, 0.0, 0.0]}
    with pytest.raises(RuleInputError, match=r"step 2: signals\.heading_error"):
        replay_arrays(HGDAgger(), StepArrays.from_columns(bad, 1), labels)
    with pytest.raises(DataError, match="lack column 'novice_var'"):
        StepArrays.from_columns({k: v for k, v in columns.items() if k != "novice_var"}, 1)
    with pytest.raises(RuleInputError, match="iteration must be >= 0"):
        StepArrays.from_columns(columns, [0, 1, -1, 2, 3])


EDGE_ROWS = [  # lane, orient, lateral, heading, mean, var, p_unsafe, z, expert label
    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0),
    (1.0, 0.0, 0.9, R(25.0), 0.5, 0.02, above(0.5), below(1.0), -0.5),
    (0.3, 0.0, above(0.9), 0.0, 0.0, above(0.02), 0.2, 0.3, 0.5),
    (0.3, 0.4, 0.45, 0.0, 0.5, 0.01, 1.0, 0.4, 0.0),
    (0.3, 0.4, below(0.45), R(12.5), 0.5, 0.005, 0.0, above(0.4), 0.0),
    (0.0, 1.0, 0.2, below(R(12.5)), -0.5, 0.0, 0.5, 1.0, 0.5),
    (0.7, 0.0, 0.95, 0.0, 0.1, 0.01, 0.9, 0.25, 0.1),
    (1.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.1, above(0.25), 0.1),
    (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.1, B3, 0.1),
    (0.1, 0.0, 0.0, 0.0, 0.1, 0.0, 0.1, above(B3), 0.1),
]
EDGE_RULES = [make_rule(name) for name in RULES] + [
    RGDoubtDAgger(floor=0.25),
    VanillaDAgger(beta0=0.0),
    EnsembleDAgger(tau=0.25),
    HGDAgger(release=1.0),
    RGDAgger(scale=2.5),
    RGDAgger(scale=0.5),
    RGDoubtDAgger(scale=3.0, floor=0.25),
]


@pytest.mark.parametrize("rule", EDGE_RULES, ids=repr)
def test_replay_arrays_matches_replay_rule_on_the_edges(rule):
    cols = list(zip(*EDGE_ROWS, strict=True))
    names = ("signal_lane", "signal_orient", "lateral_offset", "heading_error", "novice_mean",
             "novice_var", "novice_p_unsafe")  # fmt: skip
    columns = {name: list(c) for name, c in zip(names, cols, strict=False)}
    columns["boundary_distance"] = [1.0] * len(EDGE_ROWS)
    zs, labels = list(cols[7]), list(cols[8])
    want = replay_rule(rule, contexts_from_columns(columns, 3), labels, FixedDraws(*zs))
    got = replay_arrays(rule, StepArrays.from_columns(columns, 3), labels, z=zs)
    assert got.decisions() == want
    experts = sum(d.expert_controls for d in want)
    if rule == BehaviorCloning():
        assert experts == len(EDGE_ROWS)
    elif rule == VanillaDAgger(beta0=0.0):
        assert experts == 0
    else:
        assert 0 < experts < len(EDGE_ROWS)  # the rows straddle this rule's edges


@pytest.mark.parametrize(
    ("scale", "lane", "orient", "p"),
    [(1.0, 0.3, 0.1, 0.3), (2.0, 0.3, 0.1, 0.6), (2.0, 0.6, 0.1, 1.0), (0.5, 0.1, 0.4, 0.2),
     (4.0, 0.0, 0.0, 0.0)],
)  # fmt: skip
def test_rg_scale_by_hand(scale, lane, orient, p):
    """p = min(1, scale · max(lane, orient)): logged as rule_p, compared with z; a variant's
    name gives its algorithm's rule with the config's scale."""
    rule = make_rule("rg@10", RulesConfig(rg_scale=scale))
    assert rule == RGDAgger(scale=scale)
    d = rule.decide(
        ctx(signal_lane=lane, signal_orient=orient), CountingExpert(0.1), FixedDraws(0.5)
    )
    assert d.inputs.p == pytest.approx(p)
    assert d.expert_controls == (p >= 0.5)
    doubt = make_rule("rg_doubt", RulesConfig(rg_scale=scale, doubt_scale=0.02))
    half = doubt.decide(ctx(var=0.01, signal_lane=lane, signal_orient=orient),
                        CountingExpert(0.1), FixedDraws(0.5))  # fmt: skip
    assert half.inputs.p == pytest.approx(p * 0.5)
    with pytest.raises(ConfigError, match="rg_scale must be positive"):
        configlib.from_dict(RulesConfig, {"rg_scale": 0.0})
