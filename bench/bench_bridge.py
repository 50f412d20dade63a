"""The TCP bridge's cost: control steps per second through the socket vs in-process.

    .venv/bin/python -m bench.bench_bridge [--quick]

The same drive (the expert alone, no log, no novice) runs with the built-in simulator
in-process and with the reference client over 127.0.0.1 (client and server threads of one
process, in lock-step, so the GIL is no handicap), once per frame encoding on the wire, at
the network's 66x200 and the thesis's 480x640. The ratio is bridge steps/s over in-process
steps/s of the same camera size (1.0: the bridge costs nothing); real time needs 5 steps/s.
"""

from __future__ import annotations

import statistics
import sys
import threading
import time

import numpy as np

from bench import markdown
from rgdagger.collect.bridge.client import ReferenceSimulator
from rgdagger.collect.bridge.server import BridgeServer
from rgdagger.collect.experts import make_expert
from rgdagger.collect.rollout import drive
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import iteration_tracks, sim_worlds
from rgdagger.config import Config, load_config


def _drive(cfg: Config, worlds, rule, expert) -> int:
    summary = drive(
        worlds,
        dt=cfg.sim.dt,
        rule=rule,
        expert=expert,
        novice=None,
        iteration=0,
        rng=np.random.default_rng(0),
        expert_rng=np.random.default_rng(1),
    )
    return summary.steps


def in_process(cfg: Config) -> tuple[int, float]:
    """(steps, seconds) of the drive with SimWorld."""
    tracks = iteration_tracks(cfg, 1)
    t0 = time.perf_counter()
    steps = _drive(
        cfg, sim_worlds(cfg, tracks), make_rule("bc", cfg.rules), make_expert(cfg.expert, cfg.sim)
    )
    return steps, time.perf_counter() - t0


def over_bridge(cfg: Config, frame_format: str) -> tuple[int, float]:
    """(steps, seconds) of the same drive through the socket (handshake included)."""
    tracks = iteration_tracks(cfg, 1)
    client = ReferenceSimulator(cfg, frame_format=frame_format)
    with BridgeServer() as server:
        t0 = time.perf_counter()
        thread = threading.Thread(target=client.run, args=server.address, daemon=True)
        thread.start()
        conn = server.accept(30)
        rule = conn.wrap_rule(make_rule("bc", cfg.rules))
        steps = _drive(cfg, conn.worlds(cfg, tracks), rule, make_expert(cfg.expert, cfg.sim))
        conn.bye()
        thread.join(30)
        return steps, time.perf_counter() - t0


def _rate(fn, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        steps, seconds = fn()
        rates.append(steps / seconds)
    return statistics.median(rates)


def main(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 5
    seconds = 30 if quick else 60
    sizes = [(66, 200)] if quick else [(66, 200), (480, 640)]
    rows: list[dict] = []
    for h, w in sizes:
        cfg = load_config(
            overrides=[
                "tracks.train_tracks=1",
                f"tracks.train_seconds={seconds}",
                f"camera.height={h}",
                f"camera.width={w}",
            ]
        )
        base = _rate(lambda cfg=cfg: in_process(cfg), repeats)
        rows.append(
            {"bench": "bridge", "metric": f"in-process steps/s ({w}x{h})", "value": base,
             "unit": "steps/s", "ratio": 1.0, "bound": "in-process, same size"}
        )  # fmt: skip
        for fmt in ("rgb", "png", "jpeg"):
            rate = _rate(lambda cfg=cfg, fmt=fmt: over_bridge(cfg, fmt), repeats)
            rows.append(
                {"bench": "bridge", "metric": f"bridge steps/s, {fmt} frames ({w}x{h})",
                 "value": rate, "unit": "steps/s", "ratio": rate / base,
                 "bound": "in-process, same size"}
            )  # fmt: skip
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:])
