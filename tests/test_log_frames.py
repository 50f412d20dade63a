"""Log schema 1.1: camera frames in uncompressed chunks of their own (#18).

The layout (a frame chunk before the step chunk of the same second, both in one write), what
other readers make of it (the ``mcap`` package with CRCs checked and every message decoded by
its embedded schema; Rerun's importer; our replay into .rrd), step-only readers that never
touch the frame chunks, files of schema 1.0 (a stored file written by the code before this
change, and the ``frame_chunks=False`` writer), ``recover`` on files cut inside either kind of
chunk, and ``info``.
"""

from __future__ import annotations

import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rgdagger.datasets import mcapio
from rgdagger.datasets.build import build_dataset
from rgdagger.datasets.index import index_logs
from rgdagger.datasets.info import format_summary, summarize
from rgdagger.datasets.log import TOPIC_CAMERA, LogReader, LogWarning
from rgdagger.datasets.recover import recover
from rgdagger.datasets.step_table import STEP_TABLE_ATTACHMENT
from rgdagger.datasets.synthetic import arc_track, synthetic_steps, write_synthetic_log
from tests.test_log_integrity import RERUN, independent_read, rerun_check

OLD = Path(__file__).with_name("data") / "schema-1.0.mcap"
"""A log written by rgdagger before schema 1.1 (commit 2e77f0b): ``write_synthetic_log(path,
n_tracks=2, steps_per_track=8, seed=2, clock=lambda: 1.7e9)``."""
STEPS_PER_CHUNK = 5


@pytest.fixture(scope="module")
def new(tmp_path_factory) -> Path:
    return write_synthetic_log(tmp_path_factory.mktemp("new") / "drive.mcap", n_tracks=2,
                               steps_per_track=20, seed=3)  # fmt: skip


def _kinds(path: Path) -> list[str]:
    with LogReader(path) as r:
        frames = set(r.frame_chunks())
        return ["F" if c.number in frames else "S" for c in r.scan.chunks]


def test_each_second_is_a_frame_chunk_then_a_step_chunk(new):
    with LogReader(new) as r:
        assert r.metadata.schema_version == "1.2" and r.report.complete
        frames = set(r.frame_chunks())
        camera = {cid for cid, c in r.scan.channels.items() if c.topic == TOPIC_CAMERA}
        for c in r.scan.chunks:
            indexed = set(r.scan.message_indexes[c.number])
            if c.number in frames:  # camera only, stored as is
                assert indexed == camera and c.compression == ""
                assert c.uncompressed_size == c.data_end - c.data_start
            else:
                assert not indexed & camera and c.compression == "zstd"
        kinds = _kinds(new)
        # 40 steps of 0.2 s, 5 a second (track 1 starts a chunk: 4 + 1 steps at its end)
        assert kinds[:4] == ["F", "S", "F", "S"] and kinds.count("F") == 9
        # a frame chunk is written just before its steps' chunk, in the same write, and its
        # frames' times lie within that chunk's (which may hold a track's end event too)
        for a, b in zip(r.scan.chunks, r.scan.chunks[1:], strict=False):
            if a.number in frames:
                assert (
                    b.number not in frames
                    and b.offset
                    == a.data_end + sum(r.scan.message_indexes[a.number].values()) * 16 + 15
                )  # one index record
                assert b.start_time <= a.start_time <= a.end_time <= b.end_time


def test_the_mcap_package_reads_every_message_crcs_checked(new):
    """The official reader (what Foxglove's readers implement: chunks of any compression,
    overlapping in time) reads and decodes every message, in log-time order too."""
    assert independent_read(new) > 0
    with LogReader(new) as r, open(new, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        times, frames = [], {}
        for _s, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            times.append(message.log_time)
            if channel.topic == TOPIC_CAMERA:
                frames[message.sequence] = bytes(decoded.data)
        assert times == sorted(times)
        assert frames == {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()}


@pytest.mark.skipif(not RERUN.exists(), reason="the rerun CLI is not installed")
def test_rerun_reads_the_new_layout(new, tmp_path):
    """Rerun's own MCAP importer: ``rerun mcap check`` and ``rerun mcap convert`` to .rrd."""
    rerun_check(new)
    rrd = tmp_path / "direct.rrd"
    env = {**os.environ, "RERUN_ANALYTICS": "off"}
    done = subprocess.run([str(RERUN), "mcap", "convert", str(new), "-o", str(rrd)],
                          capture_output=True, text=True, timeout=120, env=env)  # fmt: skip
    assert done.returncode == 0, done.stderr[-1500:]
    assert rrd.stat().st_size > new.stat().st_size // 2  # the frames went in


def test_our_replay_into_rrd_takes_the_new_layout(new, tmp_path):
    from rgdagger.evaluate.replay import Sinks, replay_logs

    (stats,) = replay_logs([new], Sinks(rrd=tmp_path / "r.rrd"))
    with LogReader(new) as r:
        assert stats.steps == len(r) and stats.frames == len(r.frame_steps()) == 40
    assert (tmp_path / "r.rrd").stat().st_size > 0


def test_step_only_readers_do_not_read_the_frame_chunks(new, tmp_path, monkeypatch):
    """Opening a log (what index, info, metrics and rescore do) decompresses and CRC-checks
    the step chunks only; a frame's chunk is checked when a frame of it is asked for."""
    read, checked = [], []
    real_read, real_check = mcapio.read_chunk, mcapio.check_chunk_crc
    monkeypatch.setattr(
        mcapio,
        "read_chunk",
        lambda buf, ref, **kw: read.append(ref.number) or real_read(buf, ref, **kw),
    )
    monkeypatch.setattr(
        mcapio,
        "check_chunk_crc",
        lambda buf, ref, **kw: checked.append(ref.number) or real_check(buf, ref, **kw),
    )
    with LogReader(new) as r:
        frames = r.frame_chunks()
        assert len(frames) == 9 and not set(read) & set(frames) and not checked
        assert len(read) == len(r.scan.chunks) - len(frames)
        index_logs([new], use_cache=False)
        summarize(r)
        assert not set(read) & set(frames) and not checked
        r.frame_bytes(7)  # step 7: the second frame chunk
        assert checked == [frames[1]]
        r.frame_bytes(8)
        assert checked == [frames[1]]  # once per chunk
        assert isinstance(r.frame_bytes(8), memoryview)
        assert not set(read) & set(frames)  # read in place, never decompressed


def test_the_build_reads_frames_in_place(new, tmp_path, monkeypatch):
    """The build decodes the new layout's JPEGs straight from the mapped file (the chunk
    path, which decompresses, is not used), into the same frames as from a 1.0 file."""
    import rgdagger.datasets.frame_decoder as frame_decoder

    old = write_synthetic_log(tmp_path / "old.mcap", n_tracks=2, steps_per_track=20, seed=3,
                              frame_chunks=False)  # fmt: skip
    a = build_dataset([old], tmp_path / "a", "bc", cache_dir=tmp_path / "c")

    def never(*args):
        raise AssertionError("decompressed a chunk for frames")

    monkeypatch.setattr(frame_decoder.ChunkFrames, "decode", never)
    b = build_dataset([new], tmp_path / "b", "bc", cache_dir=tmp_path / "c")
    assert a.n == b.n > 0 and b.decoded == b.n
    assert np.array_equal(np.load(tmp_path / "a" / "frames.npy"),
                          np.load(tmp_path / "b" / "frames.npy"))  # fmt: skip


# --- files of schema 1.0 ------------------------------------------------------------------


def test_a_stored_schema_1_0_file_still_reads():
    """Written by the code before this change: its records and frames are what the same
    seed writes today (1.1 changes where the frames lie, not the messages)."""
    with LogReader(OLD) as r:
        assert r.metadata.schema_version == "1.0" and r.report.complete
        assert r.frame_chunks() == [] and len(r) == 16
        tracks = [arc_track(i, 2) for i in range(2)]
        assert r.steps() == list(synthetic_steps(tracks, 8, 0.2, seed=2))
        assert r.frame_steps() == list(range(16)) and r.frame(5).shape == (66, 200, 3)
        assert r.verify_frames() == []


def test_the_1_0_1_1_and_1_2_layouts_hold_the_same_drive(tmp_path):
    kw = dict(n_tracks=2, steps_per_track=8, seed=2, clock=lambda: 1.7e9)
    old = write_synthetic_log(tmp_path / "old.mcap", frame_chunks=False, **kw)
    mid = write_synthetic_log(tmp_path / "mid.mcap", step_table=False, **kw)
    new = write_synthetic_log(tmp_path / "new.mcap", **kw)
    assert old.read_bytes() == OLD.read_bytes()  # the old layout, byte for byte
    with LogReader(old) as a, LogReader(mid) as m, LogReader(new) as b:
        assert a.steps() == m.steps() == b.steps() and a.events() == m.events() == b.events()
        assert a.frame_steps() == m.frame_steps() == b.frame_steps()
        assert all(bytes(a.frame_bytes(s)) == bytes(b.frame_bytes(s)) for s in a.frame_steps())
        versions = [r.metadata.schema_version for r in (a, m, b)]
        assert versions == ["1.0", "1.1", "1.2"]
        assert STEP_TABLE_ATTACHMENT in b.attachments()
        assert STEP_TABLE_ATTACHMENT not in m.attachments()
    index = index_logs([OLD, mid, new], use_cache=False)  # minor versions index together
    assert index.frame["has_frame"].all()


# --- recover --------------------------------------------------------------------------------


def _recover_cut(new: Path, tmp_path: Path, kind: str, k: int):
    """Cut ``new`` in the middle of its k-th chunk of ``kind`` ("F" or "S"), recover it."""
    with LogReader(new) as r:
        frames = set(r.frame_chunks())
        refs = [c for c in r.scan.chunks if (c.number in frames) == (kind == "F")]
    ref = refs[k]
    cut = tmp_path / f"cut-{kind}.mcap.partial"
    cut.write_bytes(new.read_bytes()[: (ref.data_start + ref.data_end) // 2])
    with pytest.warns(LogWarning, match="incomplete log"):
        LogReader(cut).close()
    return recover(cut)


@pytest.mark.parametrize("kind", ["F", "S"])
def test_recover_a_file_cut_inside_either_kind_of_chunk(new, tmp_path, kind):
    """Cut inside the frame chunk of steps 15-19, or inside their step chunk (after their
    frame chunk was written): the steps before, 0-14, are recovered with their frames; the
    frames of steps that were lost are not kept."""
    with LogReader(new) as r:
        want = r.steps()[: 3 * STEPS_PER_CHUNK]
        frames = {s.step: bytes(r.frame_bytes(s.step)) for s in want}
    result = _recover_cut(new, tmp_path, kind, 3)
    assert result.steps == 3 * STEPS_PER_CHUNK
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with LogReader(result.output) as r:
            assert r.report.complete and r.steps() == want
            assert {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()} == frames
            assert r.verify_frames() == []
            assert _kinds(result.output) == ["F", "S"] * 3  # kinds and compression kept
            recovery = next(m for m in r.scan.metadata if m.name == "rgdagger.recovery")
            assert recovery.metadata["frame_chunks_without_steps"] == ("1" if kind == "S" else "0")
    independent_read(result.output)
    if RERUN.exists():
        rerun_check(result.output)


# --- info -----------------------------------------------------------------------------------


def test_info_shows_both_chunk_kinds(new):
    with LogReader(new) as r:
        info = summarize(r)
        by = {c["kind"]: c for c in info["chunks"]}
        assert by["frames"]["count"] == 9 and by["frames"]["compression"] == ["none"]
        assert by["frames"]["bytes"] == by["frames"]["uncompressed_bytes"]
        assert by["steps"]["count"] == len(r.scan.chunks) - 9
        assert by["steps"]["compression"] == ["zstd"]
        assert by["steps"]["bytes"] < by["steps"]["uncompressed_bytes"]
        total = sum(c["bytes"] for c in info["chunks"])
        assert total == sum(c.data_end - c.data_start for c in r.scan.chunks)
        text = format_summary(info)
    assert f"{by['steps']['count']} steps, zstd" in text and "9 frames, none" in text
    with LogReader(OLD) as r:
        assert [c["kind"] for c in summarize(r)["chunks"]] == ["steps"]


def test_a_frame_chunk_whose_index_lies_is_read_the_old_way(new, tmp_path):
    """Message indexes carry no CRC: a frame chunk whose index points between its records is
    not read in place (the headers there do not tile the chunk); it is decompressed and
    walked as before, its frames are still found, and the index's disagreement is damage."""
    from rgdagger.datasets.mcap_writer import FRAMES
    from tests.log_copies import rewrite

    with LogReader(new) as r:
        target = r.frame_chunks()[2]
        camera = next(c for c, ch in r.scan.channels.items() if ch.topic == TOPIC_CAMERA)
        good_frames = {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()}
        good_steps = r.steps()

    def shift(w, number):
        if number == target:
            entries = w._open[FRAMES].index[camera]
            entries[1] += 3  # the first frame's offset, 3 bytes into its record

    bad = rewrite(new, tmp_path / "bad.mcap", before_flush=shift)
    with pytest.warns(LogWarning, match="its message indexes .* disagree"):
        r = LogReader(bad, allow_damaged=True)
    with r:
        assert target not in r.frame_chunks() and len(r.frame_chunks()) == 8
        assert r.steps() == good_steps
        assert {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()} == good_frames
