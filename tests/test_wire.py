"""Column-wise protobuf decoding (datasets/wire.py) against the protobuf runtime, by hand-made
wire bytes, and the lockstep MCAP chunk walk against the record-by-record one."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from google.protobuf.message import DecodeError

from rgdagger.datasets import mcapio, wire
from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.records import (
    OPTIONAL_STEP_FIELDS,
    StepRecord,
    step_from_proto,
    step_to_proto_bytes,
)
from rgdagger.datasets.step_columns import STEP_WIRE_SCHEMA, StepColumns, steps_from_wire


def _varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _tag(number: int, wire_type: int) -> bytes:
    return _varint(number << 3 | wire_type)


def _double(number: int, x: float) -> bytes:
    return _tag(number, 1) + np.float64(x).tobytes()


def _joined(messages: list[bytes]):
    ends = np.cumsum([len(m) for m in messages])
    return b"".join(messages), ends - [len(m) for m in messages], ends


def _random_record(rng: random.Random, step: int) -> StepRecord:
    def maybe(x):
        return None if rng.random() < 0.4 else x

    queried = rng.random() < 0.5
    special = [0.0, -0.0, 1e-300, -1e300, math.inf, -math.inf, 0.1, -2.5]
    real = lambda: rng.choice(special) if rng.random() < 0.2 else rng.uniform(-5, 5)  # noqa: E731
    return StepRecord(
        track_index=rng.choice([0, 1, 127, 128, 2**32 - 1]),
        track_id=rng.choice(["train-000001", "", "test-ü-éé", "x" * 100]),
        step=rng.choice([step, 2**40 + step, 2**63 - 1]),
        track_step=rng.choice([0, 5, 300, 16384]),
        sim_time=real(),
        controller=rng.choice(["expert", "novice"]),
        expert_queried=queried,
        expert_steer=real() if queried else None,
        **{name: maybe(real()) for name in OPTIONAL_STEP_FIELDS if name != "expert_steer"},
        applied_steer=real(), boundary_distance=real(), lateral_offset=real(),
        heading_error=real(), signal_lane=real(), signal_orient=real(),
        x=real(), y=real(), yaw=real(), speed=real(),
        fall=rng.random() < 0.1, wall_time=real(),
    )  # fmt: skip


def _same(a: StepRecord, b: StepRecord) -> bool:
    """Equal, counting NaN == NaN and telling 0.0 from -0.0."""
    for name in StepRecord.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, float) and isinstance(y, float):
            if np.float64(x).tobytes() != np.float64(y).tobytes():
                return False
        elif x != y or type(x) is not type(y):
            return False
    return True


def test_random_step_records_decode_as_the_protobuf_runtime_does():
    rng = random.Random(7)
    records = [_random_record(rng, i) for i in range(400)]
    blobs = [step_to_proto_bytes(r) for r in records]
    buf, starts, ends = _joined(blobs)
    cols, ok, problem = steps_from_wire(
        wire.decode_columns(buf, starts, ends, STEP_WIRE_SCHEMA), buf
    )
    assert ok.all(), set(problem)
    expected = [step_from_proto(pb.StepRecord.FromString(b)) for b in blobs]
    got = cols.records()
    assert len(got) == len(expected)
    assert all(_same(g, e) for g, e in zip(got, expected, strict=True))
    # and the columns convert back to records losslessly
    assert all(_same(g, e) for g, e in zip(StepColumns.from_records(got).records(), got,
                                           strict=True))  # fmt: skip


def test_wire_rules_order_repeats_unknown_fields_and_defaults():
    msgs = [
        _double(24, 2.0) + _double(23, 1.0),  # out of order
        _double(23, 1.0) + _double(23, 3.0),  # repeated scalar: the last one wins
        _tag(99, 0) + _varint(5) + _tag(98, 2) + _varint(3) + b"abc" + _tag(97, 5) + b"\0" * 4
        + _tag(96, 1) + b"\1" * 8 + _double(23, 4.0),  # unknown fields of every kind skipped
        b"",  # empty: everything absent
        _tag(6, 0) + _varint(-1),  # a ten-byte varint (a negative enum)
    ]  # fmt: skip
    buf, starts, ends = _joined(msgs)
    cols = wire.decode_columns(buf, starts, ends)
    assert cols.ok.all()
    x = cols.get(23)
    assert x.present.tolist() == [True, True, True, False, False]
    assert x.as_float64()[:3].tolist() == [1.0, 3.0, 4.0]
    assert cols.get(24).present.tolist() == [True, False, False, False, False]
    assert cols.get(99).value[2] == 5
    # tag 99 (2 bytes) + varint 5 (1 byte), tag 98 (2 bytes) + length (1 byte): payload at +6
    assert (cols.get(98).value[2], cols.get(98).end[2]) == (starts[2] + 6, starts[2] + 9)
    assert cols.get(6).as_int64()[4] == -1
    assert cols.get(6).present.tolist() == [False] * 4 + [True]


@pytest.mark.parametrize(
    ("message", "why"),
    [
        (_tag(23, 1) + b"\0" * 7, "truncated"),  # fixed64 cut short
        (_tag(3, 0) + b"\x80\x80", "truncated"),  # varint without its last byte
        (_tag(3, 0) + b"\xff" * 11, "truncated"),  # varint longer than ten bytes
        (_tag(2, 2) + _varint(50) + b"abc", "truncated"),  # length beyond the message
        (_tag(5, 3), "truncated"),  # deprecated group wire type
        (b"\x00", "truncated"),  # field number 0
        (b"\x08", "truncated"),  # a tag with no value after it
        (b"\x88\x80\x80\x80\x80\x00\x05", "truncated"),  # a six-byte tag (protobuf: <= 5)
        (_varint(2**32 << 3) + b"\x05", "truncated"),  # a tag beyond 32 bits
    ],
)
def test_malformed_messages_are_marked_and_the_others_still_decode(message, why):
    good = _double(23, 1.5)
    buf, starts, ends = _joined([good, message, good])
    cols = wire.decode_columns(buf, starts, ends)
    assert cols.ok.tolist() == [True, False, True]
    assert why in cols.problem[1]
    assert cols.get(23).as_float64()[[0, 2]].tolist() == [1.5, 1.5]
    with pytest.raises(DecodeError):  # the protobuf runtime refuses it too
        pb.StepRecord.FromString(message)


@pytest.mark.parametrize("tail", [b"\x08", b"\x12", b"\x30\x01\x08"])
def test_a_message_cut_at_the_very_end_of_the_buffer_is_marked_not_raised(tail):
    buf, starts, ends = _joined([_double(23, 1.5), tail])
    cols = wire.decode_columns(buf, starts, ends)
    assert cols.ok.tolist() == [True, False]


def test_one_field_number_with_two_wire_types_is_malformed():
    buf, starts, ends = _joined([_double(23, 1.0), _tag(23, 0) + _varint(1)])
    cols = wire.decode_columns(buf, starts, ends)
    assert cols.ok.tolist() == [True, False]
    assert "field 23 of wire type 0, expected 1" in cols.problem[1]


def test_step_records_with_bad_values_are_refused_per_message():
    good = step_to_proto_bytes(_random_record(random.Random(1), 0))
    unknown_controller = good + _tag(6, 0) + _varint(7)
    bad_utf8 = good + _tag(2, 2) + _varint(2) + b"\xff\xfe"
    wrong_type = good + _tag(5, 0) + _varint(1)  # sim_time as a varint
    beyond_int64 = good + _tag(3, 0) + _varint(2**63)
    buf, starts, ends = _joined([good, unknown_controller, bad_utf8, wrong_type, beyond_int64])
    _, ok, problem = steps_from_wire(wire.decode_columns(buf, starts, ends, STEP_WIRE_SCHEMA), buf)
    assert ok.tolist() == [True, False, False, False, False]
    assert "controller code 7" in problem[1]
    assert "not UTF-8" in problem[2]
    assert "wire type" in problem[3]
    assert "beyond the int64 range" in problem[4]


def test_with_a_schema_one_bad_message_does_not_poison_the_others():
    # the first message sends field 5 (a double) as a varint: only it is malformed
    good = [_double(5, float(i)) for i in range(3)]
    buf, starts, ends = _joined([_tag(5, 0) + _varint(1), *good])
    cols = wire.decode_columns(buf, starts, ends, {5: wire.FIXED64})
    assert cols.ok.tolist() == [False, True, True, True]
    assert cols.get(5).as_float64()[1:].tolist() == [0.0, 1.0, 2.0]
    # a field outside the schema may come with any wire type: it is skipped
    unknown = [_tag(40, 0) + _varint(1), _tag(40, 2) + _varint(1) + b"x"]
    buf, starts, ends = _joined(unknown)
    cols = wire.decode_columns(buf, starts, ends, {5: wire.FIXED64})
    assert cols.ok.all() and cols.get(40) is None


def test_schema_of_maps_field_types_to_wire_types():
    schema = wire.schema_of(pb.StepRecord.DESCRIPTOR)
    assert schema[5] == wire.FIXED64 and schema[2] == wire.LENGTH and schema[3] == wire.VARINT


@pytest.mark.parametrize("long", [False, True])
def test_unique_payloads_groups_equal_strings(long):
    words = ["jpeg", "png", "jpeg", "", "x" * 100 if long else "jp"]
    msgs = [_tag(3, 2) + _varint(len(w)) + w.encode() for w in words] + [b""]
    buf, starts, ends = _joined(msgs)
    codes, payloads = wire.unique_payloads(buf, wire.decode_columns(buf, starts, ends).get(3))
    assert codes[-1] == -1  # absent
    assert [payloads[c].decode() for c in codes[:-1]] == words
    assert len(payloads) == 4


def _chunk_bytes(records: list[tuple[int, bytes]]) -> bytes:
    return b"".join(bytes([op]) + len(body).to_bytes(8, "little") + body for op, body in records)


def _message(channel: int, seq: int, log_time: int, data: bytes) -> tuple[int, bytes]:
    head = (channel.to_bytes(2, "little") + seq.to_bytes(4, "little")
            + log_time.to_bytes(8, "little") + (log_time + 1).to_bytes(8, "little"))  # fmt: skip
    return int(mcapio.Opcode.MESSAGE), head + data


def test_chunk_record_table_matches_the_record_by_record_walk():
    chunks = [
        _chunk_bytes([_message(1, i, 10 * i, bytes([i]) * i) for i in range(n)])
        for n in (3, 0, 7, 1)
    ]
    bounds = np.cumsum([0] + [len(c) for c in chunks])
    table = mcapio.chunk_record_table(b"".join(chunks), bounds)
    assert not table.bad
    expected = []
    for i, c in enumerate(chunks):
        for cid, seq, log, _pub, s, e in mcapio.parse_chunk_records(c, {}, {}):
            expected.append((i, cid, seq, log, s + bounds[i], e + bounds[i]))
    got = list(zip(table.chunk.tolist(), table.channel.tolist(), table.sequence.tolist(),
                   table.log_time.tolist(), table.start.tolist(), table.end.tolist(),
                   strict=True))  # fmt: skip
    assert got == expected


def test_chunk_record_table_reports_a_chunk_that_overruns_and_keeps_the_others():
    good = _chunk_bytes([_message(1, 0, 0, b"ab")])
    cut = _chunk_bytes([_message(1, 1, 0, b"ab"), _message(1, 2, 0, b"cdef")])[:-2]
    short = _chunk_bytes([(int(mcapio.Opcode.MESSAGE), b"\0" * 5)])
    chunks = [good, cut, short, good]
    bounds = np.cumsum([0] + [len(c) for c in chunks])
    table = mcapio.chunk_record_table(b"".join(chunks), bounds)
    assert sorted(table.bad) == [1, 2]
    assert "overruns" in table.bad[1]
    assert "too short" in table.bad[2]
    assert table.chunk.tolist() == [0, 3]
