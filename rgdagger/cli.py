"""Shared command-line plumbing: one error style, --debug, and the --config/--set pair."""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from collections.abc import Callable, Sequence
from typing import NamedTuple

from rgdagger.errors import RgDaggerError


def add_common_args(parser: argparse.ArgumentParser, *, config: bool = True) -> None:
    """Add --debug and (optionally) --config FILE and repeatable --set KEY=VALUE overrides."""
    parser.add_argument(
        "--debug", action="store_true", help="show full tracebacks and debug logging"
    )
    if config:
        parser.add_argument(
            "--config", metavar="FILE", default=None, help="TOML config (defaults built in)"
        )
        parser.add_argument(
            "--set",
            dest="overrides",
            metavar="KEY=VALUE",
            action="append",
            default=[],
            help="override a config value, e.g. --set sim.speed_kmh=30 (repeatable)",
        )


def run_main(
    main: Callable[[Sequence[str] | None], int | None], argv: Sequence[str] | None = None
) -> int:
    """Run a command's main: user errors become one `error:` line and exit status 2.

    With --debug anywhere on the command line, exceptions propagate with their traceback.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args
    logging.basicConfig(
        level=logging.DEBUG if debug else logging.INFO, format="%(levelname)s: %(message)s"
    )
    try:
        return int(main(args) or 0)
    except KeyboardInterrupt:
        if debug:
            raise
        print("interrupted", file=sys.stderr)
        return 130
    except (RgDaggerError, FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # an internal bug: say so, point at --debug
        if debug:
            raise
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


def subcommand_parser(
    prog: str, description: str, commands: dict[str, Subcommand]
) -> argparse.ArgumentParser:
    """A parser with one sub-parser per command (each with --debug, and --config/--set)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, cmd in commands.items():
        p = sub.add_parser(name, help=cmd.help, description=cmd.help)
        add_common_args(p, config=cmd.config)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"warning: {message}", file=sys.stderr)


def run_subcommand(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse and run the chosen command; warnings print as one ``warning:`` line."""
    args = parser.parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        if not args.debug:
            warnings.showwarning = _show_warning
        return int(args._run(args) or 0)
