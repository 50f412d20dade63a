"""``rgdagger-datasets COMMAND``: inspect, repair, index, select, build, verify.

Subcommands live in ``COMMANDS`` (name -> Subcommand(help, add_arguments, run)); a stage adds
its own (e.g. index, build) by adding an entry.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence

from rgdagger import configlib
from rgdagger.cli import Subcommand, SubcommandTool, add_strict_arg, file_arg, folder_arg
from rgdagger.config.datasets import BuildConfig, SelectConfig
from rgdagger.datasets import select as sel
from rgdagger.errors import ConfigError, RgDaggerError

# The commands that read logs import the log stack (cv2, mcap, protobuf schemas) inside their
# run functions: at module level it would add ~0.5 s to every --help.


LOG_FILE = file_arg("FILE.mcap", str)
"""A log argument: one file (a folder is refused as "is a folder, expected FILE.mcap")."""
SET_FOLDER = folder_arg("a training set folder (DIR)", str)
"""A training set argument: a folder (a file is refused as "is a file, expected ...")."""


def _positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _for_each(args: argparse.Namespace, names: Sequence[str], report, sep: str = "\n") -> int:
    """Print ``report(name)`` -> (text, ok) for each name, ``sep`` between them. One name's
    error is printed and counted and the rest still run; exit 2 if any failed or was not ok."""
    failed = 0
    for i, name in enumerate(names):
        try:
            text, ok = report(name)
        except RgDaggerError as exc:
            if args.debug:
                raise
            print(f"error: {exc}", file=sys.stderr)
            failed += 1
            continue
        print((sep if i else "") + text)
        failed += not ok
    return 2 if failed else 0


# --- info --------------------------------------------------------------------------------------
def _info_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "files", nargs="+", metavar="FILE", type=LOG_FILE, help="MCAP logs (.mcap or .mcap.partial)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object per file")
    add_strict_arg(p)


def _info_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.info import format_summary, summarize  # cv2, mcap: log stack
    from rgdagger.datasets.log import LogReader  # cv2, mcap: log stack

    def report(name: str) -> tuple[str, bool]:
        with LogReader(name, allow_damaged=not args.strict) as reader:
            summary = summarize(reader)
        text = json.dumps(summary, sort_keys=True) if args.json else format_summary(summary)
        return text, True

    return _for_each(args, args.files, report, sep="" if args.json else "\n")


# --- recover -----------------------------------------------------------------------------------
def _recover_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "file",
        metavar="FILE",
        type=LOG_FILE,
        help="incomplete or damaged log, e.g. drive.mcap.partial",
    )
    p.add_argument(
        "-o", "--output", default=None,
        help="where to write (default: FILE without .partial, or STEM.recovered.mcap)",
    )  # fmt: skip
    p.add_argument("--force", action="store_true", help="overwrite an existing output")


def _recover_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.recover import recover  # cv2, mcap: log stack

    result = recover(args.file, args.output, force=args.force)
    print(result.summary())
    return 0


# --- index / select / build (helper "datasets") -----------------------------------------------
def _cache_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cache-dir", default=None, metavar="DIR",
        help="index cache (default: $RGDAGGER_CACHE_DIR/index or ~/.cache/rgdagger/index)",
    )  # fmt: skip
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the cache")
    add_strict_arg(p)


def _index_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", type=LOG_FILE, help="MCAP logs")
    p.add_argument(
        "--out", default=None, metavar="FILE.parquet", type=file_arg("FILE.parquet", str),
        help="write the index here",
    )  # fmt: skip
    _cache_args(p)


def _index_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import index_logs, write_index  # cv2, mcap: log stack

    index = index_logs(
        args.logs, cache_dir=args.cache_dir, use_cache=not args.no_cache, strict=args.strict
    )
    for s in index.logs:
        state = "cached" if s.cached else "indexed"
        print(f"{s.file}: {s.steps} steps, {s.algorithm} iteration {s.iteration} ({s.kind}), "
              f"{state}, sha256 {s.sha256[:12]}")  # fmt: skip
    if args.out:
        print(f"wrote {write_index(index, args.out)} ({len(index)} rows)")
    else:
        print(index.frame)
    return 0


def _filter_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--select",
        dest="selection",
        required=True,
        choices=list(sel.SELECTIONS),
        help="named selection (the algorithm): which labelled steps are kept",
    )
    g = p.add_argument_group("filters (override the config's [select] table)")
    g.add_argument(
        "--upto",
        type=int,
        default=None,
        metavar="N",
        help="aggregate iterations 0..N (default: the newest in the logs)",
    )
    g.add_argument("--iterations", default=None, metavar="LIST", help="only these, e.g. 0,2-4")
    g.add_argument("--tracks", default=None, metavar="ID,...", help="only these track ids")
    g.add_argument("--controller", default=None, choices=["any", "expert", "novice"])
    g.add_argument(
        "--time",
        action="append",
        default=None,
        metavar="START:END",
        help="sim-time window [START, END) in s (repeatable: any of them)",
    )
    g.add_argument(
        "--track-time",
        action="append",
        default=None,
        metavar="START:END",
        help="window of time since the track start, s (repeatable)",
    )
    g.add_argument(
        "--range",
        dest="ranges",
        action="append",
        default=None,
        metavar="COL=LOW:HIGH",
        help="inclusive range of a column, e.g. signal_lane=0.3: (repeatable)",
    )
    g.add_argument(
        "--drop-after-takeover",
        type=int,
        default=None,
        metavar="K",
        help="drop the first K expert steps of each takeover (reaction lag)",
    )
    g.add_argument(
        "--add-before-takeover",
        type=int,
        default=None,
        metavar="N",
        help="add the N queried steps before each takeover",
    )
    g.add_argument("--falls", default=None, choices=["keep", "exclude", "only"])
    g.add_argument(
        "--dedup",
        action="store_true",
        default=None,
        help="drop near-identical consecutive rows (same pose and label cells)",
    )
    g.add_argument(
        "--where",
        default=None,
        metavar="SQL",
        help='extra condition, a polars SQL expression, e.g. "signal_lane > 0.3 AND NOT fall"',
    )
    p.add_argument(
        "--config",
        default=None,
        action="append",
        metavar="FILE",
        type=file_arg("FILE.toml", str),
        help="TOML with [select] and [build] tables (other tables are ignored; repeatable: "
        "merged in order)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override, e.g. --set select.falls=exclude (repeatable)",
    )
    _cache_args(p)


_TABLES = {"select": SelectConfig, "build": BuildConfig}
"""The config tables select and build read (--config's other tables are ignored)."""


def _config_tables(args: argparse.Namespace) -> dict:
    data: dict = {}
    for path in configlib.config_paths(args.config):  # --config given more than once: merged
        data = configlib.merge(data, configlib.read_toml(path))
    tables = {k: dict(data.get(k, {})) for k in ("select", "build")}
    for text in args.overrides:
        key, value = configlib.parse_override(text)
        section, _, rest = key.partition(".")
        if section not in tables or not rest:
            raise ConfigError(f"--set {text}: keys start with select. or build.")
        configlib.check_override_key(_TABLES[section], rest, text, prefix=f"{section}.")
        configlib._set_dotted(tables[section], rest, value)
    return tables


def _warn_config_differs(tables: dict, logs: Sequence[str], names: Sequence[str]) -> None:
    """Warn when the ``names`` tables of this command's config (files and --set, not its
    filter flags) differ from those recorded in the logs' metadata."""
    from rgdagger.datasets.log import read_metadata  # cv2, mcap: log stack

    ours = {n: configlib.to_dict(configlib.from_dict(_TABLES[n], tables[n], n)) for n in names}
    recorded = {}
    for log in logs:
        try:
            config = read_metadata(log).config
        except (RgDaggerError, OSError):  # the index reports what cannot be read
            continue
        recorded[str(log)] = {n: config[n] for n in names if n in config} or None
    configlib.warn_config_differs(ours, recorded)


def _select_config(args: argparse.Namespace, table: dict):
    flags = {
        "upto": args.upto,
        "iterations": sel.parse_int_list(args.iterations) if args.iterations is not None else None,
        "tracks": tuple(t for t in args.tracks.split(",") if t) if args.tracks else None,
        "controller": args.controller,
        "time": tuple(sel.parse_window(w) for w in args.time) if args.time else None,
        "track_time": tuple(sel.parse_window(w) for w in args.track_time)
        if args.track_time
        else None,
        "ranges": dict(sel.parse_range(r) for r in args.ranges) if args.ranges else None,
        "drop_after_takeover": args.drop_after_takeover,
        "add_before_takeover": args.add_before_takeover,
        "falls": args.falls,
        "dedup": args.dedup,
        "where": args.where,
    }
    merged = dict(table, **{k: v for k, v in flags.items() if v is not None})
    return sel.config_from_mapping(merged, "select")


def _select_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG", type=LOG_FILE, help="MCAP logs")
    _filter_args(p)
    p.add_argument(
        "--out", default=None, metavar="FILE.parquet", type=file_arg("FILE.parquet", str),
        help="write the selected rows",
    )  # fmt: skip


def _select_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.index import LogIndex, index_logs, write_index  # cv2, mcap: log stack

    cfg = _select_config(args, _config_tables(args)["select"])
    index = index_logs(
        args.logs, cache_dir=args.cache_dir, use_cache=not args.no_cache, strict=args.strict
    )
    result = sel.select(index.frame, args.selection, cfg)
    print(result.report())
    if args.out:
        print(f"wrote {write_index(LogIndex(result.frame, index.logs), args.out)}")
    return 0


def _build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "logs", nargs="*", metavar="LOG", type=LOG_FILE, help="MCAP logs (as for index and select)"
    )
    p.add_argument(
        "--logs", dest="logs_option", nargs="+", default=[], metavar="LOG", type=LOG_FILE,
        help=argparse.SUPPRESS,  # deprecated: the logs used to follow --logs
    )  # fmt: skip
    p.add_argument(
        "--out", required=True, metavar="DIR", type=SET_FOLDER, help="training set directory"
    )
    _filter_args(p)
    g = p.add_argument_group("build (override the config's [build] table)")
    g.add_argument("--members", type=int, default=None, metavar="K", help="bootstrap members")
    g.add_argument("--parts", type=int, default=None, metavar="K", help="bootstrap parts")
    g.add_argument("--seed", type=int, default=None, help="bootstrap seed")
    g.add_argument("--threads", type=int, default=None,
                   help="decoding threads (build.threads; default: the thread rule)")  # fmt: skip
    g.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        type=SET_FOLDER,
        help="copy already decoded frames from this set (default: --out if a set)",
    )
    g.add_argument("--no-reuse", action="store_true", help="decode every frame")
    g.add_argument(
        "--hash-frames", action="store_true", default=None,
        help="also record frames_sha256, the sha256 of frames.npy (about +25%% time at 66x200)",
    )  # fmt: skip
    g.add_argument("--no-progress", action="store_true", help="no progress bar")


def _build_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.build import build_dataset  # cv2, mcap: log stack

    logs = [*args.logs, *args.logs_option]
    if not logs:
        raise ConfigError(
            "build: give the MCAP logs to build from (rgdagger-datasets build LOG...)"
        )
    if args.logs_option:
        warnings.warn(
            "build --logs LOG... is deprecated: give the logs as positionals, as for index and "
            "select (rgdagger-datasets build LOG... --select NAME --out DIR)",
            FutureWarning, stacklevel=1,
        )  # fmt: skip
    tables = _config_tables(args)
    cfg = _select_config(args, tables["select"])
    flags = {"members": args.members, "parts": args.parts, "seed": args.seed,
             "threads": args.threads, "hash_frames": args.hash_frames}  # fmt: skip
    build_table = dict(tables["build"], **{k: v for k, v in flags.items() if v is not None})
    build_cfg = configlib.from_dict(BuildConfig, build_table, "build")
    _warn_config_differs(tables, logs, ["select", "build"])
    reuse = False if args.no_reuse else (args.reuse if args.reuse is not None else True)
    result = build_dataset(
        logs, args.out, args.selection, cfg, build_cfg, reuse=reuse,
        cache_dir=args.cache_dir, use_cache=not args.no_cache, strict=args.strict,
        progress=not args.no_progress and sys.stderr.isatty(),
    )  # fmt: skip
    print(result.summary())
    return 0


# --- verify ------------------------------------------------------------------------------------
def _verify_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "sets", nargs="+", metavar="DIR", type=SET_FOLDER, help="training set directories (first)"
    )
    p.add_argument(
        "--decode", action="store_true",
        help="also re-decode every frame from its log and compare (the logs must be readable)",
    )  # fmt: skip
    p.add_argument(
        "--logs", nargs="+", default=(), metavar="LOG",
        help="where the source logs are now, if moved (matched by sha256); implies --decode; "
        "give the DIRs before it",
    )  # fmt: skip
    p.add_argument("--threads", type=_positive_int, default=2, help="decoding threads (default 2)")


def _verify_run(args: argparse.Namespace) -> int:
    from rgdagger.datasets.verify import verify_dataset  # cv2, mcap: log stack

    def report(root: str) -> tuple[str, bool]:
        checked = verify_dataset(
            root, decode=args.decode or bool(args.logs), logs=args.logs,
            threads=args.threads, progress=sys.stderr.isatty(),
        )  # fmt: skip
        return checked.table(), checked.ok

    return _for_each(args, args.sets, report)


R = "runs/quick/seed_0"
"""The quick run's first seed: where the examples' logs are."""

COMMANDS: dict[str, Subcommand] = {
    "info": Subcommand(
        "channels, tracks, duration, expert/novice split, falls, metadata",
        _info_args,
        _info_run,
        examples=f"""
            rgdagger-datasets info {R}/base/drive.mcap
            rgdagger-datasets info --json {R}/rg/iter_01/drive.mcap {R}/rg/iter_01/test.mcap
        """,
    ),
    "recover": Subcommand(
        "rewrite a crashed .partial (or damaged) log as a complete indexed file",
        _recover_args,
        _recover_run,
        examples=f"""
            rgdagger-datasets recover {R}/rg/iter_01/drive.mcap.partial
            rgdagger-datasets recover damaged.mcap -o repaired.mcap
        """,
    ),
    "index": Subcommand(
        "logs -> one Parquet table, a row per step (cached)",
        _index_args,
        _index_run,
        examples=f"""
            rgdagger-datasets index {R}/base/drive.mcap {R}/rg/iter_01/drive.mcap --out s.parquet
        """,
    ),
    "select": Subcommand(
        "count (and optionally write) the steps a selection keeps, filter by filter",
        _select_args,
        _select_run,
        examples=f"""
            rgdagger-datasets select {R}/base/drive.mcap {R}/rg/iter_01/drive.mcap --select rg
            rgdagger-datasets select {R}/rg/iter_01/drive.mcap --select rg --falls exclude \\
                --where "signal_lane > 0.3" --out rows.parquet
        """,
    ),
    "build": Subcommand(
        "decode the selected frames into a training set (frames.npy, manifest, dataset.json)",
        _build_args,
        _build_run,
        examples=f"""
            rgdagger-datasets build {R}/base/drive.mcap --config configs/quick.toml \\
                --select bc --members 3 --parts 3 --out {R}/base/data
            rgdagger-datasets build {R}/base/drive.mcap {R}/rg/iter_01/drive.mcap \\
                --config configs/quick.toml --select rg --reuse {R}/base/data \\
                --out {R}/rg/iter_01/data
        """,
        description="The logs come first, as for index and select (--logs LOG... still works "
        "but is deprecated).",
    ),
    "verify": Subcommand(
        "check a built set: shape, fingerprint, frames_sha256, and (--decode) frames = logs",
        _verify_args,
        _verify_run,
        examples=f"""
            rgdagger-datasets verify {R}/base/data {R}/rg/iter_01/data
            rgdagger-datasets verify {R}/rg/iter_01/data --decode
        """,
    ),
}


TOOL = SubcommandTool("rgdagger-datasets", __doc__.splitlines()[0], COMMANDS)
build_parser, main = TOOL.build_parser, TOOL.main  # main: the console script rgdagger-datasets


if __name__ == "__main__":
    sys.exit(main())
