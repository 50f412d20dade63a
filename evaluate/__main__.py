"""``rgdagger-evaluate COMMAND``: test drives, reports, re-scoring, Rerun replay.

Subcommands live in ``COMMANDS`` (name -> Subcommand(help, add_arguments, run)); a command is
added by adding an entry: ``add_arguments(parser)`` declares its options (the common --debug,
--config and --set are added for every command), ``run(args) -> int`` does the work.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path
from urllib.parse import quote

from rgdagger import configlib
from rgdagger.atomic import atomic_folder
from rgdagger.cli import (
    Subcommand,
    SubcommandTool,
    add_drive_args,
    add_strict_arg,
    config_overrides,
    file_arg,
    folder_arg,
)
from rgdagger.collect.rules import RULES, make_rule
from rgdagger.config import config_dict, load_config
from rgdagger.errors import ConfigError

os.environ.setdefault("RERUN_ANALYTICS", "off")


# --- replay -----------------------------------------------------------------------------------
def _replay_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "logs", nargs="+", metavar="LOG",
        help="MCAP logs (.mcap, .mcap.partial) or folders searched for them",
    )  # fmt: skip
    p.add_argument(
        "--rrd", metavar="OUT", type=Path, default=None,
        help="write .rrd: a file for one log or --session, else a folder (one file per log); "
        "default without --spawn/--serve: LOG's name with .rrd next to each log "
        "(session.rrd next to the first log with --session)",
    )  # fmt: skip
    p.add_argument(
        "--session", action="store_true",
        help="one recording for all logs, each under iter_NN/<stem> (a tab per log)",
    )  # fmt: skip
    p.add_argument("--spawn", action="store_true", help="open a native Rerun viewer and stream")
    p.add_argument("--viewer-port", type=int, default=9876, help="port of the spawned viewer")
    p.add_argument(
        "--serve", action="store_true",
        help="serve the recordings over gRPC and a web viewer until Ctrl-C",
    )  # fmt: skip
    p.add_argument(
        "--bind", default="127.0.0.1",
        help="address --serve listens on (default localhost only; 0.0.0.0 for all interfaces)",
    )  # fmt: skip
    p.add_argument("--grpc-port", type=int, default=9876, help="gRPC port of --serve")
    p.add_argument("--web-port", type=int, default=9090, help="web viewer port of --serve")
    p.add_argument(
        "--server-memory-limit", default="1GiB",
        help="how much the --serve server buffers for late viewers (e.g. 4GiB, 50%%)",
    )  # fmt: skip
    p.add_argument(
        "--window", type=float, default=30.0, metavar="SECONDS",
        help="history the plots show behind the time cursor (0: the whole log)",
    )  # fmt: skip
    add_strict_arg(p)
    p.add_argument("--batch-steps", type=int, default=512, help="steps per columnar chunk")
    p.add_argument("--quiet", action="store_true", help="no per-log summary lines")


def _check_replay_args(args: argparse.Namespace) -> None:
    """Refuse option values that cannot work, before any log is read."""
    if args.batch_steps < 1:
        raise ConfigError(f"--batch-steps must be >= 1, got {args.batch_steps}")
    if args.window < 0:
        raise ConfigError(f"--window must be >= 0 s, got {args.window}")
    if args.spawn:
        from rgdagger.view.viewer import missing_display  # rerun: only replay needs it

        why = missing_display()
        if why is not None:
            raise ConfigError(
                f"--spawn opens a native Rerun viewer, which needs a display: {why}. Use "
                f"--serve (a web viewer on this machine, for a browser or `rerun URL`) or "
                f"--rrd FILE (open it later with `rerun FILE`)"
            )
    if args.spawn and args.serve and args.viewer_port == args.grpc_port:
        raise ConfigError(
            f"--spawn and --serve both want port {args.grpc_port}: give the viewer another "
            f"with --viewer-port"
        )


def _replay_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import find_logs  # cv2, mcap (the log reader): not for --help
    from rgdagger.evaluate import replay  # rerun: only replay needs it
    from rgdagger.view.entities import log_stem  # rerun, as above
    from rgdagger.view.viewer import start_server  # rerun, as above

    _check_replay_args(args)
    logs = find_logs(args.logs)
    report = None if args.quiet else (lambda s: print(s.summary(), file=sys.stderr))
    options = dict(
        session=args.session, strict=args.strict, window_s=args.window or None,
        batch_steps=args.batch_steps, progress=report,
    )  # fmt: skip
    server = None
    try:
        if args.serve:
            # SIGTERM ends serving as Ctrl-C does, so `finally` stops the server too (it runs
            # in a session of its own: killed unhandled, this process left it running)
            signal.signal(signal.SIGTERM, _terminated)
            server = start_server(
                args.bind, args.grpc_port, args.web_port, args.server_memory_limit
            )
        if args.rrd is not None or args.spawn or server is not None:
            sinks = replay.Sinks(
                rrd=args.rrd, spawn=args.spawn, viewer_port=args.viewer_port,
                grpc_url=server.grpc_url if server is not None else None,
            )  # fmt: skip
            runs = [(logs, sinks)]
        elif args.session:
            runs = [(logs, replay.Sinks(rrd=logs[0].with_name("session.rrd")))]
        else:  # default: LOG.rrd next to each log
            runs = [
                ([log], replay.Sinks(rrd=log.with_name(f"{log_stem(log)}.rrd"))) for log in logs
            ]
        stats = [s for group, out in runs for s in replay.replay_logs(group, out, **options)]
        if server is not None:
            viewer = f"{server.web_url}/?url={quote(server.grpc_url, safe='')}"
            print(
                f"serving {len(stats)} log(s): open {viewer} in a browser, or run "
                f"`rerun {server.grpc_url}`; Ctrl-C stops the server",
                file=sys.stderr,
            )
            serve_until_interrupted(server)
    finally:
        if server is not None:
            server.stop()
    return 0


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is: the same ending as Ctrl-C."""


def _terminated(signum: int, frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # a second SIGTERM kills at once
    raise Terminated()


def serve_until_interrupted(server) -> None:
    """Block while the server runs; Ctrl-C or SIGTERM ends serving normally."""
    try:
        while server.process.poll() is None:
            time.sleep(0.5)
    except KeyboardInterrupt as exc:
        how = " (SIGTERM)" if isinstance(exc, Terminated) else ""
        print(f"stopped serving{how}", file=sys.stderr)


# --- drive ------------------------------------------------------------------------------------
def _drive_args(p: argparse.ArgumentParser) -> None:
    add_drive_args(p, kinds=("test",), novice_required=False)
    p.add_argument(
        "--policy",
        default=None,
        metavar="MODULE:FACTORY",
        help="drive an outside model instead of --novice: imports MODULE (the current folder "
        "first, or a file path/to/x.py) and calls FACTORY() for an object with predict(frame) "
        "-> steering or predict_batch(frames); this RUNS THAT CODE. --algo names its rows "
        "(not one of ours). The protocol: README, 'Outside policies'",
    )


def _drive_policy(args: argparse.Namespace):
    """--policy's outside model (None: --novice's checkpoint drives); exactly one is given."""
    if (args.novice is None) == (args.policy is None):
        raise ConfigError(
            "a test drive needs a model: pass --novice CHECKPOINT or --policy MODULE:FACTORY "
            "(one of them)"
        )
    if args.policy is None:
        return None
    from rgdagger.evaluate.outside import OutsidePolicy, check_label

    check_label(args.algo)
    return OutsidePolicy(args.policy)


def _drive_run(args: argparse.Namespace) -> int:
    from rgdagger.collect.session import DriveJob, run_drive  # cv2, mcap: the camera, the log

    cfg = load_config(args.config, config_overrides(args))
    policy = _drive_policy(args)
    if policy is None:
        make_rule(args.algo, cfg.rules)  # an unknown algorithm name fails before driving
    configlib.warn_novice_config(config_dict(cfg), args.novice)
    job = DriveJob(args.algo, args.iteration, "test", args.novice, policy)
    view = None
    if args.rerun is not None:
        from rgdagger.view.live import open_live  # rerun: only a live view needs it

        view = open_live(args)
    try:
        progress = not args.no_progress and sys.stderr.isatty()
        summary = run_drive(cfg, job, args.out, progress=progress, live=view)
    finally:
        if view is not None:
            view.close()
    km = summary.steps * cfg.sim.dt * cfg.sim.speed_ms / 1000.0
    print(
        f"{args.out}: test drive of {args.algo} iteration {args.iteration}: "
        f"{summary.steps} steps ({km:.2f} km), falls {summary.falls}"
    )
    return 0


# --- report -----------------------------------------------------------------------------------
def _report_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help="drive and test logs, or folders")
    p.add_argument(
        "--out", type=folder_arg("a report folder (DIR)"), required=True, metavar="DIR",
        help="report folder",
    )  # fmt: skip
    add_strict_arg(p)
    p.add_argument(
        "--intervals",
        choices=("bootstrap", "student-t"),
        default="bootstrap",
        help="intervals over seeds: percentile bootstrap of mean and IQM (default), or the "
        "Student-t interval of the mean",
    )
    p.add_argument("--resamples", type=int, default=10_000, metavar="N", help="bootstrap resamples")
    p.add_argument("--stats-seed", type=int, default=0, metavar="S", help="bootstrap seed")


def _report_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import find_logs, index_logs  # cv2, mcap: the log reader
    from rgdagger.evaluate.logs import (  # matplotlib: the maps
        RUN_VARYING,
        RunConfig,
        recorded_configs,
        run_config,
        split_index,
        write_drive_maps,
    )
    from rgdagger.evaluate.stats import IntervalSpec
    from rgdagger.evaluate.tables import write_report  # matplotlib: the plots

    if args.out.exists() and not args.out.is_dir():
        raise ConfigError(f"{args.out}: the report folder is an existing file")

    logs = find_logs(args.logs, include_partial=False)
    index = index_logs(logs, strict=args.strict)
    recorded = recorded_configs(logs)
    cfg = load_config(args.config, args.overrides)
    if args.config or args.overrides:  # the user's config: said where it differs from the logs'
        configlib.warn_config_differs(config_dict(cfg), recorded, ignore=RUN_VARYING)
        given = " ".join([*(f"--config {c}" for c in args.config or ()),
                          *(f"--set {o}" for o in args.overrides)])  # fmt: skip
        run = RunConfig(config_dict(cfg), given)
    else:  # the run's own config, as its logs recorded it (not the built-in defaults)
        run = run_config(recorded)
    train, test = split_index(index.frame)
    seeds = sorted(set(index.frame["seed"].unique().to_list()))
    try:
        spec = IntervalSpec(args.intervals, resamples=args.resamples, seed=args.stats_seed)
    except ValueError as exc:
        raise ConfigError(f"report: {exc}") from None
    from rgdagger.evaluate.budgets import write_budget_report  # matplotlib, as above

    with atomic_folder(args.out) as tmp:  # no half a report under --out (a full disk)
        path = (
            args.out
            / write_report(
                tmp, train, test, run.config, seeds, spec=spec, config_note=run.note()
            ).name
        )
        write_budget_report(tmp, train, test, config_dict(cfg))  # its section of report.md
        maps = write_drive_maps(logs, tmp / "maps")  # damage: index_logs warned or refused
    print(
        f"{path}: {len(logs)} logs, {index.frame.height} steps, seeds {seeds}, "
        f"{len(maps)} drive maps in {args.out / 'maps'}"
    )
    return 0


# --- rescore ----------------------------------------------------------------------------------
def _rescore_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help="logs (or folders) to re-score")
    p.add_argument(
        "--rule",
        default=None,
        metavar="NAME",
        help=f"apply this rule ({', '.join(RULES)}) with the config's [rules] (default: "
        "each log's own rule, as it was driven)",
    )
    p.add_argument(
        "--draws",
        choices=("seed", "logged"),
        default="seed",
        help="the rule's z: rebuilt from the drive's seed, or the logged rule_z",
    )
    p.add_argument(
        "--rules",
        choices=("config", "logged"),
        default="config",
        help="the rule's hyperparameters: the config's [rules], or each log's own (the "
        "thresholds a calibrated drive ran with)",
    )
    p.add_argument(
        "--checkpoint",
        type=file_arg("a checkpoint (CKPT.safetensors)"),
        default=None,
        metavar="CKPT",
        help="also score this novice on the logged frames against expert labels",
    )
    p.add_argument(
        "--attached", action="store_true", help="also score each log's own attached novice"
    )
    p.add_argument(
        "--out",
        type=folder_arg("a folder (DIR)"),
        default=None,
        metavar="DIR",
        help="write rescore.md and rescore.csv here",
    )
    add_strict_arg(p)


def _rescore_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import find_logs  # cv2, mcap: the log reader
    from rgdagger.evaluate.logs import rescore_logs  # cv2, matplotlib: frames, maps
    from rgdagger.evaluate.tables import frame_markdown  # matplotlib: the plots

    cfg = load_config(args.config, args.overrides)
    table = rescore_logs(
        find_logs(args.logs, include_partial=False),
        cfg,
        rule=args.rule,
        draws=args.draws,
        checkpoint=args.checkpoint,
        attached=args.attached,
        out=args.out,
        rules=args.rules,
        strict=args.strict,
    )
    print(frame_markdown(table.with_columns(pl_basename(table))), end="")
    return 0


def pl_basename(table):
    """The file column shortened to its last two path parts, for the terminal."""
    import polars as pl  # polars (~0.2 s): --help needs none of it

    return pl.col("file").map_elements(
        lambda f: "/".join(Path(f).parts[-2:]), return_dtype=pl.String
    )


# --- calibrate --------------------------------------------------------------------------------
def _calibrate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", help="logs (or folders) to calibrate on")
    p.add_argument(
        "--rule", action="append", required=True, metavar="NAME",
        help=f"the rule to calibrate ({', '.join(RULES)}; repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--budget", type=float, required=True, metavar="F",
        help="share of the steps the expert should control (t_full / drive time), e.g. 0.1",
    )  # fmt: skip
    p.add_argument(
        "--iteration", type=int, default=None, metavar="N",
        help="the DAgger iteration the values are for (Vanilla's β_N; default: the logs')",
    )  # fmt: skip
    p.add_argument(
        "--novice", type=file_arg("a checkpoint (CKPT.safetensors)"), default=None,
        metavar="CKPT",
        help="score this novice on the logged frames instead of the logged novice outputs",
    )  # fmt: skip
    p.add_argument(
        "--out", type=file_arg("FILE.toml"), default=None, metavar="FILE.toml",
        help="write the [rules] fragment here, and FILE.md / FILE.csv beside it "
        "(default: the fragment on stdout, the table on stderr)",
    )  # fmt: skip


def _calibrate_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import find_logs  # cv2, mcap: the log reader
    from rgdagger.evaluate.calibrate import calibrate_logs, fragment_text, write_calibration
    from rgdagger.evaluate.tables import frame_markdown  # matplotlib: the plots

    cfg = load_config(args.config, args.overrides)
    logs = find_logs(args.logs, include_partial=False)
    run = calibrate_logs(
        logs, args.rule, args.budget, cfg, iteration=args.iteration, novice=args.novice
    )
    text = fragment_text(run, logs, args.budget)
    table = frame_markdown(run.table.drop("note"))
    cost = ", ".join(f"{k} {v:.2f} s" for k, v in run.seconds.items())
    if args.out is None:
        print(table, file=sys.stderr, end="")
        print(text, end="")
    else:
        written = write_calibration(run, args.out, text)
        print(table, end="")
        print(f"{', '.join(map(str, written))} ({cost})")
    return 0


R = "runs/quick/seed_0"
"""The quick run's first seed: where the examples' logs are."""

COMMANDS: dict[str, Subcommand] = {
    "drive": Subcommand(
        "drive a model on the held-out test track(s); log it",
        _drive_args,
        _drive_run,
        True,
        examples=f"""
            rgdagger-evaluate drive --config configs/quick.toml --algo rg --iteration 1 \\
                --novice {R}/rg/iter_01/novice.safetensors --out {R}/rg/iter_01/test.mcap
            rgdagger-evaluate drive --config configs/quick.toml --algo rg --iteration 1 \\
                --novice {R}/rg/iter_01/novice.safetensors --out test.mcap --rerun serve
        """,
    ),
    "report": Subcommand(
        "tables (Markdown, CSV), plots and report.md from logs",
        _report_args,
        _report_run,
        True,
        examples="""
            rgdagger-evaluate report runs/quick/seed_0 --out runs/quick/report
            rgdagger-evaluate report runs/thesis/seed_* --out runs/thesis/report --resamples 20000
        """,
        description="Folders are searched for logs. The report's Config section is the run's "
        "own config: the one its logs recorded, or --config/--set when given (a warning says "
        "where the logs' differ).",
    ),
    "rescore": Subcommand(
        "what another rule or novice would have done on logged drives",
        _rescore_args,
        _rescore_run,
        True,
        examples=f"""
            rgdagger-evaluate rescore {R} --config configs/quick.toml
            rgdagger-evaluate rescore {R}/rg/iter_01/drive.mcap --rule hg
            rgdagger-evaluate rescore {R}/rg/iter_01/drive.mcap --rules logged --draws logged
            rgdagger-evaluate rescore {R}/rg --checkpoint {R}/rg/iter_01/novice.safetensors
        """,
        description="With no --rule each log is re-scored with its own rule (the expert alone "
        "at iteration 0, the novice alone in a test drive); with the drive's seed and "
        "--rules logged that reproduces the logged controller sequence (agreement 1). A rule "
        "reads only what the log recorded: the expert's label wherever it queries the expert "
        "(BC, Vanilla, Ensemble and test drives query it at every step); Ensemble DAgger and "
        "RG-DAgger + doubt need the novice's variance (logged by drives with an ensemble "
        "novice), SafeDAgger its P(unsafe) (logged by SafeDAgger drives). A log that lacks "
        "an input is refused with what it lacks. --checkpoint / --attached score a novice on "
        "the logged frames instead (or as well).",
    ),
    "calibrate": Subcommand(
        "a rule's thresholds for an expert-time budget, from logs ([rules] TOML + table)",
        _calibrate_args,
        _calibrate_run,
        True,
        examples=f"""
            rgdagger-evaluate calibrate {R}/base/drive.mcap --rule rg --budget 0.1 --iteration 1 \\
                --config configs/quick.toml --out calib.toml
            rgdagger-evaluate calibrate {R}/ensemble/iter_01/drive.mcap --rule ensemble \\
                --budget 0.05 --novice {R}/ensemble/iter_01/novice.safetensors
        """,
    ),
    "replay": Subcommand(
        "replay logs into Rerun (.rrd file, spawned viewer or served over gRPC/web)",
        _replay_args,
        _replay_run,
        config=False,
        examples=f"""
            rgdagger-evaluate replay {R}/rg/iter_01/drive.mcap         # drive.rrd beside it
            rgdagger-evaluate replay {R}/rg --session --rrd rg.rrd
            rgdagger-evaluate replay {R}/rg --serve                     # no display needed
            rgdagger-evaluate replay {R}/rg/iter_01/drive.mcap --spawn  # needs a display
        """,
        description="--spawn opens a native viewer and needs a display; without one use "
        "--serve (a web viewer on localhost: gRPC port 9876, web port 9090) or --rrd FILE. "
        "--serve runs until Ctrl-C or SIGTERM, and stops its server with it.",
    ),
}


TOOL = SubcommandTool("rgdagger-evaluate", __doc__.splitlines()[0], COMMANDS)
build_parser, main = TOOL.build_parser, TOOL.main  # main: the console script rgdagger-evaluate


if __name__ == "__main__":
    sys.exit(main())
