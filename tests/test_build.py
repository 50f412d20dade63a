"""Build: frames decoded once, provenance per row, incremental == full byte for byte, atomic
output, bootstrap parts (thesis 3.5), the command line."""

from __future__ import annotations

import hashlib
import json
import os
import struct
from pathlib import Path

import numpy as np
import polars as pl
import pytest

import rgdagger
import rgdagger.datasets.frame_decoder as frame_decoder
from rgdagger.config.datasets import BuildConfig, SelectConfig
from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.datasets.bootstrap import assign_parts, draw_member, make_bootstrap
from rgdagger.datasets.build import build_dataset
from rgdagger.datasets.build_result import BuildWarning
from rgdagger.datasets.frames_file import FramesFile
from rgdagger.datasets.index import IndexWarning, index_logs
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.network_input import INPUT_SHAPE, to_network_input
from rgdagger.datasets.select import select
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.datasets.verify import verify_dataset
from rgdagger.errors import DataError, LogError
from rgdagger.train.data import TrainingSet, member_rows


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("logs")
    shape = {0: (1, 20), 1: (2, 15), 2: (2, 15)}
    return [
        write_synthetic_log(d / f"iter_{i:02d}.mcap", n_tracks=n, steps_per_track=k, seed=i + 1,
                            iteration=i)
        for i, (n, k) in shape.items()
    ]  # fmt: skip


@pytest.fixture
def cache(tmp_path) -> Path:
    return tmp_path / "cache"


def _files(d: Path) -> dict[str, bytes]:
    return {n: (d / n).read_bytes() for n in ("frames.npy", "manifest.parquet", "dataset.json")}


def test_build_writes_a_training_set_with_provenance(logs, tmp_path, cache):
    res = build_dataset(logs, tmp_path / "ds", "rg", SelectConfig(drop_after_takeover=1),
                        cache_dir=cache)  # fmt: skip
    expected = select(index_logs(logs, cache_dir=cache).frame, "rg",
                      SelectConfig(drop_after_takeover=1)).frame  # fmt: skip
    assert res.n == expected.height > 0 and res.decoded == res.n and res.reused == 0
    frames = np.load(tmp_path / "ds" / "frames.npy", mmap_mode="r")
    assert frames.dtype == np.uint8 and frames.shape == (res.n, 66, 200, 3)
    assert frames.flags["C_CONTIGUOUS"]
    m = pl.read_parquet(tmp_path / "ds" / "manifest.parquet")
    for col, dtype in {"label": pl.Float32, "track_id": pl.String, "iteration": pl.Int32,
                       "step": pl.Int64, "controller": pl.String, "source_file": pl.String,
                       "source_sha256": pl.String, "part": pl.Int16}.items():  # fmt: skip
        assert m[col].dtype == dtype, col
    assert "steps_since_takeover" in m.columns  # a field a filter used
    assert (m["controller"] == "expert").all()
    # every row points at its log and step: the frame and label are that step's
    readers = {str(p): LogReader(p) for p in logs}
    for i, row in enumerate(m.iter_rows(named=True)):
        path = row["source_file"]
        assert row["source_sha256"] == hashlib.sha256(Path(path).read_bytes()).hexdigest()
        reader = readers[path]
        np.testing.assert_array_equal(frames[i], reader.frame(row["step"]))
        rec = reader.steps()[row["step"]]
        assert np.float32(rec.expert_steer) == row["label"] and rec.track_id == row["track_id"]
    for r in readers.values():
        r.close()
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["version"] == 2 and info["n"] == res.n
    # the fingerprint, by hand: sha256 of manifest bytes, frames.npy header, decoder JSON
    frames_bytes = (tmp_path / "ds" / "frames.npy").read_bytes()
    header = frames_bytes[: len(frames_bytes) - res.n * 66 * 200 * 3]
    import cv2

    decoder = {"opencv": cv2.__version__, "rgdagger": rgdagger.__version__,
               "frame_shape": [66, 200, 3]}  # fmt: skip
    digest = hashlib.sha256(
        (tmp_path / "ds" / "manifest.parquet").read_bytes() + header
        + json.dumps(decoder, sort_keys=True, separators=(",", ":")).encode()
    ).hexdigest()  # fmt: skip
    assert info["decoder"] == decoder and info["fingerprint"] == digest == res.fingerprint
    assert info["frames_sha256"] is None and res.frames_sha256 is None  # opt-in
    assert info["bootstrap"]["parts"] == 10 and len(info["bootstrap"]["members"]) == 10
    assert info["selection"]["name"] == "rg" and info["selection"]["stages"]
    assert info["selection"]["counts"][-1]["after"] == res.n
    assert info["config"]["select"]["drop_after_takeover"] == 1
    assert [s["file"] for s in info["sources"]] == [str(p) for p in logs]
    assert all(s["sha256"] and s["used"] for s in info["sources"])
    # the trainer's reader accepts it
    ts = TrainingSet.open(tmp_path / "ds")
    assert len(ts) == res.n and ts.bootstrap_members == info["bootstrap"]["members"]
    rows = member_rows(np.arange(res.n), ts.parts, ts.bootstrap_members, 10)
    assert all(len(r) > 0 for r in rows)
    assert not list(tmp_path.glob("ds.partial-*")) and not list(tmp_path.glob("ds.old-*"))


def test_summary_tabulates_iterations_controllers_and_labels(logs, tmp_path, cache):
    res = build_dataset(logs, tmp_path / "ds", "rg", SelectConfig(add_before_takeover=2),
                        cache_dir=cache)  # fmt: skip
    text = res.summary()
    assert f"{res.n} frames" in text and "label histogram" in text
    m = res.manifest
    for it in (0, 1, 2):
        n_it = m.filter(pl.col("iteration") == it).height
        assert any(line.split()[:1] == [str(it)] and line.split()[-1] == str(n_it)
                   for line in text.splitlines())  # fmt: skip


def test_incremental_build_equals_full_rebuild_byte_for_byte(logs, tmp_path, cache):
    prev = build_dataset(logs[:2], tmp_path / "d1", "rg", cache_dir=cache)
    inc = build_dataset(logs, tmp_path / "d2", "rg", reuse=tmp_path / "d1", cache_dir=cache)
    full = build_dataset(logs, tmp_path / "full", "rg", reuse=False, cache_dir=cache)
    new_rows = inc.manifest.filter(pl.col("source_file") == str(logs[2])).height
    assert inc.reused == prev.n and inc.decoded == new_rows and full.decoded == full.n
    assert _files(tmp_path / "d2") == _files(tmp_path / "full")
    # rebuilding in place reuses the set already there (the default) and changes nothing
    again = build_dataset(logs, tmp_path / "full", "rg", cache_dir=cache)
    assert again.decoded == 0 and again.reused == full.n
    assert _files(tmp_path / "full") == _files(tmp_path / "d2")


def test_hash_frames_records_the_sha256_of_frames_npy(logs, tmp_path, cache):
    plain = build_dataset(logs, tmp_path / "a", "rg", cache_dir=cache)
    hashed = build_dataset(logs, tmp_path / "b", "rg", build_cfg=BuildConfig(hash_frames=True),
                           reuse=tmp_path / "a", cache_dir=cache)  # fmt: skip
    want = hashlib.sha256((tmp_path / "b" / "frames.npy").read_bytes()).hexdigest()
    assert hashed.frames_sha256 == want  # equal to `sha256sum frames.npy`, reused rows too
    assert json.loads((tmp_path / "b" / "dataset.json").read_text())["frames_sha256"] == want
    # the fingerprint does not depend on how the frames were produced or hashed
    assert hashed.reused == plain.n and hashed.fingerprint == plain.fingerprint


def test_frames_of_another_decoder_are_not_reused(logs, tmp_path, cache):
    build_dataset(logs[:2], tmp_path / "d1", "rg", cache_dir=cache)
    info_path = tmp_path / "d1" / "dataset.json"
    info = json.loads(info_path.read_text())
    info["decoder"]["opencv"] = "3.0.0"
    info_path.write_text(json.dumps(info))
    with pytest.warns(BuildWarning, match="decoded by .*3.0.0.*decoding every frame again"):
        res = build_dataset(logs, tmp_path / "d2", "rg", reuse=tmp_path / "d1", cache_dir=cache)
    assert res.reused == 0 and res.decoded == res.n


def test_verify_passes_a_fresh_set_and_names_each_kind_of_damage(logs, tmp_path, cache):
    root = tmp_path / "ds"
    build_dataset(logs, root, "rg", build_cfg=BuildConfig(hash_frames=True), cache_dir=cache)
    report = verify_dataset(root, decode=True)
    assert report.ok and [c.ok for c in report.checks] == [True, True, True, True]
    assert [c.name for c in report.checks] == ["shape", "fingerprint", "frames_sha256",
                                               "frames = logs"]  # fmt: skip
    # one flipped pixel in row 3: frames_sha256 and the re-decode catch it, the fingerprint
    # (which names the inputs) does not
    frames = np.load(root / "frames.npy", mmap_mode="r+")
    frames[3, 10, 10, 0] ^= 0xFF
    frames.flush()
    del frames
    by_name = {c.name: c for c in verify_dataset(root, decode=True).checks}
    assert by_name["fingerprint"].ok and not by_name["frames_sha256"].ok
    assert not by_name["frames = logs"].ok and "1 row(s) differ" in by_name["frames = logs"].detail
    assert "(3)" in by_name["frames = logs"].detail
    # an edited manifest changes the fingerprint
    m = pl.read_parquet(root / "manifest.parquet")
    m.with_columns(pl.col("label") * 0).write_parquet(root / "manifest.parquet")
    assert not {c.name: c for c in verify_dataset(root).checks}["fingerprint"].ok
    # logs moved away: the re-decode asked for cannot run, a failure that says why; --logs
    # finds them by hash
    moved = tmp_path / "moved"
    moved.mkdir()
    for p in logs:
        (moved / p.name).write_bytes(p.read_bytes())
    info = json.loads((root / "dataset.json").read_text())
    for src in info["sources"]:
        src["file"] = str(tmp_path / "gone" / Path(src["file"]).name)
    (root / "dataset.json").write_text(json.dumps(info))
    not_run = {c.name: c for c in verify_dataset(root, decode=True).checks}["frames = logs"]
    assert not_run.ok is False and "3 source log(s) not found" in not_run.detail
    found = verify_dataset(root, decode=True, logs=sorted(moved.iterdir()))
    assert {c.name: c for c in found.checks}["frames = logs"].ok is False  # still row 3


def test_verify_says_when_no_check_read_the_frames(logs, tmp_path, cache):
    root = tmp_path / "ds"
    build_dataset(logs[:1], root, "bc", cache_dir=cache)  # no frames_sha256 recorded
    frames = np.load(root / "frames.npy", mmap_mode="r+")
    frames[:] = 0  # overwritten: the fingerprint names the inputs, not these bytes
    frames.flush()
    del frames
    quick = verify_dataset(root)
    assert quick.ok and not quick.bytes_checked
    assert quick.table().endswith("note: no check read the frames themselves (pass --decode)")
    full = verify_dataset(root, decode=True)
    assert not full.ok and "note:" not in full.table()


def test_verify_decode_of_a_step_the_log_lacks_is_a_failed_check(logs, tmp_path, cache):
    root = tmp_path / "ds"
    build_dataset(logs[:1], root, "bc", cache_dir=cache)
    m = pl.read_parquet(root / "manifest.parquet")
    m.with_columns(pl.col("step") + 10_000).write_parquet(root / "manifest.parquet")
    checks = {c.name: c for c in verify_dataset(root, decode=True).checks}
    assert checks["fingerprint"].ok is False  # the table is kept, every check reported
    assert checks["frames = logs"].ok is False
    assert "no readable camera frame" in checks["frames = logs"].detail
    assert not list(tmp_path.glob(".ds.verify-*"))  # its scratch copy is gone
    with pytest.raises(ValueError, match="threads must be >= 1"):
        verify_dataset(root, decode=True, threads=0)


def test_verify_reports_a_truncated_frames_file(logs, tmp_path, cache):
    root = tmp_path / "ds"
    res = build_dataset(logs, root, "rg", cache_dir=cache)
    data = (root / "frames.npy").read_bytes()
    (root / "frames.npy").write_bytes(data[: len(data) - 66 * 200 * 3])
    report = verify_dataset(root)
    assert not report.ok and [c.name for c in report.checks] == ["shape"]
    need = len(data)
    assert report.checks[0].detail == (
        f"frames.npy holds {need - 39600} bytes; its header (uint8 ({res.n}, 66, 200, 3)) "
        f"needs {need} (truncated or padded)"
    )
    assert "| shape | FAILED |" in report.table()


def test_reuse_is_keyed_by_source_hash_and_step(logs, tmp_path, cache):
    prev = build_dataset(logs[:1], tmp_path / "d1", "vanilla", cache_dir=cache)
    # another selection over the same log: only the rows the old set lacks are decoded
    res = build_dataset(logs[:1], tmp_path / "d2", "bc", SelectConfig(controller="expert"),
                        reuse=tmp_path / "d1", cache_dir=cache)  # fmt: skip
    assert res.decoded == 0 and res.reused == res.n <= prev.n
    with pytest.raises(DataError, match="not a training set"):
        build_dataset(logs[:1], tmp_path / "d3", "rg", reuse=tmp_path, cache_dir=cache)


def test_larger_frames_are_cropped_and_resized_like_the_camera(tmp_path, cache):
    big = write_synthetic_log(tmp_path / "big.mcap", n_tracks=1, steps_per_track=8,
                              frame_shape=(132, 400), iteration=0)  # fmt: skip
    res = build_dataset([big], tmp_path / "ds", "bc", cache_dir=cache)
    frames = np.load(tmp_path / "ds" / "frames.npy")
    with LogReader(big) as r:
        for i, step in enumerate(res.manifest["step"]):
            np.testing.assert_array_equal(frames[i], to_network_input(r.frame(step)))


def test_failed_build_leaves_the_previous_set_and_no_partial(logs, tmp_path, cache, monkeypatch):
    build_dataset(logs[:1], tmp_path / "ds", "rg", cache_dir=cache)
    before = _files(tmp_path / "ds")

    def boom(self, refs, wanted, *frames):
        raise RuntimeError("disk full")

    monkeypatch.setattr(frame_decoder.ChunkFrames, "decode", boom)
    monkeypatch.setattr(frame_decoder.ChunkFrames, "decode_in_place", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        build_dataset(logs, tmp_path / "ds", "rg", cache_dir=cache, reuse=False)
    assert _files(tmp_path / "ds") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "ds"]


def test_a_frame_that_does_not_decode_names_its_log_and_step(tmp_path, cache, monkeypatch):
    import rgdagger.datasets.synthetic as synthetic

    clean = write_synthetic_log(tmp_path / "clean.mcap", n_tracks=1, steps_per_track=20)
    bad_step = select(index_logs([clean]).frame, "rg").frame["step"][-1]
    real = synthetic.synthetic_frame
    junk = b"\xff\xd8\xff\xe0" + bytes(64)  # a JPEG's first bytes, then nothing decodable
    monkeypatch.setattr(
        synthetic, "synthetic_frame", lambda k, shape: junk if k == bad_step else real(k, shape)
    )
    log = write_synthetic_log(tmp_path / "junk.mcap", n_tracks=1, steps_per_track=20)
    with pytest.raises(DataError, match=rf"junk\.mcap: step {bad_step}: the frame does not decode"):
        build_dataset([log], tmp_path / "ds", "rg", cache_dir=cache)
    assert not (tmp_path / "ds").exists()
    assert not list(tmp_path.glob("ds.partial-*"))


def test_opencv_without_rgb_decoding_gives_the_same_frames(logs, tmp_path, cache, monkeypatch):
    a = build_dataset(logs[:1], tmp_path / "a", "bc", cache_dir=cache)
    monkeypatch.setattr(frame_decoder, "_IMREAD_RGB", None)  # OpenCV < 4.11: BGR, then converted
    b = build_dataset(logs[:1], tmp_path / "b", "bc", cache_dir=cache)
    assert a.n == b.n > 0
    assert (tmp_path / "a/frames.npy").read_bytes() == (tmp_path / "b/frames.npy").read_bytes()


def test_frames_file_writes_rows_in_any_order_as_runs(tmp_path, monkeypatch):
    frames = FramesFile(tmp_path / "frames.npy", 8)
    calls = []
    real = os.pwritev
    monkeypatch.setattr(
        os, "pwritev", lambda fd, bufs, pos: calls.append(len(bufs)) or real(fd, bufs, pos)
    )
    rows = [5, 3, 4, 0, 7]
    imgs = [np.full(INPUT_SHAPE, r + 1, np.uint8) for r in rows]
    frames.write_frames(rows, imgs)
    frames.close(fsync=False)
    got = np.load(tmp_path / "frames.npy")
    assert [int(got[r, 0, 0, 0]) for r in range(8)] == [1, 0, 0, 4, 5, 6, 0, 8]
    assert calls == [1, 3, 1]  # rows 0 | 3, 4, 5 | 7


def test_a_short_pwritev_is_finished_with_pwrite(tmp_path, monkeypatch):
    frames = FramesFile(tmp_path / "frames.npy", 2)
    real = os.pwritev
    monkeypatch.setattr(os, "pwritev", lambda fd, bufs, pos: real(fd, [bufs[0][:1]], pos))
    frames.write_frames([0, 1], [np.full(INPUT_SHAPE, v, np.uint8) for v in (7, 9)])
    frames.close(fsync=False)
    got = np.load(tmp_path / "frames.npy")
    assert (got[0] == 7).all() and (got[1] == 9).all()


def test_a_full_disk_is_an_error_before_decoding(logs, tmp_path, cache, monkeypatch):
    import errno
    import os

    build_dataset(logs[:1], tmp_path / "ds", "rg", cache_dir=cache)
    before = _files(tmp_path / "ds")

    def full(fd, offset, size):
        raise OSError(errno.ENOSPC, "No space left on device")

    def never(*args):
        raise AssertionError("decoded although the disk is full")

    monkeypatch.setattr(os, "posix_fallocate", full)
    monkeypatch.setattr(frame_decoder.ChunkFrames, "decode", never)
    with pytest.raises(DataError, match=r"ds\.partial-\w+: no room for frames\.npy \(\d+ MiB\)"):
        build_dataset(logs, tmp_path / "ds", "rg", cache_dir=cache, reuse=False)
    assert _files(tmp_path / "ds") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache", "ds"]
    # a file system that cannot reserve blocks at all still builds
    monkeypatch.undo()
    monkeypatch.setattr(os, "posix_fallocate", lambda *a: (_ for _ in ()).throw(
        OSError(errno.EOPNOTSUPP, "Operation not supported")))  # fmt: skip
    assert build_dataset(logs[:1], tmp_path / "d2", "rg", cache_dir=cache).n > 0
    # ... and when its disk then fills up, the failed write names the file, and nothing is left
    monkeypatch.setattr(os, "pwritev", lambda *a: (_ for _ in ()).throw(
        OSError(errno.ENOSPC, "No space left on device")))  # fmt: skip
    with pytest.raises(DataError, match=r"d3\.partial-\w+/frames\.npy: cannot write frames: No "):
        build_dataset(logs[:1], tmp_path / "d3", "rg", cache_dir=cache)
    assert not list(tmp_path.glob("d3*"))
    # a quota is a full disk too; a file too large cannot be reserved
    for code, says in ((errno.EDQUOT, "no room for"), (errno.EFBIG, "cannot reserve")):
        monkeypatch.setattr(os, "posix_fallocate", lambda *a, c=code: (_ for _ in ()).throw(
            OSError(c, os.strerror(c))))  # fmt: skip
        with pytest.raises(DataError, match=f"{says} frames.npy"):
            build_dataset(logs[:1], tmp_path / "d4", "rg", cache_dir=cache)


@pytest.mark.parametrize("frame_chunks", [True, False])
def test_a_frame_logged_twice_is_decoded_once_the_last_copy_wins(tmp_path, cache, monkeypatch,
                                                                 frame_chunks):  # fmt: skip
    """The second copy sits in the last chunk (a frame chunk, or in the 1.0 layout the last
    step chunk, which another decoding task than the first's finds too); the row must be the
    last copy, as LogReader gives, and frames_sha256 must be the file's."""
    import rgdagger.datasets.synthetic as synthetic
    from rgdagger.datasets.log import TOPIC_CAMERA, LogWriter
    from rgdagger.datasets.log_channels import CAMERA
    from rgdagger.datasets.mcap_writer import FRAMES, STEPS

    kind = FRAMES if frame_chunks else STEPS
    tracks = [synthetic.arc_track(i, 1) for i in range(3)]
    first = next(r for r in synthetic.synthetic_steps(tracks, 300, 0.2, 1, iteration=0)
                 if r.expert_queried)  # fmt: skip
    t_ns = round(first.sim_time * 1e9)
    close = LogWriter.__exit__

    def exit_with_a_second_copy(self, *exc):
        image = CAMERA.encoder(self.cfg)(first, synthetic.synthetic_frame(999), t_ns)
        self._file._mcap.add_message(self._channel[TOPIC_CAMERA], first.step, t_ns, 0, image,
                                     kind)  # fmt: skip
        return close(self, *exc)

    monkeypatch.setattr(LogWriter, "__exit__", exit_with_a_second_copy)
    log = write_synthetic_log(tmp_path / "dup.mcap", n_tracks=3, steps_per_track=300, seed=1,
                              iteration=0, algorithm="vanilla",
                              frame_chunks=frame_chunks)  # fmt: skip
    monkeypatch.undo()
    with LogReader(log) as r:
        want = r.frame(first.step)
    assert np.abs(want.astype(int) - synthetic.synthetic_frame(999)).mean() < 5  # the 2nd copy
    res = build_dataset([log], tmp_path / "ds", "vanilla", cache_dir=cache,
                        build_cfg=BuildConfig(hash_frames=True, threads=2))  # fmt: skip
    row = res.manifest["step"].to_list().index(first.step)
    written = (tmp_path / "ds" / "frames.npy").read_bytes()
    frames = np.load(tmp_path / "ds" / "frames.npy")
    assert np.array_equal(frames[row], want)
    assert res.frames_sha256 == hashlib.sha256(written).hexdigest()
    assert verify_dataset(tmp_path / "ds", decode=True).ok


def test_refuses_to_replace_a_directory_that_is_not_a_set(logs, tmp_path, cache):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a training set"):
        build_dataset(logs[:1], tmp_path / "mine", "rg", cache_dir=cache)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_no_match_error_names_the_filter(logs, tmp_path, cache):
    with pytest.raises(DataError, match=r"filter 'controller=novice' removed the last"):
        build_dataset(
            logs, tmp_path / "ds", "rg", SelectConfig(controller="novice"), cache_dir=cache
        )
    assert not (tmp_path / "ds").exists()


def _chunk_crc_flipped(log: Path, out: Path, k: int, frames: bool) -> Path:
    """A copy of ``log`` whose k-th step (or frame) chunk has a wrong CRC."""
    with LogReader(log) as r:
        numbers = set(r.frame_chunks())
        offset = [c for c in r.scan.chunks if (c.number in numbers) == frames][k].offset
    data = bytearray(log.read_bytes())
    (crc,) = struct.unpack_from("<I", data, offset + 33)
    struct.pack_into("<I", data, offset + 33, crc ^ 0xDEADBEEF)
    out.write_bytes(bytes(data))
    return out


def test_a_damaged_frame_chunk_leaves_its_frames_out_with_a_warning(logs, tmp_path, cache):
    """The index does not read frame chunks; the build checks the CRC of each one it reads,
    warns, and builds again without that chunk's frames; --strict refuses."""
    bad = _chunk_crc_flipped(logs[0], tmp_path / "bad.mcap", 1, frames=True)
    with pytest.raises(LogError, match=r"bad\.mcap: damaged log: chunk 2 at byte \d+ \(the camera"):
        build_dataset([bad], tmp_path / "ds", "bc", cache_dir=cache, strict=True)
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob("ds.partial-*"))
    with pytest.warns(BuildWarning, match=r"bad\.mcap: damaged log: chunk 2 .*CRC mismatch"):
        res = build_dataset([bad], tmp_path / "ds", "bc", cache_dir=cache)
    with LogReader(logs[0]) as r:
        queried = [s.step for s in r.steps() if s.expert_queried and not 5 <= s.step < 10]
        want = np.stack([r.frame(s) for s in queried])
    assert res.manifest["step"].to_list() == queried and res.decoded == len(queried)
    assert np.array_equal(np.load(tmp_path / "ds" / "frames.npy"), want)
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert any("chunk 2" in p for p in info["sources"][0]["problems"])
    assert verify_dataset(tmp_path / "ds", decode=True).ok


def test_damaged_log_builds_from_its_good_chunks(logs, tmp_path, cache):
    with LogReader(logs[0]) as r:
        frames = set(r.frame_chunks())
        offset = [c for c in r.scan.chunks if c.number not in frames][1].offset
    data = bytearray(logs[0].read_bytes())
    (crc,) = struct.unpack_from("<I", data, offset + 33)
    struct.pack_into("<I", data, offset + 33, crc ^ 0xDEADBEEF)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.warns(IndexWarning, match="damaged log"):
        res = build_dataset([bad], tmp_path / "ds", "bc", cache_dir=cache)
    with pytest.warns(UserWarning), LogReader(bad, allow_damaged=True) as r:
        queried = [s.step for s in r.steps() if s.expert_queried]
    assert res.manifest["step"].to_list() == queried
    assert len(queried) < 20 and not set(queried) & set(range(5, 10))
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["sources"][0]["problems"]


def test_logs_of_another_algorithm_warn(logs, tmp_path, cache):
    with pytest.warns(BuildWarning, match="another algorithm"):
        build_dataset(logs[:2], tmp_path / "ds", "vanilla", cache_dir=cache)


# --- bootstrap (thesis 3.5) ------------------------------------------------------------------
def test_parts_are_balanced_and_seeded():
    parts = assign_parts(103, 10, np.random.default_rng(0))
    sizes = np.bincount(parts, minlength=10)
    assert sizes.min() == 10 and sizes.max() == 11 and parts.dtype == np.int16
    a, b = make_bootstrap(103, 10, 10, seed=4), make_bootstrap(103, 10, 10, seed=4)
    assert a.members == b.members and np.array_equal(a.row_parts, b.row_parts)
    assert make_bootstrap(103, 10, 10, seed=5).members != a.members


def test_members_draw_parts_with_replacement_until_80_percent():
    boot = make_bootstrap(1000, 10, 50, seed=0)
    assert all(len(m) == 8 for m in boot.members)  # equal parts: 8 draws = 80%
    assert any(len(set(m)) < len(m) for m in boot.members)  # with replacement
    assert len({m for m in boot.members}) > 40  # different mixes
    # each part is about as likely as any other
    counts = np.bincount(np.concatenate([np.array(m) for m in boot.members]), minlength=10)
    assert counts.min() > 20
    sizes = np.array([5, 5, 5, 5])
    rng = np.random.default_rng(1)
    for _ in range(20):
        drawn = draw_member(sizes, 0.8, 0.5, rng)
        assert 14 <= sizes[list(drawn)].sum() <= 17  # 16 rows = 80% to within half a part
    assert make_bootstrap(10, 3, 0, seed=0).members == ()
    with pytest.raises(ValueError, match="parts"):
        make_bootstrap(10, 0, 3, seed=0)


def test_build_records_bootstrap_options(logs, tmp_path, cache):
    res = build_dataset(logs[:1], tmp_path / "ds", "bc", build_cfg=BuildConfig(members=3, parts=4,
                        seed=7), cache_dir=cache)  # fmt: skip
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["bootstrap"]["parts"] == 4 and len(info["bootstrap"]["members"]) == 3
    assert info["bootstrap"]["seed"] == 7
    assert set(res.manifest["part"].unique().to_list()) == {0, 1, 2, 3}
    with pytest.raises(ValueError, match=r"build\.parts"):
        BuildConfig(parts=0)


# --- command line ----------------------------------------------------------------------------
def test_command_line_build_index_select(logs, tmp_path, cache, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text('[select]\nfalls = "exclude"\n[build]\nmembers = 4\n[sim]\nspeed_kmh = 20\n')
    argv = ["build", *map(str, logs), "--select", "rg", "--out", str(tmp_path / "ds"),
            "--cache-dir", str(cache), "--config", str(cfg), "--range", "signal_lane=0.2:",
            "--parts", "5", "--no-progress"]  # fmt: skip
    assert datasets_main(argv) == 0
    out = capsys.readouterr().out
    assert "frames by iteration and controller" in out and "falls excluded" in out
    info = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert info["config"]["select"]["falls"] == "exclude"
    assert info["config"]["select"]["ranges"] == {"signal_lane": [0.2, "inf"]}
    assert info["bootstrap"]["parts"] == 5 and len(info["bootstrap"]["members"]) == 4

    assert datasets_main(["index", *map(str, logs), "--cache-dir", str(cache),
                          "--out", str(tmp_path / "ix.parquet")]) == 0  # fmt: skip
    assert pl.read_parquet(tmp_path / "ix.parquet").height == 20 + 30 + 30
    assert "cached" in capsys.readouterr().out

    assert datasets_main(["select", *map(str, logs), "--select", "vanilla", "--cache-dir",
                          str(cache), "--set", "select.controller=novice"]) == 0  # fmt: skip
    assert "after controller=novice" in capsys.readouterr().out

    assert datasets_main(["verify", str(tmp_path / "ds"), "--decode"]) == 0
    out = capsys.readouterr().out
    assert "| fingerprint | ok |" in out and "| frames = logs | ok |" in out
    assert "| frames_sha256 | skipped | not recorded" in out
    hashed = ["build", *map(str, logs), "--select", "rg", "--out", str(tmp_path / "h"),
              "--cache-dir", str(cache), "--hash-frames", "--no-progress"]  # fmt: skip
    assert datasets_main(hashed) == 0
    capsys.readouterr()
    assert datasets_main(["verify", str(tmp_path / "h")]) == 0
    assert "| frames_sha256 | ok |" in capsys.readouterr().out
    manifest = tmp_path / "ds" / "manifest.parquet"
    pl.read_parquet(manifest).with_columns(pl.col("label") + 1).write_parquet(manifest)
    assert datasets_main(["verify", str(tmp_path / "ds")]) == 2
    assert "| fingerprint | FAILED | recorded " in capsys.readouterr().out
    # a set that does not read, and a directory that is no set: errors, and the next goes on
    manifest.write_bytes(manifest.read_bytes() + b"x")
    assert datasets_main(["verify", str(tmp_path / "ds"), str(tmp_path)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith(f"error: {manifest}: cannot read: ")
    assert err[1] == f"error: {tmp_path}: not a training set (no dataset.json)"
    with pytest.raises(SystemExit) as exit_:
        datasets_main(["verify", str(tmp_path / "h"), "--threads", "0"])
    assert exit_.value.code == 2 and "must be >= 1, got 0" in capsys.readouterr().err

    bad = ["build", str(logs[0]), "--select", "rg", "--out", str(tmp_path / "x"),
           "--cache-dir", str(cache), "--where", "controller = 'nobody'"]  # fmt: skip
    assert datasets_main(bad) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no step matches: filter \"where controller = 'nobody'\"")
    assert datasets_main([*bad[:-2], "--set", "select.colour=red"]) == 2
    assert "unknown key 'select.colour'" in capsys.readouterr().err
