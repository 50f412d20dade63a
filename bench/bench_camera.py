"""Driver-view camera speed: ms per frame at 66x200 and 480x640 on one thread, per theme.

The bound is the per-step budget of the simulator target (2,000 steps/s = 0.5 ms per step,
physics + render): ``ratio`` = render ms / 0.5 ms, so below 1 leaves room for the physics.

    python -m bench.bench_camera [--quick]
"""

from __future__ import annotations

import argparse
import math
import time

import cv2
import numpy as np

from rgdagger.collect.camera import Camera
from rgdagger.collect.themes import theme_textures
from rgdagger.config.collect import CameraConfig
from rgdagger.datasets.track import Track

STEP_BUDGET_MS = 0.5  # 2,000 steps per second


def winding_track(theme: str, seed: int, length_m: float = 3000.0) -> Track:
    """A long road of smoothly varying curvature (radius down to ~20 m), from arrays."""
    spacing = 0.5
    n = int(length_m / spacing)
    s = np.arange(n) * spacing
    kappa = 0.05 * np.sin(2 * np.pi * s / 180.0) * np.sin(2 * np.pi * s / 530.0 + seed)
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * spacing)])
    pts = np.zeros((n, 2))
    pts[1:, 0] = np.cumsum(np.cos(heading[:-1]) * spacing)
    pts[1:, 1] = np.cumsum(np.sin(heading[:-1]) * spacing)
    return Track(f"bench-{theme}-{seed}", "test", seed, pts, heading, 3.1, theme, spacing)


def drive_poses(track: Track, steps: int) -> list[tuple[float, float, float, int]]:
    """Poses 1.1 m apart (20 km/h at 5 Hz) with a lateral and heading wobble, plus hints."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(steps):
        i = min(int(k * 1.11 / track.spacing) + 20, len(track.points) - 1)
        lat = 0.8 * math.sin(k / 9.0)
        x, y = track.points[i] + track.normals[i] * lat
        yaw = float(track.heading[i]) + 0.15 * math.sin(k / 5.0) + rng.normal(0, 0.02)
        out.append((float(x), float(y), yaw, i))
    return out


def time_render(cam: Camera, track: Track, poses: list, repeats: int) -> list[float]:
    """Median-able list of ms per frame, one value per repeat over all poses."""
    frame = np.empty((cam.cfg.height, cam.cfg.width, 3), np.uint8)
    for x, y, yaw, _ in poses[:10]:
        cam.render(track, x, y, yaw, out=frame)
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x, y, yaw, _ in poses:
            cam.render(track, x, y, yaw, out=frame)
        runs.append((time.perf_counter() - t0) / len(poses) * 1e3)
    return runs


def main(quick: bool = False) -> list[dict]:
    cv2.setNumThreads(1)
    repeats = 3 if quick else 7
    rows: list[dict] = []
    for height, width in ((66, 200), (480, 640)):
        big = width > 200
        steps = (60 if big else 300) if quick else (150 if big else 1000)
        cam = Camera(CameraConfig(height=height, width=width))
        all_ms = []
        for theme in ("fields", "city", "desert"):
            track = winding_track(theme, seed=3)
            theme_textures(theme)  # made once per process; time the per-track part only
            t0 = time.perf_counter()
            cam.scene(track)
            setup_ms = (time.perf_counter() - t0) * 1e3
            ms = float(np.median(time_render(cam, track, drive_poses(track, steps), repeats)))
            all_ms.append(ms)
            rows.append(
                dict(
                    bench="camera",
                    metric=f"render {height}x{width} {theme}",
                    value=ms,
                    unit="ms/frame",
                    ratio=ms / STEP_BUDGET_MS,
                    bound="0.5 ms step budget (2000 steps/s)",
                )
            )
            rows.append(
                dict(
                    bench="camera",
                    metric=f"track set-up {height}x{width} {theme}",
                    value=setup_ms,
                    unit="ms/track",
                    ratio=None,
                    bound="",
                )
            )
        mean_ms = float(np.mean(all_ms))
        rows.append(
            dict(
                bench="camera",
                metric=f"render {height}x{width} mean of themes",
                value=1e3 / mean_ms,
                unit="frames/s",
                ratio=mean_ms / STEP_BUDGET_MS,
                bound="0.5 ms step budget (2000 steps/s)",
            )
        )
        if big:
            frame = cam.render(track, *drive_poses(track, 1)[0][:3])
            t = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                for _ in range(50):
                    cam.to_network_input(frame)
                t.append((time.perf_counter() - t0) / 50 * 1e3)
            ms = float(np.median(t))
            rows.append(
                dict(
                    bench="camera",
                    metric="to_network_input 480x640 -> 66x200",
                    value=ms,
                    unit="ms/frame",
                    ratio=ms / STEP_BUDGET_MS,
                    bound="0.5 ms step budget (2000 steps/s)",
                )
            )
    print("| metric | value | unit | ratio | bound |\n|---|---|---|---|---|")
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        print(f"| {r['metric']} | {r['value']:.3g} | {r['unit']} | {ratio} | {r['bound']} |")
    return rows


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    main(quick=parser.parse_args().quick)
