"""CarRacing world speed on one thread: control steps per second with the AI expert
(render + expert + 10 physics frames + projection), the parts alone, and world setup.

    .venv/bin/python -m bench.bench_carracing [--quick]

Ratios: a step's rate against real time at the control rate (5 Hz: a ratio of 30 drives
30x faster than real time), and against the built-in SimWorld (66x200 camera) measured in
the same run. Needs the extra gymnasium[box2d]; without it the bench returns no rows.
"""

from __future__ import annotations

import importlib.util
import sys

import numpy as np

from bench import markdown, median_time, row
from rgdagger.collect.experts import make_expert


def _drive_rate(world, expert, steps: int, repeats: int, render: bool = True) -> float:
    """Control steps per second of the collection loop's world calls."""

    def run() -> None:
        world.reset()
        expert.reset(world.track, np.random.default_rng(0))
        for _ in range(steps):
            if render:
                world.network_input(world.render())
            world.step(expert.act(world.expert_view(), True))

    return steps / median_time(run, repeats)


def main(quick: bool = False) -> list[dict]:
    if importlib.util.find_spec("Box2D") is None:
        print("bench_carracing: Box2D missing (pip install 'gymnasium[box2d]'); skipped")
        return []
    from rgdagger.collect.camera import Camera
    from rgdagger.collect.carracing import CarRacingWorld
    from rgdagger.collect.session import iteration_tracks
    from rgdagger.collect.world import SimWorld
    from rgdagger.config import load_config

    cfg = load_config()
    repeats, steps = (3, 50) if quick else (5, 150)
    seconds = steps * cfg.sim.dt
    hz = cfg.sim.control_hz
    world = CarRacingWorld(1, seconds, cfg)
    expert = make_expert(cfg.expert, cfg.sim)
    rows: list[dict] = []

    def add(metric: str, value: float, unit: str, ratio: float, bound: str) -> None:
        rows.append(row("carracing", metric, value, unit, ratio, bound))

    full = _drive_rate(world, expert, steps, repeats)
    physics = _drive_rate(world, expert, steps, repeats, render=False)
    world.reset()
    render_s = median_time(world.render, 5 * repeats)
    track, _ = iteration_tracks(cfg, 1)[0]
    sim = SimWorld(track, cfg.sim, cfg.signals, Camera(cfg.camera), seconds)
    builtin = _drive_rate(sim, expert, steps, repeats)
    add("step with render + expert", full, "steps/s", full / hz, f"real time at {hz:g} Hz")
    add("step, same, vs built-in", full, "steps/s", full / builtin,
        f"SimWorld 66x200 {builtin:,.0f} steps/s")  # fmt: skip
    add("step without render", physics, "steps/s", physics / hz, f"real time at {hz:g} Hz")
    add("render (96x96 -> 66x200)", render_s * 1e3, "ms", render_s * full, "share of a step")
    setup = median_time(lambda: CarRacingWorld(1, seconds, cfg).close(), repeats)
    add("world setup (episode + track)", setup * 1e3, "ms", setup * hz, "control periods")
    world.close()
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:])
