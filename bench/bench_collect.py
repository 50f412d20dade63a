"""Collection throughput: the real loop with the expert alone and with a real novice.

The loop should cost little next to what it drives: the rows give collection steps per
second and the share of a step spent in the simulator + camera and in the novice, each
measured alone on the same poses in the same run.

    python -m bench.bench_collect
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _drive(cfg, rule_name: str, novice, tracks) -> tuple[float, int]:
    from rgdagger.collect.camera import Camera
    from rgdagger.collect.experts import make_expert
    from rgdagger.collect.rollout import drive
    from rgdagger.collect.rules import make_rule
    from rgdagger.collect.session import expert_rng, rule_rng, sim_worlds

    camera = Camera(cfg.camera)
    start = time.perf_counter()
    summary = drive(
        sim_worlds(cfg, tracks, camera), dt=cfg.sim.dt, rule=make_rule(rule_name, cfg.rules),
        expert=make_expert(cfg.expert, cfg.sim), novice=novice, iteration=1,
        rng=rule_rng(0, rule_name, 1), expert_rng=expert_rng(0, rule_name, 1),
    )  # fmt: skip
    return time.perf_counter() - start, summary.steps


def _parts(cfg, novice, tracks) -> tuple[float, float]:
    """Seconds per step of simulator + camera alone, and of the novice alone."""
    from rgdagger.collect.camera import Camera
    from rgdagger.collect.experts import make_expert
    from rgdagger.collect.session import sim_worlds

    camera = Camera(cfg.camera)
    expert = make_expert(cfg.expert, cfg.sim)
    frames, sim_t, n = [], 0.0, 0
    for world in sim_worlds(cfg, tracks, camera):
        world.reset()
        expert.reset(world.track, np.random.default_rng(0))
        t0 = time.perf_counter()
        while True:
            frame = world.render()
            out = world.step(expert.act(world.expert_view(), True))
            n += 1
            if n % 10 == 0:
                frames.append(frame.copy())
            if out.done:
                break
        sim_t += time.perf_counter() - t0
    t0 = time.perf_counter()
    for frame in frames:
        novice.predict(frame)
    return sim_t / n, (time.perf_counter() - t0) / len(frames)


def main(quick: bool = False) -> list[dict]:
    """Rows: steps/s with the expert alone and with novices, and the loop's own share."""
    import torch

    from rgdagger.collect.session import iteration_tracks
    from rgdagger.config import load_config
    from rgdagger.train.novice import init_novice, load_novice

    torch.set_num_threads(1)
    cfg = load_config(overrides=["tracks.train_tracks=2", "tracks.train_seconds=30"])
    tracks = iteration_tracks(cfg, 1)
    repeats = 3 if quick else 5
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        novices = {
            "1 network": load_novice(init_novice(1, 0, Path(tmp) / "one.safetensors")),
            "10-member ensemble": load_novice(init_novice(10, 0, Path(tmp) / "ten.safetensors")),
        }
        _drive(cfg, "bc", None, tracks)  # warm-up: scenes, textures, torch
        runs = [_drive(cfg, "bc", None, tracks) for _ in range(repeats)]
        steps = runs[0][1]
        t_expert = statistics.median(t for t, _ in runs) / steps
        sim_step, _ = _parts(cfg, novices["1 network"], tracks)
        rows.append({
            "bench": "collect", "metric": "expert alone (bc), steps/s", "value": 1 / t_expert,
            "unit": "steps/s", "ratio": t_expert / sim_step,
            "bound": f"x simulator + camera + expert alone ({sim_step * 1e3:.3f} ms/step)",
        })  # fmt: skip
        for name, novice in novices.items():
            rule = "ensemble" if "ensemble" in name else "rg"
            runs = [_drive(cfg, rule, novice, tracks) for _ in range(repeats)]
            t_step = statistics.median(t for t, _ in runs) / steps
            _, t_novice = _parts(cfg, novice, tracks)
            rows.append({
                "bench": "collect", "metric": f"{rule} with a {name}, steps/s",
                "value": 1 / t_step, "unit": "steps/s", "ratio": t_step / (sim_step + t_novice),
                "bound": f"x (simulator + camera + expert) + novice alone "
                         f"({(sim_step + t_novice) * 1e3:.3f} ms/step; the loop is the rest)",
            })  # fmt: skip
    for r in rows:
        print(
            f"| {r['metric']} | {r['value']:,.0f} {r['unit']} | {r['ratio']:.2f} | {r['bound']} |"
        )
    return rows


if __name__ == "__main__":
    main()
