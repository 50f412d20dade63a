"""Collection throughput: the real loop with the expert alone and with a real novice.

The loop should cost little next to what it drives: the rows give collection steps per
second and the share of a step spent in the simulator + camera and in the novice, each
measured alone on the same poses in the same run; the log writer's overhead on that loop
(with against without a writer, goal <= 1.15; inline and as a writer process). The live
view's rows: a whole collection (``run_drive``, log written) with ``--rerun serve`` against
the same collection without it (goal: at least 0.9 of its steps/s), and the memory the
serving side (the ``rerun --serve-web`` server and its viewer binary) holds after a 1,200 s
drive with the default limit.

    python -m bench.bench_collect
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Iterator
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
        rows += logging_rows(Path(tmp), repeats)
        rows += live_rows(quick, tmp, novices["1 network"])
    for r in rows:
        print(
            f"| {r['metric']} | {r['value']:,.0f} {r['unit']} | {r['ratio']:.2f} | {r['bound']} |"
        )
    return rows


if __name__ == "__main__":
    main()


def logging_rows(tmp: Path, repeats: int) -> list[dict]:
    """The log writer's overhead on the real collection loop (``drive()`` with and without a
    ``LogWriter``, RG with one PilotNet, 66x200, alternating runs; goal <= 1.15): the row of
    ``bench_log``, here beside the loop it measures."""
    from bench.bench_log import _real_loop_rows

    return [{**r, "bench": "collect"} for r in _real_loop_rows(tmp, repeats)]


def _process_tree(pid: int) -> Iterator[int]:
    """``pid`` and every descendant still alive (Linux /proc), each once."""
    todo, seen = [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        yield p
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as fh:
                    todo += [int(c) for c in fh.read().split()]
        except OSError:
            continue


def _rss_bytes(pid: int) -> int:
    """Resident memory of a process and its children (Linux /proc), bytes."""
    total = 0
    for p in _process_tree(pid):
        try:
            with open(f"/proc/{p}/status") as fh:
                total += sum(int(line.split()[1]) * 1024 for line in fh
                             if line.startswith("VmRSS:"))  # fmt: skip
        except OSError:
            continue
    return total


def _cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system) of a process and its children so far (Linux /proc)."""
    total = 0.0
    for p in _process_tree(pid):
        try:
            with open(f"/proc/{p}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_rows(quick: bool, tmp: str, one_network_ckpt) -> list[dict]:
    """Collection steps/s with --rerun serve against without (RG, one network, 66x200), and
    the serving side's memory after a 1,200 s drive."""
    from rgdagger.collect.session import DriveJob, run_drive
    from rgdagger.config import load_config
    from rgdagger.view.live import DEFAULT_MEMORY_LIMIT, LiveView

    del one_network_ckpt  # the loaded novice; run_drive loads its own from the file
    ckpt = Path(tmp) / "one.safetensors"
    cfg = load_config(overrides=["tracks.train_tracks=2", "tracks.train_seconds=60"])
    job = DriveJob("rg", 1, "train", ckpt)
    out = Path(tmp) / "drive.mcap"
    quiet = dict(announce=lambda line: None)
    live = LiveView.open("serve", f"127.0.0.1:{_free_port()}", web_port=_free_port(), **quiet)
    assert live.server is not None
    server = live.server.process.pid
    try:
        run_drive(cfg, job, out, progress=False)  # warm-up
        plain, watched, cpu_plain, cpu_watched, sending = [], [], [], [], []
        for _ in range(3 if quick else 5):  # alternating, so load drifts hit both alike
            c0, t0 = time.process_time(), time.perf_counter()
            steps = run_drive(cfg, job, out, progress=False).steps
            plain.append(time.perf_counter() - t0)
            cpu_plain.append(time.process_time() - c0)
            s0, c0, t0 = _cpu_seconds(server), time.process_time(), time.perf_counter()
            sent = live.send_seconds
            run_drive(cfg, job, out, progress=False, live=live)
            watched.append(time.perf_counter() - t0)
            sending.append((live.send_seconds - sent) / watched[-1])
            # the drive's process (its threads: the SDK's too) and the server it feeds
            cpu_watched.append(time.process_time() - c0 + _cpu_seconds(server) - s0)
        failed = live.failed
    finally:
        live.close()
    t_plain, t_live = statistics.median(plain), statistics.median(watched)
    c_plain, c_live = statistics.median(cpu_plain), statistics.median(cpu_watched)
    rows = [{
        "bench": "collect", "metric": "rg with a 1 network, --rerun serve, steps/s",
        "value": steps / t_live, "unit": "steps/s", "ratio": t_plain / t_live,
        "bound": f"of the same collection without --rerun ({steps / t_plain:,.0f} steps/s; "
                 f"goal >= 0.9); CPU per step {c_live / steps * 1e3:.2f} ms (drive + server) vs "
                 f"{c_plain / steps * 1e3:.2f} ms: {c_plain / c_live:.2f}; sending took "
                 f"{statistics.median(sending):.1%} of the drive's time"
                 f"{'; live view failed: ' + failed if failed else ''}",
    }]  # fmt: skip
    # the serving side after a 1,200 s drive (6,000 steps; the expert alone, as its data is
    # the same as with a novice: one frame and the series per step), with the default limit
    # and with a small one (the server drops the oldest data beyond it)
    cfg = load_config(overrides=["tracks.base_seconds=1200"])
    from rgdagger.evaluate.replay import Sinks, replay_logs

    rrd = Path(tmp) / "drive.rrd"
    for limit in (DEFAULT_MEMORY_LIMIT, "16MiB"):
        live = LiveView.open("serve", f"127.0.0.1:{_free_port()}", web_port=_free_port(),
                             memory_limit=limit, **quiet)  # fmt: skip
        try:
            assert live.server is not None
            idle = _rss_bytes(live.server.process.pid)
            summary = run_drive(cfg, DriveJob("bc", 0), out, progress=False, live=live)
            assert live.rec is not None
            live.rec.flush(timeout_sec=30)
            time.sleep(1.0)
            held = _rss_bytes(live.server.process.pid)
        finally:
            live.close()
        if not rrd.exists():
            replay_logs([out], Sinks(rrd=rrd))
        size = rrd.stat().st_size
        rows.append({
            "bench": "collect",
            "metric": f"--rerun serve: server memory after a {summary.steps * cfg.sim.dt:,.0f} s "
                      f"drive, limit {limit}",
            "value": held / 2**20, "unit": "MiB", "ratio": (held - idle) / size,
            "bound": f"x the drive's replay .rrd ({size / 2**20:.1f} MiB) above the idle "
                     f"server ({idle / 2**20:.0f} MiB RSS)",
        })  # fmt: skip
    return rows
