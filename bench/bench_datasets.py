"""Datasets: build frames/s against a bare cv2.imdecode loop, and index steps/s (cold, cached).

The bound of ``build`` is a bare loop of ``cv2.imdecode`` over the very JPEG bytes the build
decodes (taken out of the log beforehand), on one thread, measured in the same run; the build
itself runs end to end (index from the cache, selection, reading the MCAP, decoding on two
threads, writing frames.npy, manifest and dataset.json with the set's fingerprint). Target:
>= 0.9 of the loop (#18; 0.8 before). A third row builds with ``build.hash_frames`` (the
opt-in sha256 of frames.npy), the largest work a build can do besides decoding.
The index is timed cold (no cache: a closed 1.2 log's step table read and the file hashed, on
a second thread) and cached (Parquet read back); cold targets (#18): 150,000 steps/s at 66x200,
50,000 at 480x640. A third index row times the same drive written as a 1.1 log (no step table:
every step chunk decoded), the path of older, recovered and damaged logs. The logs are
synthetic (``write_synthetic_log``: gradient frames, which zstd halves, unlike camera renders:
see bench_log's bytes per step); the last row gives their bytes per step.
"""

from __future__ import annotations

import shutil
import statistics
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from bench import median_time
from rgdagger.config.datasets import BuildConfig
from rgdagger.datasets.build import build_dataset
from rgdagger.datasets.index import index_logs
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.select import select
from rgdagger.datasets.synthetic import write_synthetic_log


def _bare_loop(bufs: list[np.ndarray]) -> None:
    for b in bufs:
        cv2.imdecode(b, cv2.IMREAD_COLOR)


def _bare_pool(bufs: list[np.ndarray], pool: ThreadPoolExecutor, threads: int) -> None:
    step = (len(bufs) + threads - 1) // threads
    list(pool.map(_bare_loop, [bufs[i : i + step] for i in range(0, len(bufs), step)]))


def _case(root: Path, name: str, steps: int, shape: tuple[int, int], repeats: int) -> list[dict]:
    tracks = 4
    log = write_synthetic_log(root / f"{name}.mcap", n_tracks=tracks,
                              steps_per_track=steps // tracks, frame_shape=shape,
                              algorithm="vanilla")  # fmt: skip
    old = write_synthetic_log(root / f"{name}-1.1.mcap", n_tracks=tracks,
                              steps_per_track=steps // tracks, frame_shape=shape,
                              algorithm="vanilla", step_table=False)  # fmt: skip
    cache = root / f"cache-{name}"
    index_logs([log], cache_dir=cache)  # warm the cache for the build runs
    runs = iter(range(10**6))

    two = BuildConfig(threads=2)  # the rows say 2 threads (the thread rule would give 1 here)

    def build(cfg: BuildConfig = two) -> float:
        """Seconds of one full build into a fresh directory (no old set to replace)."""
        out = root / f"ds-{name}-{next(runs)}"
        t = time.perf_counter()
        build_dataset([log], out, "vanilla", build_cfg=cfg, reuse=False, cache_dir=cache)
        dt = time.perf_counter() - t
        shutil.rmtree(out)
        return dt

    build()
    picked = select(index_logs([log], cache_dir=cache).frame, "vanilla").frame["step"].to_list()
    n = len(picked)
    with LogReader(log) as r:
        bufs = [np.frombuffer(bytes(r.frame_bytes(s)), np.uint8) for s in picked]
    cv2.setNumThreads(1)
    t_bare, t_pool, t_build, t_hashed = [], [], [], []
    hashed = BuildConfig(hash_frames=True, threads=2)
    with ThreadPoolExecutor(2) as pool:
        for _ in range(repeats):  # interleaved, so that load from elsewhere hits all four
            t_bare.append(median_time(lambda: _bare_loop(bufs), 1))
            t_pool.append(median_time(lambda: _bare_pool(bufs, pool, 2), 1))
            t_build.append(build())
            t_hashed.append(build(hashed))
    t_bare, t_pool, t_build, t_hashed = map(statistics.median, (t_bare, t_pool, t_build, t_hashed))
    t_cold = median_time(lambda: index_logs([log], use_cache=False), repeats)
    t_chunks = median_time(lambda: index_logs([old], use_cache=False), repeats)
    t_warm = median_time(lambda: index_logs([log], cache_dir=cache), repeats)
    goal = 150_000 if shape == (66, 200) else 50_000
    bare_fps, pool_fps, build_fps, hashed_fps = n / t_bare, n / t_pool, n / t_build, n / t_hashed
    size = f"{shape[0]}x{shape[1]}"
    return [
        {"bench": f"datasets.build {size}", "metric": "frames/s (2 threads, end to end)",
         "value": build_fps, "unit": "frames/s", "ratio": build_fps / bare_fps,
         "bound": f"bare cv2.imdecode loop, 1 thread ({bare_fps:,.0f}/s); target >= 0.9"},
        {"bench": f"datasets.build {size}", "metric": "frames/s vs 2-thread bare decode",
         "value": build_fps, "unit": "frames/s", "ratio": build_fps / pool_fps,
         "bound": f"bare cv2.imdecode, 2 threads ({pool_fps:,.0f}/s)"},
        {"bench": f"datasets.build {size}", "metric": "frames/s with build.hash_frames",
         "value": hashed_fps, "unit": "frames/s", "ratio": hashed_fps / bare_fps,
         "bound": f"bare cv2.imdecode loop, 1 thread ({bare_fps:,.0f}/s)"},
        {"bench": f"datasets.index {size}", "metric": "steps/s cold (step table, hashed)",
         "value": steps / t_cold, "unit": "steps/s", "ratio": steps / t_cold / goal,
         "bound": f"target {goal:,} steps/s"},
        {"bench": f"datasets.index {size}", "metric": "steps/s cold, 1.1 log (chunks decoded)",
         "value": steps / t_chunks, "unit": "steps/s", "ratio": steps / t_chunks / goal,
         "bound": f"target {goal:,} steps/s (for 1.2 logs)"},
        {"bench": f"datasets.index {size}", "metric": "steps/s cached",
         "value": steps / t_warm, "unit": "steps/s", "ratio": steps / t_warm / goal,
         "bound": f"target {goal:,} steps/s"},
        {"bench": f"datasets.index {size}", "metric": "bytes per step of the synthetic log",
         "value": log.stat().st_size / steps, "unit": "B", "ratio": None, "bound": ""},
    ]  # fmt: skip


def main(quick: bool = False) -> list[dict]:
    repeats = 3 if quick else 7
    root = Path(tempfile.mkdtemp(prefix="bench-datasets-"))
    try:
        rows = _case(root, "net", 1200 if quick else 6000, (66, 200), repeats)
        rows += _case(root, "vga", 200 if quick else 600, (480, 640), repeats)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    from bench import markdown

    print(markdown(rows))
    return rows


if __name__ == "__main__":
    main()
