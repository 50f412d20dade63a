"""Column-wise protobuf decoding: many small messages of one type, decoded in lockstep.

A session log holds one ``StepRecord`` message per step. Decoding them one by one through the
protobuf runtime and then reading every field back costs about 30 Python attribute reads per
step; the index needs every field of every step as a column, so that dominated opening a log.
:func:`decode_columns` instead walks the wire format of *all* messages at once with numpy: at
each round, every message that still has bytes left decodes its next field (tag varint, then
the value by wire type), so the number of rounds is the number of fields in the longest
message, not the number of messages. It follows the protobuf rules a reader must: fields in
any order, the last occurrence of a scalar field wins, unknown fields are skipped, absent
fields are reported as absent (the caller applies defaults). Packed repeated fields and
groups are not used by the log schema and are refused as malformed.

Pure: bytes and offsets in, arrays out. A message that does not parse (a truncated varint, a
field that overruns its message, a deprecated group wire type) does not raise; it is marked in
``WireColumns.ok`` so the caller can drop exactly the chunks that hold it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from google.protobuf.descriptor import FieldDescriptor

VARINT, FIXED64, LENGTH, FIXED32 = 0, 1, 2, 5
"""Protobuf wire types (3 and 4, the deprecated groups, are refused)."""
_MAX_VARINT = 10
_SHIFTS = (np.arange(_MAX_VARINT, dtype=np.uint64) * np.uint64(7)).astype(np.uint64)


@dataclass
class WireField:
    """One field number across all messages: its wire type, where it is present, its value.

    ``value``: the varint (uint64), or the raw fixed64/fixed32 bits (uint64; view as
    float64/float32 with :meth:`as_float64`), or for length-delimited fields the offset of the
    payload's first byte; ``end`` the payload's end offset (length-delimited only).
    """

    number: int
    wire_type: int
    present: np.ndarray
    value: np.ndarray
    end: np.ndarray | None = None

    def as_float64(self) -> np.ndarray:
        """The fixed64 bits as doubles (absent entries are 0.0, the proto3 default)."""
        if self.wire_type != FIXED64:
            raise ValueError(f"field {self.number} has wire type {self.wire_type}, not fixed64")
        return self.value.view(np.float64)

    def as_int64(self) -> np.ndarray:
        """The varint as a signed 64-bit integer (two's complement, as protobuf encodes int64,
        int32 and enums)."""
        if self.wire_type != VARINT:
            raise ValueError(f"field {self.number} has wire type {self.wire_type}, not varint")
        return self.value.view(np.int64)


@dataclass
class WireColumns:
    """The result of :func:`decode_columns`: one :class:`WireField` per field number seen."""

    fields: dict[int, WireField]
    ok: np.ndarray
    """False for a message that is malformed (its fields are unreliable)."""
    problem: np.ndarray
    """Why a message is malformed ('' when ok)."""

    def get(self, number: int) -> WireField | None:
        return self.fields.get(number)


def _varints(data: np.ndarray, pos: np.ndarray, end: np.ndarray):
    """(value, position after, ok) of the varints starting at ``pos`` (each within its own
    message, which ends at ``end``). One- and two-byte varints (tags, small integers) take a
    fast path; only the rest gather a ten-byte window."""
    last = data.size - 1
    b0 = data[np.minimum(pos, last)]  # past the end only in a message that overruns
    value = b0.astype(np.uint64)
    length = np.ones(pos.size, dtype=np.int64)
    ok = np.ones(pos.size, dtype=bool)
    long = np.flatnonzero(b0 >= 0x80)
    if long.size:
        b1 = data[np.minimum(pos[long] + 1, last)]
        two = b1 < 0x80
        rows = long[two]
        value[rows] = (b0[rows] & 0x7F).astype(np.uint64) | (b1[two].astype(np.uint64) << 7)
        length[rows] = 2
        rest = long[~two]
        if rest.size:
            # bytes past the buffer read as its last byte: such a varint overruns anyway
            window = _window(data, pos[rest], _MAX_VARINT)
            more = window >= 0x80
            n = np.argmin(more, axis=1) + 1  # first byte without the continuation bit
            ok[rest] = ~more.all(axis=1)
            keep = np.arange(_MAX_VARINT) < n[:, None]
            parts = (window & 0x7F).astype(np.uint64) << _SHIFTS
            value[rest] = np.bitwise_or.reduce(np.where(keep, parts, np.uint64(0)), axis=1)
            length[rest] = n
    after = pos + length
    ok &= after <= end
    return value, after, ok


def _window(data: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    """(n, width) bytes from each of ``pos``; bytes past the buffer read as its last byte."""
    if data.size < width or (pos > data.size - width).any():
        return data[np.minimum(pos[:, None] + np.arange(width), data.size - 1)]
    items = np.ndarray((data.size - width + 1,), f"V{width}", data, strides=(1,))
    return items[pos].view(np.uint8).reshape(-1, width)


def _fixed(data: np.ndarray, pos: np.ndarray, width: int) -> np.ndarray:
    """Little-endian fixed64/fixed32 values at ``pos`` as uint64 (a position whose value
    would run past the buffer reads garbage: such a field overruns its message anyway)."""
    if data.size < width:
        return np.zeros(pos.size, dtype=np.uint64)
    # the buffer seen as overlapping width-byte items, one per byte offset: one gather
    items = np.ndarray((data.size - width + 1,), f"V{width}", data, strides=(1,))
    got = items[np.minimum(pos, data.size - width)]
    return got.view("<u8" if width == 8 else "<u4").astype(np.uint64)


_WIRE_OF_FIELD_TYPE = {
    FieldDescriptor.TYPE_DOUBLE: FIXED64,
    FieldDescriptor.TYPE_FIXED64: FIXED64,
    FieldDescriptor.TYPE_SFIXED64: FIXED64,
    FieldDescriptor.TYPE_FLOAT: FIXED32,
    FieldDescriptor.TYPE_FIXED32: FIXED32,
    FieldDescriptor.TYPE_SFIXED32: FIXED32,
    FieldDescriptor.TYPE_STRING: LENGTH,
    FieldDescriptor.TYPE_MESSAGE: LENGTH,
    FieldDescriptor.TYPE_BYTES: LENGTH,
}
"""Wire type of each field type that is not a varint (non-packed fields)."""
_MAX_TAG = np.uint64(2**32 - 1)
_WIRE_OK = np.isin(np.arange(8), [VARINT, FIXED64, LENGTH, FIXED32])
"""Wire types a field may have (3 and 4, the deprecated groups, and 6, 7 are refused)."""


def schema_of(descriptor) -> dict[int, int]:
    """Field number -> wire type of a protobuf message descriptor (non-packed fields)."""
    return {f.number: _WIRE_OF_FIELD_TYPE.get(f.type, VARINT) for f in descriptor.fields}


def decode_columns(buf, starts, ends, schema: dict[int, int] | None = None) -> WireColumns:
    """Decode the messages ``buf[starts[i]:ends[i]]`` field by field into columns.

    ``buf``: bytes-like; ``starts``/``ends``: integer offsets of each message. ``schema``
    (field number -> wire type, see :func:`schema_of`): only those fields are kept, a message
    that sends one of them with another wire type is malformed (stricter than protobuf, which
    would treat it as an unknown field), and any other field is skipped. Without a schema every
    field is kept, with the wire type of the first message that has it; messages that send it
    otherwise are malformed.
    """
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    n = len(starts)
    data = np.frombuffer(buf, dtype=np.uint8)
    if n and (starts.min() < 0 or ends.max() > data.size or (ends < starts).any()):
        raise ValueError("message offsets outside the buffer")
    ok = np.ones(n, dtype=bool)
    problem = np.full(n, "", dtype=object)
    # every field's columns are columns of three (message, slot) arrays, one slot per field
    # number: a round (whose messages are at up to a dozen different fields) assigns all its
    # fields with one flat scatter each instead of one loop step per field number
    slots: dict[int, int] = {}
    wires: list[int] = []
    if schema is not None:
        for field_number, wtype in schema.items():
            slots[field_number] = len(wires)
            wires.append(wtype)
    cap = max(len(wires), 1 if schema is not None else 16)
    present2d = np.zeros((n, cap), dtype=bool)
    value2d = np.zeros((n, cap), dtype=np.uint64)
    end2d = np.zeros((n, cap), dtype=np.int64)
    lut = _slot_table(slots)  # field number -> slot, -1 for none (numbers < 2^16)
    slot_wire = np.array(wires, dtype=np.int64)
    pos = starts.copy()

    def fail(rows: np.ndarray, why: str) -> None:
        fresh = rows[ok[rows]]
        ok[fresh] = False
        problem[fresh] = why

    active = np.flatnonzero(pos < ends)
    while active.size:
        p, e = pos[active], ends[active]
        start = p
        key, p, good = _varints(data, p, e)
        wire = (key & np.uint64(7)).astype(np.int64)
        number = (key >> np.uint64(3)).astype(np.int64)
        # as protobuf: a tag is at most 5 bytes and 32 bits, its field number > 0, its wire
        # type not a (deprecated) group, and a value follows it inside the message
        good &= (p - start <= 5) & (key <= _MAX_TAG) & (number > 0) & (p < e)
        good &= _WIRE_OK[wire]
        value = np.zeros(active.size, dtype=np.uint64)
        stop = np.zeros(active.size, dtype=np.int64)
        kinds = np.bincount(wire[good], minlength=8)
        if kinds[VARINT]:
            is_var = good & (wire == VARINT)
            v, q, g = _varints(data, p[is_var], e[is_var])
            value[is_var], p[is_var] = v, q
            good[np.flatnonzero(is_var)[~g]] = False
        for wtype, width in ((FIXED64, 8), (FIXED32, 4)):
            if kinds[wtype]:
                sel = good & (wire == wtype)
                value[sel] = _fixed(data, p[sel], width)
                p[sel] += width
        if kinds[LENGTH]:
            is_len = good & (wire == LENGTH)
            size, q, g = _varints(data, p[is_len], e[is_len])
            g &= size <= np.uint64(2**62)
            value[is_len] = q
            stop[is_len] = q + size.astype(np.int64)
            p[is_len] = stop[is_len]
            good[np.flatnonzero(is_len)[~g]] = False
        good &= p <= e
        if not good.all():
            fail(active[~good], "truncated or malformed field")
        g_rows = np.flatnonzero(good)
        nums = number[g_rows]
        slot = _slots_of(nums, lut, slots)
        if schema is None and (slot < 0).any():  # fields seen first: their first message's type
            fresh = g_rows[slot < 0]
            new_nums, first = np.unique(number[fresh], return_index=True)
            for num, row in zip(new_nums.tolist(), fresh[first].tolist(), strict=True):
                slots[num] = len(wires)
                wires.append(int(wire[row]))
            lut = _slot_table(slots)
            slot_wire = np.array(wires, dtype=np.int64)
            if len(wires) > present2d.shape[1]:
                grow = len(wires) - present2d.shape[1] + 16
                present2d = np.concatenate([present2d, np.zeros((n, grow), dtype=bool)], 1)
                value2d = np.concatenate([value2d, np.zeros((n, grow), dtype=np.uint64)], 1)
                end2d = np.concatenate([end2d, np.zeros((n, grow), dtype=np.int64)], 1)
            slot = _slots_of(nums, lut, slots)
        known = slot >= 0  # not in the schema: skipped, whatever its wire type
        mismatch = known & (slot_wire[slot] != wire[g_rows])
        if mismatch.any():
            for num in np.unique(nums[mismatch]).tolist():
                these = mismatch & (nums == num)
                got = int(wire[g_rows[np.flatnonzero(these)[0]]])
                fail(active[g_rows[these]], f"field {num} of wire type {got}, expected "
                     f"{wires[slots[num]]}")  # fmt: skip
            known &= ~mismatch
        at = g_rows[known]
        flat = active[at] * present2d.shape[1] + slot[known]
        present2d.ravel()[flat] = True
        value2d.ravel()[flat] = value[at]
        end2d.ravel()[flat] = stop[at]
        pos[active] = np.where(good, p, e)  # a malformed message stops here
        active = active[good & (p < e)]
    fields = {  # columns as (strided) views, not copied
        num: WireField(num, wires[k], present2d[:, k], value2d[:, k],
                       end2d[:, k] if wires[k] == LENGTH else None)
        for num, k in slots.items()
    }  # fmt: skip
    if schema is not None:
        fields = {k: f for k, f in fields.items() if f.present.any()}
    return WireColumns(fields, ok, problem)


def _slot_table(slots: dict[int, int]) -> np.ndarray:
    """Field number -> slot as an array (-1: no slot), for the numbers below 2^16."""
    small = [k for k in slots if k < 1 << 16]
    table = np.full(max(small, default=0) + 1, -1, dtype=np.int64)
    for k in small:
        table[k] = slots[k]
    return table


def _slots_of(nums: np.ndarray, table: np.ndarray, slots: dict[int, int]) -> np.ndarray:
    """The slot of each field number in ``nums`` (-1: none)."""
    if not nums.size or nums.max() < table.size:
        return table[nums]
    if nums.max() < 1 << 16:  # above every slotted number: none there
        return np.where(nums < table.size, table[np.minimum(nums, table.size - 1)], -1)
    return np.array([slots.get(x, -1) for x in nums.tolist()], dtype=np.int64)


_SHORT_STRING = 64


def unique_payloads(buf, field: WireField) -> tuple[np.ndarray, list[bytes]]:
    """The payloads of a length-delimited field as (code per message, distinct payloads):
    ``payloads[code[i]]`` is message i's bytes, code -1 where the field is absent. Short
    payloads (names, formats: the usual case) are grouped with numpy, not one by one."""
    if field.wire_type != LENGTH or field.end is None:
        raise ValueError(f"field {field.number} is not length-delimited")
    codes = np.full(field.present.size, -1, dtype=np.int64)
    rows = np.flatnonzero(field.present)
    if not rows.size:
        return codes, []
    start = field.value[rows].astype(np.int64)
    length = field.end[rows] - start
    width = int(length.max())
    if width > _SHORT_STRING:
        seen: dict[bytes, int] = {}
        view = memoryview(buf)
        for row, a, b in zip(rows.tolist(), start.tolist(), field.end[rows].tolist(), strict=True):
            codes[row] = seen.setdefault(bytes(view[a:b]), len(seen))
        return codes, list(seen)
    data = np.frombuffer(buf, dtype=np.uint8)
    cols = np.arange(width)
    inside = cols < length[:, None]
    window = np.where(inside, data[np.minimum(start[:, None] + cols, data.size - 1)], 0)
    key = np.concatenate([window, length[:, None].astype("<u8").view(np.uint8)], axis=1)
    if (key == key[0]).all():
        codes[rows] = 0
        first = np.zeros(1, dtype=np.int64)
    else:
        flat = np.ascontiguousarray(key).view(np.dtype((np.void, key.shape[1]))).ravel()
        _, first, inverse = np.unique(flat, return_index=True, return_inverse=True)
        codes[rows] = inverse.ravel()
    payloads = [bytes(window[i, : length[i]]) for i in first.tolist()]
    return codes, payloads
