"""Disks that fill up or refuse writes: a clear error naming the output (exit 2), nothing
half-written under a final name, a drive's .partial kept (it is data) and named, no hang.

The full and read-only disks are small tmpfs mounts, which needs root (the tests run as root
here); elsewhere they are skipped with that reason. Folder/file mix-ups need no mount."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from rgdagger.atomic import atomic_folder, write_bytes_atomic
from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.datasets.log import LogReader, LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.recover import recover
from rgdagger.datasets.synthetic import (
    arc_track,
    synthetic_frame,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.errors import OutputError

ENV = {**os.environ, "RERUN_ANALYTICS": "off", "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def log(tmp_path_factory) -> Path:
    return write_synthetic_log(tmp_path_factory.mktemp("log") / "drive.mcap", steps_per_track=100)


def _mount(where: Path, options: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs (a full or read-only disk) needs root")
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                          capture_output=True, text=True)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")


@pytest.fixture
def full(tmp_path):
    """A 256 KiB file system with 8 KiB left."""
    fs = tmp_path / "full"
    _mount(fs, "size=256k")
    (fs / "filler").write_bytes(bytes(256 * 1024 - 8 * 1024))
    yield fs
    subprocess.run(["umount", "-l", str(fs)], check=False)


@pytest.fixture
def read_only(tmp_path):
    fs = tmp_path / "ro"
    _mount(fs, "size=256k,ro")
    yield fs
    subprocess.run(["umount", "-l", str(fs)], check=False)


def _names(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def _cli(*argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """A command in its own process, with a timeout: a hang fails the test, not the suite."""
    return subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True,
                          env=ENV, timeout=timeout)  # fmt: skip


def _one_error(done: subprocess.CompletedProcess, *words: str) -> str:
    assert done.returncode == 2, (done.returncode, done.stderr[-2000:])
    errors = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    for word in words:
        assert word in errors[0], errors[0]
    return errors[0]


# --- full -----------------------------------------------------------------------------------


def test_replay_to_a_full_disk_ends_with_an_error_and_no_partial(log, full):
    done = _cli("rgdagger.evaluate", "replay", str(log), "--rrd", str(full / "r.rrd"), "--quiet")
    _one_error(done, f"{full / 'r.rrd'}: no space left on the device")
    assert _names(full) == ["filler"]


def test_recover_index_and_report_to_a_full_disk(log, full):
    _one_error(_cli("rgdagger.datasets", "recover", str(log), "-o", str(full / "x.mcap")),
               f"{full / 'x.mcap'}: no space left")  # fmt: skip
    big = log.parent / "big.mcap"
    if not big.exists():
        write_synthetic_log(big, steps_per_track=1500)  # an index that does not fit
    _one_error(
        _cli("rgdagger.datasets", "index", str(big), "--no-cache", "--out", str(full / "i.pq")),
        f"{full / 'i.pq'}: no space left",
    )
    _one_error(_cli("rgdagger.evaluate", "report", str(log), "--out", str(full / "report")),
               f"{full / 'report'}", "no space left")  # fmt: skip
    assert _names(full) == ["filler"]  # nothing half-written under a final name


def test_a_drive_to_a_full_disk_keeps_its_partial_and_names_it(full, tmp_path):
    tracks = [arc_track(0, 3)]
    meta = RunMetadata(algorithm="rg", iteration=0, seed=3, dt=0.2,
                       tracks=tuple(TrackInfo.of(t) for t in tracks))  # fmt: skip
    records = synthetic_steps(tracks, 400, 0.2, seed=3, iteration=0)
    os.truncate(full / "filler", 128 * 1024)  # room for the header and a few chunks
    path = full / "drive.mcap"
    writer = LogWriter(path, meta, clock=lambda: 1.0)
    with pytest.raises(OutputError) as exc, writer:
        writer.begin_track(tracks[0], 0, 0.0)
        for rec in records:
            writer.write_step(rec, synthetic_frame(rec.step, (240, 320)))
    msg = str(exc.value)
    assert f"{path}.partial: no space left on the device" in msg
    assert f"kept in {path}.partial" in msg and "recover" in msg
    assert _names(full) == ["drive.mcap.partial", "filler"]
    moved = tmp_path / "drive.mcap.partial"  # room elsewhere: the steps driven are there
    moved.write_bytes((full / "drive.mcap.partial").read_bytes())
    out = recover(moved).output
    with LogReader(out) as r:
        assert len(r) > 0 and r.report.complete


def test_a_checkpoint_to_a_full_disk(full):
    with pytest.raises(OutputError, match=f"{full / 'n.safetensors'}: no space left"):
        write_bytes_atomic(full / "n.safetensors", bytes(64 * 1024))
    assert _names(full) == ["filler"]


# --- read-only ------------------------------------------------------------------------------


def test_a_read_only_disk_is_named(log, read_only, capsys):
    assert datasets_main(["index", str(log), "--no-cache", "--out", str(read_only / "i.pq")]) == 2
    assert f"error: {read_only / 'i.pq'}: the file system is read-only" in capsys.readouterr().err
    done = _cli("rgdagger.evaluate", "replay", str(log), "--rrd", str(read_only / "r.rrd"))
    _one_error(done, f"{read_only / 'r.rrd'}: the file system is read-only")


# --- a folder or a file in the way ----------------------------------------------------------


def test_rrd_under_a_file_and_config_a_folder(log, tmp_path, capsys):
    from rgdagger.evaluate.__main__ import main as evaluate_main

    assert evaluate_main(["replay", str(log), "--rrd", str(log / "r.rrd"), "--quiet"]) == 2
    assert f"error: {log}: a file is in the way" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # argparse's own refusal of the argument
        evaluate_main(["report", str(log), "--out", str(tmp_path / "o"), "--config", str(tmp_path)])
    assert exit_.value.code == 2
    assert f"{tmp_path}: is a folder, expected FILE.toml" in capsys.readouterr().err
    with pytest.raises(OutputError, match="a file is in the way"), atomic_folder(log / "x"):
        pass


def test_an_unknown_theme_leaves_no_partial(tmp_path):
    out = tmp_path / "d.mcap"
    done = _cli("rgdagger.collect", "--set", 'tracks.themes=["moon"]', "--iteration", "0",
                "--out", str(out), "--no-progress")  # fmt: skip
    _one_error(done, "unknown theme 'moon'")
    assert _names(tmp_path) == []
