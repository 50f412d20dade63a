"""A live view in a real (headless) Rerun viewer: a screenshot taken while a drive streams to
it, and the memory the viewer holds after a 1,200 s drive with the default limit.

Not part of ``python -m bench`` (it is not a ``bench_*.py``): the headless viewer needs a
graphics stack, a GPU or a software rasterizer (Mesa's lavapipe: ``apt-get install
mesa-vulkan-drivers``), and renders on the CPU without a GPU.

    python -m bench.live_viewer [--shot docs/images/rerun_live.png] [--seconds 1200]
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "off")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _viewer(memory_limit: str):
    import rerun as rr

    from rgdagger.view.viewer import rerun_cli

    port = _free_port()
    viewer = rr.Viewer.spawn(
        headless=True, port=port, memory_limit=memory_limit, executable_path=rerun_cli(),
        hide_welcome_screen=True, detach_process=False, extra_args=["--window-size", "1600x900"],
    )  # fmt: skip
    return viewer, port


def _rss_mib(pid: int) -> float:
    """Resident memory of the viewer: the ``rerun`` script and the viewer binary under it."""
    from bench.bench_collect import _rss_bytes

    return _rss_bytes(pid) / 2**20


def screenshot(out: Path, tmp: Path) -> None:
    """An RG-DAgger collection with a random novice streamed live (``--rerun connect``),
    paced at 50 steps/s; the viewer's screenshot is taken while it drives (step ~220)."""
    from rgdagger.collect.session import DriveJob, run_drive
    from rgdagger.config import load_config
    from rgdagger.train.novice import init_novice
    from rgdagger.view.live import LiveView

    cfg = load_config(overrides=["tracks.train_tracks=2", "tracks.train_seconds=60"])
    ckpt = init_novice(1, 0, tmp / "one.safetensors")
    viewer, port = _viewer("1GiB")
    taken = threading.Event()
    try:
        live = LiveView.open("connect", f"127.0.0.1:{port}")
        steps = iter(range(10**9))

        def pace(sim_time: float) -> None:
            time.sleep(0.02)
            if next(steps) == 420 and not taken.is_set():
                time.sleep(1.0)  # let the viewer draw the latest batch
                viewer.save_screenshot(str(out.resolve()))
                taken.set()

        try:
            run_drive(cfg, DriveJob("rg", 1, "train", ckpt), tmp / "drive.mcap",
                      progress=False, live=live, pace=pace)  # fmt: skip
        finally:
            live.close()
    finally:
        viewer.quit()
    print(f"{out}: screenshot at step 420 of 600, while driving", file=sys.stderr)


def memory(seconds: float, tmp: Path, limit: str | None = None) -> None:
    """A base drive of ``seconds`` (the expert alone) streamed to a headless viewer with the
    default limit (or ``limit``); the viewer's resident memory before and after."""
    from rgdagger.collect.session import DriveJob, run_drive
    from rgdagger.config import load_config
    from rgdagger.view.live import DEFAULT_MEMORY_LIMIT, LiveView

    cfg = load_config(overrides=[f"tracks.base_seconds={seconds}"])
    limit = limit or DEFAULT_MEMORY_LIMIT
    viewer, port = _viewer(limit)
    try:
        time.sleep(3.0)
        pid = viewer._pid
        assert pid is not None
        idle = _rss_mib(pid)
        live = LiveView.open("connect", f"127.0.0.1:{port}")
        t0 = time.perf_counter()
        try:
            summary = run_drive(cfg, DriveJob("bc", 0), tmp / "base.mcap", progress=False,
                                live=live)  # fmt: skip
        finally:
            live.close()
        wall = time.perf_counter() - t0
        time.sleep(5.0)
        held = _rss_mib(pid)
    finally:
        viewer.quit()
    size = (tmp / "base.mcap").stat().st_size / 2**20
    print(
        f"viewer (headless, --memory-limit {limit}): {idle:.0f} MiB idle, "
        f"{held:.0f} MiB after a {summary.steps * cfg.sim.dt:,.0f} s drive ({summary.steps} "
        f"steps in {wall:.0f} s; its log {size:.1f} MiB); live view failed: {live.failed}"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shot", type=Path, default=None, help="write the screenshot here")
    parser.add_argument("--seconds", type=float, default=1200.0, help="memory drive length")
    parser.add_argument("--limit", default=None, help="the viewer's --memory-limit")
    parser.add_argument("--no-memory", action="store_true")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        if args.shot is not None:
            screenshot(args.shot, Path(tmp))
        if not args.no_memory:
            memory(args.seconds, Path(tmp), args.limit)
    return 0


if __name__ == "__main__":
    sys.exit(main())
