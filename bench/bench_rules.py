"""Decision rules: decisions per second per rule, and offline re-scoring throughput.

The bound is the least a per-step Python rule can cost: a bare loop that draws one z from a
numpy Generator and calls query_expert. A collection step runs at 5 Hz of sim time and is
dominated by rendering and the novice, so the rules only matter for offline re-scoring, where
``replay_arrays`` (numpy columns) replaces the per-step objects of ``replay_rule`` (the
tests' scalar reference replay, ``tests/rule_replay.py``).
"""

from __future__ import annotations

import numpy as np

from bench import median_time
from rgdagger.collect.rule_arrays import replay_arrays
from rgdagger.collect.rule_calibration import calibrate
from rgdagger.collect.rule_types import RuleContext, StepArrays
from rgdagger.collect.rules import RULES, make_rule
from rgdagger.config.collect import RulesConfig

# The scalar per-step replay is test support (the reference the tests pin replay_arrays to);
# it lives in the tests, which `python -m bench` reaches from the repository root.
from tests.rule_replay import LoggedSignals, ReplayedDraws, replay_rule


def _contexts(n: int, seed: int = 0) -> list[RuleContext]:
    g = np.random.default_rng(seed)
    lane = g.choice([0.0, 0.1, 0.5, 1.0], n)
    orient = g.choice([0.0, 0.4, 1.0], n)
    lat = g.uniform(-1.6, 1.6, n)
    head = g.uniform(-1.0, 1.0, n)
    mean = g.uniform(-1, 1, n)
    var = g.uniform(0, 0.05, n)
    pu = g.uniform(0, 1, n)
    return [
        RuleContext(
            3,
            LoggedSignals(1.55 - abs(lat[i]), lat[i], head[i], lane[i], orient[i]),
            float(mean[i]),
            float(var[i]),
            float(pu[i]),
        )
        for i in range(n)
    ]


def main(quick: bool = False) -> list[dict]:
    n = 2_000 if quick else 20_000
    repeats = 3 if quick else 7
    contexts = _contexts(n)

    def query() -> float:
        return 0.25

    def bare() -> None:
        rng = np.random.default_rng(0)
        for _ in contexts:
            rng.random()
            query()

    base = median_time(bare, repeats)
    rows = [
        {
            "bench": "rules",
            "metric": "bare loop (z draw + query)",
            "value": n / base,
            "unit": "steps/s",
            "ratio": 1.0,
            "bound": "itself",
        }
    ]
    for name in RULES:
        rule = make_rule(name)

        def run(rule=rule) -> None:
            rng = np.random.default_rng(0)
            decide = rule.decide
            for c in contexts:
                decide(c, query, rng)

        t = median_time(run, repeats)
        rows.append(
            {
                "bench": "rules",
                "metric": f"decide {name}",
                "value": n / t,
                "unit": "decisions/s",
                "ratio": t / base,
                "bound": "time vs bare loop",
            }
        )

    def build() -> None:
        _contexts(n)

    t_ctx = median_time(build, repeats)
    rows.append(
        {
            "bench": "rules",
            "metric": "build RuleContext + signals",
            "value": n / t_ctx,
            "unit": "contexts/s",
            "ratio": t_ctx / base,
            "bound": "time vs bare loop",
        }
    )
    labels = [0.25] * n
    zs = np.random.default_rng(1).random(n)
    for name in ("vanilla", "hg"):
        rule = make_rule(name)
        t = median_time(
            lambda rule=rule: replay_rule(rule, contexts, labels, ReplayedDraws(zs)), repeats
        )
        rows.append(
            {
                "bench": "rules",
                "metric": f"replay {name} (logged z)",
                "value": n / t,
                "unit": "steps/s",
                "ratio": t / base,
                "bound": "time vs bare loop",
            }
        )
    columns = {
        "lateral_offset": [c.signals.lateral_offset for c in contexts],
        "heading_error": [c.signals.heading_error for c in contexts],
        "signal_lane": [c.signals.signal_lane for c in contexts],
        "signal_orient": [c.signals.signal_orient for c in contexts],
        "novice_mean": [c.novice_mean for c in contexts],
        "novice_var": [c.novice_var for c in contexts],
        "novice_p_unsafe": [c.novice_p_unsafe for c in contexts],
    }
    steps = StepArrays.from_columns({k: np.asarray(v) for k, v in columns.items()}, 3)
    for name in ("vanilla", "ensemble", "hg"):
        rule = make_rule(name)
        t = median_time(lambda rule=rule: replay_arrays(rule, steps, labels, z=zs), repeats)
        rows.append(
            {
                "bench": "rules",
                "metric": f"replay_arrays {name} (logged z)",
                "value": n / t,
                "unit": "steps/s",
                "ratio": t / base,
                "bound": "time vs bare loop",
            }
        )
    # calibration to a budget: the pure search over the same columns, against one replay
    expert = np.asarray(labels, dtype=np.float64)
    for name in ("ensemble", "rg", "rg_doubt", "safe"):
        rule = make_rule(name)
        t_replay = median_time(lambda rule=rule: replay_arrays(rule, steps, labels, z=zs), repeats)
        t = median_time(
            lambda name=name: calibrate(name, steps, expert, 0.1, RulesConfig(), 3), repeats
        )
        rows.append(
            {
                "bench": "rules",
                "metric": f"calibrate {name} to a 10% budget (search)",
                "value": n / t,
                "unit": "steps/s",
                "ratio": t / t_replay,
                "bound": "time vs one replay_arrays pass of the rule",
            }
        )
    print("| metric | value | unit | ratio | bound |\n|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['metric']} | {r['value']:,.0f} | {r['unit']} | {r['ratio']:.2f} | {r['bound']} |"
        )
    return rows


if __name__ == "__main__":
    main()
