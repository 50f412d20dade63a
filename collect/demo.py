"""A look at the simulator: the AI expert drives seeded tracks; frames and maps become PNGs.

    python -m rgdagger.collect.demo --out out/demo [--seconds 60] [--seed 0]

Writes ``contact_sheet.png`` (driver-view frames from every theme, at the network's 66x200
and at the thesis's 480x640) and ``track_<theme>.png`` (top-down road with the driven path).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rgdagger import configlib
from rgdagger.cli import add_common_args, config_overrides, run_main
from rgdagger.collect.experts import make_expert
from rgdagger.collect.sim import Simulator
from rgdagger.collect.tracks import make_track
from rgdagger.config import load_config
from rgdagger.config.collect import CameraConfig


def demo_main(argv: Sequence[str] | None = None) -> int:
    """Drive one track per theme with the AI expert; write the pictures."""
    parser = argparse.ArgumentParser(
        prog="python -m rgdagger.collect.demo", description=__doc__.splitlines()[0]
    )
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    parser.add_argument("--seconds", type=float, default=60.0, help="drive time per track")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    add_common_args(parser)
    args = parser.parse_args(argv)
    # cv2 and matplotlib add ~0.6 s to --help:
    from rgdagger.collect.camera import Camera  # cv2
    from rgdagger.collect.pictures import contact_sheet, plot_track_topdown, save_png  # matplotlib

    cfg = load_config(args.config, config_overrides(args))
    net_cam = Camera(cfg.camera)
    big_cam = Camera(configlib.replace(CameraConfig(), width=640, height=480))
    frames, labels = [], []
    args.out.mkdir(parents=True, exist_ok=True)
    for k, theme in enumerate(cfg.tracks.themes):
        tracks_cfg = configlib.replace(cfg.tracks, themes=(theme,))
        track = make_track("train", k, args.seconds, cfg.sim, tracks_cfg, cfg.seed)
        sim = Simulator(track, cfg.sim, cfg.signals, duration_s=args.seconds)
        sim.reset()
        expert = make_expert(cfg.expert, cfg.sim)
        expert.reset(track, np.random.default_rng(cfg.seed))
        path, falls = [], 0
        shots = {int(args.seconds * cfg.sim.control_hz * f) for f in (0.2, 0.5, 0.8)}
        while not sim.done:
            st = sim.state
            path.append((st.x, st.y))
            if sim.step_index in shots:
                frames.append(net_cam.render(track, st.x, st.y, st.yaw).copy())
                labels.append(f"{theme} t={sim.time:.0f}s")
            if sim.step_index == max(shots):
                big = big_cam.render(track, st.x, st.y, st.yaw)
                frames.append(big_cam.to_network_input(big))
                labels.append(f"{theme} 480x640->66x200")
                save_png(args.out / f"frame_{theme}_480x640.png", big)
            falls += sim.step(expert.act(sim.expert_view(), True)).fall
        plot_track_topdown(
            track,
            np.asarray(path),
            None,
            args.out / f"track_{theme}.png",
            title=f"{track.track_id} ({theme}): AI expert, {falls} falls",
        )
        print(
            f"{track.track_id}: {theme}, {track.length:.0f} m, {sim.step_index} steps, "
            f"{falls} falls"
        )
    save_png(args.out / "contact_sheet.png", contact_sheet(frames, labels, cols=4))
    print(f"wrote {args.out}/contact_sheet.png and track_*.png")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point with the shared error handling."""
    return run_main(demo_main, argv)


if __name__ == "__main__":
    sys.exit(main())
