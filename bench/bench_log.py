"""Session-log benchmark: write/read throughput, bytes per step, and logging overhead.

    .venv/bin/python -m bench.bench_log [--quick]

- write: steps/s of ``LogWriter.write_step`` with an RGB frame (JPEG encode, protobuf, chunk
  compression, file write) at 66x200 and 480x640;
- read: steps/s of opening a log (every step record decoded, no image) and of decoding frames;
- bytes per step on disk;
- overhead: a collection-like loop (a fixed 0.5 ms of CPU work per step standing in for
  simulate + render, then build the step record and write it with its frame) against the same
  loop without logging; the target is at most 1.15 at 66x200; the same ratio with
  ``Camera.render`` as the work, and for the real ``drive()`` loop, with the writer in the
  loop's process and with its file side in a writer process (``log.writer = "process"``),
  as the median of each round's ratio to the same round's loop without a writer;
- crash loss: a paced writer in a child process, SIGKILLed at a seeded random moment; the child
  counts each step on its stdout before writing it (the step in flight counts as lost), the
  parent reads the .partial: steps lost, max over the trials, against chunk_seconds / dt.

Frames are camera renders (realistic JPEG sizes). Medians of several repeats, ratios from one
run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import cast

import numpy as np

from bench import markdown
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import make_expert
from rgdagger.collect.rollout import drive
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import expert_rng, iteration_tracks, rule_rng, sim_worlds
from rgdagger.config import config_dict, load_config
from rgdagger.config.collect import CameraConfig
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.log import LogReader, LogWriter
from rgdagger.datasets.records import RunMetadata, StepRecord, TrackInfo
from rgdagger.datasets.synthetic import arc_track
from rgdagger.train.novice import init_novice, load_novice

DT = 0.2
WORK_S = 0.5e-3


def _camera(height: int, width: int) -> Camera:
    return Camera(CameraConfig(height=height, width=width))


def _frames(track, shape: tuple[int, int], n: int) -> tuple[list[np.ndarray], str]:
    """``n`` camera renders along the track (realistic JPEG sizes)."""
    cam = _camera(*shape)
    idx = np.linspace(0, len(track.points) - 1, n).astype(int)
    frames = [cam.render(track, *track.points[i], track.heading[i]).copy() for i in idx]
    return frames, "camera renders"


def _template(track) -> dict:
    return dict(
        track_index=0, track_id=track.track_id, step=0, track_step=0, sim_time=0.0,
        controller="novice", expert_queried=True, expert_steer=0.1, novice_mean=0.05,
        novice_var=0.01, novice_p_unsafe=None, applied_steer=0.05, boundary_distance=1.2,
        lateral_offset=0.3, heading_error=0.02, signal_lane=0.0, signal_orient=0.0, rule_z=0.4,
        rule_beta=None, rule_discrepancy=0.0025, rule_doubt=0.01, rule_p=0.0, rule_safety=None,
        x=1.0, y=2.0, yaw=0.1, speed=5.56, fall=False, wall_time=1.7e9,
    )  # fmt: skip


def _meta(track) -> RunMetadata:
    return RunMetadata("rg", 1, 0, DT, {"bench": True}, (TrackInfo.of(track),))


def _busy(seconds: float) -> None:
    """Fixed per-step work: numpy arithmetic until this thread has used ``seconds`` of CPU
    (CPU time, not wall time: the same work however loaded the shared machine is)."""
    end = time.thread_time() + seconds
    a = np.ones(64)
    while time.thread_time() < end:
        a = a * 1.000001


_BIG = np.ones(200_000)


def _busy_numpy(seconds: float) -> None:
    """Like ``_busy`` but on a 1.6 MB array, which evicts the writer's code and tables from
    the caches between steps, as rendering does."""
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        np.multiply(_BIG, 1.000001, out=_BIG)


def _loop(
    n: int, track, frames, work: Callable[[int], np.ndarray | None], path: Path | None,
    timer: Callable[[], float] = time.perf_counter,
) -> float:  # fmt: skip
    """A collection-like loop; logs every step to ``path`` when given. Returns the seconds of
    the step loop (opening and closing the file are timed by ``_open_close``)."""
    tpl = _template(track)
    writer = LogWriter(path, _meta(track), LogConfig()) if path is not None else None
    if writer is not None:
        writer.begin_track(track, 0, 0.0)
    start = timer()
    for i in range(n):
        frame = work(i)
        if frame is None:
            frame = frames[i % len(frames)]
        if writer is not None:
            tpl["step"] = tpl["track_step"] = i
            tpl["sim_time"] = i * DT
            tpl["controller"] = "expert" if (i // 25) % 2 else "novice"
            writer.write_step(StepRecord(**tpl), frame)
    elapsed = timer() - start
    if writer is not None:
        writer.close()
    return elapsed


def _open_close(track, path: Path) -> float:
    """Seconds to open a log, write a track's road and close it (summary, fsync, rename)."""
    start = time.perf_counter()
    with LogWriter(path, _meta(track), LogConfig()) as writer:
        writer.begin_track(track, 0, 0.0)
    return time.perf_counter() - start


def _median(fn: Callable[[], float], repeats: int) -> float:
    return statistics.median(fn() for _ in range(repeats))


def main(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 5
    track = arc_track(0, 0, n_points=2000)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        for shape, n in (((66, 200), 200 if quick else 1000), ((480, 640), 40 if quick else 200)):
            label = f"{shape[0]}x{shape[1]}"
            frames, source = _frames(track, shape, 50)

            def write(n=n, frames=frames) -> float:
                return _loop(n, track, frames, lambda i: None, path)

            t_write = _median(write, repeats)
            size = path.stat().st_size

            def open_read() -> float:
                t0 = time.perf_counter()
                with LogReader(path) as r:
                    r.steps_frame()
                return time.perf_counter() - t0

            def decode(n=n) -> float:
                with LogReader(path) as r:
                    t0 = time.perf_counter()
                    for _ in r.iter_frames():
                        pass
                    return time.perf_counter() - t0

            t_open = _median(open_read, repeats)
            t_fixed = _median(lambda: _open_close(track, Path(tmp) / "oc.mcap"), repeats)
            t_decode = _median(decode, repeats)
            rows += [
                {"bench": "log", "metric": f"write {label} JPEG", "value": n / t_write,
                 "unit": "steps/s", "ratio": None, "bound": source},
                {"bench": "log", "metric": f"read steps {label} (open + steps_frame)",
                 "value": n / t_open, "unit": "steps/s", "ratio": None, "bound": ""},
                {"bench": "log", "metric": f"read frames {label} (decode to RGB)",
                 "value": n / t_decode, "unit": "frames/s", "ratio": None, "bound": ""},
                {"bench": "log", "metric": f"bytes per step {label} JPEG q90",
                 "value": size / n, "unit": "B", "ratio": None, "bound": ""},
                {"bench": "log", "metric": "open + road + close (once per file)",
                 "value": t_fixed * 1e3, "unit": "ms", "ratio": None,
                 "bound": f"{len(track.points)}-point road"},
            ]  # fmt: skip

        # logging overhead at 66x200: the same loop with and without the writer, interleaved,
        # timed in CPU time of this thread (robust on a shared machine) and in wall time
        frames, source = _frames(track, (66, 200), 50)
        n = 300 if quick else 1500
        # (name, per-step work, timer): fixed work timed in this thread's CPU time (robust on
        # a shared machine), the camera in wall time
        works = [
            ("0.5 ms CPU of small numpy ops", lambda i: _busy(WORK_S), time.thread_time),
            ("0.5 ms CPU of 1.6 MB numpy ops (cache-heavy)", lambda i: _busy_numpy(WORK_S),
             time.thread_time),
        ]  # fmt: skip
        cam = _camera(66, 200)
        out = np.empty((66, 200, 3), np.uint8)
        pts, hdg = track.points, track.heading

        def render(i: int) -> np.ndarray:
            k = (i * 2) % len(pts)
            return cam.render(track, pts[k, 0], pts[k, 1], hdg[k], out=out, hint=k)

        works.append(("Camera.render only", render, time.perf_counter))
        for name, work, timer in works:
            base, logged = [], []
            for _ in range(repeats):
                base.append(_loop(n, track, frames, work, None, timer))
                logged.append(_loop(n, track, frames, work, path, timer))
            b, lg = statistics.median(base), statistics.median(logged)
            rows.append(
                {"bench": "log", "metric": f"loop overhead 66x200, work = {name}",
                 "value": (lg - b) / n * 1e6, "unit": "us/step", "ratio": lg / b,
                 "bound": f"same loop without logging ({b / n * 1e3:.3f} ms/step); "
                          "target <= 1.15"}
            )  # fmt: skip
        rows += _real_loop_rows(Path(tmp), repeats)
        rows += _crash_loss_rows(Path(tmp), 10 if quick else 30)
    print(markdown(rows))
    return rows


def _real_loop_rows(tmp: Path, repeats: int) -> list[dict]:
    """The actual collection loop (``rgdagger.collect.rollout.drive``: simulator, camera,
    a randomly initialised PilotNet novice, pure-pursuit expert, RG-DAgger rule) on two
    training tracks, without a log writer, with only the frame's JPEG encode (``_EncodeOnly``:
    the floor), with the writer in the loop's process (``log.writer = "inline"``) and with its
    file side in a writer process (``"process"``), in alternating rounds (nine per repeat: a
    run is 0.3 s, and the ratios are noisy here)."""
    cfg = load_config()
    tracks = iteration_tracks(cfg, 1)[:2]
    novice_path = init_novice(1, seed=0, out=tmp / "novice.safetensors")
    novice = load_novice(novice_path)
    camera = Camera(cfg.camera)
    meta = RunMetadata("rg", 1, cfg.seed, cfg.sim.dt, config_dict(cfg),
                       tuple(TrackInfo.of(t) for t, _ in tracks))  # fmt: skip

    def run(writer_kind: str | None) -> tuple[float, int]:
        writer: LogWriter | None = None
        if writer_kind == "jpeg":
            writer = cast(LogWriter, _EncodeOnly(cfg.log))
        elif writer_kind is not None:
            log_cfg = replace(cfg.log, writer=writer_kind)
            writer = LogWriter(tmp / "real.mcap", meta, log_cfg, novice=novice_path)
            _until_started(writer)
        start = time.perf_counter()
        summary = drive(
            sim_worlds(cfg, tracks, camera), dt=cfg.sim.dt, rule=make_rule("rg", cfg.rules),
            expert=make_expert(cfg.expert, cfg.sim), novice=novice, iteration=1,
            rng=rule_rng(cfg.seed, "rg", 1), expert_rng=expert_rng(cfg.seed, "rg", 1),
            writer=writer,
        )  # fmt: skip
        elapsed = time.perf_counter() - start
        if writer is not None:
            writer.close()
        return elapsed, summary.steps

    run(None)  # warm up (scenes, torch)
    times: dict[str | None, list[float]] = {None: [], "jpeg": [], "inline": [], "process": []}
    rounds = 9 * repeats
    for _ in range(rounds):
        for kind, runs in times.items():
            t, steps = run(kind)
            runs.append(t)
    b = statistics.median(times[None])
    rows = []
    # the ratio of each round's run to the same round's run without a writer: the machine's
    # slow swings hit both alike, so the median of those ratios is steadier than one of medians
    for kind, metric, note in (
        ("jpeg", "real collect loop, the frame's JPEG encode alone (no log)",
         "; no target: the floor of any JPEG log written in the loop's process"),
        ("inline", "real collect loop overhead (drive(), 66x200, rg, PilotNet)",
         "; target <= 1.15"),
        ("process", "real collect loop overhead, log.writer = process",
         "; target <= 1.15; the writer process started before the clock (its start: ~0.3 s "
         "of CPU once per log, on the other core)"),
    ):  # fmt: skip
        paired = statistics.median(t / t0 for t, t0 in zip(times[kind], times[None], strict=True))
        rows.append({
            "bench": "log", "metric": metric, "value": (paired - 1) * b / steps * 1e6,
            "unit": "us/step", "ratio": paired,
            "bound": f"drive() without a writer in the same round ({b / steps * 1e3:.3f} ms/step, "
                     f"{steps} steps; median of {rounds} rounds' ratios){note}",
        })  # fmt: skip
    return rows


class _EncodeOnly:
    """Stands in for the log writer in ``drive()``: encodes each step's frame as the writer
    would (checked, RGB -> BGR, JPEG) and keeps nothing, so the loop's ratio with it is the
    part of any JPEG log's overhead that no writer can avoid."""

    def __init__(self, cfg: LogConfig) -> None:
        self.cfg = cfg
        self._encoder = FrameEncoder(cfg.image_format, cfg.jpeg_quality, cfg.png_compression)

    def begin_track(self, *args) -> None:
        pass

    def end_track(self, *args) -> None:
        pass

    def write_event(self, *args) -> None:
        pass

    def write_step(self, rec: StepRecord, frame: np.ndarray | bytes | None = None) -> None:
        if isinstance(frame, np.ndarray):
            self._encoder.encode(frame)

    def close(self) -> None:
        pass


def _until_started(writer: LogWriter, timeout_s: float = 30.0) -> None:
    """Wait until a writer process has written the file's head (inline: at once)."""
    deadline = time.monotonic() + timeout_s
    while writer.partial_path.stat().st_size == 0 and time.monotonic() < deadline:
        time.sleep(0.01)


_CRASH_CHILD = """
import sys, time
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import arc_track, synthetic_frame, synthetic_steps
path, pace = sys.argv[1], float(sys.argv[2])
tracks = [arc_track(i, 5) for i in range(4)]
meta = RunMetadata(algorithm="rg", iteration=0, seed=5, dt=0.2,
                   tracks=tuple(TrackInfo.of(t) for t in tracks))
w = LogWriter(path, meta, LogConfig(chunk_seconds=1.0))
records = synthetic_steps(tracks, 60, 0.2, seed=5, iteration=0)
out = sys.stdout
for ti, track in enumerate(tracks):
    w.begin_track(track, ti, ti * 60 * 0.2)
    for _ in range(60):
        rec = next(records)
        out.write(f"{rec.step}\\n"); out.flush()  # counted before it is written: in flight
        time.sleep(pace)
        w.write_step(rec, synthetic_frame(rec.step))
time.sleep(60)
"""


def _crash_loss_rows(tmp: Path, trials: int) -> list[dict]:
    """Steps a SIGKILL at a random moment loses: counted by the child, read from .partial."""
    import os
    import random
    import signal
    import subprocess
    import warnings

    from rgdagger.datasets.log import LogWarning

    rng = random.Random(19)
    pace = 0.004
    worst, losses = 0, []
    for trial in range(trials):
        path = tmp / f"crash{trial}.mcap"
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen(
            [sys.executable, "-c", _CRASH_CHILD, str(path), str(pace)],
            stdout=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
        assert proc.stdout is not None
        target = rng.randrange(8, 200)  # kill after this many steps were counted, mid-step
        counted = -1
        for line in proc.stdout:
            counted = int(line)
            if counted >= target:
                time.sleep(rng.random() * pace)
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        for line in proc.stdout:  # steps counted before the kill landed
            counted = int(line)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)
            with LogReader(path.with_name(path.name + ".partial"), allow_damaged=True) as r:
                kept = len(r)
        lost = counted + 1 - kept
        losses.append(lost)
        worst = max(worst, lost)
    bound = round(1.0 / DT)
    return [
        {"bench": "log", "metric": f"crash loss: steps lost to a SIGKILL (max of {trials})",
         "value": worst, "unit": "steps", "ratio": worst / bound,
         "bound": f"chunk_seconds 1.0 / dt {DT} = {bound} steps (1 s); median "
                  f"{statistics.median(losses):g} steps; target <= 1.0"}
    ]  # fmt: skip


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    main(parser.parse_args().quick)
    sys.exit(0)
