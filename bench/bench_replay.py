"""Benchmark of the Rerun replay: steps per second from an MCAP log into an .rrd file.

The log is a thesis-sized test drive (900 s at 5 Hz = 4,500 steps; 1,500 with --quick) of
synthetic 66x200 JPEG frames. The bound is reading the log alone: opening it (every step
record and event decoded), the steps table and every frame's encoded bytes, i.e. what any
replay must do before it sends anything. A row-wise baseline (per-step ``rr.log`` of just the
camera and the applied steering) shows what the columnar ``send_columns`` path saves.
"""

from __future__ import annotations

import os

from bench import median_time

os.environ.setdefault("RERUN_ANALYTICS", "off")

import tempfile
from pathlib import Path

import rerun as rr

from rgdagger.datasets.log import LogReader
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.evaluate.replay import Sinks, replay_logs


def read_only(log: Path) -> int:
    """The bound: open the log, build its steps table, touch every frame's bytes."""
    with LogReader(log) as reader:
        reader.steps_frame()
        reader.events()
        reader.tracks()
        n = 0
        for step in reader.frame_steps():
            n += len(bytes(reader.frame_bytes(step)))
    return n


def rowwise_partial(log: Path, out: Path) -> None:
    """Baseline: per-step ``rr.log`` of the camera and the applied steering only."""
    rec = rr.RecordingStream("rgdagger-bench")
    rec.save(out)
    with LogReader(log) as reader:
        rec.log("camera", rr.EncodedImage.from_fields(media_type="image/jpeg"), static=True)
        for s in reader.steps():
            rec.set_time("step", sequence=s.step)
            rec.set_time("sim_time", duration=s.sim_time)
            rec.log("steering/applied", rr.Scalars(s.applied_steer))
            rec.log("camera", rr.EncodedImage(contents=bytes(reader.frame_bytes(s.step)),
                                              media_type="image/jpeg"))  # fmt: skip
    rec.flush()
    rec.disconnect()


def main(quick: bool = False) -> list[dict]:
    steps = 1500 if quick else 4500
    repeats = 3 if quick else 5
    tracks = 10
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        tmp_path = Path(tmp)
        log = write_synthetic_log(
            tmp_path / "test.mcap", n_tracks=tracks, steps_per_track=steps // tracks,
            frame_shape=(66, 200), iteration=3,
        )  # fmt: skip
        out = tmp_path / "test.rrd"
        read_only(log)  # warm the page cache
        t_read = median_time(lambda: read_only(log), repeats)
        t_replay = median_time(lambda: replay_logs([log], Sinks(rrd=out)), repeats)
        t_rows = median_time(lambda: rowwise_partial(log, tmp_path / "rows.rrd"), 1)
        mcap_mb = log.stat().st_size / 1e6
        rrd_mb = out.stat().st_size / 1e6
    bound = "x reading the log alone (open + steps table + every frame's bytes)"
    rows = [
        {
            "bench": "replay", "metric": "log -> .rrd (66x200 JPEG)", "value": steps / t_replay,
            "unit": "steps/s", "ratio": t_replay / t_read, "bound": bound,
        },
        {
            "bench": "replay", "metric": "read the log alone", "value": steps / t_read,
            "unit": "steps/s", "ratio": 1.0, "bound": "the bound itself",
        },
        {
            "bench": "replay", "metric": "row-wise rr.log, camera + 1 series only",
            "value": steps / t_rows, "unit": "steps/s", "ratio": t_rows / t_replay,
            "bound": "x the full columnar replay (which sends ~20 entities more)",
        },
        {
            "bench": "replay", "metric": ".rrd size", "value": rrd_mb, "unit": "MB",
            "ratio": rrd_mb / mcap_mb, "bound": f"x the MCAP log ({mcap_mb:.1f} MB)",
        },
    ]  # fmt: skip
    print(f"replay of a {steps}-step log ({tracks} tracks), median of {repeats}\n")
    print("| metric | value | unit | ratio | bound |\n|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['metric']} | {r['value']:,.1f} | {r['unit']} | {r['ratio']:.2f} | {r['bound']} |"
        )
    return rows


if __name__ == "__main__":
    import sys

    main(quick="--quick" in sys.argv)
