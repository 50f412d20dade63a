"""The session log: every field round-trips, events are derived, files are valid MCAP, bytes
are deterministic, and the writer refuses inconsistent input."""

from __future__ import annotations

import dataclasses
import io
import itertools
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.log import (
    TOPIC_CAMERA,
    TOPIC_STEP,
    LogReader,
    LogWarning,
    LogWriter,
    read_metadata,
)
from rgdagger.datasets.records import (
    OPTIONAL_STEP_FIELDS,
    STEP_FIELDS,
    DriveEvent,
    NoviceCheckpoint,
    RunMetadata,
    StepRecord,
    TrackInfo,
)
from rgdagger.datasets.step_table import STEP_TABLE_ATTACHMENT, decode_step_table
from rgdagger.datasets.synthetic import (
    arc_track,
    fake_checkpoint,
    synthetic_frame,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.errors import LogError

DT = 0.2


def _meta(tracks, **kw) -> RunMetadata:
    base = dict(
        algorithm="rg", iteration=2, seed=7, dt=DT,
        config={"seed": 7, "sim": {"control_hz": 5.0}, "tracks": {"themes": ["city"]}},
        tracks=tuple(TrackInfo.of(t) for t in tracks),
    )  # fmt: skip
    base.update(kw)
    return RunMetadata(**base)


def _drive(path, *, n_tracks=2, steps=12, cfg=None, clock=lambda: 1.7e9, frames="rgb",
           iteration=2, novice=True, wall_clock=None):  # fmt: skip
    """Write a drive; returns (tracks, records, frames)."""
    tracks = [arc_track(i, 3) for i in range(n_tracks)]
    records = list(synthetic_steps(tracks, steps, DT, seed=5, iteration=iteration,
                                   wall_clock=wall_clock))  # fmt: skip
    imgs = [synthetic_frame(r.step) for r in records]
    ckpt = fake_checkpoint(1) if novice else None
    with LogWriter(path, _meta(tracks, iteration=iteration), cfg, novice=ckpt, clock=clock) as w:
        it = iter(zip(records, imgs, strict=True))
        for ti, track in enumerate(tracks):
            w.begin_track(track, ti, ti * steps * DT)
            for _ in range(steps):
                rec, img = next(it)
                w.write_step(rec, img if frames == "rgb" else None)
    return tracks, records, imgs


def test_every_step_field_round_trips(tmp_path):
    path = tmp_path / "drive.mcap"
    _tracks, records, _ = _drive(path)
    assert path.exists() and not (tmp_path / "drive.mcap.partial").exists()
    with LogReader(path) as r:
        assert r.report.complete and not r.report.problems
        assert r.steps() == records
        assert list(r) == records and len(r) == len(records)
    # the drive exercises both values of every optional field (novice_mean is None only at
    # iteration 0: test_iteration_zero_has_no_novice) and of every boolean
    for name in set(OPTIONAL_STEP_FIELDS) - {"novice_mean"}:
        values = [getattr(rec, name) for rec in records]
        assert any(v is None for v in values) and any(v is not None for v in values), name
    assert {r.controller for r in records} == {"expert", "novice"}
    assert any(r.fall for r in records) and not all(r.fall for r in records)


def test_steps_frame_columns_nulls_and_control_switches(tmp_path):
    path = tmp_path / "drive.mcap"
    _tracks, records, _ = _drive(path, steps=15)
    df = LogReader(path).steps_frame()
    assert df.columns == [*STEP_FIELDS, "takeover", "handback", "dt"]
    assert df.height == len(records)
    for name in OPTIONAL_STEP_FIELDS:
        assert df[name].null_count() == sum(getattr(r, name) is None for r in records), name
    assert df["expert_steer"].to_list() == [r.expert_steer for r in records]
    assert df["dt"].unique().to_list() == [DT]
    # takeover/handback by hand: a controller change inside a track, never at its first step
    takeover, handback = [], []
    for prev, rec in zip([None, *records[:-1]], records, strict=True):
        changed = (
            prev is not None
            and prev.track_index == rec.track_index
            and (prev.controller != rec.controller)
        )
        takeover.append(changed and rec.controller == "expert")
        handback.append(changed and rec.controller == "novice")
    assert df["takeover"].to_list() == takeover
    assert df["handback"].to_list() == handback
    assert any(takeover) and any(handback)


def test_events_are_derived_from_tracks_and_steps(tmp_path):
    path = tmp_path / "drive.mcap"
    tracks, records, _ = _drive(path, steps=15)
    expected = []
    by_track = {ti: [r for r in records if r.track_index == ti] for ti in range(len(tracks))}
    for ti, recs in by_track.items():
        expected.append(DriveEvent("track_start", recs[0].sim_time, ti, recs[0].step,
                                   tracks[ti].track_id))  # fmt: skip
        for prev, rec in zip([None, *recs[:-1]], recs, strict=True):
            if prev is not None and prev.controller != rec.controller:
                kind = "takeover" if rec.controller == "expert" else "handback"
                expected.append(DriveEvent(kind, rec.sim_time, ti, rec.step, ""))
            if rec.fall:
                expected.append(
                    DriveEvent(
                        "fall",
                        rec.sim_time,
                        ti,
                        rec.step,
                        f"boundary_distance={rec.boundary_distance:.3f}",
                    )
                )
        end = recs[-1]
        # track 0 ends when track 1 begins; the last track at its last step (on close)
        end_time = (ti + 1 < len(tracks) and by_track[ti + 1][0].sim_time) or end.sim_time
        expected.append(DriveEvent("track_end", end_time, ti, end.step, f"{len(recs)} steps"))
    assert LogReader(path).events() == expected


def test_reset_events_and_explicit_track_end(tmp_path):
    path = tmp_path / "drive.mcap"
    track = arc_track(0, 1)
    (rec,) = list(synthetic_steps([track], 1, DT))
    with LogWriter(path, _meta([track]), clock=lambda: 0.0) as w:
        w.begin_track(track, 0, 0.0)
        w.write_step(rec, synthetic_frame(0))
        w.write_event(DriveEvent("reset", 0.1, 0, 0, "operator"))
        w.end_track(0.15)
    kinds = [(e.kind, e.sim_time, e.detail) for e in LogReader(path).events()]
    assert kinds[-2:] == [("reset", 0.1, "operator"), ("track_end", 0.15, "1 steps")]


def test_metadata_attachments_and_checkpoint_round_trip(tmp_path):
    path = tmp_path / "drive.mcap"
    tracks, _records, _ = _drive(path)
    with LogReader(path) as r:
        meta = r.metadata
        expected = _meta(tracks)
        ckpt = fake_checkpoint(1)
        assert meta == dataclasses.replace(expected, novice_sha256=ckpt.sha256,
                                           created_unix=1.7e9)  # fmt: skip
        atts = r.attachments()
        assert set(atts) == {"novice.safetensors", "novice.json", STEP_TABLE_ATTACHMENT}
        assert atts["novice.safetensors"].data == ckpt.weights
        assert atts["novice.json"].media_type == "application/json"
        got = r.novice_checkpoint()
        assert got is not None and got.weights == ckpt.weights and got.card == ckpt.card
        saved = got.save(tmp_path / "ck" / "novice")
        assert saved.name == "novice.safetensors" and (tmp_path / "ck" / "novice.json").exists()
        assert NoviceCheckpoint.from_path(saved).sha256 == ckpt.sha256
    assert read_metadata(path) == meta


def test_a_novice_that_fails_its_crc_is_not_returned_and_says_so(tmp_path):
    path = tmp_path / "drive.mcap"
    _drive(path)
    weights = fake_checkpoint(1).weights
    data = bytearray(path.read_bytes())
    at = data.find(weights[-64:]) + 10  # inside the attached weights' bytes
    data[at] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.warns(LogWarning, match="attachment 'novice.safetensors' .*fails its CRC"):
        r = LogReader(path, allow_damaged=True)
    with r:
        assert "novice.safetensors" not in r.attachments()
        with pytest.raises(LogError, match=r"its novice\.safetensors attachment fails its CRC"):
            r.novice_checkpoint()


def test_iteration_zero_has_no_novice(tmp_path):
    path = tmp_path / "d.mcap"
    _drive(path, iteration=0, novice=False)
    with LogReader(path) as r:
        assert r.metadata.novice_sha256 == "" and r.novice_checkpoint() is None
        assert set(r.attachments()) == {STEP_TABLE_ATTACHMENT}  # no novice: only the table
        assert all(s.novice_mean is None for s in r)


def test_checkpoint_from_files_and_hash_mismatch(tmp_path):
    ckpt = fake_checkpoint(4)
    ckpt.save(tmp_path / "pi")
    track = arc_track(0, 0)
    meta = _meta([track])
    with LogWriter(tmp_path / "a.mcap", meta, novice=tmp_path / "pi.safetensors") as w:
        assert w.metadata.novice_sha256 == ckpt.sha256
    with pytest.raises(ValueError, match="does not match"):
        LogWriter(tmp_path / "b.mcap", dataclasses.replace(meta, novice_sha256="ab" * 32),
                  novice=ckpt)  # fmt: skip
    assert not (tmp_path / "b.mcap.partial").exists()


def test_roads_round_trip_to_tracks(tmp_path):
    path = tmp_path / "drive.mcap"
    tracks, _, _ = _drive(path)
    roads = LogReader(path).tracks()
    assert [r.track_id for r in roads] == [t.track_id for t in tracks]
    for road, track in zip(roads, tracks, strict=True):
        left, right = track.edges()
        np.testing.assert_array_equal(road.left, left)
        np.testing.assert_array_equal(road.right, right)
        np.testing.assert_array_equal(road.centre, track.points)
        again = road.to_track()
        assert (again.kind, again.seed, again.theme, again.width) == (
            track.kind, track.seed, track.theme, track.width)  # fmt: skip
        np.testing.assert_allclose(again.heading, track.heading, atol=1e-12)


def test_frames_jpeg_lazy_and_raw(tmp_path):
    path = tmp_path / "drive.mcap"
    _, records, imgs = _drive(path)
    with LogReader(path) as r:
        assert r.frame_steps() == [rec.step for rec in records]
        for step in (0, 7, len(records) - 1, 3):
            got = r.frame(step)
            assert got.shape == (66, 200, 3) and got.dtype == np.uint8
            assert np.abs(got.astype(int) - imgs[step]).mean() < 4.0  # JPEG, quality 90
            raw = r.frame_bytes(step)
            assert bytes(raw[:3]) == b"\xff\xd8\xff" and r.frame_format(step) == "jpeg"
        out = np.empty((66, 200, 3), np.uint8)
        assert r.frame(5, out=out) is out
        steps = [s for s, _ in r.iter_frames([2, 3])]
        assert steps == [2, 3]


def test_png_frames_are_lossless(tmp_path):
    path = tmp_path / "drive.mcap"
    _, _, imgs = _drive(path, cfg=LogConfig(image_format="png"), n_tracks=1, steps=4)
    with LogReader(path) as r:
        for step, frame in r.iter_frames():
            np.testing.assert_array_equal(frame, imgs[step])
            assert r.frame_format(step) == "png"


def test_pre_encoded_frames_are_stored_as_given(tmp_path):
    track = arc_track(0, 0)
    records = list(synthetic_steps([track], 3, DT))
    enc = FrameEncoder("jpeg", 50)
    blobs = [enc.encode(synthetic_frame(r.step)) for r in records]
    path = tmp_path / "d.mcap"
    with LogWriter(path, _meta([track])) as w:
        w.begin_track(track, 0, 0.0)
        for rec, blob in zip(records, blobs, strict=True):
            w.write_step(rec, blob)
        png = FrameEncoder("png").encode(synthetic_frame(0))
        with pytest.raises(ValueError, match="encoded frame is png"):
            w.write_step(dataclasses.replace(records[-1], step=3, track_step=3,
                                             sim_time=0.6), png)  # fmt: skip
    with LogReader(path) as r:
        assert [bytes(r.frame_bytes(s)) for s in range(3)] == blobs


def test_steps_without_frames(tmp_path):
    path = tmp_path / "d.mcap"
    _, records, _ = _drive(path, frames=None, n_tracks=1, steps=3)
    with LogReader(path) as r:
        assert r.steps() == records and r.frame_steps() == []
        with pytest.raises(Exception, match="no camera frame for step 1"):
            r.frame(1)


def test_reader_accepts_a_binary_stream(tmp_path):
    path = tmp_path / "d.mcap"
    _, records, _ = _drive(path, n_tracks=1, steps=6)
    with LogReader(io.BytesIO(path.read_bytes())) as r:
        assert r.steps() == records and r.frame(2).shape == (66, 200, 3)
    with open(path, "rb") as fh, LogReader(fh) as r:
        assert r.name == str(path) and len(r) == 6


def test_official_mcap_reader_decodes_every_channel_from_embedded_schemas(tmp_path):
    path = tmp_path / "d.mcap"
    _, records, _ = _drive(path, steps=10)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/camera/front", "/drive/step", "/drive/event",
                               "/vehicle/pose", "/map/road"}  # fmt: skip
        assert summary.statistics.channel_message_counts[topics[TOPIC_STEP].id] == len(records)
        # one chunk per second of driving at most; frames in uncompressed chunks of their own
        camera = topics[TOPIC_CAMERA].id
        kinds = []
        for ci in summary.chunk_indexes:
            assert ci.message_end_time - ci.message_start_time < 1_000_000_000
            frames_only = set(ci.message_index_offsets) == {camera}
            assert frames_only or camera not in ci.message_index_offsets
            assert ci.compression == ("" if frames_only else "zstd")
            kinds.append(frames_only)
        assert kinds[:4] == [True, False, True, False]  # a frame chunk before its steps' chunk
        log_times: dict[str, list[int]] = {}
        steps, poses = [], []
        n = 0
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            log_time_order=False
        ):
            n += 1
            log_times.setdefault(channel.topic, []).append(message.log_time)
            if channel.topic == TOPIC_STEP:
                steps.append(decoded)
                assert message.sequence == decoded.step
                assert message.log_time == round(decoded.sim_time * 1e9)
                assert message.publish_time == int(1.7e9 * 1e9)
            elif channel.topic == "/vehicle/pose":
                poses.append(decoded)
            elif channel.topic == TOPIC_CAMERA:
                assert decoded.format == "jpeg" and decoded.frame_id == "camera_front"
        assert n == summary.statistics.message_count
        assert all(t == sorted(t) for t in log_times.values())  # each channel in time order
    for msg, rec in zip(steps, records, strict=True):
        assert msg.HasField("expert_steer") == rec.expert_queried  # absent, not 0
        assert msg.HasField("novice_var") == (rec.novice_var is not None)
    for pose, rec in zip(poses, records, strict=True):
        q = pose.pose.orientation
        assert math.isclose(2 * math.atan2(q.z, q.w), rec.yaw, abs_tol=1e-12)
        assert pose.pose.position.x == rec.x and pose.frame_id == "map"


def test_chunks_close_on_simulation_time(tmp_path):
    path = tmp_path / "d.mcap"
    _drive(path, n_tracks=1, steps=25, cfg=LogConfig(chunk_seconds=1.0))
    with LogReader(path) as r:
        # 25 steps of 0.2 s, 5 a chunk; the track_end event; each step chunk's frames before it
        assert r.report.chunks == 6 + 5 and len(r.frame_chunks()) == 5
    _drive(path, n_tracks=1, steps=25, cfg=LogConfig(chunk_seconds=0.4))
    with LogReader(path) as r:
        assert r.report.chunks == 13 + 13 and len(r.frame_chunks()) == 13


def test_same_inputs_same_bytes(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_synthetic_log(a, seed=3, clock=lambda: 1234.5)
    write_synthetic_log(b, seed=3, clock=lambda: 1234.5)
    assert a.read_bytes() == b.read_bytes()
    c = tmp_path / "c.mcap"
    write_synthetic_log(c, seed=4, clock=lambda: 1234.5)
    assert c.read_bytes() != a.read_bytes()


def _messages(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(c.topic, m.log_time, m.sequence, m.publish_time, d)
                for _s, c, m, d in reader.iter_decoded_messages(log_time_order=False)]  # fmt: skip


def test_only_wall_clock_fields_differ_between_runs(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    clock_a, clock_b = itertools.count(1e9, 0.01), itertools.count(5e8, 0.03)
    _drive(a, clock=lambda: float(next(clock_a)), wall_clock=lambda: float(next(clock_a)))
    _drive(b, clock=lambda: float(next(clock_b)), wall_clock=lambda: float(next(clock_b)))
    assert a.read_bytes() != b.read_bytes()
    ma, mb = _messages(a), _messages(b)
    assert len(ma) == len(mb)
    for (ta, la, sa, pa, da), (tb, lb, sb, pb_, db) in zip(ma, mb, strict=True):
        assert (ta, la, sa) == (tb, lb, sb) and pa != pb_
        if ta == TOPIC_STEP:
            assert da.wall_time != db.wall_time
            da.ClearField("wall_time")
            db.ClearField("wall_time")
        # (messages from two readers' dynamic classes: compare their encodings)
        assert da.SerializeToString(deterministic=True) == db.SerializeToString(deterministic=True)
    ra, rb = LogReader(a), LogReader(b)
    assert dataclasses.replace(ra.metadata, created_unix=0) == dataclasses.replace(
        rb.metadata, created_unix=0
    )
    atts_a, atts_b = ra.attachments(), rb.attachments()
    table_a = decode_step_table(atts_a.pop(STEP_TABLE_ATTACHMENT).data).columns
    table_b = decode_step_table(atts_b.pop(STEP_TABLE_ATTACHMENT).data).columns
    assert {k: v.data for k, v in atts_a.items()} == {k: v.data for k, v in atts_b.items()}
    # the step tables: the same steps but for their wall times
    assert (table_a.values["wall_time"] != table_b.values["wall_time"]).all()
    for name in set(table_a.values) - {"wall_time"}:
        assert (table_a.values[name] == table_b.values[name]).all(), name


# --- the writer refuses inconsistent input ---------------------------------------------------


@pytest.fixture
def writer(tmp_path):
    track = arc_track(0, 0)
    w = LogWriter(tmp_path / "w.mcap", _meta([track]), clock=lambda: 0.0)
    w.begin_track(track, 0, 0.0)
    recs = list(synthetic_steps([track], 3, DT))
    yield w, recs, track
    w.abort()


def test_writer_rejects_out_of_order_steps(writer):
    w, recs, _ = writer
    with pytest.raises(ValueError, match="expected step 0"):
        w.write_step(recs[1])
    w.write_step(recs[0])
    with pytest.raises(ValueError, match="before the previous message"):
        w.write_step(dataclasses.replace(recs[1], sim_time=-0.0 + 0.0 - 1e-3 + 0.0))


def test_writer_rejects_expert_steer_without_query_and_zero_for_none(writer):
    w, recs, _ = writer
    rec = recs[0]
    with pytest.raises(ValueError, match="exactly when expert_queried"):
        w.write_step(dataclasses.replace(rec, expert_queried=False, expert_steer=0.0))
    with pytest.raises(ValueError, match="exactly when expert_queried"):
        w.write_step(dataclasses.replace(rec, expert_queried=True, expert_steer=None))
    with pytest.raises(ValueError, match="controller"):
        w.write_step(dataclasses.replace(rec, controller="robot"))


def test_writer_rejects_automatic_events_wrong_tracks_and_bad_frames(writer):
    w, recs, _track = writer
    with pytest.raises(ValueError, match="written automatically"):
        w.write_event(DriveEvent("fall", 0.0, 0, 0))
    with pytest.raises(ValueError, match=r"metadata lists nothing there"):
        w.begin_track(arc_track(1, 0), 1, 1.0)
    with pytest.raises(ValueError, match="RGB uint8"):
        w.write_step(recs[0], np.zeros((66, 200), np.uint8))
    with pytest.raises(ValueError, match="not the open track"):
        w.write_step(dataclasses.replace(recs[0], track_index=3))


def test_exception_in_with_block_leaves_only_a_partial(tmp_path):
    track = arc_track(0, 0)
    recs = list(synthetic_steps([track], 8, DT))
    path = tmp_path / "x.mcap"
    with pytest.raises(RuntimeError), LogWriter(path, _meta([track])) as w:
        w.begin_track(track, 0, 0.0)
        for rec in recs:
            w.write_step(rec, synthetic_frame(rec.step))
        raise RuntimeError("simulator crashed")
    assert not path.exists()
    with pytest.warns(UserWarning, match="8 steps"):
        r = LogReader(tmp_path / "x.mcap.partial")
    assert r.steps() == recs


def test_step_record_fields_match_the_brief():
    assert STEP_FIELDS == (
        "track_index", "track_id", "step", "track_step", "sim_time", "controller",
        "expert_queried", "expert_steer", "novice_mean", "novice_var", "novice_p_unsafe",
        "applied_steer",
        "boundary_distance", "lateral_offset", "heading_error", "signal_lane", "signal_orient",
        "rule_z", "rule_beta", "rule_discrepancy", "rule_doubt", "rule_p", "rule_safety",
        "x", "y", "yaw", "speed", "fall", "wall_time",
    )  # fmt: skip
    assert StepRecord.__dataclass_params__.frozen


def test_caller_may_reuse_its_frame_buffer_at_once(tmp_path):
    track = arc_track(0, 0)
    recs = list(synthetic_steps([track], 6, DT))
    buf = np.empty((66, 200, 3), np.uint8)
    path = tmp_path / "d.mcap"
    with LogWriter(path, _meta([track]), LogConfig(image_format="png")) as w:
        w.begin_track(track, 0, 0.0)
        for rec in recs:
            buf[:] = synthetic_frame(rec.step)
            w.write_step(rec, buf)
            buf[:] = 0  # the caller reuses its buffer at once
    with LogReader(path) as r:
        for step, frame in r.iter_frames():
            np.testing.assert_array_equal(frame, synthetic_frame(step))
