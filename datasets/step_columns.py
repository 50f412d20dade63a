"""Step records as columns: what a log reader keeps, what tables are built from, and how the
column-wise wire decoding (``wire``) of ``rgdagger.log.v1.StepRecord`` messages becomes them."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from google.protobuf.descriptor import FieldDescriptor

from rgdagger.datasets import wire
from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.records import (
    CONTROLLER_NAMES,
    OPTIONAL_STEP_FIELDS,
    STEP_FIELDS,
    STEP_PROTO_FIELDS,
    StepRecord,
)

STEP_WIRE_SCHEMA = wire.schema_of(pb.StepRecord.DESCRIPTOR)
"""Field number -> wire type of StepRecord, for :func:`rgdagger.datasets.wire.decode_columns`."""


@dataclass(frozen=True)
class StepColumns:
    """Step records as columns: what a log reader keeps, and what tables are built from.

    ``values[name]`` is a numpy array per StepRecord field (float64, int64, bool; ``track_id``
    and ``controller`` as object arrays of str); ``present[name]`` says, for the optional
    fields, where a value exists (elsewhere ``values`` holds 0.0 and the record says None).
    """

    values: dict[str, np.ndarray]
    present: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.values["step"])

    @classmethod
    def empty(cls) -> StepColumns:
        return cls.from_records([])

    @classmethod
    def from_records(cls, records: list[StepRecord]) -> StepColumns:
        """Columns of records (the inverse of :meth:`records`)."""
        values: dict[str, np.ndarray] = {}
        present: dict[str, np.ndarray] = {}
        for name in STEP_FIELDS:
            raw = [getattr(r, name) for r in records]
            if name in OPTIONAL_STEP_FIELDS:
                present[name] = np.array([v is not None for v in raw], dtype=bool)
                raw = [0.0 if v is None else v for v in raw]
            values[name] = np.array(raw, dtype=STEP_DTYPES[name])
        return cls(values, present)

    @classmethod
    def concat(cls, parts: list[StepColumns]) -> StepColumns:
        if not parts:
            return cls.empty()
        if len(parts) == 1:
            return parts[0]
        return cls(
            {k: np.concatenate([p.values[k] for p in parts]) for k in parts[0].values},
            {k: np.concatenate([p.present[k] for p in parts]) for k in parts[0].present},
        )

    def take(self, rows: np.ndarray) -> StepColumns:
        """The rows ``rows`` (indices or a boolean mask)."""
        return StepColumns(
            {k: v[rows] for k, v in self.values.items()},
            {k: v[rows] for k, v in self.present.items()},
        )

    def column(self, name: str) -> list:
        """One field as a list of Python values (None where absent)."""
        out = self.values[name].tolist()
        mask = self.present.get(name)
        if mask is not None and not mask.all():
            out = [v if p else None for v, p in zip(out, mask.tolist(), strict=True)]
        return out

    def records(self) -> list[StepRecord]:
        """The StepRecords, in order."""
        return [
            StepRecord(*row) for row in zip(*(self.column(n) for n in STEP_FIELDS), strict=True)
        ]


STEP_DTYPES: dict[str, Any] = {
    name: {
        FieldDescriptor.TYPE_DOUBLE: np.float64,
        FieldDescriptor.TYPE_BOOL: bool,
        FieldDescriptor.TYPE_STRING: object,
        FieldDescriptor.TYPE_ENUM: object,  # the controller, by name
    }.get(f.type, np.int64)
    for name, f in STEP_PROTO_FIELDS.items()
}


def steps_from_wire(cols: wire.WireColumns, buf) -> tuple[StepColumns, np.ndarray, np.ndarray]:
    """StepColumns of ``rgdagger.log.v1.StepRecord`` messages decoded column-wise by
    :func:`rgdagger.datasets.wire.decode_columns` with :data:`STEP_WIRE_SCHEMA`; also (ok,
    problem) per message, with the rows that are not valid records marked (bad wire data,
    wrong wire types, bad UTF-8, an unknown controller code, a uint64 beyond int64). Values
    follow protobuf's rules: proto3 defaults for absent plain fields, uint32 and enums
    truncated to 32 bits."""
    ok = cols.ok.copy()
    problem = cols.problem.copy()
    n = ok.size

    def fail(rows: np.ndarray, why: str) -> None:
        fresh = rows[ok[rows]]
        ok[fresh] = False
        problem[fresh] = why

    values: dict[str, np.ndarray] = {}
    present: dict[str, np.ndarray] = {}
    for name in STEP_FIELDS:
        fd = STEP_PROTO_FIELDS[name]
        col = cols.get(fd.number)
        if col is not None and col.wire_type != STEP_WIRE_SCHEMA[fd.number]:  # decoded without
            fail(np.flatnonzero(col.present), f"field {name} has wire type {col.wire_type}")
            col = None  # the schema: the type was taken from the data
        has = col.present if col is not None else np.zeros(n, dtype=bool)
        out: np.ndarray
        if fd.type == FieldDescriptor.TYPE_DOUBLE:
            out = col.as_float64().copy() if col is not None else np.zeros(n)
            out[~has] = 0.0
        elif fd.type == FieldDescriptor.TYPE_STRING:
            out = np.full(n, "", dtype=object)
            if col is not None:
                codes, payloads = wire.unique_payloads(buf, col)
                texts = []
                for code, payload in enumerate(payloads):
                    try:
                        texts.append(payload.decode("utf-8"))
                    except UnicodeDecodeError:
                        fail(np.flatnonzero(codes == code), f"field {name} is not UTF-8")
                        texts.append("")
                table = np.array([*texts, ""], dtype=object)
                out = table[codes]
        else:
            raw: np.ndarray = col.value if col is not None else np.zeros(n, dtype=np.uint64)
            raw = np.where(has, raw, np.uint64(0))
            if fd.type == FieldDescriptor.TYPE_BOOL:
                out = raw != 0
            elif fd.type == FieldDescriptor.TYPE_UINT32:
                out = (raw & np.uint64(0xFFFFFFFF)).astype(np.int64)
            elif fd.type == FieldDescriptor.TYPE_ENUM:  # an int32 on the wire
                enum = (raw & np.uint64(0xFFFFFFFF)).astype(np.uint32).view(np.int32)
                known = np.isin(enum, list(CONTROLLER_NAMES))
                for bad in np.unique(enum[~known]).tolist():
                    fail(np.flatnonzero(enum == bad), f"unknown controller code {bad}")
                names = np.array(
                    [CONTROLLER_NAMES.get(c, "") for c in range(max(CONTROLLER_NAMES) + 1)],
                    dtype=object,
                )
                out = names[np.where(known, enum, 0)]
            elif fd.type == FieldDescriptor.TYPE_UINT64:  # as int64: a step is never near 2^63
                beyond = has & (raw >= np.uint64(2**63))
                if beyond.any():
                    fail(np.flatnonzero(beyond), f"field {name} is beyond the int64 range")
                out = raw.view(np.int64)
            else:
                raise TypeError(f"StepRecord field {name}: no column decoder for type {fd.type}")
        if name in OPTIONAL_STEP_FIELDS:
            present[name] = has
        values[name] = out
    return StepColumns(values, present), ok, problem
