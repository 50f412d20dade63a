"""The log's file side in a writer process of its own (``log.writer = "process"``): the same
bytes as in the caller's process, input refused at the call, and nothing lost when either
side dies."""

from __future__ import annotations

import dataclasses
import functools
import resource
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets import log_process
from rgdagger.datasets.log import LogReader, LogWarning, LogWriter
from rgdagger.datasets.records import DriveEvent, RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import (
    arc_track,
    fake_checkpoint,
    synthetic_frame,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.errors import OutputError

PROCESS = LogConfig(writer="process")


@pytest.mark.parametrize(
    ("frame_chunks", "step_table"), [(True, True), (True, False), (False, True)],
    ids=["1.2", "1.1", "1.0"],
)  # fmt: skip
def test_the_writer_process_writes_the_same_bytes(tmp_path, frame_chunks, step_table):
    kw = dict(n_tracks=3, steps_per_track=40, iteration=1, frame_chunks=frame_chunks,
              step_table=step_table)  # fmt: skip  # iteration 1: a novice, falls, resets
    inline = write_synthetic_log(tmp_path / "inline.mcap", **kw)
    process = write_synthetic_log(tmp_path / "process.mcap", cfg=PROCESS, **kw)
    assert process.read_bytes() == inline.read_bytes()
    assert not list(tmp_path.glob("*.partial"))


def _writer(path: Path, cfg: LogConfig, n_tracks: int = 1) -> tuple[LogWriter, list]:
    tracks = [arc_track(i, 3) for i in range(n_tracks)]
    meta = RunMetadata(algorithm="rg", iteration=1, seed=3, dt=0.2,
                       tracks=tuple(TrackInfo.of(t) for t in tracks))  # fmt: skip
    writer = LogWriter(path, meta, cfg, novice=fake_checkpoint(3), clock=lambda: 1.7e9)
    writer.begin_track(tracks[0], 0, 0.0)
    return writer, list(synthetic_steps(tracks, 60, 0.2, 3, iteration=1))


def _write_all(path: Path, cfg: LogConfig, bad_calls: bool) -> bytes:
    writer, records = _writer(path, cfg)
    for i, rec in enumerate(records):
        if i == 10 and bad_calls:
            for frame, says in (
                (np.zeros((66, 200), np.uint8), "RGB uint8"),
                (b"\x89PNG\r\n\x1a\n" + bytes(40), "encoded frame is png, the log writes jpeg"),
                (np.zeros((1, 70_000, 3), np.uint8), "at most 65500 pixels a side, got 70000x1"),
                (np.zeros((0, 200, 3), np.uint8), "a frame must have pixels, got 0x200"),
            ):  # fmt: skip
                with pytest.raises(ValueError, match=says):
                    writer.write_step(rec, frame)
            with pytest.raises(ValueError, match="expected step 10"):
                writer.write_step(records[i + 1], synthetic_frame(rec.step + 1))
        writer.write_step(rec, synthetic_frame(rec.step))
    return writer.close().read_bytes()


@pytest.mark.parametrize("writer", ["inline", "process"])
def test_bad_input_is_refused_at_the_call_and_leaves_no_trace(tmp_path, writer):
    """Frames the encoder cannot take (too wide for JPEG, empty) are refused by the check
    the writer makes at the call, in both writers: the file equals one without the calls."""
    clean = _write_all(tmp_path / "clean.mcap", LogConfig(), bad_calls=False)
    assert _write_all(tmp_path / "bad.mcap", LogConfig(writer=writer), bad_calls=True) == clean


def test_an_abort_keeps_the_same_partial(tmp_path):
    partials = {}
    for name, cfg in (("inline", LogConfig(chunk_seconds=5.0)), ("process",
                      LogConfig(chunk_seconds=5.0, writer="process"))):  # fmt: skip
        writer, records = _writer(tmp_path / f"{name}.mcap", cfg)
        for rec in records[:23]:
            writer.write_step(rec, synthetic_frame(rec.step))
        partials[name] = writer.abort().read_bytes()
    assert partials["process"] == partials["inline"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with LogReader(tmp_path / "process.mcap.partial", allow_damaged=True) as r:
            assert len(r.steps()) == 23  # the open chunk was written by the abort


def test_a_writer_process_that_dies_is_said_and_the_steps_it_wrote_are_kept(tmp_path):
    writer, records = _writer(tmp_path / "died.mcap", PROCESS)
    for rec in records[:20]:
        writer.write_step(rec, synthetic_frame(rec.step))
    side = writer._file  # the ProcessLogFile
    proc = side._proc  # type: ignore[union-attr]
    deadline = time.monotonic() + 30
    while (int.from_bytes(side._map[0:8], "little") < side._written  # type: ignore[union-attr]
           and time.monotonic() < deadline):  # fmt: skip
        time.sleep(0.05)  # until the writer has taken all 20 steps (chunks of 4 written)
    proc.kill()
    proc.wait()
    with pytest.raises(OSError, match=rf"writer process \(pid {proc.pid}\) exited with code -9"):
        for rec in records[20:]:
            writer.write_step(rec, synthetic_frame(rec.step))
            time.sleep(0.001)
    writer.abort()
    with pytest.warns(LogWarning), LogReader(writer.partial_path, allow_damaged=True) as r:
        assert 16 <= len(r.steps()) <= 20  # all but the open chunk's (the crash-loss bound)


def test_a_failed_write_in_the_writer_is_raised_by_the_caller(tmp_path, monkeypatch):
    """The writer process starts with a file-size limit (and SIGXFSZ ignored): its write
    fails with EFBIG, which the drive's next call raises, worded as a full disk."""

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, resource.RLIM_INFINITY))

    monkeypatch.setattr(log_process.subprocess, "Popen",
                        functools.partial(subprocess.Popen, preexec_fn=limited))  # fmt: skip
    writer, records = _writer(tmp_path / "full.mcap", PROCESS)
    monkeypatch.undo()
    with pytest.raises(OutputError, match=r"full\.mcap\.partial: no space left on the device.*"
                       r"the steps written before it are kept in .*recover"):  # fmt: skip
        for rec in records:
            writer.write_step(rec, synthetic_frame(rec.step))
            time.sleep(0.002)  # the writer's failure reaches the caller a call or two later
        writer.close()
    writer.abort()
    assert writer.partial_path.exists() and not writer.path.exists()
    with pytest.warns(LogWarning), LogReader(writer.partial_path, allow_damaged=True) as r:
        assert 0 < len(r.steps()) < len(records)


_KILLED_DRIVE = """
import os, signal, sys
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import arc_track, synthetic_frame, synthetic_steps
path, n = sys.argv[1], int(sys.argv[2])
track = arc_track(0, 5)
meta = RunMetadata(algorithm="bc", iteration=0, seed=5, dt=0.2, tracks=(TrackInfo.of(track),))
w = LogWriter(path, meta, LogConfig(chunk_seconds=30.0, writer="process"))
w.begin_track(track, 0, 0.0)
for rec, _ in zip(synthetic_steps([track], 100, 0.2, seed=5, iteration=0), range(n)):
    w.write_step(rec, synthetic_frame(rec.step))
print(w._file._proc.pid, flush=True)
os.kill(os.getpid(), signal.SIGKILL)
"""


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads /proc to see the writer exit")
def test_a_killed_drive_loses_nothing_it_handed_over(tmp_path):
    """With chunks of 30 s, the caller's own writer would lose all 37 steps to a SIGKILL; the
    writer process reads the pipe to its end and writes them all."""
    path = tmp_path / "killed.mcap"
    out = subprocess.run([sys.executable, "-c", _KILLED_DRIVE, str(path), "37"],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == -signal.SIGKILL, out.stderr
    pid = int(out.stdout.split()[0])
    deadline = time.monotonic() + 60
    while not _gone(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _gone(pid)
    with pytest.warns(LogWarning), LogReader(Path(f"{path}.partial"), allow_damaged=True) as r:
        assert [s.step for s in r.steps()] == list(range(37))
        assert r.frame(36).shape == (66, 200, 3)


def test_an_unknown_writer_is_a_config_error():
    with pytest.raises(
        ValueError, match=r"log\.writer must be 'inline' or 'process', got 'thread'"
    ):
        LogConfig(writer="thread")  # type: ignore[arg-type]


def test_events_given_reach_the_file(tmp_path):
    writer, records = _writer(tmp_path / "ev.mcap", PROCESS)
    for rec in records[:5]:
        writer.write_step(rec, synthetic_frame(rec.step))
    writer.write_event(DriveEvent("reset", records[4].sim_time, 0, 4, "centreline"))
    with LogReader(writer.close()) as r:
        assert [e.kind for e in r.events()] == ["track_start", "reset", "track_end"]


def test_the_collect_command_writes_through_a_writer_process(tmp_path):
    """The same base drive through the real command, inline and with ``--set
    log.writer=process``: the same steps, frames and events (the wall clock differs)."""
    from rgdagger.collect.__main__ import main as collect_cli

    logs = {}
    for writer in ("inline", "process"):
        out = tmp_path / f"{writer}.mcap"
        argv = ["--iteration", "0", "--no-progress", "--set", "tracks.base_seconds=6",
                "--set", f"log.writer={writer}", "--out", str(out)]  # fmt: skip
        assert collect_cli(argv) == 0
        logs[writer] = LogReader(out)
    inline, process = logs["inline"], logs["process"]
    assert len(process.steps()) == len(inline.steps()) == 30
    strip = [dataclasses.replace(s, wall_time=0.0) for s in inline.steps()]
    assert [dataclasses.replace(s, wall_time=0.0) for s in process.steps()] == strip
    assert process.events() == inline.events()
    assert bytes(process.frame_bytes(29)) == bytes(inline.frame_bytes(29))
    assert not list(tmp_path.glob("*.partial"))


_BIG_FRAMES = """
import os, signal, sys, threading
from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import arc_track, synthetic_frame, synthetic_steps
path, how = sys.argv[1], sys.argv[2]
track = arc_track(0, 5, n_points=400)
meta = RunMetadata(algorithm="bc", iteration=0, seed=5, dt=0.2, tracks=(TrackInfo.of(track),))
w = LogWriter(path, meta, LogConfig(chunk_seconds=30.0, writer="process"))
w.begin_track(track, 0, 0.0)
frames = [synthetic_frame(i, (1200, 1600)) for i in range(2)]  # 5.8 MB: bodies on the pipe
print(w._file._proc.pid, flush=True)
sig = signal.SIGKILL if how == "kill" else signal.SIGINT
try:
    for handed, rec in enumerate(synthetic_steps([track], 1000, 0.2, seed=5, iteration=0)):
        if handed == 6:  # from another thread: it lands inside a pipe write (nearly always)
            threading.Timer(0.01, os.kill, (os.getpid(), sig)).start()
        w.write_step(rec, frames[rec.step % 2])
        print(handed + 1, flush=True)  # steps handed over whole
except KeyboardInterrupt:
    w.abort()
    print("aborted", flush=True)
"""


@pytest.mark.parametrize("how", ["kill", "interrupt"])
def test_a_drive_stopped_inside_a_big_frame_keeps_what_it_handed_over(tmp_path, how):
    """A SIGKILL or a Ctrl-C while a 5.8 MB frame is on the pipe: the writer takes the body
    that ends early as the caller gone and keeps every step before it; abort() returns."""
    path = tmp_path / "big.mcap"
    out = subprocess.run([sys.executable, "-c", _BIG_FRAMES, str(path), how],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    pid, *lines = out.stdout.split()
    if how == "kill":
        assert out.returncode == -signal.SIGKILL, out.stderr
    else:
        assert out.returncode == 0 and lines[-1] == "aborted", out.stderr
        lines = lines[:-1]
    handed = int(lines[-1])
    assert handed >= 6
    deadline = time.monotonic() + 60
    while not _gone(int(pid)) and time.monotonic() < deadline:  # it finishes what it has
        time.sleep(0.05)
    assert _gone(int(pid))
    with pytest.warns(LogWarning), LogReader(Path(f"{path}.partial"), allow_damaged=True) as r:
        assert [s.step for s in r.steps()][:handed] == list(range(handed))
