"""``rgdagger-collect``: drive one DAgger iteration and write its MCAP log.

    rgdagger-collect --config configs/quick.toml --iteration 0 --out runs/x/base/drive.mcap
    rgdagger-collect --config configs/quick.toml --algo rg --iteration 3 \\
        --novice runs/x/rg/iter_02/novice.safetensors --out runs/x/rg/iter_03/drive.mcap
    rgdagger-collect --config configs/quick.toml --algo hg --iteration 1 --expert live \\
        --novice runs/x/base/novice_single.safetensors --out runs/x/hg/iter_01/drive.mcap
    xvfb-run -a rgdagger-collect --config configs/quick.toml --iteration 0 --expert live \\
        --autostart --out drive.mcap         # the live window with no person and no display

Iteration 0 drives the base track with the expert alone (shared by every algorithm);
iteration N >= 1 drives the training tracks with the given novice and the algorithm's rule.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from rgdagger import configlib
from rgdagger.cli import (
    add_common_args,
    add_drive_args,
    config_overrides,
    run_main,
)
from rgdagger.collect.rules import make_rule
from rgdagger.config import config_dict, load_config

WORLDS = {
    "sim": None,
    "carracing": "rgdagger.collect.carracing:carracing_worlds",
}
"""--world name -> 'module:factory' (a session.WorldFactory); None: the built-in simulator."""


def _load(ref: str):
    """The factory ``ref`` names, imported only when chosen (CarRacing needs Box2D)."""
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


def build_parser() -> argparse.ArgumentParser:
    """The command's arguments (its config comes from --config/--set)."""
    parser = argparse.ArgumentParser(
        prog="rgdagger-collect",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    add_drive_args(parser, kinds=("train",))
    parser.add_argument(
        "--world",
        choices=sorted(WORLDS),
        default="sim",
        help="what is driven: the built-in simulator, or Gymnasium's CarRacing-v3 (carracing "
        "needs the carracing extra: pip install 'rgdagger[carracing]', Box2D)",
    )
    parser.add_argument(
        "--expert",
        dest="expert_source",
        choices=["config", "live"],
        default="config",
        help="config: the config's expert (AI or simulated human); live: a human "
        "at the keyboard or gamepad in a window, paced in real time (needs the human extra: "
        "pip install 'rgdagger[human]', pygame-ce; headless: see --autostart)",
    )
    parser.add_argument(
        "--autostart",
        action="store_true",
        help="--expert live: start driving at once, without waiting for ENTER in the window "
        "(sets expert.live_autostart; for an unattended drive, e.g. under Xvfb)",
    )
    add_common_args(parser)
    return parser


def collect_main(argv: Sequence[str] | None = None) -> int:
    """Parse, load the config, drive, print the one-line summary."""
    args = build_parser().parse_args(argv)
    # the session loads the log stack (cv2, mcap, polars): not needed for --help or a bad flag
    from rgdagger.collect.session import DriveJob, run_drive

    overrides = config_overrides(args) + (["expert.live_autostart=true"] if args.autostart else [])
    cfg = load_config(args.config, overrides)
    make_rule(args.algo, cfg.rules)  # unknown names fail before anything is driven
    configlib.warn_novice_config(config_dict(cfg), args.novice)
    job = DriveJob(args.algo, args.iteration, args.kind, args.novice)
    hooks: dict = {}
    factory = WORLDS[args.world]
    if factory is not None:
        hooks["worlds"] = _load(factory)
    view = None
    if args.rerun is not None:
        from rgdagger.view.live import open_live  # rerun: only a live view needs it

        view = open_live(args)
    live = None
    stops: tuple[type[BaseException], ...] = ()  # how a live drive ends early
    try:
        if args.expert_source == "live":
            # lazy: pygame-ce, an optional extra
            from rgdagger.collect.human import DriveStopped, DriveTerminated, LiveSession

            stops = (DriveStopped, DriveTerminated)
            live = LiveSession(cfg)
            hooks |= {"expert": live.expert, "pace": live.pace, "rule_wrapper": live.wrap_rule}
            if view is not None:
                live.on_alert = view.alert  # the window's TAKE OVER moments, as events
        try:
            summary = run_drive(
                cfg, job, args.out, progress=not args.no_progress and sys.stderr.isatty(),
                live=view, **hooks,
            )  # fmt: skip
        except stops as exc:  # the human (ESC, the window closed) or a SIGTERM ended it
            partial = f"{args.out}.partial"
            raise type(exc)(
                f"{exc}; the steps driven so far are in {partial} "
                f"(`rgdagger-datasets recover {partial}` makes it a complete log)"
            ) from None
    finally:
        if live is not None:
            live.close()
        if view is not None:
            view.close()
    print(f"{args.out}: {summary.line()}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: user errors as one line, tracebacks only with --debug."""
    return run_main(collect_main, argv)


if __name__ == "__main__":
    sys.exit(main())
