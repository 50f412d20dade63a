"""Index: one row per step with per-file columns, a cache keyed by content, clear bad input."""

from __future__ import annotations

import hashlib
import struct
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest

import rgdagger.datasets.index as index_mod
import rgdagger.datasets.log as log
import rgdagger.datasets.log_writer as log_writer
from rgdagger.datasets.index import (
    FILE_COLUMNS,
    IndexWarning,
    check_same_schema,
    default_cache_dir,
    file_kind,
    index_log,
    index_logs,
    write_index,
)
from rgdagger.datasets.log import LogReader, LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import (
    arc_track,
    synthetic_frame,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.datasets.track import Track
from rgdagger.errors import DataError, LogError

STEPS_PER_CHUNK = 5  # dt 0.2 s, chunk_seconds 1.0


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("logs")
    base = write_synthetic_log(d / "iter_00.mcap", n_tracks=1, steps_per_track=15, seed=2,
                               iteration=0)  # fmt: skip
    it1 = write_synthetic_log(d / "iter_01.mcap", n_tracks=2, steps_per_track=10, seed=3,
                              iteration=1, algorithm="vanilla")  # fmt: skip
    return base, it1


def _test_drive(path: Path, steps: int = 6) -> Path:
    """A log of one test track (track kind 'test')."""
    arc = arc_track(0, 9)
    track = Track("test-0000-abcd", "test", 9, arc.points, arc.heading, arc.width, arc.theme)
    meta = RunMetadata(algorithm="rg", iteration=3, seed=9, dt=0.2,
                       tracks=(TrackInfo.of(track),))  # fmt: skip
    with LogWriter(path, meta, clock=lambda: 1.7e9) as w:
        w.begin_track(track, 0, 0.0)
        for rec in synthetic_steps([track], steps, 0.2, seed=1, iteration=0):
            w.write_step(rec, synthetic_frame(rec.step))
    return path


def test_rows_and_per_file_columns(logs, tmp_path):
    base, it1 = logs
    ix = index_logs([base, it1], cache_dir=tmp_path / "cache")
    f = ix.frame
    assert f.height == 15 + 20 and len(ix) == 35
    assert tuple(f.columns[: len(FILE_COLUMNS)]) == FILE_COLUMNS
    with LogReader(it1) as r:
        reader_cols = r.steps_frame().columns
        expected = r.steps_frame()
    assert set(reader_cols) <= set(f.columns)
    part = f.filter(pl.col("file") == str(it1))
    assert part.select(reader_cols).equals(expected)
    assert part["file_sha256"].unique().to_list() == [hashlib.sha256(it1.read_bytes()).hexdigest()]
    assert part["algorithm"].unique().to_list() == ["vanilla"]
    assert part["iteration"].dtype == pl.Int32 and part["iteration"].unique().to_list() == [1]
    assert part["seed"].unique().to_list() == [3] and part["kind"].unique().to_list() == ["train"]
    assert part["track_kind"].unique().to_list() == ["train"]
    assert part["schema_version"].unique().to_list() == [log.SCHEMA_VERSION]
    assert part["has_frame"].all()
    np.testing.assert_allclose(part["track_time"], part["track_step"] * 0.2)
    assert [s.steps for s in ix.logs] == [15, 20] and [s.frames for s in ix.logs] == [15, 20]
    assert [s.iteration for s in ix.logs] == [0, 1] and ix.logs[1].novice_sha256


def test_kind_comes_from_the_tracks(tmp_path):
    frame, summary = index_log(_test_drive(tmp_path / "test.mcap"), cache_dir=tmp_path / "c")
    assert summary.kind == "test" and frame["kind"].unique().to_list() == ["test"]
    assert frame["track_kind"].unique().to_list() == ["test"]
    assert file_kind(["test", "test"]) == "test"
    assert file_kind(["base"]) == "train" and file_kind(["train", "test"]) == "train"
    assert file_kind([], ["test-0001-aa", "test-0002-bb"]) == "test"
    assert file_kind([], []) == "train"


def test_steps_without_frames_are_marked(tmp_path):
    arc = arc_track(0, 4)
    meta = RunMetadata(algorithm="rg", iteration=1, seed=4, dt=0.2, tracks=(TrackInfo.of(arc),))
    with LogWriter(tmp_path / "f.mcap", meta, clock=lambda: 1.7e9) as w:
        w.begin_track(arc, 0, 0.0)
        for rec in synthetic_steps([arc], 4, 0.2, seed=1):
            w.write_step(rec, synthetic_frame(rec.step) if rec.step % 2 else None)
    frame, summary = index_log(tmp_path / "f.mcap", cache_dir=tmp_path / "c")
    assert frame["has_frame"].to_list() == [False, True, False, True] and summary.frames == 2


def test_second_index_does_not_open_or_hash_the_log(logs, tmp_path, monkeypatch):
    base, it1 = logs
    cold = index_logs([base, it1], cache_dir=tmp_path)
    assert not any(s.cached for s in cold.logs)

    def refuse(*a, **k):
        raise AssertionError("the cached index opened or hashed the MCAP")

    monkeypatch.setattr(index_mod, "LogReader", refuse)
    monkeypatch.setattr(index_mod, "file_sha256", refuse)
    warm = index_logs([base, it1], cache_dir=tmp_path)
    assert all(s.cached for s in warm.logs)
    assert warm.frame.equals(cold.frame) and warm.logs[1].sha256 == cold.logs[1].sha256


def test_changed_log_is_reindexed_and_moved_log_keeps_its_entry(logs, tmp_path, monkeypatch):
    base, _ = logs
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(base.read_bytes())
    index_log(copy, cache_dir=tmp_path / "c")
    _, again = index_log(copy, cache_dir=tmp_path / "c")
    assert again.cached
    write_synthetic_log(copy, n_tracks=1, steps_per_track=7, seed=5, iteration=0)
    frame, changed = index_log(copy, cache_dir=tmp_path / "c")
    assert not changed.cached and frame.height == 7
    # another path with the same bytes: hashed, but not re-read (keyed by content)
    moved = tmp_path / "moved.mcap"
    moved.write_bytes(copy.read_bytes())
    monkeypatch.setattr(index_mod, "LogReader", None)
    frame2, summary = index_log(moved, cache_dir=tmp_path / "c")
    assert summary.cached and frame2["file"].unique().to_list() == [str(moved)]


def test_no_cache_writes_nothing(logs, tmp_path):
    index_log(logs[0], cache_dir=tmp_path / "c", use_cache=False)
    assert not (tmp_path / "c").exists()


def test_a_broken_cache_entry_is_rebuilt(logs, tmp_path):
    index_log(logs[0], cache_dir=tmp_path)
    for p in tmp_path.glob("*.parquet"):
        p.write_bytes(b"garbage")
    frame, summary = index_log(logs[0], cache_dir=tmp_path)
    assert not summary.cached and frame.height == 15
    assert index_log(logs[0], cache_dir=tmp_path)[1].cached


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("RGDAGGER_CACHE_DIR", str(tmp_path))
    assert default_cache_dir() == tmp_path / "index"
    monkeypatch.delenv("RGDAGGER_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "x"))
    assert default_cache_dir() == tmp_path / "x" / "rgdagger" / "index"


def _corrupt_chunk(src: Path, dst: Path, k: int) -> Path:
    """A copy of ``src`` whose k-th step chunk has a wrong CRC."""
    with LogReader(src) as r:
        frames = set(r.frame_chunks())
        offset = [c for c in r.scan.chunks if c.number not in frames][k].offset
    data = bytearray(src.read_bytes())
    crc_at = offset + 9 + 24
    (crc,) = struct.unpack_from("<I", data, crc_at)
    struct.pack_into("<I", data, crc_at, crc ^ 0xDEADBEEF)
    dst.write_bytes(bytes(data))
    return dst


def test_damaged_log_gives_its_good_chunks_with_a_warning_every_time(logs, tmp_path):
    bad = _corrupt_chunk(logs[0], tmp_path / "bad.mcap", 1)
    for cached in (False, True):
        with pytest.warns(IndexWarning, match=r"bad\.mcap: damaged log.*chunk 3"):
            frame, summary = index_log(bad, cache_dir=tmp_path / "c")
        assert summary.cached is cached and summary.problems
        assert frame.height == 15 - STEPS_PER_CHUNK
        assert not set(frame["step"].to_list()) & set(range(5, 10))


def test_logs_of_different_schema_versions(logs, tmp_path, monkeypatch):
    """Minor versions index together (the reader's columns are its own, whatever minor wrote
    the file: 1.0's frames inside the step chunks, 1.1's apart); another major is refused."""
    older = write_synthetic_log(tmp_path / "older.mcap", n_tracks=1, steps_per_track=3,
                                seed=7, frame_chunks=False)  # fmt: skip
    both = index_logs([logs[0], older], cache_dir=tmp_path / "c")
    assert [s.schema_version for s in both.logs] == [log.SCHEMA_VERSION, "1.0"]
    assert both.frame.height == 15 + 3 and both.frame["has_frame"].all()
    monkeypatch.setattr(log_writer, "SCHEMA_VERSION", "2.0")
    future = write_synthetic_log(tmp_path / "future.mcap", n_tracks=1, steps_per_track=3)
    monkeypatch.undo()
    with pytest.raises(LogError, match=r"future\.mcap: log schema version 2\.0 is not supported"):
        index_logs([logs[0], future], cache_dir=tmp_path / "c")
    with pytest.raises(DataError, match=r"different schema majors \(1\.2: .*iter_00.*2\.0: "):
        check_same_schema([both.logs[0], replace(both.logs[1], schema_version="2.0")])


def test_bad_inputs(logs, tmp_path):
    with pytest.raises(LogError, match="no such log file"):
        index_logs([tmp_path / "nope.mcap"], cache_dir=tmp_path)
    with pytest.raises(DataError, match="no logs"):
        index_logs([], cache_dir=tmp_path)
    with pytest.raises(DataError, match="same content"):
        index_logs([logs[0], logs[0]], cache_dir=tmp_path)


def test_write_index_round_trips(logs, tmp_path):
    ix = index_logs(list(logs), cache_dir=tmp_path / "c")
    out = write_index(ix, tmp_path / "out" / "index.parquet")
    assert pl.read_parquet(out).equals(ix.frame)
    assert not list((tmp_path / "out").glob("*.tmp"))
