"""The step table: a closed log's steps as columns in one attachment, so a reader that needs
only the steps (the index) reads one record instead of decoding every step chunk.

Schema 1.2. The writer keeps each step's ``/drive/step`` message bytes as it writes them and,
on ``close``, decodes them with the reader's own column decoder (``steps_from_wire``) into the
table: by construction it holds what a reader decoding the chunks gets. The chunks stay the
log's content (Foxglove, Rerun and ``recover`` read them); the table is an index of them, like
MCAP's own summary section, written last and trusted only when the file is whole (see
``log_reader.read_step_table``). A full read (``LogReader``) compares the two, so damage to
either is reported where it was before.

Layout: zstd over a safetensors file (a JSON header, then raw little-endian arrays; no
pickle), tensors ``values/<field>`` (float64, int64, bool; the string fields as int32 codes
into ``vocab/<field>``, a JSON list in the header metadata's ``table`` object),
``present/<field>`` for the optional fields, and ``frame_steps`` (int64: the steps that have
a camera frame).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np
import safetensors.numpy
import zstandard

from rgdagger.datasets.records import OPTIONAL_STEP_FIELDS, STEP_FIELDS
from rgdagger.datasets.step_columns import STEP_DTYPES, StepColumns

STEP_TABLE_ATTACHMENT = "rgdagger.steps"
"""Name of the step table's MCAP attachment."""
STEP_TABLE_MEDIA_TYPE = "application/vnd.rgdagger.step-table+safetensors+zstd"
STEP_TABLE_VERSION = "1"
"""Layout version of the table, in its metadata."""
_MAX_TABLE_BYTES = 1 << 31
"""A decompressed table larger than this is refused (about 10 million steps)."""
_BYTES_PER_ROW_BOUND = 2048
"""More decompressed bytes a step than a table can hold (~400 written, vocabularies apart)."""


class UnknownTableLayout(ValueError):
    """The table is in a layout this reader does not know (a newer minor version's): not
    damage, just not readable here."""


def table_size_bound(rows: int) -> int:
    """The most decompressed bytes a table of ``rows`` steps may have: a larger one is refused
    before it is made (a small attachment may inflate to gigabytes)."""
    return min(_MAX_TABLE_BYTES, (1 << 20) + _BYTES_PER_ROW_BOUND * max(rows, 0))


_ZSTD_LEVEL = 3


@dataclass(frozen=True)
class StepTable:
    """A log's steps as columns, and the steps that have a camera frame."""

    columns: StepColumns
    frame_steps: np.ndarray


def encode_step_table(columns: StepColumns, frame_steps: np.ndarray) -> bytes:
    """The attachment's bytes for ``columns`` and ``frame_steps`` (deterministic)."""
    tensors: dict[str, np.ndarray] = {}
    meta = {"version": STEP_TABLE_VERSION, "rows": str(len(columns))}
    for name in STEP_FIELDS:
        values = columns.values[name]
        if STEP_DTYPES[name] is object:
            # sorted Python strings, not numpy's fixed-width unicode (which drops trailing NULs)
            strings = values.tolist()
            vocab = sorted(set(strings))
            code = {v: i for i, v in enumerate(vocab)}
            meta[f"vocab/{name}"] = json.dumps(vocab)
            values = np.fromiter((code[v] for v in strings), np.int32, len(strings))
        tensors[f"values/{name}"] = np.ascontiguousarray(values)
    for name in OPTIONAL_STEP_FIELDS:
        tensors[f"present/{name}"] = np.ascontiguousarray(columns.present[name])
    tensors["frame_steps"] = np.ascontiguousarray(frame_steps, dtype=np.int64)
    # one metadata key: the library writes a map's keys in no fixed order (same input, other bytes)
    raw = safetensors.numpy.save(tensors, metadata={"table": json.dumps(meta, sort_keys=True)})
    return zstandard.ZstdCompressor(level=_ZSTD_LEVEL).compress(raw)


def decode_step_table(data: bytes, max_bytes: int = _MAX_TABLE_BYTES) -> StepTable:
    """The table in an attachment's bytes (at most ``max_bytes`` decompressed, see
    :func:`table_size_bound`); ValueError saying what is wrong with them (UnknownTableLayout
    for a layout of a newer writer)."""
    try:
        # the frame's declared size, checked first: with one, zstandard allocates it whole
        # (max_output_size bounds only frames that declare none)
        size = zstandard.frame_content_size(data)
        if size > max_bytes:
            raise ValueError(f"it would inflate to {size} bytes, more than {max_bytes}")
        raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=max_bytes)
    except (zstandard.ZstdError, ValueError) as exc:
        raise ValueError(f"the step table does not decompress ({exc})") from None
    meta = _metadata(raw)
    if meta.get("version") != STEP_TABLE_VERSION:
        raise UnknownTableLayout(
            f"step table layout {meta.get('version')!r}, this reader reads {STEP_TABLE_VERSION}"
        )
    try:
        tensors = safetensors.numpy.load(raw)
        rows = int(meta["rows"])
    except Exception as exc:  # the library's errors are plain exceptions
        raise ValueError(f"the step table does not parse ({exc})") from None
    values: dict[str, np.ndarray] = {}
    for name in STEP_FIELDS:
        want = STEP_DTYPES[name]
        col = _tensor(tensors, f"values/{name}", np.int32 if want is object else want, rows)
        if want is object:
            vocab = _vocab(meta, name)
            if rows and (col.min() < 0 or col.max() >= len(vocab)):
                raise ValueError(f"the step table's {name} codes are outside its vocabulary")
            col = np.array(vocab, dtype=object)[col] if vocab else np.full(rows, "", object)
        values[name] = col
    present = {n: _tensor(tensors, f"present/{n}", bool, rows) for n in OPTIONAL_STEP_FIELDS}
    frames = tensors.get("frame_steps")
    if frames is None or frames.dtype != np.int64 or frames.ndim != 1:
        raise ValueError("the step table has no int64 frame_steps")
    return StepTable(StepColumns(values, present), frames)


def _metadata(raw: bytes) -> dict[str, str]:
    """The safetensors header's ``__metadata__`` (the library's loader does not return it)."""
    if len(raw) < 8:
        raise ValueError("the step table is shorter than its header")
    (size,) = struct.unpack_from("<Q", raw)
    if size > len(raw) - 8:
        raise ValueError("the step table's header overruns it")
    try:
        head = json.loads(raw[8 : 8 + size])
        meta = json.loads(head["__metadata__"]["table"])
    except (ValueError, KeyError, TypeError, RecursionError) as exc:  # deep nesting too
        raise ValueError(f"the step table's header does not parse ({exc})") from None
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise ValueError("the step table's metadata is not a map of strings")
    return meta


def _tensor(tensors: dict[str, np.ndarray], key: str, dtype, rows: int) -> np.ndarray:
    col = tensors.get(key)
    if col is None:
        raise ValueError(f"the step table has no {key}")
    if col.dtype != np.dtype(dtype) or col.shape != (rows,):
        raise ValueError(
            f"the step table's {key} is {col.dtype}{list(col.shape)}, expected "
            f"{np.dtype(dtype)}[{rows}]"
        )
    return col


def _vocab(meta: dict[str, str], name: str) -> list[str]:
    try:
        vocab = json.loads(meta[f"vocab/{name}"])
    except (KeyError, ValueError, RecursionError):
        raise ValueError(f"the step table has no vocabulary for {name}") from None
    if not isinstance(vocab, list) or not all(isinstance(v, str) for v in vocab):
        raise ValueError(f"the step table's vocabulary for {name} is not a list of strings")
    return vocab
