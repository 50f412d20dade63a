"""The simulator through the Gymnasium API against the bare simulator, side by side (#18).

    OMP_NUM_THREADS=1 .venv/bin/python -m bench.bench_gym [--quick]

Both loops drive the same held-out test road for the same steps with the AI expert and
render every step at the camera's 66x200:

- bare: ``SimWorld.render`` + ``network_input`` + ``expert.act`` + ``SimWorld.step`` (the
  collection loop's world calls);
- Gymnasium: ``gym.make("rgdagger/Driving-v0")`` (every wrapper ``make`` adds: the passive
  checker, order enforcing, the time limit), stepped with ``info["expert_action"]``, the
  expert's action that the env computes for each observation.

The two loops run side by side in alternating chunks of 50 steps (bare, gym, bare, ...), so
a change in the machine's load hits both alike; the ratio is the median over chunk pairs of
the Gymnasium rate over the bare rate, against the 0.85 bound of issue #18. Resets (track
generation, the camera's scene) are outside the timed chunks in both.
"""

from __future__ import annotations

import statistics
import sys
import time

import gymnasium as gym
import numpy as np

import rgdagger  # noqa: F401  registers rgdagger/Driving-v0
from bench import markdown, row
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import make_expert
from rgdagger.collect.gym_env import ENV_ID
from rgdagger.collect.tracks import make_track
from rgdagger.collect.world import SimWorld
from rgdagger.config import Config

BOUND = 0.85
"""Issue #18: the Gymnasium API at >= 0.85 of the bare step + render + expert."""


def measure(steps: int, chunk: int = 50) -> tuple[float, float, float]:
    """(bare steps/s, gym steps/s, median of the per-chunk ratios).

    The two loops run side by side in alternating chunks of ``chunk`` steps (bare, gym,
    bare, ...) over the same road, so a change in the machine's load hits both alike; the
    ratio is the median over chunk pairs of gym rate / bare rate."""
    cfg = Config()
    seconds = (steps + 1) * cfg.sim.dt
    track = make_track("test", 0, seconds, cfg.sim, cfg.tracks, cfg.seed)
    world = SimWorld(track, cfg.sim, cfg.signals, Camera(cfg.camera), seconds)
    expert = make_expert(cfg.expert, cfg.sim)
    world.reset()
    expert.reset(track, np.random.default_rng(0))
    world.render()  # the camera's scene for this road, as the env's reset builds it
    env = gym.make(ENV_ID, config=cfg, kind="test", duration_s=seconds)
    _, info = env.reset(seed=0, options={"track_index": 0})
    assert env.unwrapped.track.track_id == track.track_id  # the same road in both loops
    bare_s, gym_s = [], []
    for _ in range(steps // chunk):
        t0 = time.perf_counter()
        for _ in range(chunk):
            world.network_input(world.render())
            world.step(expert.act(world.expert_view(), True))
        t1 = time.perf_counter()
        for _ in range(chunk):
            _, _, _, _, info = env.step(info["expert_action"])
        t2 = time.perf_counter()
        bare_s.append(t1 - t0)
        gym_s.append(t2 - t1)
    env.close()
    ratio = statistics.median(b / g for b, g in zip(bare_s, gym_s, strict=True))
    n = chunk * len(bare_s)
    return n / sum(bare_s), n / sum(gym_s), ratio


def main(quick: bool = False) -> list[dict]:
    steps = 1000 if quick else 4000
    bare, api, ratio = measure(steps)
    rows = [
        row("gym", f"bare step + render + expert ({steps} steps)", bare, "steps/s", 1.0, "itself"),
        row("gym", f"gym.make env.step, expert action ({steps} steps)", api, "steps/s",
            ratio, f">= {BOUND} of bare (median of 50-step chunk pairs)"),
    ]  # fmt: skip
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:])
