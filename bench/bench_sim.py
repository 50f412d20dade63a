"""Simulator speed on one thread: steps per second (physics + geometry + signals, no
rendering), step + render per theme at the default 66x200 camera, geometry queries per
second (hinted, grid, vectorised) and track generation.

    .venv/bin/python -m bench.bench_sim [--quick]

The per-step budget is 0.5 ms (2000 steps/s with rendering at 66x200 on one core); the
step's ratio is its cost against that budget. The step + render rows give their ratio as
steps/s over the 2,000 steps/s goal (>= 1 meets it), on one thread: OpenCV pinned with
``cv2.setNumThreads(1)`` for the row (numpy here runs no threaded kernels; run the bench
with ``OMP_NUM_THREADS=1 MKL_NUM_THREADS=1`` as the README says).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np

from bench import markdown, median_time, row
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import Expert, make_expert
from rgdagger.collect.geometry import TrackGeometry
from rgdagger.collect.signals import compute_signals
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import make_track
from rgdagger.config.collect import (
    CameraConfig,
    ExpertConfig,
    SignalsConfig,
    SimConfig,
    TracksConfig,
)
from rgdagger.datasets.track import Track

STEP_BUDGET_S = 0.5e-3
STEP_BUDGET = "0.5 ms per-step budget"
STEP_RENDER_GOAL = 2000.0
"""Steps per second that step + render must reach on one thread for every theme (#18)."""
THEMES = ("fields", "city", "desert")


def main(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 7
    sim_cfg, tracks, signals = SimConfig(), TracksConfig(), SignalsConfig()
    gen_s = median_time(lambda: make_track("base", 0, 1200, sim_cfg, tracks, 0), repeats)
    rows = [row("sim", "generate base track (1200 s, 6.7 km)", gen_s * 1e3, "ms", gen_s, "1 s")]
    track = make_track("test", 0, 900, sim_cfg, tracks, 0)
    sim = Simulator(track, sim_cfg, signals)
    n_steps = 1000 if quick else 4000
    step_rows, step_s = _step_rows(sim, track, sim_cfg, n_steps, repeats)
    rows += step_rows
    rows += step_render_rows(sim_cfg, signals, 500 if quick else 2000, repeats)
    rows += _query_rows(track, signals, step_s, 2000 if quick else 10000, repeats)
    print(markdown(rows))
    return rows


def expert_actions(sim: Simulator, track: Track, sim_cfg: SimConfig, n_steps: int) -> list:
    """The AI expert's actions over ``n_steps`` of ``track``, recorded once to be replayed
    (so a timing measures the step, not the expert's choice)."""
    expert = make_expert(ExpertConfig(), sim_cfg)
    sim.reset()
    expert.reset(track, np.random.default_rng(0))
    actions = []
    for _ in range(n_steps):
        a = expert.act(sim.expert_view(), True)
        actions.append(a)
        sim.step(a)
    return actions


def _step_row(metric: str, step_s: float) -> dict:
    return row("sim", metric, 1.0 / step_s, "steps/s", step_s / STEP_BUDGET_S, STEP_BUDGET)


def _step_rows(
    sim: Simulator, track: Track, sim_cfg: SimConfig, n_steps: int, repeats: int
) -> tuple[list[dict], float]:
    """A step alone (the AI expert's actions, recorded once, replayed), then a step with the
    AI expert and with the simulated human choosing each action; and the lone step's time."""
    actions = expert_actions(sim, track, sim_cfg, n_steps)

    def steps() -> None:
        sim.reset()
        for a in actions:
            sim.step(a)

    def driven_step_s(driver: Expert) -> float:
        def driven_steps() -> None:
            sim.reset()
            driver.reset(track, np.random.default_rng(0))
            for _ in range(n_steps):
                sim.step(driver.act(sim.expert_view(), True))

        return median_time(driven_steps, repeats) / n_steps

    step_s = median_time(steps, repeats) / n_steps
    rows = [
        _step_row("sim step (physics + geometry + signals)", step_s),
        _step_row("sim step + AI expert act", driven_step_s(make_expert(ExpertConfig(), sim_cfg))),
    ]
    human = make_expert(ExpertConfig(kind="human"), sim_cfg)
    rows.append(_step_row("sim step + simulated human act", driven_step_s(human)))
    return rows, step_s


def step_render_rows(
    sim_cfg: SimConfig, signals: SignalsConfig, n_steps: int, repeats: int
) -> list[dict]:
    """Step + render, one row per theme (see :func:`step_render_rate`), OpenCV on one
    thread."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        rows = []
        for theme in THEMES:
            rate = step_render_rate(theme, sim_cfg, signals, n_steps, repeats)
            rows.append(
                row("sim", f"step + render 66x200, {theme} (1 thread)", rate, "steps/s",
                    rate / STEP_RENDER_GOAL, "x the 2,000 steps/s goal (>= 1 meets it)")
            )  # fmt: skip
        return rows
    finally:
        cv2.setNumThreads(threads)


def step_render_rate(
    theme: str, sim_cfg: SimConfig, signals: SignalsConfig, n_steps: int, repeats: int
) -> float:
    """Steps per second of a step followed by a 66x200 render at the new pose (the
    simulator's projection index as the camera's hint), median of ``repeats`` drives: the
    same test track in each theme (the track's seed fixes the road; only the theme
    differs), driven by the AI expert's actions recorded once and replayed."""
    track = make_track("test", 0, 900, sim_cfg, TracksConfig(themes=(theme,)), 0)
    sim = Simulator(track, sim_cfg, signals)
    actions = expert_actions(sim, track, sim_cfg, n_steps)
    cam = Camera(CameraConfig())
    frame = np.empty((cam.cfg.height, cam.cfg.width, 3), np.uint8)

    def drive() -> None:
        sim.reset()
        for a in actions:
            out = sim.step(a)
            st = out.state
            cam.render(track, st.x, st.y, st.yaw, out=frame, hint=out.projection.index)

    drive()  # the scene (lit textures, sky, roadside objects) is made once per track
    return n_steps / median_time(drive, repeats)


def _query_rows(
    track: Track, signals: SignalsConfig, step_s: float, m: int, repeats: int
) -> list[dict]:
    """Projections onto the road (hinted walk, grid, vectorised) and the signals, against
    the cost of a sim step."""
    geom = TrackGeometry(track)
    rng = np.random.default_rng(1)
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
    proj = geom.project(*qs[0], hints[0], 0.1)

    def signal_calls() -> list:
        return [compute_signals(proj, track.width, signals) for _ in range(m)]

    sig_s = median_time(signal_calls, repeats) / m
    return [
        row("sim", "project, hinted walk (single)", 1.0 / hinted_s, "queries/s",
            hinted_s / step_s, "share of a sim step"),
        row("sim", "project, no hint: grid (single)", 1.0 / grid_s, "queries/s",
            grid_s / hinted_s, "x hinted query cost"),
        row("sim", f"project_many ({m} points)", 1.0 / many_s, "queries/s",
            hinted_s / many_s, "x faster than hinted single"),
        row("sim", "compute_signals", 1.0 / sig_s, "calls/s", sig_s / step_s,
            "share of a sim step"),
    ]  # fmt: skip


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:])
