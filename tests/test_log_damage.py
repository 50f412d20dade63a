"""Bad input and crashes: each gives a clear LogError (file + problem + what is readable), a
crashed writer's .partial reads up to its last chunk, and ``recover`` makes it whole."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer as ProtobufWriter

import rgdagger.datasets.log as log
import rgdagger.datasets.log_writer as log_writer
from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.mcap_writer import McapFileWriter
from rgdagger.datasets.records import check_schema_version
from rgdagger.datasets.recover import default_output, recover
from rgdagger.datasets.synthetic import (
    arc_track,
    fake_checkpoint,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.errors import LogError
from tests.log_copies import rewrite

STEPS_PER_CHUNK = 5  # dt 0.2 s, chunk_seconds 1.0


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_synthetic_log(tmp_path_factory.mktemp("log") / "drive.mcap", steps_per_track=20)


@pytest.fixture(scope="module")
def good_steps(good):
    with LogReader(good) as r:
        return r.steps()


def _copy(src: Path, dst: Path, data: bytes | None = None) -> Path:
    dst.write_bytes(src.read_bytes() if data is None else data)
    return dst


# --- not ours ----------------------------------------------------------------------------------


def test_not_mcap(tmp_path):
    path = _copy(Path(__file__), tmp_path / "notes.mcap")
    with pytest.raises(LogError, match=r"notes\.mcap: not an MCAP file"):
        LogReader(path)
    with pytest.raises(LogError, match=r"empty\.mcap: empty file"):
        LogReader(_copy(path, tmp_path / "empty.mcap", b""))


def test_missing_file(tmp_path):
    with pytest.raises(LogError, match=r"nope\.mcap: no such log file"):
        LogReader(tmp_path / "nope.mcap")


def test_mcap_from_another_tool(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as fh, ProtobufWriter(fh) as w:
        w.write_message("/rosout", Log(message="hi"), log_time=1, publish_time=1)
    with pytest.raises(LogError) as exc:
        LogReader(path)
    msg = str(exc.value)
    assert "other.mcap: not an rgdagger log" in msg and "/rosout" in msg
    assert "no 'rgdagger' metadata record" in msg and "mcap-python" in msg


def test_unknown_major_schema_version_is_rejected(tmp_path, monkeypatch):
    monkeypatch.setattr(log_writer, "SCHEMA_VERSION", "2.0")
    path = write_synthetic_log(tmp_path / "future.mcap", n_tracks=1, steps_per_track=3)
    monkeypatch.undo()
    with pytest.raises(LogError, match=r"future\.mcap: log schema version 2\.0 is not supported"):
        LogReader(path)
    with pytest.raises(LogError, match="reads major version 1"):
        LogReader(path, allow_damaged=True)


def test_newer_minor_version_is_read(tmp_path, monkeypatch):
    monkeypatch.setattr(log_writer, "SCHEMA_VERSION", "1.9")
    path = write_synthetic_log(tmp_path / "minor.mcap", n_tracks=1, steps_per_track=3)
    monkeypatch.undo()
    with LogReader(path) as r:
        assert r.metadata.schema_version == "1.9" and len(r) == 3


@pytest.mark.parametrize(
    ("version", "match"),
    [("1.0", None), ("1.12", None), ("0.9", "not supported"), ("3.1", "not supported"),
     ("one", "malformed"), ("1", "malformed"), (None, "no schema version")],
)  # fmt: skip
def test_check_schema_version(version, match):
    if match is None:
        assert check_schema_version(version, "f")[0] == 1
    else:
        with pytest.raises(LogError, match=match):
            check_schema_version(version, "f")


# --- truncation --------------------------------------------------------------------------------


def test_truncated_complete_file_is_an_error_naming_what_is_readable(good, tmp_path):
    data = good.read_bytes()
    cut = _copy(good, tmp_path / "cut.mcap", data[: len(data) * 2 // 3])
    with pytest.raises(LogError) as exc:
        LogReader(cut)
    msg = str(exc.value)
    assert msg.startswith(f"{cut}: incomplete log (file ends inside a")
    assert "could still read" in msg and "steps" in msg and "recover" in msg


def test_truncated_file_reads_a_prefix_with_a_warning(good, good_steps, tmp_path):
    data = good.read_bytes()
    cut = _copy(good, tmp_path / "cut.mcap", data[: len(data) // 2])
    with pytest.warns(LogWarning, match=r"cut\.mcap: incomplete log .* read \d+ steps"):
        r = LogReader(cut, allow_damaged=True)
    steps = r.steps()
    assert 0 < len(steps) < len(good_steps) and steps == good_steps[: len(steps)]
    assert len(steps) % STEPS_PER_CHUNK == 0  # whole chunks only
    assert not r.report.complete and r.report.bytes_read < r.report.file_size


def test_truncation_at_any_byte_reads_a_prefix_or_says_why_not(good, good_steps, tmp_path):
    data = good.read_bytes()
    path = tmp_path / "cut.mcap.partial"
    for cut in range(0, len(data), max(len(data) // 97, 1)):
        path.write_bytes(data[:cut])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)
            try:
                r = LogReader(path)
            except LogError as exc:
                assert str(path) in str(exc)
                continue
        steps = r.steps()
        assert steps == good_steps[: len(steps)], cut
        for step in r.frame_steps():
            assert r.frame(step).shape == (66, 200, 3)
        r.close()


# --- corruption --------------------------------------------------------------------------------


def _chunk_offsets(path: Path) -> list[int]:
    with LogReader(path) as r:
        return [c.offset for c in r.scan.chunks]


def _step_chunk(path: Path, k: int):
    """The k-th step chunk (schema 1.1: each follows the chunk of its steps' frames)."""
    with LogReader(path) as r:
        frames = set(r.frame_chunks())
        return [c for c in r.scan.chunks if c.number not in frames][k]


def _frame_chunk(path: Path, k: int):
    with LogReader(path) as r:
        return r.scan.chunks[r.frame_chunks()[k]]


def _flip_crc(good: Path, out: Path, offset: int) -> Path:
    data = bytearray(good.read_bytes())
    crc_at = offset + 9 + 24  # opcode, length, start, end, uncompressed size
    (crc,) = struct.unpack_from("<I", data, crc_at)
    struct.pack_into("<I", data, crc_at, crc ^ 0xDEADBEEF)
    return _copy(good, out, bytes(data))


def test_corrupted_chunk_crc_is_an_error_that_says_what_else_reads(good, good_steps, tmp_path):
    ref = _step_chunk(good, 2)
    bad = _flip_crc(good, tmp_path / "bad.mcap", ref.offset)
    with pytest.raises(LogError) as exc:
        LogReader(bad)
    msg = str(exc.value)
    n, offset = ref.number, ref.offset
    assert f"bad.mcap: damaged log (chunk {n} at byte {offset} is corrupted: CRC mismatch" in msg
    assert f"could still read {len(good_steps) - STEPS_PER_CHUNK} steps" in msg
    with pytest.warns(LogWarning, match=f"chunk {n}"):
        r = LogReader(bad, allow_damaged=True)
    lost = set(range(2 * STEPS_PER_CHUNK, 3 * STEPS_PER_CHUNK))
    assert r.steps() == [s for s in good_steps if s.step not in lost]
    assert r.report.chunks_bad == 1


def test_a_frame_chunk_is_not_read_on_opening_and_fails_its_crc_when_asked(good, good_steps,
                                                                           tmp_path):  # fmt: skip
    """Opening reads no frame chunk (so a wrong CRC there is not seen: the steps are all
    there); the first frame asked for from it, or ``verify_frames``, checks it."""
    ref = _frame_chunk(good, 2)
    bad = _flip_crc(good, tmp_path / "bad.mcap", ref.offset)
    lost = list(range(2 * STEPS_PER_CHUNK, 3 * STEPS_PER_CHUNK))
    with LogReader(bad) as r:
        assert r.steps() == good_steps and r.report.complete
        assert r.frame(0).shape == (66, 200, 3)
        with pytest.raises(LogError, match=rf"chunk {ref.number} at byte {ref.offset} \(camera"):
            r.frame(lost[0])
        with pytest.raises(LogError, match=f"damaged log .chunk {ref.number} .*CRC mismatch"):
            r.verify_frames()
    with (
        pytest.warns(LogWarning, match=f"chunk {ref.number}"),
        LogReader(bad, allow_damaged=True) as r,
    ):
        assert r.verify_frames() and not r.report.complete and r.report.chunks_bad == 1
        assert r.frame_steps() == [s.step for s in good_steps if s.step not in lost]
        assert r.steps() == good_steps  # a frame chunk's damage costs frames, not steps
    with LogReader(good) as r:
        assert r.verify_frames() == [] and r.report.complete


def test_corrupted_chunk_data_is_an_error(good, tmp_path):
    offset = _chunk_offsets(good)[1]
    data = bytearray(good.read_bytes())
    for i in range(offset + 200, offset + 216):
        data[i] ^= 0x5A
    bad = _copy(good, tmp_path / "bad.mcap", bytes(data))
    with pytest.raises(
        LogError, match=r"chunk 1 at byte \d+ is corrupted: (CRC mismatch|does not)"
    ):
        LogReader(bad)


@pytest.mark.parametrize(
    ("topic", "head", "tail", "what"),
    [
        (log.TOPIC_STEP, b"", b"\x2b", "a step record does not decode"),  # group wire type
        (log.TOPIC_STEP, b"", b"\x30\x07", "unknown controller code 7"),
        (log.TOPIC_CAMERA, b"", b"\x12\x7f", "a camera frame does not decode"),  # overruns
        # a schema field with the wrong wire type early in a message (field 5 as a varint, field
        # 2 of the image as a varint): that chunk only, not every chunk decoded with it
        (log.TOPIC_STEP, b"\x28\x00", b"", "field 5 of wire type 0"),
        (log.TOPIC_CAMERA, b"\x10\x00", b"", "field 2 of wire type 0"),
    ],
)
def test_a_message_that_does_not_decode_drops_its_chunk(good, good_steps, tmp_path, topic, head,
                                                        tail, what):  # fmt: skip
    bad_step = 2 * STEPS_PER_CHUNK + 1  # in chunk 2; the CRC of the rewritten chunk is valid
    bad = rewrite(
        good, tmp_path / "bad.mcap",
        edit=lambda t, seq, data: head + data + tail if (t, seq) == (topic, bad_step) else data,
    )  # fmt: skip
    camera = topic == log.TOPIC_CAMERA  # the frame chunk of steps 10-14, or their step chunk
    n = (_frame_chunk if camera else _step_chunk)(good, 2).number
    with pytest.raises(LogError, match=rf"chunk {n} at byte \d+ is corrupted: .*{what}"):
        LogReader(bad)
    with pytest.warns(LogWarning, match=f"chunk {n}"):
        r = LogReader(bad, allow_damaged=True)
    lost = set(range(2 * STEPS_PER_CHUNK, 3 * STEPS_PER_CHUNK))
    assert r.steps() == [s for s in good_steps if camera or s.step not in lost]
    assert r.frame_steps() == [s.step for s in good_steps if not camera or s.step not in lost]
    assert r.report.chunks_bad == 1


def test_the_first_message_that_does_not_decode_names_the_chunks_problem(good, tmp_path):
    """Two bad messages in one chunk, on two channels: the error names the first in the file
    (the road of track 1 comes before the record of step 21), whatever the channel order."""
    broken = {(log.TOPIC_ROAD, 1): b"\x12\x7f", (log.TOPIC_STEP, 21): b"\x2b"}
    bad = rewrite(good, tmp_path / "bad.mcap",
                  edit=lambda t, seq, data: data + broken.get((t, seq), b""))  # fmt: skip
    n = _step_chunk(good, 4).number  # track 1 starts at step 20
    with pytest.raises(LogError, match=rf"chunk {n} at byte \d+ is corrupted: a /map/road"):
        LogReader(bad)


def test_a_faithful_rewrite_reads_the_same(good, good_steps, tmp_path):
    same = rewrite(good, tmp_path / "same.mcap", edit=lambda t, seq, data: data)
    with LogReader(same) as r:
        assert r.steps() == good_steps
        assert r.report.complete


# --- a writer killed mid-drive -----------------------------------------------------------------

CHILD = textwrap.dedent(
    """
    import sys, time
    from rgdagger.config.datasets import LogConfig
    from rgdagger.datasets.log import LogWriter
    from rgdagger.datasets.records import RunMetadata, TrackInfo
    from rgdagger.datasets.synthetic import (arc_track, fake_checkpoint, synthetic_frame,
                                             synthetic_steps)
    path, n_before_signal = sys.argv[1], int(sys.argv[2])
    tracks = [arc_track(0, 9), arc_track(1, 9)]
    meta = RunMetadata(algorithm="rg", iteration=1, seed=9, dt=0.2,
                       tracks=tuple(TrackInfo.of(t) for t in tracks))
    w = LogWriter(path, meta, LogConfig(chunk_seconds=1.0), novice=fake_checkpoint(9),
                  clock=lambda: 1.0)
    records = synthetic_steps(tracks, 30, 0.2, seed=9)
    n = 0
    for ti, track in enumerate(tracks):
        w.begin_track(track, ti, ti * 30 * 0.2)
        for _ in range(30):
            rec = next(records)
            w.write_step(rec, synthetic_frame(rec.step))
            n += 1
            if n == n_before_signal:
                print("ready", flush=True)
                time.sleep(120)  # killed here, mid-drive
    """
)


def test_sigkill_mid_drive_then_read_and_recover(tmp_path):
    path = tmp_path / "drive.mcap"
    env = {**os.environ, "RERUN_ANALYTICS": "off"}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), "42"], stdout=subprocess.PIPE, env=env
    )
    try:
        line = proc.stdout.readline()
        assert line.strip() == b"ready", line
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    partial = tmp_path / "drive.mcap.partial"
    assert partial.exists() and not path.exists()

    tracks = [arc_track(0, 9), arc_track(1, 9)]
    expected = list(synthetic_steps(tracks, 30, 0.2, seed=9))
    # 42 steps written; the chunk holding steps 40-41 was still open: lost (< 1 s of driving)
    with pytest.warns(LogWarning, match=r"drive\.mcap\.partial: incomplete log .* read 40 steps"):
        r = LogReader(partial)
    assert r.steps() == expected[:40]
    assert r.novice_checkpoint().weights == fake_checkpoint(9).weights
    assert [t.track_id for t in r.tracks()] == [t.track_id for t in tracks]
    r.close()

    result = recover(partial)
    assert result.output == path and result.steps == 40
    assert "file ends" in "; ".join(result.problems)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with LogReader(path) as fixed:
            assert fixed.report.complete and fixed.steps() == expected[:40]
            assert fixed.frame(39).shape == (66, 200, 3)
            meta = fixed.metadata
            assert [t.track_id for t in meta.tracks] == [t.track_id for t in tracks]
            assert fixed.novice_checkpoint().sha256 == meta.novice_sha256
            recovery = [m for m in fixed.scan.metadata if m.name == "rgdagger.recovery"]
            assert recovery and recovery[0].metadata["steps"] == "40"
    with open(path, "rb") as fh:  # a complete, indexed file for other tools too
        summary = make_reader(fh, validate_crcs=True).get_summary()
        assert summary is not None and len(summary.chunk_indexes) == 8 + 8  # steps, frames
        assert [c.compression for c in summary.chunk_indexes[:2]] == ["", "zstd"]
    with pytest.raises(LogError, match="already exists"):
        recover(partial)


@pytest.mark.parametrize("kind", ["steps", "frames"])
def test_recover_a_corrupted_file_drops_the_bad_chunk(good, good_steps, tmp_path, kind):
    offset = (_step_chunk if kind == "steps" else _frame_chunk)(good, 0).offset
    data = bytearray(good.read_bytes())
    struct.pack_into("<I", data, offset + 9 + 24, 1)  # a wrong (non-zero) CRC
    bad = _copy(good, tmp_path / "bad.mcap", bytes(data))
    result = recover(bad)
    # a lost step chunk takes its frame chunk along (frames of no step are not kept)
    assert result.output == tmp_path / "bad.recovered.mcap"
    assert result.chunks_lost == (2 if kind == "steps" else 1)
    with LogReader(result.output) as r:
        if kind == "steps":
            assert r.steps() == good_steps[STEPS_PER_CHUNK:]
        else:  # the steps stay, without their frames
            assert r.steps() == good_steps and r.frame_steps()[0] == STEPS_PER_CHUNK
        assert r.verify_frames() == [] and r.report.complete


def test_a_failed_recover_leaves_neither_output_nor_temporary_file(good, tmp_path, monkeypatch):
    src = _copy(good, tmp_path / "d.mcap.partial")

    def fail(self):
        raise OSError("disk full")

    monkeypatch.setattr(McapFileWriter, "finish", fail)
    with pytest.raises(OSError, match="disk full"):
        recover(src)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mcap.partial"]


def test_default_output_names():
    assert default_output("a/drive.mcap.partial") == Path("a/drive.mcap")
    assert default_output("a/drive.mcap") == Path("a/drive.recovered.mcap")


# --- the command -------------------------------------------------------------------------------


def test_info_command(good, capsys):
    assert datasets_main(["info", str(good)]) == 0
    out = capsys.readouterr().out
    for text in ("status      complete", "/drive/step", "/camera/front", "falls",
                 "algorithm rg, iteration 1", "train-000000", "expert queried"):  # fmt: skip
        assert text in out, text
    assert datasets_main(["info", "--json", str(good)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 40 and summary["expert_steps"] + summary["novice_steps"] == 40
    assert {c["topic"]: c["count"] for c in summary["channels"]}["/camera/front"] == 40


def test_info_bad_files_print_one_error_line_each(good, tmp_path, capsys):
    junk = _copy(Path(__file__), tmp_path / "junk.mcap")
    assert datasets_main(["info", str(junk), str(good), str(tmp_path / "gone.mcap")]) == 2
    captured = capsys.readouterr()
    errors = captured.err.strip().splitlines()
    assert len(errors) == 2 and all(e.startswith("error: ") for e in errors)
    assert "Traceback" not in captured.err and "status      complete" in captured.out
    with pytest.raises(LogError):
        datasets_main(["info", str(junk), "--debug"])


def test_info_partial_warns_and_recover_command(good, tmp_path, capsys):
    data = good.read_bytes()
    partial = _copy(good, tmp_path / "d.mcap.partial", data[: len(data) // 2])
    assert datasets_main(["info", str(partial)]) == 0
    captured = capsys.readouterr()
    assert captured.err.startswith("warning: ") and "INCOMPLETE" in captured.out
    assert datasets_main(["info", "--strict", str(partial)]) == 2
    capsys.readouterr()
    assert datasets_main(["recover", str(partial)]) == 0
    assert "recovered" in capsys.readouterr().out and (tmp_path / "d.mcap").exists()
    assert datasets_main(["recover", str(partial)]) == 2
    assert capsys.readouterr().err.startswith("error: ")
