"""The records of a session log and their protobuf forms (schema version 1.x).

``StepRecord`` and ``DriveEvent`` map one-to-one onto ``rgdagger.log.v1`` messages
(``proto/rgdagger_log_v1.proto``); ``RunMetadata`` is the file's ``rgdagger`` metadata record;
``RoadRecord`` is a track's ``/map/road`` scene update (a ``foxglove.SceneUpdate``). Step records
as columns (what a reader keeps) are in ``step_columns``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

from rgdagger import __version__
from rgdagger.datasets.proto import rgdagger_log_v1_pb2 as pb
from rgdagger.datasets.track import Track
from rgdagger.errors import CheckpointError, LogError

SCHEMA_VERSION = "1.2"
"""Version of the log schema this code writes: MAJOR.MINOR (see the README's versioning).
1.2: a closed log carries its steps as one table attachment too (``step_table``); 1.1: camera
frames in uncompressed chunks of their own (1.0: in the zstd chunks with the steps); the
messages and fields are those of 1.0."""
FRAME_CHUNKS_VERSION = "1.1"
"""The version of files with frame chunks but no step table (still read; ``LogWriter(...,
step_table=False)`` writes one, for tests)."""
FIRST_LAYOUT_VERSION = "1.0"
"""The version of files with frames inside the step chunks (still read; ``LogWriter(...,
frame_chunks=False)`` writes one, for tests)."""
SCHEMA_MAJOR = 1
"""The only major version this code reads."""
METADATA_NAME = "rgdagger"
"""Name of the file-level metadata record."""

Controller = Literal["expert", "novice"]
EventKind = Literal["track_start", "track_end", "fall", "reset", "takeover", "handback"]

CONTROLLER_CODES: dict[str, int] = {"expert": pb.CONTROLLER_EXPERT, "novice": pb.CONTROLLER_NOVICE}
CONTROLLER_NAMES: dict[int, str] = {v: k for k, v in CONTROLLER_CODES.items()}
EVENT_CODES: dict[str, int] = {
    "track_start": pb.EVENT_KIND_TRACK_START,
    "track_end": pb.EVENT_KIND_TRACK_END,
    "fall": pb.EVENT_KIND_FALL,
    "reset": pb.EVENT_KIND_RESET,
    "takeover": pb.EVENT_KIND_TAKEOVER,
    "handback": pb.EVENT_KIND_HANDBACK,
}
EVENT_NAMES: dict[int, str] = {v: k for k, v in EVENT_CODES.items()}


@dataclass(frozen=True)
class StepRecord:
    """One control step. ``None`` means "does not exist" (never 0): the expert was not queried,
    there is no novice (iteration 0), the ensemble has no variance, the rule used no such input.
    """

    track_index: int
    """Index of the track in this file (0-based)."""
    track_id: str
    """Stable track name."""
    step: int
    """Step index, global in the file (0, 1, 2, ...)."""
    track_step: int
    """Step index within the track."""
    sim_time: float
    """Simulation clock, s (tracks laid end to end)."""
    controller: Controller
    """Who steered: 'expert' or 'novice'."""
    expert_queried: bool
    """Whether the expert was asked for an action."""
    expert_steer: float | None
    """Expert steering in [-1, 1]; None when not queried."""
    novice_mean: float | None
    """Novice steering (ensemble mean); None at iteration 0."""
    novice_var: float | None
    """Ensemble variance; None for a single network."""
    novice_p_unsafe: float | None
    """The novice's P(unsafe) (SafeDAgger's safety head); None without one."""
    applied_steer: float
    """Steering applied to the car."""
    boundary_distance: float
    """width/2 - |lateral offset|, m (negative off road)."""
    lateral_offset: float
    """Offset from the centreline, m, > 0 to the left."""
    heading_error: float
    """wrap(yaw - road heading), rad."""
    signal_lane: float
    """RG-DAgger signalLane."""
    signal_orient: float
    """RG-DAgger signalOrient."""
    rule_z: float | None
    """The rule's uniform draw z."""
    rule_beta: float | None
    """Vanilla DAgger's beta_i."""
    rule_discrepancy: float | None
    """(novice mean - expert)^2."""
    rule_doubt: float | None
    """Doubt term (e.g. ensemble variance)."""
    rule_p: float | None
    """Probability the rule compared z with."""
    rule_safety: float | None
    """SafeDAgger's P(unsafe)."""
    x: float
    """Car position, m."""
    y: float
    """Car position, m."""
    yaw: float
    """Car heading, rad."""
    speed: float
    """Car speed, m/s."""
    fall: bool
    """The car left the road in this step (and was put back on the centreline)."""
    wall_time: float
    """Wall clock, s since the Unix epoch."""


STEP_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(StepRecord))
STEP_PROTO_FIELDS = {f.name: f for f in pb.StepRecord.DESCRIPTOR.fields}
"""StepRecord field name -> its protobuf field descriptor."""
OPTIONAL_STEP_FIELDS: tuple[str, ...] = tuple(
    name for name in STEP_FIELDS if STEP_PROTO_FIELDS[name].has_presence
)
"""The fields that may be None: those declared ``optional`` in the proto (field presence)."""
_StepProto = pb.StepRecord


def step_to_proto_bytes(rec: StepRecord) -> bytes:
    """Serialise a StepRecord as ``rgdagger.log.v1.StepRecord`` (None fields left absent)."""
    kw = rec.__dict__.copy()
    kw["controller"] = CONTROLLER_CODES[kw["controller"]]
    for name in OPTIONAL_STEP_FIELDS:
        if kw[name] is None:
            del kw[name]
    return _StepProto(**kw).SerializeToString()


def step_from_proto(msg: pb.StepRecord) -> StepRecord:
    """The StepRecord of a decoded ``rgdagger.log.v1.StepRecord``."""
    kw = {name: getattr(msg, name) for name in STEP_FIELDS}
    for name in OPTIONAL_STEP_FIELDS:
        if not msg.HasField(name):
            kw[name] = None
    code = msg.controller
    if code not in CONTROLLER_NAMES:
        raise ValueError(f"step {msg.step}: unknown controller code {code}")
    kw["controller"] = CONTROLLER_NAMES[code]
    return StepRecord(**kw)


@dataclass(frozen=True)
class DriveEvent:
    """Something that happened during a drive (topic /drive/event)."""

    kind: EventKind
    """track_start, track_end, fall, reset, takeover or handback."""
    sim_time: float
    """Simulation clock, s."""
    track_index: int
    """Track the event belongs to."""
    step: int
    """Global step index the event belongs to."""
    detail: str = ""
    """Free text, e.g. the track id at track_start."""


def event_to_proto_bytes(ev: DriveEvent) -> bytes:
    if ev.kind not in EVENT_CODES:
        raise ValueError(f"unknown event kind {ev.kind!r} (known: {', '.join(EVENT_CODES)})")
    return pb.DriveEvent(
        kind=EVENT_CODES[ev.kind],  # type: ignore[arg-type]  # the stubs want the enum's NewType
        sim_time=ev.sim_time,
        track_index=ev.track_index,
        step=ev.step,
        detail=ev.detail,
    ).SerializeToString()


def event_from_proto(msg: pb.DriveEvent) -> DriveEvent:
    if msg.kind not in EVENT_NAMES:
        raise ValueError(f"unknown event kind code {msg.kind}")
    return DriveEvent(
        kind=EVENT_NAMES[msg.kind],  # type: ignore[arg-type]  # the names are the EventKinds
        sim_time=msg.sim_time,
        track_index=msg.track_index,
        step=msg.step,
        detail=msg.detail,
    )


@dataclass(frozen=True)
class TrackInfo:
    """A track driven in the file: enough to regenerate it (kind + seed) and to name it."""

    track_id: str
    kind: str
    seed: int
    theme: str
    width: float
    length: float

    @classmethod
    def of(cls, track: Track) -> TrackInfo:
        return cls(
            track.track_id, track.kind, int(track.seed), track.theme, float(track.width),
            float(track.length),
        )  # fmt: skip


@dataclass(frozen=True)
class RunMetadata:
    """The file's ``rgdagger`` metadata record: what made the log."""

    algorithm: str
    """Decision rule / algorithm name (bc, vanilla, ensemble, rg, ...)."""
    iteration: int
    """DAgger iteration (0: expert only)."""
    seed: int
    """Master seed of the run."""
    dt: float
    """Control period, s."""
    config: Mapping[str, Any] = field(default_factory=dict)
    """The full resolved config as plain data (``rgdagger.config.config_dict``)."""
    tracks: tuple[TrackInfo, ...] = ()
    """The tracks of the drive, in order (track_index = position)."""
    novice_sha256: str = ""
    """sha256 of the novice checkpoint's safetensors bytes; empty without a novice."""
    kind: str = "train"
    """What drive this is: 'base' or 'train' (collection) or 'test' (held-out evaluation)."""
    tool_version: str = __version__
    """rgdagger version that wrote the file."""
    schema_version: str = SCHEMA_VERSION
    """Log schema version, MAJOR.MINOR."""
    created_unix: float = 0.0
    threads: str = ""
    """The drive's intra-op threads and the step of the thread rule that chose them
    (``1 (make -j2)``; see rgdagger.threads): what a timing read from the log ran with."""
    """Wall clock when the file was opened, s since the epoch (set by the writer)."""

    def to_mcap(self) -> dict[str, str]:
        """The metadata record's string map (JSON for the structured values, sorted keys)."""
        return {
            "schema_version": self.schema_version,
            "tool_version": self.tool_version,
            "algorithm": self.algorithm,
            "kind": self.kind,
            "iteration": str(int(self.iteration)),
            "seed": str(int(self.seed)),
            "dt": repr(float(self.dt)),
            "config": json.dumps(self.config, sort_keys=True, separators=(",", ":")),
            "tracks": json.dumps(
                [t.__dict__ for t in self.tracks], sort_keys=True, separators=(",", ":")
            ),
            "novice_sha256": self.novice_sha256,
            "created_unix": repr(float(self.created_unix)),
            **({"threads": self.threads} if self.threads else {}),  # unknown: left out
        }

    @classmethod
    def from_mcap(cls, data: Mapping[str, str], where: str) -> RunMetadata:
        """Parse the record; ``where`` (the file) goes into any LogError."""
        check_schema_version(data.get("schema_version"), where)
        try:
            tracks = tuple(TrackInfo(**t) for t in json.loads(data.get("tracks", "[]")))
            return cls(
                algorithm=data["algorithm"],
                iteration=int(data["iteration"]),
                seed=int(data["seed"]),
                dt=float(data["dt"]),
                config=json.loads(data.get("config", "{}")),
                tracks=tracks,
                novice_sha256=data.get("novice_sha256", ""),
                kind=data.get("kind", "train"),
                tool_version=data.get("tool_version", ""),
                schema_version=data["schema_version"],
                created_unix=float(data.get("created_unix", "0")),
                threads=data.get("threads", ""),
            )
        except KeyError as exc:
            raise LogError(f"{where}: metadata record '{METADATA_NAME}' lacks {exc}") from None
        except (ValueError, TypeError, RecursionError) as exc:  # RecursionError: deep JSON
            raise LogError(
                f"{where}: metadata record '{METADATA_NAME}' is invalid: {exc}"
            ) from None


def check_schema_version(version: str | None, where: str) -> tuple[int, int]:
    """(major, minor) of a schema version string; LogError unless the major is ours."""
    if not version:
        raise LogError(f"{where}: no schema version in the '{METADATA_NAME}' metadata record")
    try:
        major_s, minor_s = version.split(".")
        major, minor = int(major_s), int(minor_s)
    except ValueError:
        raise LogError(
            f"{where}: malformed schema version {version!r} (expected MAJOR.MINOR)"
        ) from None
    if major != SCHEMA_MAJOR:
        raise LogError(
            f"{where}: log schema version {version} is not supported: rgdagger {__version__} "
            f"reads major version {SCHEMA_MAJOR} (schema {SCHEMA_VERSION}); "
            f"use a matching rgdagger version"
        )
    return major, minor


@dataclass(frozen=True)
class NoviceCheckpoint:
    """The novice that drove, carried in the log: safetensors weights plus the JSON card."""

    weights: bytes
    """The ``X.safetensors`` bytes."""
    card: bytes
    """The ``X.json`` card bytes."""
    name: str = "novice"
    """Stem of the checkpoint files."""

    WEIGHTS_ATTACHMENT = "novice.safetensors"
    CARD_ATTACHMENT = "novice.json"

    @property
    def sha256(self) -> str:
        """sha256 of the weights (what the metadata records)."""
        return hashlib.sha256(self.weights).hexdigest()

    @classmethod
    def from_path(cls, path: str | Path) -> NoviceCheckpoint:
        """Read ``X.safetensors`` and its card ``X.json`` (path may name either or the stem)."""
        path = Path(path)
        stem = path.with_suffix("") if path.suffix in (".safetensors", ".json") else path
        weights_path = stem.with_name(stem.name + ".safetensors")
        card_path = stem.with_name(stem.name + ".json")
        for p in (weights_path, card_path):
            if not p.is_file():
                raise CheckpointError(f"{p}: checkpoint file not found")
        return cls(weights_path.read_bytes(), card_path.read_bytes(), stem.name)

    def save(self, path: str | Path) -> Path:
        """Write ``X.safetensors`` and ``X.json`` (``path`` is X or X.safetensors); returns
        the safetensors path, which ``rgdagger.train`` loads."""
        path = Path(path)
        stem = path.with_suffix("") if path.suffix == ".safetensors" else path
        stem.parent.mkdir(parents=True, exist_ok=True)
        weights_path = stem.with_name(stem.name + ".safetensors")
        weights_path.write_bytes(self.weights)
        stem.with_name(stem.name + ".json").write_bytes(self.card)
        return weights_path


@dataclass(frozen=True)
class Attachment:
    """A file attached to the log."""

    name: str
    media_type: str
    data: bytes
    log_time: int
    create_time: int


# --- /map/road -------------------------------------------------------------------------------

_ROAD_LINES = ("left", "right", "centre")
_ROAD_COLOURS = {
    "left": Color(r=1.0, g=1.0, b=1.0, a=1.0),
    "right": Color(r=1.0, g=1.0, b=1.0, a=1.0),
    "centre": Color(r=1.0, g=0.8, b=0.0, a=1.0),
}


@dataclass(frozen=True, eq=False)
class RoadRecord:
    """A track as logged on /map/road: its identity and its centreline and edges."""

    track_index: int
    track_id: str
    kind: str
    seed: int
    theme: str
    width: float
    spacing: float
    centre: np.ndarray
    """(N, 2) centreline, m."""
    left: np.ndarray
    """(N, 2) left edge."""
    right: np.ndarray
    """(N, 2) right edge."""

    @property
    def heading(self) -> np.ndarray:
        """(N,) road direction, from the edge normals (left - right = width * normal)."""
        n = self.left - self.right
        return np.arctan2(-n[:, 0], n[:, 1])

    def to_track(self) -> Track:
        """The Track (for geometry, maps and re-scoring without the generator)."""
        return Track(
            track_id=self.track_id, kind=self.kind, seed=self.seed,  # type: ignore[arg-type]  # logged str
            points=self.centre, heading=self.heading, width=self.width, theme=self.theme,
            spacing=self.spacing,
        )  # fmt: skip


def _timestamp(msg, log_time_ns: int) -> None:
    msg.seconds, msg.nanos = divmod(log_time_ns, 1_000_000_000)


def road_to_proto_bytes(track: Track, track_index: int, log_time_ns: int) -> bytes:
    """The SceneUpdate drawing the track (edges white, centreline yellow); it first deletes
    the previous track's entities so Foxglove shows the road being driven.

    The bytes are protobuf's own serialisation (fields in number order, so a message is the
    concatenation of its fields' bytes): the small fields through the library, the lines'
    points (thousands a track) in one numpy pass (``_points_field``), which a call per point
    made ~2 ms a track."""
    update = SceneUpdate()
    if track_index > 0:
        deletion = update.deletions.add()
        _timestamp(deletion.timestamp, log_time_ns)
        deletion.type = SceneEntityDeletion.ALL
    entity = SceneEntity()  # everything before its lines (field 11, the last it has)
    _timestamp(entity.timestamp, log_time_ns)
    entity.frame_id = "map"
    entity.id = f"road/{track_index}"
    meta = {
        "track_index": str(track_index),
        "track_id": track.track_id,
        "kind": track.kind,
        "seed": str(int(track.seed)),
        "theme": track.theme,
        "width": repr(float(track.width)),
        "spacing": repr(float(track.spacing)),
        "lines": ",".join(_ROAD_LINES),
    }
    entity.metadata.extend(KeyValuePair(key=k, value=v) for k, v in meta.items())
    parts = [entity.SerializeToString()]
    left, right = track.edges()
    for name, pts in zip(_ROAD_LINES, (left, right, track.points), strict=True):
        head = LinePrimitive(type=LinePrimitive.LINE_STRIP,
                             thickness=0.15 if name != "centre" else 0.08)  # fmt: skip
        head.pose.orientation.w = 1.0  # fields 1-3; then the points (5), the colour (6)
        line = b"".join((head.SerializeToString(), _points_field(pts),
                         LinePrimitive(color=_ROAD_COLOURS[name]).SerializeToString()))  # fmt: skip
        parts += [_ENTITY_LINES_TAG, _varint(len(line)), line]
    body = b"".join(parts)
    return update.SerializeToString() + _UPDATE_ENTITIES_TAG + _varint(len(body)) + body


def _tag(message: Any, field_name: str, wire_type: int) -> int:
    return message.DESCRIPTOR.fields_by_name[field_name].number << 3 | wire_type


_LEN, _I64 = 2, 1  # protobuf wire types: length-delimited, 64-bit
_ENTITY_LINES_TAG = bytes([_tag(SceneEntity, "lines", _LEN)])
_UPDATE_ENTITIES_TAG = bytes([_tag(SceneUpdate, "entities", _LEN)])
_POINTS_TAG = _tag(LinePrimitive, "points", _LEN)
_X_TAG, _Y_TAG = _tag(Point3, "x", _I64), _tag(Point3, "y", _I64)


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _points_field(pts: np.ndarray) -> bytes:
    """A LinePrimitive's repeated ``points`` field for (N, 2) x, y, as protobuf writes it: one
    Point3 per point, z left out (0), and so is a coordinate of +0.0 (proto3; -0.0 is kept)."""
    xy = np.ascontiguousarray(pts, dtype="<f8").reshape(-1, 2)
    n = len(xy)
    has = xy.view("<u8") != 0  # (n, 2): x, y present (any bit set)
    rec = np.empty((n, 20), np.uint8)  # tag, length, x tag, x, y tag, y
    rec[:, 0] = _POINTS_TAG
    rec[:, 1] = 9 * has.sum(axis=1)
    rec[:, 2] = _X_TAG
    rec[:, 11] = _Y_TAG
    raw = xy.view(np.uint8).reshape(n, 16)
    rec[:, 3:11] = raw[:, :8]
    rec[:, 12:20] = raw[:, 8:]
    keep = np.ones((n, 20), dtype=bool)
    keep[:, 2:11] = has[:, :1]
    keep[:, 11:20] = has[:, 1:]
    return rec[keep].tobytes()


def road_from_proto(update: SceneUpdate) -> RoadRecord:
    if len(update.entities) != 1:
        raise ValueError(f"expected one road entity, found {len(update.entities)}")
    entity = update.entities[0]
    meta = {kv.key: kv.value for kv in entity.metadata}
    names = meta["lines"].split(",")
    lines = {}
    for name, line in zip(names, entity.lines, strict=True):
        lines[name] = np.array([(p.x, p.y) for p in line.points], dtype=np.float64).reshape(-1, 2)
    return RoadRecord(
        track_index=int(meta["track_index"]),
        track_id=meta["track_id"],
        kind=meta["kind"],
        seed=int(meta["seed"]),
        theme=meta["theme"],
        width=float(meta["width"]),
        spacing=float(meta["spacing"]),
        centre=lines["centre"],
        left=lines["left"],
        right=lines["right"],
    )


def yaw_quaternion(yaw: float) -> tuple[float, float]:
    """(z, w) of the rotation by ``yaw`` about the vertical axis."""
    half = 0.5 * yaw
    return math.sin(half), math.cos(half)
