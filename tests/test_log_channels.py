"""The channel declarations drive the log: the file's channels are the declared ones, and a new
channel is one declaration (written, read, listed by ``info``, kept by ``recover``)."""

from __future__ import annotations

import warnings

import pytest
from google.protobuf.wrappers_pb2 import DoubleValue
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from rgdagger.datasets import log_channels
from rgdagger.datasets.info import format_summary, summarize
from rgdagger.datasets.log_channels import CHANNELS, TOPICS, Channel, RecordList
from rgdagger.datasets.log_reader import LogReader, LogWarning
from rgdagger.datasets.recover import recover
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.errors import LogError

SPEED = Channel(
    "/test/speed", DoubleValue, per="step",
    encoder=lambda cfg: lambda rec, frame, t: DoubleValue(value=rec.speed).SerializeToString(),
    decoder=lambda: RecordList(lambda data: DoubleValue.FromString(data).value),
    accessor="channel_data",
)  # fmt: skip
"""A channel a later minor version might add: the car's speed at every step, on its own."""


def test_the_file_has_the_declared_channels_in_order(tmp_path):
    path = write_synthetic_log(tmp_path / "d.mcap", n_tracks=1, steps_per_track=5)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    got = [(cid, c.topic, summary.schemas[c.schema_id].name)
           for cid, c in sorted(summary.channels.items())]  # fmt: skip
    assert got == [(i, c.topic, c.schema_name) for i, c in enumerate(CHANNELS, start=1)]
    assert list(TOPICS) == [c.topic for c in CHANNELS]
    assert [c.topic for c in log_channels.step_write_order(CHANNELS)] == [
        "/drive/step", "/camera/front", "/vehicle/pose"
    ]  # fmt: skip


def test_every_declared_accessor_gives_the_channel_data(tmp_path):
    path = write_synthetic_log(tmp_path / "d.mcap", n_tracks=2, steps_per_track=5)
    with LogReader(path) as r:
        for channel in CHANNELS:
            if channel.decoder is None:
                assert channel.accessor == "" and channel.topic == "/vehicle/pose"
                with pytest.raises(LogError, match="no decoded channel '/vehicle/pose'"):
                    r.channel_data(channel.topic)
                continue
            assert callable(getattr(LogReader, channel.accessor)), channel
        assert r.events() == r.channel_data("/drive/event")
        assert [t.track_id for t in r.tracks()] == [t.track_id for t in r.channel_data("/map/road")]
        assert r.steps() == r.channel_data("/drive/step").records()
        assert r.frame_steps() == r.channel_data("/camera/front").steps()


def test_a_new_channel_is_one_declaration(tmp_path, monkeypatch):
    plain = write_synthetic_log(tmp_path / "plain.mcap", seed=2)
    monkeypatch.setattr(log_channels, "CHANNELS", (*CHANNELS, SPEED))
    path = write_synthetic_log(tmp_path / "d.mcap", seed=2)
    with LogReader(path) as r:
        steps, events = r.steps(), r.events()
        assert r.channel_data("/test/speed") == [s.speed for s in steps]
        info = summarize(r)
    counts = {c["topic"]: c["count"] for c in info["channels"]}
    assert counts["/test/speed"] == len(steps) == counts["/drive/step"]
    assert "/test/speed" in format_summary(info)
    # the other channels are as before
    with LogReader(plain) as p:
        assert p.steps() == steps and p.events() == events
        assert p.channel_data("/test/speed") == []  # declared, not in an older file
    # the official reader decodes it from the embedded schema
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        values = [d.value for _s, c, _m, d in reader.iter_decoded_messages(topics=["/test/speed"])]
    assert values == [s.speed for s in steps]
    # recover keeps it
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap.partial"
    cut.write_bytes(data[: len(data) // 2])
    result = recover(cut)
    with LogReader(result.output) as fixed:
        kept = fixed.steps()
        assert 0 < len(kept) < len(steps)
        assert fixed.channel_data("/test/speed") == [s.speed for s in kept]
    # and a reader that does not declare it still reads the file, counting its messages
    monkeypatch.undo()
    with warnings.catch_warnings():
        warnings.simplefilter("error", LogWarning)
        with LogReader(path) as old:
            assert old.steps() == steps
            assert {c.topic: c.count for c in old.channels()}["/test/speed"] == len(steps)


def test_events_decode_column_wise_as_protobuf_does():
    """The events' column decoder against ``pb.DriveEvent.FromString`` + ``event_from_proto``
    on seeded mutations of real messages: it never accepts what protobuf refuses, and gives
    the same record wherever both accept (it may refuse more: a known field sent with another
    wire type, which protobuf keeps as an unknown field)."""
    import random

    import numpy as np

    from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
    from rgdagger.datasets.records import DriveEvent, event_from_proto, event_to_proto_bytes

    rng = random.Random(18)
    base = [
        event_to_proto_bytes(
            DriveEvent(kind, rng.uniform(0, 500), rng.randrange(7), rng.randrange(2**40), detail)
        )
        for kind in ("track_start", "track_end", "fall", "reset", "takeover", "handback")
        for detail in ("", "train-003001", "é" * 40)
    ]
    msgs = list(base)
    for _ in range(2000):
        m = bytearray(rng.choice(base))
        for _ in range(rng.randrange(1, 4)):
            op = rng.randrange(3)
            if op == 0 and m:
                m[rng.randrange(len(m))] = rng.randrange(256)
            elif op == 1:
                m.insert(rng.randrange(len(m) + 1), rng.randrange(256))
            elif m:
                del m[rng.randrange(len(m))]
        msgs.append(bytes(m))
    ends = np.cumsum([len(m) for m in msgs])
    starts = ends - np.array([len(m) for m in msgs])
    zeros = np.zeros(len(msgs), dtype=np.int64)
    decoder = log_channels.EventColumnsDecoder()
    ok, _ = decoder.decode(log_channels.Messages(b"".join(msgs), starts, ends, zeros, zeros, zeros))
    decoder.keep(np.ones(len(msgs), dtype=bool))
    got = decoder.result()
    both = 0
    for i, m in enumerate(msgs):
        try:
            want = event_from_proto(pb.DriveEvent.FromString(m))
        except Exception:
            assert not ok[i], m
            continue
        if ok[i]:
            both += 1
            assert repr(got[i]) == repr(want)  # every field, a NaN time too
    assert ok[: len(base)].all() and both > len(base)  # the real messages, and some mutations
