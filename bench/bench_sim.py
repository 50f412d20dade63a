"""Simulator speed on one thread: steps per second (physics + geometry + signals, no
rendering), geometry queries per second (hinted, grid, vectorised) and track generation.

    .venv/bin/python -m bench.bench_sim [--quick]

The per-step budget is 0.5 ms (2000 steps/s with rendering at 66x200 on one core); the
step's ratio is its cost against that budget.
"""

from __future__ import annotations

import sys

import numpy as np

from bench import markdown, median_time, row
from rgdagger.collect.experts import make_expert
from rgdagger.collect.geometry import TrackGeometry
from rgdagger.collect.signals import compute_signals
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import make_track
from rgdagger.config.collect import ExpertConfig, SignalsConfig, SimConfig, TracksConfig

STEP_BUDGET_S = 0.5e-3


def main(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 7
    sim_cfg, tracks, signals = SimConfig(), TracksConfig(), SignalsConfig()
    rows: list[dict] = []

    def add(metric: str, value: float, unit: str, ratio: float, bound: str) -> None:
        rows.append(row("sim", metric, value, unit, ratio, bound))

    gen_s = median_time(lambda: make_track("base", 0, 1200, sim_cfg, tracks, 0), repeats)
    add("generate base track (1200 s, 6.7 km)", gen_s * 1e3, "ms", gen_s / 1.0, "1 s")

    track = make_track("test", 0, 900, sim_cfg, tracks, 0)
    n_steps = 1000 if quick else 4000
    # the AI expert's actions, recorded once, so the step is timed alone
    expert = make_expert(ExpertConfig(), sim_cfg)
    sim = Simulator(track, sim_cfg, signals)
    sim.reset()
    expert.reset(track, np.random.default_rng(0))
    actions = []
    for _ in range(n_steps):
        a = expert.act(sim.expert_view(), True)
        actions.append(a)
        sim.step(a)

    def steps() -> None:
        sim.reset()
        for a in actions:
            sim.step(a)

    step_s = median_time(steps, repeats) / n_steps
    add(
        "sim step (physics + geometry + signals)",
        1.0 / step_s,
        "steps/s",
        step_s / STEP_BUDGET_S,
        "0.5 ms per-step budget",
    )

    def expert_steps() -> None:
        sim.reset()
        expert.reset(track, np.random.default_rng(0))
        for _ in range(n_steps):
            sim.step(expert.act(sim.expert_view(), True))

    both_s = median_time(expert_steps, repeats) / n_steps
    add(
        "sim step + AI expert act",
        1.0 / both_s,
        "steps/s",
        both_s / STEP_BUDGET_S,
        "0.5 ms per-step budget",
    )

    human = make_expert(ExpertConfig(kind="human"), sim_cfg)

    def human_steps() -> None:
        sim.reset()
        human.reset(track, np.random.default_rng(0))
        for _ in range(n_steps):
            sim.step(human.act(sim.expert_view(), True))

    human_s = median_time(human_steps, repeats) / n_steps
    add(
        "sim step + simulated human act",
        1.0 / human_s,
        "steps/s",
        human_s / STEP_BUDGET_S,
        "0.5 ms per-step budget",
    )

    geom = TrackGeometry(track)
    rng = np.random.default_rng(1)
    m = 2000 if quick else 10000
    idx = np.sort(rng.integers(0, len(track.points) - 1, m))
    q = track.points[idx] + rng.normal(0.0, 1.0, (m, 2))
    qs = q.tolist()
    hints = idx.tolist()

    def hinted() -> None:
        for (x, y), h in zip(qs, hints, strict=True):
            geom.project(x, y, h, 0.0)

    def grid() -> None:
        for x, y in qs[: m // 10]:
            geom.project(x, y, None, 0.0)

    hinted_s = median_time(hinted, repeats) / m
    grid_s = median_time(grid, repeats) / (m // 10)
    many_s = median_time(lambda: geom.project_many(q, np.zeros(m)), repeats) / m
    add(
        "project, hinted walk (single)",
        1.0 / hinted_s,
        "queries/s",
        hinted_s / step_s,
        "share of a sim step",
    )
    add(
        "project, no hint: grid (single)",
        1.0 / grid_s,
        "queries/s",
        grid_s / hinted_s,
        "x hinted query cost",
    )
    add(
        f"project_many ({m} points)",
        1.0 / many_s,
        "queries/s",
        hinted_s / many_s,
        "x faster than hinted single",
    )

    proj = geom.project(*qs[0], hints[0], 0.1)
    sig_s = (
        median_time(
            lambda: [compute_signals(proj, track.width, signals) for _ in range(m)], repeats
        )
        / m
    )
    add("compute_signals", 1.0 / sig_s, "calls/s", sig_s / step_s, "share of a sim step")
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:])
