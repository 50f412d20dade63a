"""The commands' shared plumbing (rgdagger.cli): the drive arguments of rgdagger-collect,
``rgdagger-evaluate drive`` and ``rgdagger-bridge serve``; the help of every command; paths of
the wrong kind; --set keys; make iter; build's logs; the config-differs warnings; replay's
--spawn and --serve; each through the real command-line entry."""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest

from rgdagger.algorithms import ALGORITHMS
from rgdagger.cli import add_drive_args
from rgdagger.collect.__main__ import build_parser as collect_parser
from rgdagger.collect.__main__ import main as collect_main
from rgdagger.collect.bridge.cli import TOOL as BRIDGE
from rgdagger.collect.bridge.cli import build_parser as bridge_parser
from rgdagger.datasets.__main__ import TOOL as DATASETS
from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.evaluate.__main__ import TOOL as EVALUATE
from rgdagger.evaluate.__main__ import build_parser as evaluate_parser
from rgdagger.evaluate.__main__ import main as evaluate_main
from rgdagger.experiment.__main__ import TOOL as EXPERIMENT
from rgdagger.experiment.__main__ import main as experiment_main
from rgdagger.train.__main__ import main as train_main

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


# --- the commands' help: installed names, examples, descriptions (#17 "Commands") -------------

ROOT = Path(__file__).resolve().parents[1]
TOOLS = {"rgdagger-datasets": DATASETS, "rgdagger-evaluate": EVALUATE,
         "rgdagger-bridge": BRIDGE, "rgdagger-experiment": EXPERIMENT}  # fmt: skip


def help_text(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--help"])
    assert exit_.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("name", sorted(TOOLS))
def test_usage_lines_name_the_installed_command_and_every_subcommand_has_examples(name, capsys):
    # before: "usage: python -m rgdagger.datasets [-h] COMMAND ..." and no examples
    tool = TOOLS[name]
    text = help_text(tool.main, [], capsys)
    assert text.startswith(f"usage: {name} ") and "python -m" not in text
    assert "examples:" in text
    for command, sub in tool.commands.items():
        text = help_text(tool.main, [command], capsys)
        assert text.startswith(f"usage: {name} {command} "), command
        assert "examples:" in text and f"  {name} {command}" in text, command
        # the first example of every command is in the tool's own help
        first = sub.examples.strip().splitlines()[0].strip()
        assert first in help_text(tool.main, [], capsys)


def test_train_and_collect_help(capsys):
    text = help_text(train_main, [], capsys)
    assert text.startswith("usage: rgdagger-train (--data DIR | --random-init) --out FILE")
    assert "required unless --random-init" in text and "examples:" in text
    text = " ".join(help_text(collect_main, [], capsys).split())
    assert "needs the human extra: pip install 'rgdagger[human]'" in text
    assert "needs the carracing extra: pip install 'rgdagger[carracing]'" in text
    assert "--autostart" in text


def test_the_bridge_commands_describe_themselves_with_their_defaults(capsys):
    serve = " ".join(help_text(BRIDGE.main, ["serve"], capsys).split())
    assert "listens on 127.0.0.1:7447 (--bind, --port)" in serve
    assert "30 s (--timeout) and 16 MiB (--max-message-mib)" in serve
    client = " ".join(help_text(BRIDGE.main, ["client"], capsys).split())
    assert "at 127.0.0.1:7447 (--host, --port)" in client and "120 s" in client


def test_train_without_data_says_what_it_needs(tmp_path, capsys):
    assert train_main(["--out", str(tmp_path / "n.safetensors")]) == 2
    assert capsys.readouterr().err == "error: --data DIR is required (or --random-init)\n"


# --- a path of the wrong kind says so ---------------------------------------------------------


def test_a_path_of_the_wrong_kind_says_so(tmp_path, capsys):
    folder, log, ckpt = tmp_path / "logs", tmp_path / "a.mcap", tmp_path / "n.safetensors"
    folder.mkdir()
    log.write_bytes(b"")
    ckpt.write_bytes(b"")
    cases = [
        # before: "error: logs: no such log file"
        (datasets_main, ["info", str(folder)], f"{folder}: is a folder, expected FILE.mcap"),
        (datasets_main, ["recover", str(folder)], f"{folder}: is a folder, expected FILE.mcap"),
        (datasets_main, ["build", str(folder), "--select", "bc", "--out", str(tmp_path / "d")],
         f"{folder}: is a folder, expected FILE.mcap"),
        (datasets_main, ["build", str(log), "--select", "bc", "--out", str(log)],
         f"{log}: is a file, expected a training set folder (DIR)"),
        # before: "error: a.mcap: not a training set (no dataset.json)"
        (datasets_main, ["verify", str(log)], f"{log}: is a file, expected a training set folder"),
        # before: "error: a.mcap: training set directory not found"
        (train_main, ["--data", str(log), "--out", str(ckpt)],
         f"{log}: is a file, expected a training set folder (DIR)"),
        (train_main, ["--data", str(folder), "--out", str(folder)],
         f"{folder}: is a folder, expected FILE.safetensors"),
        (train_main, ["--random-init", "--out", str(ckpt), "--config", str(folder)],
         f"{folder}: is a folder, expected FILE.toml"),
        # before: "error: logs: checkpoint file not found"
        (evaluate_main, ["drive", "--iteration", "0", "--novice", str(folder), "--out",
                         str(tmp_path / "t.mcap")],
         f"{folder}: is a folder, expected CHECKPOINT.safetensors"),
        (evaluate_main, ["report", str(folder), "--out", str(log)],
         f"{log}: is a file, expected a report folder (DIR)"),
        (collect_main, ["--iteration", "1", "--novice", str(folder), "--out", str(log)],
         f"{folder}: is a folder, expected CHECKPOINT.safetensors"),
    ]  # fmt: skip
    for main, argv, message in cases:
        with pytest.raises(SystemExit) as exit_:
            main(argv)
        err = capsys.readouterr().err
        assert exit_.value.code == 2, argv
        assert message in err and "not found" not in err, (argv, err)


def test_a_bad_set_key_names_the_set_argument_through_the_commands(tmp_path, capsys):
    conf = tmp_path / "c.toml"
    conf.write_text("seed = 2\n")
    out = str(tmp_path / "n.safetensors")
    assert train_main(["--random-init", "--out", out, "--config", str(conf),
                       "--set", "train.membres=2"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert err == (
        "error: --set train.membres=2: unknown key 'train.membres'; did you mean train.members?\n"
    )
    assert datasets_main(["select", str(tmp_path / "x.mcap"), "--select", "bc",
                          "--set", "select.fals=exclude"]) == 2  # fmt: skip
    assert "--set select.fals=exclude: unknown key 'select.fals'; did you mean select.falls?" in (
        capsys.readouterr().err
    )


# --- make iter: an unknown algorithm or iteration lists the valid ones -------------------------


def test_make_iter_with_an_unknown_algorithm_or_iteration_lists_the_valid_ones(tmp_path, capsys):
    quick = str(ROOT / "configs/quick.toml")
    assert experiment_main(["plan", "--config", quick, "iter-x-1"]) == 2
    assert capsys.readouterr().err == (
        "error: unknown algorithm 'x' (ALGO=): this config plans bc, ensemble, hg, rg, "
        "rg_doubt, safe, vanilla\n"
    )
    assert experiment_main(["plan", "--config", quick, "iter-rg-7"]) == 2
    assert "rg has no iteration '7' (N=): this config plans iterations 0..2" in (
        capsys.readouterr().err
    )
    # through make itself (before: "make: *** No rule to make target 'iter-x-1'.  Stop."); a
    # fresh stamp stands for the venv's, so make installs nothing
    stamp = tmp_path / "stamp"
    stamp.touch()
    done = subprocess.run(
        ["make", "--no-print-directory", "iter", "ALGO=x", "N=1", f"PY={sys.executable}",
         f"STAMP={stamp}", f"RUNS={tmp_path / 'runs'}"],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode != 0
    assert "unknown algorithm 'x' (ALGO=): this config plans bc, ensemble" in done.stderr
    assert not (tmp_path / "runs").exists()  # refused before anything was planned or made


# --- a tiny run through the real commands: build's logs, warnings, train's messages ------------


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("run")
    conf = root / "tiny.toml"
    conf.write_text(
        "[tracks]\nbase_seconds = 4.0\ntest_seconds = 2.0\n[train]\nepochs = 1\nwarm_start = true\n"
    )
    log = root / "base" / "drive.mcap"
    assert collect_main(["--config", str(conf), "--iteration", "0", "--out", str(log),
                         "--no-progress"]) == 0  # fmt: skip
    return root, conf, log


def test_build_takes_its_logs_as_positionals_and_warns_on_the_old_flag(tiny_run, capsys):
    root, conf, log = tiny_run
    argv = ["--config", str(conf), "--select", "bc", "--members", "1", "--parts", "1",
            "--no-progress"]  # fmt: skip
    assert datasets_main(["build", str(log), *argv, "--out", str(root / "d1")]) == 0
    first = capsys.readouterr()
    assert "warning" not in first.err  # the same config as the log's: nothing to say
    assert datasets_main(["build", "--logs", str(log), *argv, "--out", str(root / "d2")]) == 0
    assert "warning: build --logs LOG... is deprecated: give the logs as positionals" in (
        capsys.readouterr().err
    )
    assert (root / "d1" / "frames.npy").read_bytes() == (root / "d2" / "frames.npy").read_bytes()
    assert datasets_main(["build", *argv, "--out", str(root / "d3")]) == 2
    assert "give the MCAP logs to build from" in capsys.readouterr().err
    # a build whose [select] differs from the one the log recorded says which key
    assert datasets_main(["build", str(log), *argv, "--set", "select.falls=exclude",
                          "--out", str(root / "d4")]) == 0  # fmt: skip
    assert (
        f"warning: the config differs from the one recorded in {log}: select.falls 'exclude' "
        "here, 'keep' recorded" in capsys.readouterr().err
    )


def test_train_warns_when_its_config_differs_from_its_logs_and_checkpoints(tiny_run, capsys):
    root, conf, log = tiny_run
    data = root / "d1"
    if not data.exists():
        datasets_main(
            [
                "build",
                str(log),
                "--config",
                str(conf),
                "--select",
                "bc",
                "--members",
                "1",
                "--parts",
                "1",
                "--out",
                str(data),
                "--no-progress",
            ]
        )
    capsys.readouterr()
    pi0 = root / "pi0.safetensors"
    # the run's config: no warning, and no INFO line about warm_start for a base model
    assert train_main(["--config", str(conf), "--data", str(data), "--members", "1",
                       "--out", str(pi0)]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert "warning" not in err and "warm_start" not in err and "no --warm-start" not in err
    # the built-in defaults (no --config): the warning names the keys of the log's config
    assert (
        train_main(
            [
                "--data",
                str(data),
                "--set",
                "train.epochs=1",
                "--members",
                "1",
                "--warm-start",
                str(pi0),
                "--out",
                str(root / "pi1.safetensors"),
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(lines) == 1, err  # the card of --warm-start and the set's log differ alike
    assert f"recorded in the card of {pi0} and {log}: " in lines[0]
    assert "tracks.base_seconds 1200.0 here, 4.0 recorded" in lines[0]
    assert "train.warm_start" not in lines[0]  # a stage's own key
    # a drive with its novice's config is quiet; another config says so (the card)
    test = root / "t.mcap"
    assert evaluate_main(["drive", "--config", str(conf), "--iteration", "0", "--novice",
                          str(pi0), "--out", str(test), "--no-progress"]) == 0  # fmt: skip
    assert "warning" not in capsys.readouterr().err
    assert (
        evaluate_main(
            [
                "drive",
                "--set",
                "tracks.test_seconds=2.0",
                "--iteration",
                "0",
                "--novice",
                str(pi0),
                "--out",
                str(test),
                "--no-progress",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert f"warning: the config differs from the one recorded in the card of {pi0}: " in err
    assert "tracks.base_seconds 1200.0 here, 4.0 recorded" in err


# --- replay: --spawn without a display, --serve ended by SIGTERM --------------------------------


def test_replay_spawn_without_a_display_says_to_serve_or_write_a_file(tiny_run, monkeypatch,
                                                                      capsys):  # fmt: skip
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    _, _, log = tiny_run
    # before: "internal error: RuntimeError: gRPC has been unable to connect for 6s, ..."
    assert evaluate_main(["replay", str(log), "--spawn"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --spawn opens a native Rerun viewer, which needs a display: ")
    assert "Use --serve" in err and "--rrd FILE" in err and "gRPC" not in err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=0.5):
            return True
    except OSError:
        return False


def test_replay_serve_stopped_by_sigterm_stops_its_server(tiny_run):
    _, _, log = tiny_run
    grpc, web = _free_port(), _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "rgdagger.evaluate", "replay", str(log), "--serve", "--quiet",
         "--grpc-port", str(grpc), "--web-port", str(web)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "RERUN_ANALYTICS": "off"},
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (_port_open(grpc) and _port_open(web)):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.2)
        time.sleep(1.0)  # the replay is sent, the server is serving
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "stopped serving (SIGTERM)" in err
    # before: the viewer outlived the command and kept both ports
    deadline = time.monotonic() + 10
    while (_port_open(grpc) or _port_open(web)) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _port_open(grpc) and not _port_open(web)
