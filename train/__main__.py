"""``rgdagger-train --data DIR --out FILE``: train the novice, write its checkpoint."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from collections.abc import Sequence
from pathlib import Path

from rgdagger import configlib
from rgdagger.cli import add_common_args, file_arg, folder_arg, run_main
from rgdagger.config import config_dict, load_config
from rgdagger.errors import ConfigError, RgDaggerError
from rgdagger.train.novice import init_novice

log = logging.getLogger("rgdagger.train")

EXAMPLES = """examples:
  rgdagger-train --config configs/quick.toml --data runs/quick/seed_0/base/data \\
      --members 1 --out runs/quick/seed_0/base/novice_single.safetensors
  rgdagger-train --config configs/quick.toml --data runs/quick/seed_0/rg/iter_01/data \\
      --warm-start runs/quick/seed_0/base/novice_single.safetensors \\
      --out runs/quick/seed_0/rg/iter_01/novice.safetensors
  rgdagger-train --random-init --members 3 --out pi_random.safetensors
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rgdagger-train",
        usage="rgdagger-train (--data DIR | --random-init) --out FILE [options]",
        description="Train the novice (Fig. 3.3 network, or an ensemble) on a built training set.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLES,
    )
    p.add_argument(
        "--data", metavar="DIR", type=folder_arg("a training set folder (DIR)"),
        help="training set directory (rgdagger-datasets build); required unless --random-init",
    )  # fmt: skip
    p.add_argument(
        "--out",
        metavar="FILE",
        type=file_arg("FILE.safetensors"),
        required=True,
        help="checkpoint to write (X.safetensors; the card goes to X.json)",
    )
    p.add_argument("--members", type=int, default=None, help="ensemble members (train.members)")
    p.add_argument(
        "--warm-start",
        metavar="FILE",
        type=file_arg("a checkpoint (FILE.safetensors)"),
        default=None,
        help="warm start from this checkpoint, the previous iteration's (sets train.warm_start)",
    )
    p.add_argument("--seed", type=int, default=None, help="seed (the config's seed)")
    p.add_argument(
        "--safety-head",
        action="store_true",
        help="also train the SafeDAgger classifier (train.safety_head)",
    )
    p.add_argument(
        "--member",
        metavar="K",
        type=int,
        default=None,
        help="train only member K (0-based) of the --members ensemble: a part for --merge "
        "(the plan trains an ensemble's members as parallel tasks this way)",
    )
    p.add_argument(
        "--merge",
        metavar="PART",
        type=Path,
        nargs="+",
        default=None,
        help="stack these --member checkpoints (every member once) into --out: the same "
        "weights as training the members in one process",
    )
    p.add_argument(
        "--random-init",
        action="store_true",
        help="write a randomly initialised checkpoint (no --data needed)",
    )
    add_common_args(p)
    return p


SOURCE_VARYING = ("rules",)
"""What a training set's logs may differ in from the training: the rule's thresholds (a
calibrated budget variant's drives carry their ``[rules]`` fragment)."""


def _source_configs(data: Path) -> dict[str, dict | None]:
    """The configs recorded in the logs a training set was built from (its dataset.json's
    sources, those still where they were); none when the set or a log cannot be read (the
    training set's own checks report a broken set)."""
    try:
        sources = json.loads((data / "dataset.json").read_text(encoding="utf-8"))["sources"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    from rgdagger.datasets.log import read_metadata  # the log stack: only a training needs it

    out: dict[str, dict | None] = {}
    for source in sources:
        path = Path(str(source.get("file", ""))) if isinstance(source, dict) else None
        if path is None or not path.is_file() or not source.get("used", True):
            continue
        try:
            out[str(path)] = dict(read_metadata(path).config)
        except (RgDaggerError, OSError, ValueError):
            continue
    return out


def train_main(argv: Sequence[str] | None = None) -> int:
    """The command without the error plumbing (raises RgDaggerError on user errors)."""
    args = build_parser().parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    train_changes = {}
    if args.members is not None:
        train_changes["members"] = args.members
    if args.safety_head:
        train_changes["safety_head"] = True
    if args.warm_start is not None:
        train_changes["warm_start"] = True
    try:
        cfg = dataclasses.replace(
            cfg,
            seed=cfg.seed if args.seed is None else args.seed,
            train=dataclasses.replace(cfg.train, **train_changes),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.out.suffix != ".safetensors":
        raise ConfigError(f"--out {args.out}: the checkpoint name must end in .safetensors")

    if args.random_init:
        out = init_novice(
            cfg.train.members,
            cfg.seed,
            args.out,
            safety=cfg.train.safety_head,
            config=config_dict(cfg),
        )
        log.info("wrote randomly initialised %s (%d members)", out, cfg.train.members)
        return 0
    if args.data is None:
        raise ConfigError("--data DIR is required (or --random-init)")
    if args.member is not None and args.merge is not None:
        raise ConfigError("--member trains one part and --merge stacks parts: give one of them")
    # train.warm_start without --warm-start is a base model, trained from scratch: no message
    recorded = {f"the card of {args.warm_start}": configlib.card_config(args.warm_start)} if (
        args.warm_start is not None) else {}  # fmt: skip
    recorded |= _source_configs(args.data)
    configlib.warn_config_differs(config_dict(cfg), recorded, ignore=SOURCE_VARYING)

    # --help and argument errors answer without these (seconds):
    from rgdagger.train.checkpoint import load_checkpoint, save_checkpoint  # torch
    from rgdagger.train.data import TrainingSet  # cv2, polars
    from rgdagger.train.trainer import merge_members, train_novice  # torch

    data = TrainingSet.open(args.data)
    init = load_checkpoint(args.warm_start) if args.warm_start is not None else None
    seed, tau, conf = cfg.seed, cfg.rules.tau, config_dict(cfg)
    if args.merge is not None:
        parts = [load_checkpoint(p) for p in args.merge]
        result = merge_members(data, parts, cfg.train, seed, tau, init, conf)
    else:
        result = train_novice(data, cfg.train, seed, tau, init, conf, member=args.member)
    save_checkpoint(args.out, result.checkpoint)
    m = result.metrics
    if args.member is not None:
        best = m["members"][0]["best_val_loss"]
        log.info(
            "wrote %s: member %d of %d, best val loss %s, %.0f samples/s (%s threads)",
            args.out, args.member, cfg.train.members,
            "n/a" if best is None else f"{best:.4f}",
            m["member_samples_per_second"], m["threads"],
        )  # fmt: skip
        return 0
    val = m["ensemble_val_mse"]
    log.info(
        "wrote %s: %d member(s), train MSE %.4f, val MSE %s, %.0f member-samples/s (%s, "
        "%s threads)",
        args.out,
        cfg.train.members,
        m["ensemble_train_mse"],
        "n/a" if val is None else f"{val:.4f}",
        m["member_samples_per_second"],
        m["member_path"],
        f"{m['threads']} from {m['threads_from']}",
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry: one ``error:`` line and exit 2 on user errors."""
    return run_main(train_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
