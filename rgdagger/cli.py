"""Shared command-line plumbing: one error style, --debug, the --config/--set pair, the
arguments of a drive (--algo/--iteration/--novice/--out) shared by the commands that drive, and
the ``tool COMMAND`` programs (a table of subcommands and one entry point)."""

from __future__ import annotations

import argparse
import logging
import sys
import textwrap
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from rgdagger.algorithms import ALGORITHMS
from rgdagger.atomic import output_problem
from rgdagger.errors import RgDaggerError
from rgdagger.heap import keep_freed_memory


def add_common_args(parser: argparse.ArgumentParser, *, config: bool = True) -> None:
    """Add --debug and (optionally) --config FILE and repeatable --set KEY=VALUE overrides."""
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks and debug logging"
    )
    if config:
        parser.add_argument(
            "--config", metavar="FILE", default=None, action="append",
            type=file_arg("FILE.toml", str),
            help="TOML config (defaults built in); repeatable: a later file (e.g. the [rules] "
            "fragment of `rgdagger-evaluate calibrate`) is merged over the earlier ones",
        )  # fmt: skip
        parser.add_argument(
            "--set",
            dest="overrides",
            metavar="KEY=VALUE",
            action="append",
            default=[],
            help="override a config value, e.g. --set sim.speed_kmh=30 (repeatable)",
        )


# --- paths of the right kind ------------------------------------------------------------------
def path_kind_problem(path: str | Path, expected: str, metavar: str) -> str | None:
    """What is wrong with ``path`` being of the other kind than ``expected`` ("file" or
    "folder"), in words; None when it is of that kind or does not exist (a missing path is
    the reader's to report, with what it looked for)."""
    path = Path(path)
    if expected == "file" and path.is_dir():
        return f"{path}: is a folder, expected {metavar}"
    if expected == "folder" and path.exists() and not path.is_dir():
        return f"{path}: is a file, expected {metavar}"
    return None


def _path_type(expected: str, metavar: str, result: Callable = Path) -> Callable:
    def convert(text: str):
        problem = path_kind_problem(text, expected, metavar)
        if problem is not None:
            raise argparse.ArgumentTypeError(problem)
        return result(text)

    convert.__name__ = metavar  # argparse names the type in its own messages
    return convert


def file_arg(metavar: str = "FILE", result: Callable = Path) -> Callable:
    """argparse type of an input file: a folder is refused as "is a folder, expected FILE";
    the value is ``result(text)`` (a Path unless told)."""
    return _path_type("file", metavar, result)


def folder_arg(metavar: str = "DIR", result: Callable = Path) -> Callable:
    """argparse type of an input folder: a file is refused as "is a file, expected DIR"."""
    return _path_type("folder", metavar, result)


RERUN_MODES = ("serve", "spawn", "connect")
"""The live Rerun views of a drive (``--rerun MODE[=ADDR]``, ``rgdagger.view.live``)."""


class RerunOption(NamedTuple):
    """``--rerun MODE[=ADDR]``, parsed: the mode and its address (None: the default)."""

    mode: str
    addr: str | None


def rerun_option(text: str) -> RerunOption:
    """Parse ``serve``, ``spawn``, ``connect`` with an optional ``=ADDR`` (argparse's type)."""
    mode, sep, addr = text.partition("=")
    if mode not in RERUN_MODES:
        raise argparse.ArgumentTypeError(
            f"{text!r}: give serve, spawn or connect, optionally with =ADDR "
            f"(serve=HOST:PORT, spawn=PORT, connect=URL or HOST:PORT)"
        )
    if sep and not addr:
        raise argparse.ArgumentTypeError(f"{text!r}: an empty address after '='")
    return RerunOption(mode, addr or None)


class _DriveHelp(NamedTuple):
    algo: str
    iteration: str
    novice: str
    out: str


_DRIVE_HELP: dict[tuple[str, ...], _DriveHelp] = {
    ("train",): _DriveHelp(
        "decision rule: {names} (default bc)",
        "DAgger iteration: 0 = base track, expert only",
        "the previous iteration's novice",
        "the log to write",
    ),
    ("test",): _DriveHelp(
        "the algorithm the model belongs to, recorded in the log: {names} (default bc)",
        "the model's DAgger iteration (recorded in the log)",
        "the model to test",
        "the test-drive log to write",
    ),
    ("train", "test"): _DriveHelp(
        "decision rule: {names} (default bc; with --kind test: the algorithm the model belongs to)",
        "DAgger iteration: 0 = base track, expert only (with --kind test: the model's)",
        "the previous iteration's novice, or with --kind test the model to test",
        "the log to write",
    ),
}
"""Help texts of the drive arguments, by the kinds of drive a command makes."""


def add_drive_args(
    parser: argparse.ArgumentParser,
    *,
    kinds: tuple[str, ...] = ("train",),
    seed: bool = True,
    novice_required: bool | None = None,
) -> None:
    """Add the arguments of one drive: --algo, --iteration, --novice, --out, --no-progress,
    the live view (--rerun, --rerun-web-port, --rerun-memory-limit), and --seed (``seed``)
    and --kind (when ``kinds`` has both).

    ``kinds`` are the drives the command makes: ``("train",)`` a collection (iteration >= 1
    needs --novice), ``("test",)`` a held-out test drive (--novice required), ``("train",
    "test")`` either, chosen by --kind. ``args.kind`` is set in every case.
    ``novice_required`` overrides whether --novice is required (None: for a test drive
    only), for a command that takes the model another way too (``--policy``).
    """
    text = _DRIVE_HELP[kinds]
    parser.add_argument(
        "--algo",
        default="bc",
        metavar="NAME",
        help=text.algo.format(names=", ".join(ALGORITHMS)),
    )
    parser.add_argument("--iteration", type=int, required=True, metavar="N", help=text.iteration)
    parser.add_argument(
        "--novice",
        type=file_arg("CHECKPOINT.safetensors"),
        required=kinds == ("test",) if novice_required is None else novice_required,
        default=None,
        metavar="CHECKPOINT",
        help=f"{text.novice} (.safetensors + .json card)",
    )
    if len(kinds) > 1:
        parser.add_argument(
            "--kind",
            choices=kinds,
            default=kinds[0],
            help="a collection (train) or a held-out test drive (test)",
        )
    else:
        parser.set_defaults(kind=kinds[0])
    parser.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.mcap",
        help=f"{text.out} (FILE.mcap.partial until complete)",
    )
    if seed:
        parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--rerun",
        type=rerun_option,
        default=None,
        metavar="serve|spawn|connect[=ADDR]",
        help="watch the drive live in Rerun (the replay's entities and layout; the log is the "
        "same as without it): serve[=HOST:PORT] a web viewer on localhost (gRPC port 9876), "
        "spawn[=PORT] a native viewer, connect[=URL] to a running one "
        "(default rerun+http://127.0.0.1:9876/proxy)",
    )
    parser.add_argument(
        "--rerun-web-port", type=int, default=9090, metavar="PORT",
        help="web viewer port of --rerun serve (default 9090)",
    )  # fmt: skip
    parser.add_argument(
        "--rerun-memory-limit", default="1GiB", metavar="SIZE",
        help="what the viewer side keeps, oldest dropped first (--rerun serve: the server; "
        "spawn: the viewer; e.g. 500MiB, 25%%; default 1GiB)",
    )  # fmt: skip


STRICT_HELP = (
    "refuse any damaged or incomplete log (default: read what verifies, and warn what was skipped)"
)
"""The one wording of --strict: every command that reads logs takes it, with this meaning."""


def add_strict_arg(parser: argparse.ArgumentParser) -> None:
    """Add --strict (see STRICT_HELP): the damage policy shared by every log-reading command."""
    parser.add_argument("--strict", action="store_true", help=STRICT_HELP)


def config_overrides(args: argparse.Namespace) -> list[str]:
    """The --set overrides, then ``seed=S`` when --seed S was given (it wins)."""
    return [*args.overrides, *([f"seed={args.seed}"] if args.seed is not None else [])]


def run_main(
    main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None
) -> int:
    """Run a command's main: user errors become one `error:` line and exit status 2, and
    warnings one `warning:` line each (every command, not only the ``tool COMMAND`` ones).

    With --debug anywhere on the command line, exceptions propagate with their traceback.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    keep_freed_memory()
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO, format="%(levelname)s: %(message)s"
    )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            # a file the garbage collector closes is the developer's business, as in Python's
            # default filters, not a warning the user must read (--debug shows them)
            warnings.simplefilter("default" if debug else "ignore", ResourceWarning)
            if not debug:
                warnings.showwarning = _show_warning
            return int(main(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except (RgDaggerError, FileNotFoundError, PermissionError) as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only one, a folder or file in the way
        if debug:
            raise
        problem = output_problem(exc)
        if problem is None:
            return _internal_error(exc)
        print(f"error: {problem}", file=sys.stderr)
        return 2
    except Exception as exc:  # an internal bug: say so, point at --debug
        if debug:
            raise
        return _internal_error(exc)


def _internal_error(exc: BaseException) -> int:
    """An internal bug: one line that says so and points at --debug; exit status 1."""
    print(
        f"internal error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
        file=sys.stderr,
    )
    return 1


class Subcommand(NamedTuple):
    """One ``tool COMMAND``: its help line, its arguments and what it runs."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    config: bool = False
    """Whether the command takes --config FILE / --set KEY=VALUE."""
    examples: str = ""
    """Command lines shown under "examples:" in its --help, one per line (a trailing ``\\``
    continues a line); the first also goes into the tool's own --help."""
    description: str = ""
    """More about the command (its defaults, what it needs) after the help line in --help."""


def _fill(text: str) -> str:
    """Paragraphs (blank-line separated) wrapped at 88 columns, for a raw --help text."""
    return "\n\n".join(
        textwrap.fill(" ".join(p.split()), 88, break_on_hyphens=False) for p in text.split("\n\n")
    )


def _first_example(examples: str) -> str:
    """The first command line of ``examples`` with its continuation lines."""
    lines = textwrap.dedent(examples).strip("\n").splitlines()
    end = next((i for i, line in enumerate(lines) if not line.endswith("\\")), len(lines) - 1)
    return "\n".join(lines[: end + 1])


def examples_epilog(examples: str) -> str | None:
    """The ``examples:`` block of a --help (None when there are none)."""
    lines = [line for line in textwrap.dedent(examples).strip("\n").splitlines()]
    return "examples:\n" + "\n".join(f"  {line}" for line in lines) if lines else None


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


@dataclass(frozen=True)
class SubcommandTool:
    """A ``tool COMMAND`` program (rgdagger-datasets, -evaluate, -bridge): its parser, one
    sub-parser per entry of ``commands``, and its entry point."""

    prog: str
    description: str
    commands: dict[str, Subcommand]

    def build_parser(self) -> argparse.ArgumentParser:
        """One sub-parser per command (each with --debug, and --config/--set), each with its
        examples; the tool's --help shows the first example of every command."""
        firsts = [_first_example(c.examples) for c in self.commands.values() if c.examples]
        parser = argparse.ArgumentParser(
            prog=self.prog,
            description=self.description,
            formatter_class=argparse.RawDescriptionHelpFormatter,
            epilog=examples_epilog("\n".join(firsts)),
        )
        sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
        for name, cmd in self.commands.items():
            text = _fill(cmd.help[:1].upper() + cmd.help[1:] + ".")
            if cmd.description:
                text += "\n\n" + _fill(cmd.description)
            p = sub.add_parser(
                name,
                help=cmd.help,
                description=text,
                epilog=examples_epilog(cmd.examples),
                formatter_class=argparse.RawDescriptionHelpFormatter,
            )
            add_common_args(p, config=cmd.config)
            cmd.add_arguments(p)
            p.set_defaults(_run=cmd.run)
        return parser

    def run(self, argv: Sequence[str] | None) -> int:
        """Parse and run the chosen command (``run_main`` prints its warnings as one
        ``warning:`` line each)."""
        args = self.build_parser().parse_args(argv)
        return int(args._run(args) or 0)

    def main(self, argv: Sequence[str] | None = None) -> int:
        """The console script: user errors as one line, tracebacks only with --debug."""
        return run_main(self.run, argv)
