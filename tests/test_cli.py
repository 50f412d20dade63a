"""The shared drive arguments (rgdagger.cli.add_drive_args) of rgdagger-collect,
``rgdagger-evaluate drive`` and ``rgdagger-bridge serve``."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import pytest

from rgdagger.algorithms import ALGORITHMS
from rgdagger.cli import add_drive_args
from rgdagger.collect.__main__ import build_parser as collect_parser
from rgdagger.collect.bridge.cli import build_parser as bridge_parser
from rgdagger.evaluate.__main__ import build_parser as evaluate_parser

DRIVE = ["--algo", "rg", "--iteration", "2", "--novice", "n.safetensors", "--out", "o.mcap"]


def test_every_drive_command_reads_the_same_drive_arguments():
    parsed = [
        collect_parser().parse_args([*DRIVE, "--no-progress"]),
        evaluate_parser().parse_args(["drive", *DRIVE, "--no-progress"]),
        bridge_parser().parse_args(["serve", *DRIVE, "--no-progress"]),
    ]
    for args in parsed:
        assert (args.algo, args.iteration, args.novice, args.out, args.no_progress) == (
            "rg",
            2,
            Path("n.safetensors"),
            Path("o.mcap"),
            True,
        )
    assert [args.kind for args in parsed] == ["train", "test", "train"]
    assert bridge_parser().parse_args(["serve", *DRIVE, "--kind", "test"]).kind == "test"
    assert collect_parser().parse_args([*DRIVE, "--seed", "3"]).seed == 3
    assert not hasattr(bridge_parser().parse_args(["serve", *DRIVE]), "seed")


def test_only_a_test_drive_requires_its_novice():
    base = ["--algo", "bc", "--iteration", "0", "--out", "o.mcap"]
    assert collect_parser().parse_args(base).novice is None
    assert bridge_parser().parse_args(["serve", *base]).novice is None
    # evaluate drive takes --novice or --policy: neither is refused before anything is read
    from rgdagger.evaluate.__main__ import main as evaluate_main

    assert evaluate_parser().parse_args(["drive", *base]).novice is None
    assert evaluate_main(["drive", *base]) == 2


@pytest.mark.parametrize("kinds", [("train",), ("test",), ("train", "test")])
def test_drive_help_names_every_algorithm_and_kind(kinds):
    parser = argparse.ArgumentParser()
    add_drive_args(parser, kinds=kinds)
    text = " ".join(parser.format_help().split())
    assert ", ".join(ALGORITHMS) in text
    assert ("--kind" in text) == (len(kinds) > 1)
    assert ("the model to test" in text) == ("test" in kinds)
    assert ("the previous iteration's novice" in text) == ("train" in kinds)


def test_a_file_closed_by_the_garbage_collector_is_no_warning_for_the_user(capsys):
    from rgdagger.cli import Subcommand, SubcommandTool

    def leak(args) -> int:
        warnings.warn("unclosed file <_io.BufferedReader name='x'>", ResourceWarning, stacklevel=1)
        warnings.warn("a damaged log", UserWarning, stacklevel=1)
        return 0

    tool = SubcommandTool("t", "test", {"go": Subcommand("go", lambda p: None, leak)})
    assert tool.main(["go"]) == 0
    err = capsys.readouterr().err
    assert err == "warning: a damaged log\n"
