"""A file whose parts disagree is damaged and says so: the chunk index, the message indexes,
the statistics and the step numbers are checked against the chunks, the summary against its
CRC; reading goes on past a damaged range; ``recover`` writes what an independent reader takes.
"""

from __future__ import annotations

import bisect
import gc
import os
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rgdagger.datasets import mcapio
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.mcap_writer import STEPS
from rgdagger.datasets.recover import recover
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.errors import LogError
from tests.log_copies import rewrite

STEPS_PER_CHUNK = 5


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_synthetic_log(tmp_path_factory.mktemp("log") / "drive.mcap", steps_per_track=20)


@pytest.fixture(scope="module")
def good_steps(good):
    with LogReader(good) as r:
        chunks = _chunks(good)
        _CHUNKS[:] = [chunks]
        ends = [c.end_time for c in chunks]  # a step is in the first chunk that ends after it
        times = [round(s.sim_time * 1e9) for s in r.steps()]
        _STEP_CHUNK.update({s.step: bisect.bisect_left(ends, t)
                            for s, t in zip(r.steps(), times, strict=True)})  # fmt: skip
        return r.steps()


def _chunks(path: Path) -> list[mcapio.ChunkRef]:
    """The step chunks (schema 1.1 writes each second's frames in a chunk of their own,
    before it): the chunks whose damage costs steps."""
    with LogReader(path) as r:
        frames = set(r.frame_chunks())
        return [c for c in r.scan.chunks if c.number not in frames]


def _frame_chunks(path: Path) -> list[mcapio.ChunkRef]:
    with LogReader(path) as r:
        return [r.scan.chunks[n] for n in r.frame_chunks()]


def _summary_start(data: bytes) -> int:
    footer = len(data) - 8 - 29
    return struct.unpack_from("<Q", data, footer + 9)[0]


def _write(path: Path, data: bytes | bytearray) -> Path:
    path.write_bytes(bytes(data))
    return path


def _without(good_steps, *chunks: int):
    """The good log's steps but those of step chunks ``chunks`` (negative: from the end)."""
    n = len(_CHUNKS[0])
    lost = {c % n for c in chunks}
    return [s for s in good_steps if _STEP_CHUNK[s.step] not in lost]


_STEP_CHUNK: dict[int, int] = {}
_CHUNKS: list[list[mcapio.ChunkRef]] = []


def independent_read(path: Path) -> int:
    """Read every message with the ``mcap`` package (CRCs validated) and decode each with its
    embedded protobuf schema (mcap_protobuf); returns the message count."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = 0
        for _schema, _channel, _message, decoded in reader.iter_decoded_messages():
            assert decoded is not None
            n += 1
        assert n == summary.statistics.message_count
        return n


# --- the cases of the issue ----------------------------------------------------------------


def test_a_chunk_zeroed_after_its_header_is_damage(good, good_steps, tmp_path):
    """The chunk reads as an empty one with CRC 0: the chunk index, the message indexes, the
    statistics and the step numbers all say otherwise."""
    ref = _chunks(good)[2]
    data = bytearray(good.read_bytes())
    data[ref.offset + 9 : ref.offset + 49] = bytes(40)
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.raises(LogError) as exc:
        LogReader(bad)
    msg = str(exc.value)
    assert f"record at byte {ref.offset} is malformed" in msg  # its records do not fill it
    assert "steps missing: 10-14" in msg and "the summary counts" in msg  # chunk 2: 10-14
    with pytest.warns(LogWarning, match=f"byte {ref.offset}"):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == _without(good_steps, 2) and not r.report.complete


def test_an_empty_zero_crc_chunk_without_a_summary_is_damage(good, good_steps, tmp_path):
    """The same in a file cut before its summary (a crash's .partial): our writer writes no
    empty chunk and always a CRC."""
    ref = _chunks(good)[2]
    data = bytearray(good.read_bytes())
    data[ref.offset + 9 : ref.offset + 49] = bytes(40)
    cut = _write(tmp_path / "bad.mcap.partial", data[: _summary_start(bytes(data)) - 13])
    with pytest.warns(LogWarning, match=r"record at byte \d+ is malformed.*steps missing: 10-14"):
        r = LogReader(cut)
    assert r.steps() == _without(good_steps, 2)


def test_a_flipped_byte_in_the_summary_fails_its_crc(good, good_steps, tmp_path):
    data = bytearray(good.read_bytes())
    at = _summary_start(bytes(data)) + 40  # inside the first summary schema
    data[at] ^= 0x10
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.raises(LogError, match="the summary section fails its CRC"):
        LogReader(bad)
    with pytest.warns(LogWarning, match="summary section fails its CRC"):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == good_steps
    good_schemas = {k: v.data for k, v in _scan(good).schemas.items()}
    assert {k: v.data for k, v in r.scan.schemas.items()} == good_schemas  # data-section copies
    r.close()
    out = recover(bad).output
    assert independent_read(out) == independent_read(good)
    with LogReader(out) as fixed:
        assert fixed.report.complete and fixed.steps() == good_steps


def _scan(path: Path) -> mcapio.Scan:
    return mcapio.scan(path.read_bytes())


def test_a_damaged_data_section_schema_is_replaced_by_the_verified_summary_copy(good, tmp_path):
    sc = _scan(good)
    schema = sc.schemas[1]
    data = bytearray(good.read_bytes())
    at = bytes(data).index(schema.data)
    data[at + 20] ^= 0x01
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.raises(LogError, match="schema 1 in the data section differs from the summary"):
        LogReader(bad)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        out = recover(bad).output
    with LogReader(out) as r:
        assert r.scan.schemas[1].data == schema.data
    independent_read(out)


def test_recover_never_copies_an_unverified_schema(good, tmp_path):
    """A .partial (no summary to verify against) whose schema was damaged: recover writes the
    project's own schema for the project's channels, and other tools decode the result."""
    sc = _scan(good)
    data = bytearray(good.read_bytes())
    at = bytes(data).index(sc.schemas[2].data)
    data[at + 30] ^= 0x40
    cut = _write(tmp_path / "d.mcap.partial", data[: _summary_start(bytes(data)) - 13])
    out = recover(cut).output
    assert independent_read(out) == independent_read(good)
    with LogReader(out) as r:
        assert {k: v.data for k, v in r.scan.schemas.items()} == {
            k: v.data for k, v in sc.schemas.items()
        }


def test_statistics_that_disagree_with_the_chunks_are_damage(good, good_steps, tmp_path):
    def more(w):
        w._message_count += 3
        w._channel_counts[1] += 3

    bad = rewrite(good, tmp_path / "bad.mcap", before_finish=more)
    with pytest.raises(LogError, match=r"the summary counts \d+ messages, \d+ were read"):
        LogReader(bad)


def test_a_chunk_the_chunk_index_does_not_list_is_not_read(good, good_steps, tmp_path):
    n = _chunks(good)[3].number
    bad = rewrite(good, tmp_path / "bad.mcap", before_finish=lambda w: w._chunk_indexes.pop(n))
    with pytest.raises(LogError, match=rf"chunk {n} at byte \d+ is corrupted: not in the summary"):
        LogReader(bad)
    with pytest.warns(LogWarning):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == _without(good_steps, 3)


def test_a_chunk_index_entry_that_disagrees_drops_its_chunk(good, good_steps, tmp_path):
    def shift(w):
        ci = w._chunk_indexes[4]
        ci.message_end_time += 1

    bad = rewrite(good, tmp_path / "bad.mcap", before_finish=shift)
    with pytest.raises(LogError, match=r"chunk 4 .* disagrees with the summary's chunk index"):
        LogReader(bad)


def test_message_indexes_that_disagree_with_their_chunk_are_damage(good, good_steps, tmp_path):
    n = _chunks(good)[1].number
    steps = next(c for c, ch in _scan(good).channels.items() if ch.topic == "/drive/step")

    def drop_one(w, number):
        if number == n:
            entries = w._open[STEPS].index[steps]
            del entries[-2:]

    bad = rewrite(good, tmp_path / "bad.mcap", before_flush=drop_one)
    with pytest.raises(
        LogError, match=rf"chunk {n} at byte \d+: its message indexes \(\d+ entries\) disagree"
    ):
        LogReader(bad)
    with pytest.warns(LogWarning):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == good_steps  # the chunk's records verify by their CRC: kept


# --- reading on past damage ----------------------------------------------------------------


def test_a_zeroed_range_across_records_reads_on_from_the_chunk_index(good, good_steps, tmp_path):
    refs = _chunks(good)
    data = bytearray(good.read_bytes())
    a = (refs[3].data_start + refs[3].data_end) // 2
    b = (refs[4].data_start + refs[4].data_end) // 2
    data[a:b] = bytes(b - a)
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.raises(LogError, match=r"skipped bytes \d+-\d+"):
        LogReader(bad)
    with pytest.warns(LogWarning):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == _without(good_steps, 3, 4)
    for step in r.frame_steps():
        assert r.frame(step).shape == (66, 200, 3)


def test_without_a_summary_reading_scans_for_the_next_verified_chunk(good, good_steps, tmp_path):
    refs = _chunks(good)
    data = bytearray(good.read_bytes())
    a = (refs[3].data_start + refs[3].data_end) // 2
    b = (refs[4].data_start + refs[4].data_end) // 2
    data[a:b] = bytes(b - a)
    cut = _write(tmp_path / "d.mcap.partial", data[: refs[-1].data_end - 10])  # last chunk cut
    with pytest.warns(LogWarning, match=r"skipped bytes \d+-\d+"):
        r = LogReader(cut)
    assert r.steps() == _without(good_steps, 3, 4, -1)
    r.close()
    out = recover(cut).output
    with LogReader(out) as fixed:
        assert fixed.report.complete and fixed.steps() == _without(good_steps, 3, 4, -1)
    independent_read(out)


def test_a_flipped_length_field_reads_on(good, good_steps, tmp_path):
    ref = _chunks(good)[5]
    data = bytearray(good.read_bytes())
    data[ref.offset + 6] ^= 0x20  # the chunk record's length now overruns the file
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.warns(LogWarning):
        r = LogReader(bad, allow_damaged=True)
    assert r.steps() == _without(good_steps, 5)


def test_recover_says_what_to_do_with_the_partial(good, tmp_path):
    data = good.read_bytes()
    partial = _write(tmp_path / "d.mcap.partial", data[: len(data) // 2])
    text = recover(partial).summary()
    assert f"{partial} is left as it was: delete it once the recovered log reads" in text
    assert partial.exists() and (tmp_path / "d.mcap").exists()


RERUN = Path(sys.executable).with_name("rerun")


def rerun_check(path: Path) -> None:
    """Rerun's MCAP importer (the Rust ``mcap`` crate) takes the file: ``rerun mcap check``."""
    if not RERUN.exists():
        pytest.skip("the rerun CLI is not installed beside this Python")
    env = {**os.environ, "RERUN_ANALYTICS": "off"}
    done = subprocess.run([str(RERUN), "mcap", "check", str(path)], capture_output=True,
                          text=True, timeout=120, env=env)  # fmt: skip
    assert done.returncode == 0, done.stdout[-1500:] + done.stderr[-1500:]


def test_rerun_rejects_the_damaged_summary_and_takes_the_recovered_file(good, tmp_path):
    data = bytearray(good.read_bytes())
    data[_summary_start(bytes(data)) + 40] ^= 0x10
    bad = _write(tmp_path / "bad.mcap", data)
    with pytest.raises(AssertionError):
        rerun_check(bad)  # the check can fail: it does on the damaged file
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        out = recover(bad).output
    rerun_check(out)


def test_one_policy_for_every_command(good, tmp_path, capsys):
    """A damaged log (one corrupted chunk): every command reads the rest and warns, naming
    the file; with --strict every command refuses it."""
    from rgdagger.datasets.__main__ import main as datasets_main
    from rgdagger.evaluate.__main__ import main as evaluate_main

    ref = _chunks(good)[2]
    data = bytearray(good.read_bytes())
    data[ref.data_start + 30] ^= 0xFF
    bad = _write(tmp_path / "bad.mcap", data)
    commands = [
        (datasets_main, ["info", str(bad)]),
        (datasets_main, ["index", str(bad), "--no-cache"]),
        (datasets_main, ["select", str(bad), "--select", "rg", "--no-cache"]),
        (datasets_main, ["build", str(bad), "--select", "rg", "--no-cache",
                         "--no-progress", "--out", str(tmp_path / "ds")]),
        (evaluate_main, ["report", str(bad), "--out", str(tmp_path / "report")]),
        (evaluate_main, ["rescore", str(bad), "--rule", "rg"]),
        (evaluate_main, ["replay", str(bad), "--rrd", str(tmp_path / "r.rrd"), "--quiet"]),
    ]  # fmt: skip
    for main, argv in commands:
        gc.collect()  # readers other tests left open warn now, not inside the command's output
        code = main(argv)
        # rescore reads the log, then needs expert labels the synthetic drive lacks: exit 2
        assert code == (2 if argv[0] == "rescore" else 0), argv
        err = capsys.readouterr().err
        assert f"warning: {bad}: damaged log" in err and f"chunk {ref.number}" in err, (argv, err)
        assert main([*argv, "--strict"]) == 2, argv
        err = capsys.readouterr().err
        errors = [line for line in err.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and errors[0].startswith(f"error: {bad}: damaged log"), (argv, err)


# --- the bulk walk of a verified summary's chunk groups (#18) --------------------------------


def _both_scans(path: Path, monkeypatch) -> tuple[mcapio.Scan, mcapio.Scan]:
    """The scan as made (chunk groups the verified index vouches for taken in bulk) and the
    record-by-record walk of the same bytes."""
    data = path.read_bytes()
    bulk = mcapio.scan(data)
    with monkeypatch.context() as m:
        m.setattr(mcapio, "_indexed_groups", lambda *args: {})
        walked = mcapio.scan(data)
    return bulk, walked


def _edited(good: Path, tmp_path: Path, name: str) -> Path:
    """Copies of ``good`` whose data section disagrees with its (still verified) summary, or
    whose records are damaged, one way each."""
    refs = _chunks(good)
    data = bytearray(good.read_bytes())
    if name == "end time":  # a chunk's header (no CRC) no longer says what the index says
        data[refs[2].offset + 9 + 8] ^= 0x01
    elif name == "message index channel":  # a MessageIndex record names another channel
        data[refs[4].data_end + 9] ^= 0x04
    elif name == "message index entry":  # an entry's offset (no CRC): the walk takes it too
        data[refs[1].data_end + 15 + 8] ^= 0x10
    elif name == "length":
        data[refs[5].offset + 6] ^= 0x20
    elif name == "opcode":
        data[refs[3].offset] = 0x7E
    return _write(tmp_path / f"{name.replace(' ', '-')}.mcap", data)


@pytest.mark.parametrize(
    "name",
    ["none", "end time", "message index channel", "message index entry", "length", "opcode"],
)
def test_the_bulk_walk_finds_what_the_record_walk_finds(good, tmp_path, monkeypatch, name):
    path = good if name == "none" else _edited(good, tmp_path, name)
    bulk, walked = _both_scans(path, monkeypatch)
    assert bulk.chunks == walked.chunks
    assert bulk.mi_table.tolist() == walked.mi_table.tolist()
    assert bulk.message_indexes == walked.message_indexes
    assert (bulk.problems, bulk.end, bulk.footer) == (walked.problems, walked.end, walked.footer)
    assert bulk.index_checked == (name in ("none", "message index entry"))
    assert not walked.index_checked  # nothing was taken in bulk
    if name != "none":  # and the reader says the file is damaged, whichever walk it took
        with pytest.raises(LogError):
            LogReader(path)


def test_the_chunk_index_parsed_at_once_is_the_record_by_record_parse(good):
    data = good.read_bytes()
    summary = mcapio.scan(data).summary
    assert summary is not None and summary.verified
    pos, parsed = summary.start, []
    while pos < summary.footer:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == mcapio.Opcode.CHUNK_INDEX:
            parsed.append(mcapio._chunk_index(data, pos + 9, pos + 9 + length))
        pos += 9 + length
    assert len(parsed) == len(_chunks(good)) + len(_frame_chunks(good))
    assert summary.chunk_indexes == parsed
