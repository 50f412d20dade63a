"""The TCP bridge's cost: control steps per second through the socket vs in-process.

    .venv/bin/python -m bench.bench_bridge [--quick] [--logged]   # --logged: the logged rows only

The same drive (the expert alone, no log, no novice) runs with the built-in simulator
in-process and with the reference client over 127.0.0.1 (client and server threads of one
process, in lock-step, so the GIL is no handicap), once per frame encoding on the wire, at
the network's 66x200 and the thesis's 480x640. The ratio is bridge steps/s over in-process
steps/s of the same camera size (1.0: the bridge costs nothing); real time needs 5 steps/s.

The logged rows drive the same way with JPEG frames on the wire and a JPEG log: with the
simulator's bytes passed through to the log (``World.encoded_frame()``: no decode, no
re-encode) against the old path (decode the frame, re-encode it for the log), and against
the same drive without a log; the logging overhead is the wall time spent in the log
writer's ``write_step`` per step, and its share of the drive. Runs alternate; values are
medians.
"""

from __future__ import annotations

import contextlib
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bench import markdown
from rgdagger.collect.bridge.client import ReferenceSimulator
from rgdagger.collect.bridge.server import BridgeServer
from rgdagger.collect.experts import make_expert
from rgdagger.collect.rollout import drive
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import iteration_tracks, sim_worlds
from rgdagger.config import Config, load_config
from rgdagger.datasets.log import LogWriter, RunMetadata, TrackInfo


def _drive(cfg: Config, worlds, rule, expert, writer=None) -> int:
    summary = drive(
        worlds,
        dt=cfg.sim.dt,
        rule=rule,
        expert=expert,
        novice=None,
        iteration=0,
        rng=np.random.default_rng(0),
        expert_rng=np.random.default_rng(1),
        writer=writer,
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


@contextlib.contextmanager
def _bridged(cfg: Config, frame_format: str) -> Iterator[tuple[Any, Any, float]]:
    """A reference client on a thread, connected: (connection, its bc rule, start time);
    the connection says bye and the client is joined on leaving."""
    client = ReferenceSimulator(cfg, frame_format=frame_format)
    with BridgeServer() as server:
        t0 = time.perf_counter()
        thread = threading.Thread(target=client.run, args=server.address, daemon=True)
        thread.start()
        conn = server.accept(30)
        yield conn, conn.wrap_rule(make_rule("bc", cfg.rules)), t0
        conn.bye()
        thread.join(30)


def over_bridge(cfg: Config, frame_format: str) -> tuple[int, float]:
    """(steps, seconds) of the same drive through the socket (handshake included)."""
    tracks = iteration_tracks(cfg, 1)
    with _bridged(cfg, frame_format) as (conn, rule, t0):
        steps = _drive(cfg, conn.worlds(cfg, tracks), rule, make_expert(cfg.expert, cfg.sim))
    return steps, time.perf_counter() - t0


class _ReEncoded:
    """A world as the loop saw it before pass-through: no ``encoded_frame``, so every
    logged frame is decoded (``render``) and encoded again by the log writer. It keeps the
    wall time of the frame work (``render``, ``encoded_frame``) in ``timer``."""

    def __init__(self, world, timer: list[float]) -> None:
        self._world = world
        self.track = world.track
        self.timer = timer

    def reset(self):
        return self._world.reset()

    def render(self):
        t0 = time.perf_counter()
        frame = self._world.render()
        self.timer[0] += time.perf_counter() - t0
        return frame

    def network_input(self, frame):
        return self._world.network_input(frame)

    def step(self, steer):
        return self._world.step(steer)

    def expert_view(self):
        return self._world.expert_view()


class _PassedThrough(_ReEncoded):
    """The remote world as it is (``encoded_frame``: pass-through), with the same timer."""

    def encoded_frame(self):
        t0 = time.perf_counter()
        data = self._world.encoded_frame()
        self.timer[0] += time.perf_counter() - t0
        return data


LOGGED_MODES = ("pass-through", "decode+re-encode", "no log")


class _TimedWriter(LogWriter):
    """A log writer that keeps the wall time spent in ``write_step`` (the logging)."""

    seconds = 0.0

    def write_step(self, rec, frame=None) -> None:
        t0 = time.perf_counter()
        super().write_step(rec, frame)
        self.seconds += time.perf_counter() - t0


def logged_bridge(cfg: Config, mode: str, folder: Path) -> tuple[int, float, float, float]:
    """(steps, seconds, seconds in write_step, seconds of the toolkit's frame work: the
    world's render or encoded_frame, and write_step) of the drive over the socket with JPEG frames,
    logged to a JPEG log with the simulator's bytes (``pass-through``), with them decoded
    and re-encoded (``decode+re-encode``, the path before pass-through), or not logged
    (``no log``: the loop still decodes every frame, as it renders whether or not anyone
    looks)."""
    tracks = iteration_tracks(cfg, 1)
    infos = tuple(TrackInfo.of(t) for t, _ in tracks)
    meta = RunMetadata("bc", 1, cfg.seed, cfg.sim.dt, tracks=infos)
    with _bridged(cfg, "jpeg") as (conn, rule, t0):
        timer = [0.0]
        wrap = _ReEncoded if mode == "decode+re-encode" else _PassedThrough
        worlds = (wrap(w, timer) for w in conn.worlds(cfg, tracks))
        writer = None if mode == "no log" else _TimedWriter(folder / "drive.mcap", meta, cfg.log)
        steps = _drive(cfg, worlds, rule, make_expert(cfg.expert, cfg.sim), writer)
        if writer is not None:
            writer.close()
    in_log = 0.0 if writer is None else writer.seconds
    return steps, time.perf_counter() - t0, in_log, in_log + timer[0]


def _logged_rows(cfg: Config, repeats: int, size: str) -> list[dict]:
    """The logged rows: the modes run alternately, ``repeats`` times each; medians."""
    rates: dict[str, list[float]] = {m: [] for m in LOGGED_MODES}
    logging: dict[str, list[float]] = {m: [] for m in LOGGED_MODES}
    share: dict[str, list[float]] = {m: [] for m in LOGGED_MODES}
    work: dict[str, list[float]] = {m: [] for m in LOGGED_MODES}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            for mode in LOGGED_MODES:
                steps, seconds, in_log, frame_work = logged_bridge(cfg, mode, Path(tmp))
                work[mode].append(frame_work / steps)
                rates[mode].append(steps / seconds)
                logging[mode].append(in_log / steps)
                share[mode].append(in_log / seconds)
    med = {m: statistics.median(r) for m, r in rates.items()}
    through, again, bare = med["pass-through"], med["decode+re-encode"], med["no log"]
    rows = [
        {"bench": "bridge", "metric": f"logged bridge steps/s, jpeg pass-through ({size})",
         "value": through, "unit": "steps/s", "ratio": through / again,
         "bound": "decode + re-encode (the path before), same run"},
        {"bench": "bridge", "metric": f"logged bridge steps/s, jpeg decode+re-encode ({size})",
         "value": again, "unit": "steps/s", "ratio": again / bare,
         "bound": "the same drive without a log (which still decodes every frame)"},
    ]  # fmt: skip
    w_through, w_again = (statistics.median(work[m]) for m in ("pass-through", "decode+re-encode"))
    rows.append(
        {"bench": "bridge", "metric": f"toolkit frame work per step, pass-through ({size})",
         "value": w_through * 1e3, "unit": "ms/step", "ratio": w_through / w_again,
         "bound": "decode + re-encode: render (decode) + write_step (encode), same run"}
    )  # fmt: skip
    for mode in ("pass-through", "decode+re-encode"):
        rows.append(
            {"bench": "bridge", "metric": f"logging overhead (write_step), {mode} ({size})",
             "value": statistics.median(logging[mode]) * 1e3, "unit": "ms/step",
             "ratio": statistics.median(share[mode]), "bound": "share of the drive's wall time"}
        )  # fmt: skip
    return rows


def _rate(fn, repeats: int) -> float:
    rates = []
    for _ in range(repeats):
        steps, seconds = fn()
        rates.append(steps / seconds)
    return statistics.median(rates)


def main(quick: bool = False, logged_only: bool = False) -> list[dict]:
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
        if logged_only:
            rows += _logged_rows(cfg, repeats, f"{w}x{h}")
            continue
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
        rows += _logged_rows(cfg, repeats, f"{w}x{h}")
    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main(quick="--quick" in sys.argv[1:], logged_only="--logged" in sys.argv[1:])
