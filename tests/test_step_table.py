"""The step table (schema 1.2): its bytes round trip, bad bytes say what is wrong, a closed log's
table holds what its chunks hold, the index reads it instead of the chunks, and every kind of
damage sends a reader back to the chunks (which say what is wrong)."""

from __future__ import annotations

import json
import mmap
import struct
import warnings
import zlib

import numpy as np
import pytest
import safetensors.numpy
import zstandard
from mcap.stream_reader import StreamReader

from rgdagger.datasets import index as index_mod
from rgdagger.datasets import log_file, mcapio
from rgdagger.datasets.index import index_logs
from rgdagger.datasets.info import format_summary, summarize
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.log_reader import read_step_table, step_table_mismatch
from rgdagger.datasets.recover import recover
from rgdagger.datasets.step_columns import StepColumns
from rgdagger.datasets.step_table import (
    STEP_TABLE_ATTACHMENT,
    UnknownTableLayout,
    decode_step_table,
    encode_step_table,
    table_size_bound,
)
from rgdagger.datasets.synthetic import arc_track, synthetic_steps, write_synthetic_log


def _columns(n: int = 12) -> StepColumns:
    tracks = [arc_track(0, 1), arc_track(1, 1)]
    return StepColumns.from_records(list(synthetic_steps(tracks, n // 2, 0.2, seed=1)))


def _same(a: StepColumns, b: StepColumns) -> None:
    assert set(a.values) == set(b.values) and set(a.present) == set(b.present)
    for name, col in a.values.items():
        assert col.dtype == b.values[name].dtype, name
        assert col.tolist() == b.values[name].tolist(), name
    for name, mask in a.present.items():
        assert mask.tolist() == b.present[name].tolist(), name


# --- the bytes ----------------------------------------------------------------------------------
def test_round_trip_keeps_every_field_its_type_and_absent_values():
    cols = _columns()
    assert not cols.present["expert_steer"].all()  # some steps were not labelled: None there
    table = decode_step_table(encode_step_table(cols, np.array([0, 2, 5])))
    _same(table.columns, cols)
    assert table.frame_steps.tolist() == [0, 2, 5]
    assert table.columns.records() == cols.records()


def test_an_empty_table_round_trips():
    table = decode_step_table(encode_step_table(StepColumns.empty(), np.array([], np.int64)))
    assert len(table.columns) == 0 and table.frame_steps.tolist() == []
    _same(table.columns, StepColumns.empty())


def test_same_columns_same_bytes():
    cols = _columns()
    frames = np.arange(len(cols))
    assert encode_step_table(cols, frames) == encode_step_table(_columns(), frames.copy())


def _raw(cols: StepColumns) -> tuple[dict[str, np.ndarray], dict]:
    data = zstandard.ZstdDecompressor().decompress(encode_step_table(cols, np.arange(3)))
    (size,) = struct.unpack_from("<Q", data)
    meta = json.loads(json.loads(data[8 : 8 + size])["__metadata__"]["table"])
    return safetensors.numpy.load(data), meta


def _pack(tensors: dict[str, np.ndarray], meta: dict) -> bytes:
    raw = safetensors.numpy.save(tensors, metadata={"table": json.dumps(meta)})
    return zstandard.ZstdCompressor().compress(raw)


def test_bad_tables_say_what_is_wrong():
    tensors, meta = _raw(_columns())
    with pytest.raises(ValueError, match="does not decompress"):
        decode_step_table(b"not zstd at all")
    with pytest.raises(ValueError, match="shorter than its header"):
        decode_step_table(zstandard.ZstdCompressor().compress(b"abc"))
    with pytest.raises(UnknownTableLayout, match="layout '9', this reader reads 1"):
        decode_step_table(_pack(tensors, {**meta, "version": "9"}))
    missing = {k: v for k, v in tensors.items() if k != "values/speed"}
    with pytest.raises(ValueError, match="has no values/speed"):
        decode_step_table(_pack(missing, meta))
    short = {**tensors, "values/speed": tensors["values/speed"][:-1]}
    with pytest.raises(ValueError, match=r"values/speed is float64\[11\], expected float64\[12\]"):
        decode_step_table(_pack(short, meta))
    codes = {**tensors, "values/controller": np.full(12, 7, dtype=np.int32)}
    with pytest.raises(ValueError, match="controller codes are outside its vocabulary"):
        decode_step_table(_pack(codes, meta))
    with pytest.raises(ValueError, match="no vocabulary for track_id"):
        decode_step_table(_pack(tensors, {k: v for k, v in meta.items() if k != "vocab/track_id"}))


def test_strings_keep_trailing_nuls():
    """The vocabulary is made of Python strings: numpy's fixed-width unicode would drop a
    trailing NUL, and the table would disagree with the chunks of a log its writer made."""
    cols = _columns()
    ids = np.array([v + "\x00" * (i % 3) for i, v in enumerate(cols.values["track_id"])], object)
    named = StepColumns({**cols.values, "track_id": ids}, cols.present)
    table = decode_step_table(encode_step_table(named, np.arange(3)))
    assert table.columns.values["track_id"].tolist() == ids.tolist()


def test_a_table_is_refused_before_it_inflates_past_its_bound():
    assert table_size_bound(0) == 1 << 20
    assert table_size_bound(1000) == (1 << 20) + 2048 * 1000
    assert table_size_bound(10**12) == 1 << 31  # never more than 2 GiB
    cols = _columns()
    data = encode_step_table(cols, np.arange(3))
    assert len(decode_step_table(data, table_size_bound(len(cols))).columns) == len(cols)
    with pytest.raises(ValueError, match="does not decompress"):
        decode_step_table(data, 100)
    bomb = zstandard.ZstdCompressor().compress(bytes(64 << 20))  # 64 MiB of zeros in ~2 kB
    with pytest.raises(ValueError, match="does not decompress"):
        decode_step_table(bomb, table_size_bound(45))


def test_deeply_nested_json_is_a_value_error():
    deep = b"[" * 100_000
    with pytest.raises(ValueError, match="header does not parse"):
        decode_step_table(zstandard.ZstdCompressor().compress(struct.pack("<Q", len(deep)) + deep))
    tensors, meta = _raw(_columns())
    with pytest.raises(ValueError, match="no vocabulary for track_id"):
        decode_step_table(_pack(tensors, {**meta, "vocab/track_id": "[" * 100_000}))


def test_mismatch_names_the_field_and_step():
    cols = _columns()
    table = decode_step_table(encode_step_table(cols, np.arange(len(cols))))
    assert step_table_mismatch(table, cols, list(range(len(cols)))) == ""
    speed = cols.values["speed"].copy()
    speed[4] = -0.0 if speed[4] == 0.0 else speed[4] * 2  # bit for bit: -0.0 differs from 0.0
    other = StepColumns({**cols.values, "speed": speed}, cols.present)
    why = step_table_mismatch(table, other, list(range(len(cols))))
    assert why == "speed differs at step 4 (1 rows)"
    assert "lists 12 frames, the chunks 11" in step_table_mismatch(table, cols, list(range(11)))
    assert "holds 12 steps, the chunks 6" in step_table_mismatch(table, cols.take(np.arange(6)), [])


# --- a written log ------------------------------------------------------------------------------
@pytest.fixture
def log(tmp_path):
    return write_synthetic_log(tmp_path / "d.mcap", n_tracks=3, steps_per_track=15, seed=5)


def _fast(path):
    with open(path, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        return read_step_table(buf, str(path))


def test_a_closed_log_carries_the_steps_its_chunks_hold(log):
    fast = _fast(log)
    assert fast is not None
    with LogReader(log) as r:
        assert r.report.complete
        _same(fast.table.columns, r.channel_data("/drive/step"))
        assert fast.table.frame_steps.tolist() == r.frame_steps()
        assert fast.metadata == r.metadata and fast.metadata.schema_version == "1.2"


def test_the_official_reader_checks_the_data_section_crc(log):
    """The mcap library validates DataEnd's CRC over the data section: it must agree."""
    data = log.read_bytes()
    records = list(StreamReader(open(log, "rb"), validate_crcs=True).records)  # noqa: SIM115
    (end,) = [r for r in records if type(r).__name__ == "DataEnd"]
    assert end.data_section_crc != 0
    summary = mcapio.read_summary(data)
    assert summary is not None and mcapio.data_section_crc_ok(data, summary)


def test_the_index_reads_the_table_and_gives_what_the_chunks_give(tmp_path, monkeypatch):
    kw = dict(n_tracks=3, steps_per_track=15, seed=5)
    new = write_synthetic_log(tmp_path / "new.mcap", **kw)
    old = write_synthetic_log(tmp_path / "old.mcap", step_table=False, **kw)  # schema 1.1
    from_chunks = index_logs([old], use_cache=False)

    def no_reader(*a, **k):
        raise AssertionError("the chunks were read")

    monkeypatch.setattr(index_mod, "LogReader", no_reader)
    from_table = index_logs([new], use_cache=False)
    assert from_table.logs[0].sha256 == index_mod.file_sha256(new)  # hashed on its thread
    assert from_table.logs[0].steps == 45 and from_table.logs[0].frames == 45
    per_file = ("file", "file_sha256", "schema_version")
    same = [c for c in from_table.frame.columns if c not in per_file]
    assert from_table.frame.select(same).equals(from_chunks.frame.select(same))
    with pytest.raises(AssertionError, match="the chunks were read"):
        index_logs([old], use_cache=False)  # a 1.1 log has no table


def _flip(path, offset: int) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= 0xFF
    path.write_bytes(bytes(data))


def test_a_changed_byte_in_a_step_chunk_sends_the_index_to_the_chunks(log):
    with LogReader(log) as r:
        ref = next(c for c in r.scan.chunks if c.number not in set(r.frame_chunks()))
    _flip(log, ref.data_start + 3)
    assert _fast(log) is None  # the data section's CRC no longer matches
    with pytest.warns(index_mod.IndexWarning, match=f"chunk {ref.number} at byte"):
        index = index_logs([log], use_cache=False)
    assert index.logs[0].problems and index.logs[0].steps < 45


def test_a_damaged_table_is_reported_and_the_chunks_are_used(log):
    with LogReader(log) as r:
        (att,) = [a for a in r.scan.attachments if a.name == STEP_TABLE_ATTACHMENT]
    at = log.read_bytes().find(att.data[:64], att.offset)
    _flip(log, at + len(att.data) // 2)  # inside the table's bytes: the attachment's CRC fails
    assert _fast(log) is None
    with pytest.warns(index_mod.IndexWarning, match="attachment 'rgdagger.steps'.*fails its CRC"):
        index = index_logs([log], use_cache=False)
    assert index.logs[0].steps == 45  # every step is still read, from the chunks
    with pytest.warns(LogWarning, match="fails its CRC"), LogReader(log, allow_damaged=True) as r:
        assert STEP_TABLE_ATTACHMENT not in r.attachments()  # not the bytes that were written
        assert any("rgdagger.steps" in p for p in r.report.problems)


def test_a_table_that_disagrees_with_the_chunks_is_damage(tmp_path, monkeypatch):
    real = log_file.encode_step_table

    def lying(columns, frames):
        speed = columns.values["speed"].copy()
        speed[7] += 1.0
        return real(StepColumns({**columns.values, "speed": speed}, columns.present), frames)

    monkeypatch.setattr(log_file, "encode_step_table", lying)
    path = write_synthetic_log(tmp_path / "lie.mcap", n_tracks=1, steps_per_track=10)
    with pytest.warns(LogWarning, match="step table attachment disagrees with the chunks: "
                      "speed differs at step 7"):  # fmt: skip
        LogReader(path, allow_damaged=True).close()


def test_a_recovered_log_has_no_table_and_reads_from_its_chunks(log, tmp_path):
    """A damaged closed log's table still lists the steps of the chunk recover drops: it is
    not copied (copied, the recovered file would disagree with it)."""
    with LogReader(log) as r:
        ref = next(c for c in r.scan.chunks if c.number not in set(r.frame_chunks()))
    _flip(log, ref.data_start + 3)
    out = recover(log, tmp_path / "out.mcap").output
    with LogReader(out) as r:
        assert STEP_TABLE_ATTACHMENT not in r.attachments() and r.report.complete
        steps = len(r)
    assert 0 < steps < 45 and _fast(out) is None
    index = index_logs([out], use_cache=False)
    assert index.frame.height == steps and not index.logs[0].problems


def test_info_shows_the_table(log, tmp_path):
    old = write_synthetic_log(
        tmp_path / "old.mcap", n_tracks=1, steps_per_track=4, step_table=False
    )
    with LogReader(log) as r:
        s = summarize(r)
    assert s["step_table"]["steps"] == 45 and STEP_TABLE_ATTACHMENT not in s["attachments"]
    assert "  step table  45 steps, " in format_summary(s)
    with LogReader(old) as r:
        s = summarize(r)
    assert s["step_table"] is None
    assert "step table  none (the index decodes the step chunks)" in format_summary(s)


def test_a_newer_layout_is_not_damage(tmp_path, monkeypatch):
    """A table in a layout this reader does not know (a newer minor version's) is neither
    trusted nor called damage: the chunks are read, without a warning."""
    real = log_file.encode_step_table

    def future(columns, frames):
        raw = zstandard.ZstdDecompressor().decompress(real(columns, frames))
        (size,) = struct.unpack_from("<Q", raw)
        meta = json.loads(json.loads(raw[8 : 8 + size])["__metadata__"]["table"])
        return _pack(safetensors.numpy.load(raw), {**meta, "version": "9"})

    monkeypatch.setattr(log_file, "encode_step_table", future)
    path = write_synthetic_log(tmp_path / "new.mcap", n_tracks=1, steps_per_track=10)
    assert _fast(path) is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any LogWarning or IndexWarning fails the test
        with LogReader(path) as r:
            assert r.report.complete and not r.report.problems
        assert index_logs([path], use_cache=False).logs[0].steps == 10


def test_a_malformed_table_record_with_every_crc_kept_is_not_trusted(log):
    """The table's record says it holds more bytes than it does, and the data section's CRC is
    made to match: the mcap library's own errors (EndOfFile, OverflowError) must not escape
    the fast path; the chunks are read and say what is wrong."""
    data = bytearray(log.read_bytes())
    summary = mcapio.read_summary(bytes(data))
    (ref,) = [a for a in summary.attachment_indexes if a.name == STEP_TABLE_ATTACHMENT]
    pos = ref.offset + 9 + 16  # opcode and length, log and create time
    pos += 4 + struct.unpack_from("<I", data, pos)[0]  # the name
    pos += 4 + struct.unpack_from("<I", data, pos)[0]  # the media type
    (length,) = struct.unpack_from("<Q", data, pos)
    crc_at = summary.start - 4  # DataEnd's CRC, the last 4 bytes before the summary
    for declared in (length + 4, (1 << 64) - 1):
        bad = bytearray(data)
        struct.pack_into("<Q", bad, pos, declared)
        struct.pack_into("<I", bad, crc_at, zlib.crc32(bytes(bad[: summary.start - 13])))
        log.write_bytes(bytes(bad))
        assert _fast(log) is None
        with pytest.warns(index_mod.IndexWarning, match="Attachment record at byte"):
            assert index_logs([log], use_cache=False).logs[0].steps == 45
