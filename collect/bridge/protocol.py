"""The TCP bridge protocol, version 1.0: framing, message types and their codecs (no sockets).

An outside simulator (VBS3 in the thesis, section 3.1, or any other) connects to the toolkit
over TCP and drives the same collection loop as the built-in simulator. The simulator is the
client, the toolkit the server. Everything here is pure: bytes in, typed messages out.

Framing (all integers unsigned big-endian)::

    offset  size     field
    0       4        N, the length of everything that follows (1 + 4 + H + P)
    4       1        message type (table below)
    5       4        H, the length of the header
    9       H        header: one UTF-8 JSON object (no NaN/Infinity)
    9 + H   P        payload: raw bytes (the camera frame of an OBSERVATION; else empty)

``N`` must be at least 5 and at most the receiver's ``max_message_bytes`` (default 16 MiB);
a larger ``N`` is refused before its body is read.

Message types and flow::

    simulator (client)                         toolkit (server)
    HELLO {protocol, simulator, expert}   ->
                                          <-   WELCOME {protocol, server, max_message_bytes}
    per track:                            <-   TRACK_REQUEST {track_index, dt, seconds, road}
    TRACK {track_index, track_id, road?}  ->
    OBSERVATION step 0 (after reset)      ->
                                          <-   COMMAND {step, steer, controller}
    OBSERVATION step 1                    ->
    ...                                        (until the observation says done, or the
                                               requested seconds are driven)
    after the last track:                 <-   BYE {reason}
    either side, on a fault:                   ERROR {code, message}, then it closes

=============  ====  =========  ============================================================
type           code  direction  header fields (``?``: optional)
=============  ====  =========  ============================================================
HELLO          1     sim -> tk  protocol "MAJOR.MINOR"; simulator? name; expert? bool: the
                                simulator sends its own expert's action every observation
WELCOME        2     tk -> sim  protocol; server; max_message_bytes; timeout_s
TRACK_REQUEST  3     tk -> sim  track_index; dt (control period, s); seconds (drive time);
                                track_id, kind, seed, theme, width, spacing, centre
                                [[x, y], ...] (m), heading [rad, ...]: the road to drive
TRACK          4     sim -> tk  track_index; track_id (must be the requested one); road?:
                                kind, seed, theme, width, spacing?, and centre [+ heading]
                                or left + right edges (the road actually driven; without
                                it the requested road is logged)
OBSERVATION    5     sim -> tk  track_index; step (0 after reset, +1 per command); time
                                (s since the track's start); state {x, y, yaw, speed};
                                signals? {boundary_distance, lateral_offset, heading_error,
                                signal_lane, signal_orient} (each optional: a missing one
                                is computed by the toolkit from the road); road? {s, index,
                                road_heading} (the car's foot point on the centreline);
                                fall bool (this step left the road, the car was put back);
                                done bool; done_reason?; steer? (applied last step);
                                fall_state? {x, y, yaw, speed}; expert_steer? (required
                                when HELLO said expert); image? {format: jpeg|png|rgb,
                                width, height} with the frame as payload (rgb: raw H*W*3
                                RGB bytes); the image may be left out when done
COMMAND        6     tk -> sim  track_index; step (the observation it answers); steer in
                                [-1, 1]; controller "expert"|"novice"|null
BYE            7     either     reason; summary? {steps, falls, t_full, t_limited, ...}
ERROR          127   either     code (table in ``ERROR_CODES``); message
=============  ====  =========  ============================================================

Angles are radians, distances metres, speeds m/s, positions in the road's map frame
(lateral > 0 is left of the driving direction, heading_error = yaw - road heading wrapped to
(-pi, pi], boundary_distance = width/2 - |lateral|, negative off the road).

Versioning: ``protocol`` is "MAJOR.MINOR". A receiver accepts any minor version of its own
major and ignores header fields it does not know; a minor version only adds optional fields
or message types a peer may ignore. A different major version is answered with ERROR
``unsupported_version`` and the connection is closed.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from rgdagger.collect.track import Track
from rgdagger.collect.vehicle import VehicleState
from rgdagger.errors import RgDaggerError

PROTOCOL_VERSION = "1.0"
"""The protocol version this module speaks."""
PROTOCOL_MAJOR = 1
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
"""Largest message (N) a receiver accepts by default: a 1080p raw frame fits."""
LENGTH_BYTES = 4
MIN_BODY_BYTES = 5
"""type (1) + header length (4)."""
IMAGE_FORMATS = ("jpeg", "png", "rgb")
MAX_FRAME_PIXELS = 4096 * 4096
"""Largest camera frame (width * height) accepted, whatever its encoding."""
CONTROLLERS = ("expert", "novice")
RESAMPLE_SPACING_M = 0.5
"""Spacing a road without one (or unevenly sampled) is resampled to."""

_U32 = struct.Struct(">I")
_TYPE_HLEN = struct.Struct(">BI")


class MsgType(IntEnum):
    """The one-byte message type."""

    HELLO = 1
    WELCOME = 2
    TRACK_REQUEST = 3
    TRACK = 4
    OBSERVATION = 5
    COMMAND = 6
    BYE = 7
    ERROR = 127


ERROR_CODES: dict[str, str] = {
    "bad_length": "a length field is impossible (N < 5, header longer than the message, "
    "or the stream ended inside a message)",
    "too_large": "N exceeds the receiver's max_message_bytes",
    "bad_type": "unknown message type byte",
    "bad_json": "the header is not a UTF-8 JSON object (or holds NaN/Infinity)",
    "bad_message": "a header field is missing, of the wrong type or out of range",
    "unsupported_version": "the peer speaks another major protocol version",
    "unexpected_message": "a valid message that does not belong at this point of the flow",
    "track_mismatch": "the simulator reported another track than the one requested",
    "timeout": "a message did not arrive in time",
    "internal": "the sender failed for a reason of its own",
}
"""ERROR codes and what they mean."""


class BridgeError(RgDaggerError):
    """A bridge session failed; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


class ProtocolError(BridgeError):
    """The peer broke the protocol (malformed, oversized, unexpected): reply ERROR, close."""


class BridgeTimeout(BridgeError):
    """A message did not arrive within the timeout."""

    def __init__(self, message: str) -> None:
        super().__init__("timeout", message)


class PeerClosed(BridgeError):
    """The peer closed the connection (or it broke) between messages."""

    def __init__(self, message: str) -> None:
        super().__init__("closed", message)


class RemoteError(BridgeError):
    """The peer sent an ERROR message."""


# ============================================================================== framing


@dataclass(frozen=True, slots=True)
class Message:
    """One framed message: its type, JSON header and binary payload."""

    type: MsgType
    header: dict[str, Any]
    payload: bytes = b""


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def encode_message(msg_type: MsgType, header: dict[str, Any], payload: bytes = b"") -> bytes:
    """The bytes of one message (length prefix included)."""
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    n = MIN_BODY_BYTES + len(head) + len(payload)
    if n > 0xFFFFFFFF:
        raise ValueError(f"message of {n} bytes does not fit the 4-byte length field")
    return b"".join((_U32.pack(n), _TYPE_HLEN.pack(int(msg_type), len(head)), head, payload))


def read_length(prefix: bytes | memoryview, max_message_bytes: int) -> int:
    """N from the 4-byte prefix; ProtocolError when impossible or over the limit."""
    if len(prefix) != LENGTH_BYTES:
        raise ProtocolError("bad_length", f"length prefix is {len(prefix)} bytes, not 4")
    (n,) = _U32.unpack(prefix)
    if n < MIN_BODY_BYTES:
        raise ProtocolError("bad_length", f"message length {n} is below the minimum of 5")
    if n > max_message_bytes:
        raise ProtocolError(
            "too_large", f"message of {n} bytes exceeds the limit of {max_message_bytes} bytes"
        )
    return n


def decode_body(body: bytes | memoryview) -> Message:
    """The message in ``body`` (the N bytes after the length prefix)."""
    if len(body) < MIN_BODY_BYTES:
        raise ProtocolError("bad_length", f"message body of {len(body)} bytes is below 5")
    code, hlen = _TYPE_HLEN.unpack_from(body)
    try:
        msg_type = MsgType(code)
    except ValueError:
        raise ProtocolError("bad_type", f"unknown message type {code}") from None
    if MIN_BODY_BYTES + hlen > len(body):
        raise ProtocolError(
            "bad_length", f"header length {hlen} exceeds the message body ({len(body)} bytes)"
        )
    raw = bytes(body[MIN_BODY_BYTES : MIN_BODY_BYTES + hlen])
    try:
        header = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except (UnicodeDecodeError, ValueError) as exc:
        raise ProtocolError(
            "bad_json", f"{msg_type.name} header is not valid JSON: {exc}"
        ) from None
    if not isinstance(header, dict):
        raise ProtocolError(
            "bad_json", f"{msg_type.name} header must be a JSON object, got {type(header).__name__}"
        )
    return Message(msg_type, header, bytes(body[MIN_BODY_BYTES + hlen :]))


def decode_message(data: bytes, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> Message:
    """One whole message (prefix included, nothing after it)."""
    n = read_length(data[:LENGTH_BYTES], max_message_bytes)
    if len(data) != LENGTH_BYTES + n:
        raise ProtocolError(
            "bad_length", f"length prefix says {n} bytes, {len(data) - LENGTH_BYTES} follow"
        )
    return decode_body(memoryview(data)[LENGTH_BYTES:])


def parse_version(version: object) -> tuple[int, int]:
    """(major, minor) of a "MAJOR.MINOR" string; ProtocolError when malformed."""
    if isinstance(version, str):
        major, dot, minor = version.partition(".")
        if dot and major.isdigit() and minor.isdigit():
            return int(major), int(minor)
    raise ProtocolError("bad_message", f"protocol version must be 'MAJOR.MINOR', got {version!r}")


def check_version(version: object) -> tuple[int, int]:
    """(major, minor), or ProtocolError ``unsupported_version`` for another major."""
    major, minor = parse_version(version)
    if major != PROTOCOL_MAJOR:
        raise ProtocolError(
            "unsupported_version",
            f"protocol version {version} is not supported: this toolkit speaks "
            f"{PROTOCOL_VERSION} (major {PROTOCOL_MAJOR})",
        )
    return major, minor


# ====================================================================== field readers


class _Fields:
    """Typed, checked reads of one header (ProtocolError naming message and field)."""

    __slots__ = ("h", "where")

    def __init__(self, header: dict[str, Any], where: str) -> None:
        self.h = header
        self.where = where

    def fail(self, key: str, what: str) -> ProtocolError:
        return ProtocolError("bad_message", f"{self.where}: field {key!r} {what}")

    def has(self, key: str) -> bool:
        return self.h.get(key) is not None

    def number(self, key: str, default: float | None = None, lo=-math.inf, hi=math.inf):
        v = self.h.get(key)
        if v is None:
            if default is None:
                raise self.fail(key, "is missing")
            return default
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(key, f"must be a number, got {v!r}")
        v = float(v)
        if not (math.isfinite(v) and lo <= v <= hi):
            raise self.fail(key, f"must be in [{lo}, {hi}], got {v!r}")
        return v

    def opt_number(self, key: str, lo=-math.inf, hi=math.inf) -> float | None:
        return self.number(key, lo=lo, hi=hi) if self.has(key) else None

    def integer(self, key: str, lo: int = 0, default: int | None = None) -> int:
        v = self.h.get(key)
        if v is None and default is not None:
            return default
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"must be an integer, got {v!r}")
        if v < lo:
            raise self.fail(key, f"must be >= {lo}, got {v}")
        return v

    def boolean(self, key: str, default: bool | None = None) -> bool:
        v = self.h.get(key)
        if v is None and default is not None:
            return default
        if not isinstance(v, bool):
            raise self.fail(key, f"must be true or false, got {v!r}")
        return v

    def string(self, key: str, default: str | None = None, choices=None) -> str:
        v = self.h.get(key)
        if v is None and default is not None:
            return default
        if not isinstance(v, str):
            raise self.fail(key, f"must be a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"must be one of {list(choices)}, got {v!r}")
        return v

    def obj(self, key: str, optional: bool = False) -> _Fields | None:
        v = self.h.get(key)
        if v is None and optional:
            return None
        if not isinstance(v, dict):
            raise self.fail(key, f"must be a JSON object, got {v!r}")
        return _Fields(v, f"{self.where}.{key}")

    def array(self, key: str, ncols: int | None) -> np.ndarray:
        """A list of numbers (ncols None) or of [x, y] pairs (ncols 2), float64, finite."""
        v = self.h.get(key)
        if not isinstance(v, list):
            raise self.fail(key, "must be a JSON array")
        try:
            arr = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(key, "must hold only numbers (pairs [x, y] for points)") from None
        shape_ok = arr.ndim == 1 if ncols is None else arr.ndim == 2 and arr.shape[1] == ncols
        if not shape_ok or len(arr) < 2:
            want = "a list of >= 2 numbers" if ncols is None else "a list of >= 2 [x, y] pairs"
            raise self.fail(key, f"must be {want}, got shape {arr.shape}")
        if not np.isfinite(arr).all():
            raise self.fail(key, "holds non-finite values")
        return arr


def _state_header(st: VehicleState) -> dict[str, float]:
    return {"x": st.x, "y": st.y, "yaw": st.yaw, "speed": st.speed}


def _state_from(f: _Fields) -> VehicleState:
    return VehicleState(f.number("x"), f.number("y"), f.number("yaw"), f.number("speed"))


def _expect(msg: Message, msg_type: MsgType) -> None:
    if msg.type != msg_type:
        raise ProtocolError("unexpected_message", f"expected {msg_type.name}, got {msg.type.name}")


# ============================================================================== roads


def road_header(track: Track) -> dict[str, Any]:
    """A track as header fields (identity plus centreline and headings, exact floats)."""
    return {
        "track_id": track.track_id,
        "kind": track.kind,
        "seed": int(track.seed),
        "theme": track.theme,
        "width": float(track.width),
        "spacing": float(track.spacing),
        "centre": track.points.tolist(),
        "heading": track.heading.tolist(),
    }


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """``points`` resampled at uniform arclength ``spacing`` (the last point kept when the
    length is not a multiple); duplicate consecutive points are dropped first."""
    step = np.hypot(*np.diff(points, axis=0).T)
    keep = np.concatenate([[True], step > 1e-9])
    pts = points[keep]
    s = np.concatenate([[0.0], np.cumsum(step[step > 1e-9])])
    if len(pts) < 2 or s[-1] <= 0.0:
        raise ValueError("the road has no length")
    grid = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.stack([np.interp(grid, s, pts[:, 0]), np.interp(grid, s, pts[:, 1])], axis=1)


def headings_of(points: np.ndarray) -> np.ndarray:
    """Road direction at each point from the polyline (central differences)."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def track_from_header(f: _Fields, track_id: str) -> Track:
    """The Track a road header describes (centre [+ heading], or left + right edges)."""
    if f.has("centre"):
        centre = f.array("centre", 2)
        width = f.number("width", lo=0.1)
    elif f.has("left") and f.has("right"):
        left, right = f.array("left", 2), f.array("right", 2)
        if left.shape != right.shape:
            raise f.fail("right", f"must match left's shape {left.shape}, got {right.shape}")
        centre = (left + right) / 2.0
        width = f.number("width", default=float(np.median(np.hypot(*(left - right).T))))
        if width < 0.1:
            raise f.fail("width", f"must be >= 0.1 m, got {width}")
    else:
        raise f.fail("centre", "is missing (send centre, or left and right)")
    spacing = f.opt_number("spacing", lo=1e-3)
    heading = f.array("heading", None) if f.has("heading") and f.has("centre") else None
    chords = np.hypot(*np.diff(centre, axis=0).T)
    uniform = spacing is not None and np.allclose(chords, spacing, rtol=1e-3, atol=1e-6)
    if not uniform:
        try:
            centre = resample_polyline(centre, spacing or RESAMPLE_SPACING_M)
        except ValueError as exc:
            raise f.fail("centre", str(exc)) from None
        spacing, heading = spacing or RESAMPLE_SPACING_M, None
    if heading is None:
        heading = headings_of(centre)
    elif heading.shape != (len(centre),):
        raise f.fail("heading", f"must have one value per centre point ({len(centre)})")
    kind = f.string("kind", default="train", choices=("base", "train", "test"))
    try:
        return Track(
            track_id=track_id,
            kind=kind,  # type: ignore[arg-type]
            seed=f.integer("seed", default=0),
            points=centre,
            heading=heading,
            width=width,
            theme=f.string("theme", default="fields"),
            spacing=float(spacing),
        )
    except ValueError as exc:
        raise ProtocolError("bad_message", f"{f.where}: {exc}") from None


# ============================================================================ messages


@dataclass(frozen=True)
class Hello:
    """The simulator introduces itself."""

    protocol: str = PROTOCOL_VERSION
    simulator: str = ""
    sends_expert: bool = False
    """The simulator sends its own expert's action (joystick, AI) in every observation."""

    def to_message(self) -> Message:
        h = {"protocol": self.protocol, "simulator": self.simulator, "expert": self.sends_expert}
        return Message(MsgType.HELLO, h)

    @classmethod
    def from_message(cls, msg: Message) -> Hello:
        """Checks the type and the version (ProtocolError ``unsupported_version``)."""
        _expect(msg, MsgType.HELLO)
        f = _Fields(msg.header, "HELLO")
        if "protocol" not in msg.header:
            raise f.fail("protocol", "is missing")
        check_version(msg.header["protocol"])
        return cls(msg.header["protocol"], f.string("simulator", ""), f.boolean("expert", False))


@dataclass(frozen=True)
class Welcome:
    """The toolkit accepts the simulator."""

    protocol: str = PROTOCOL_VERSION
    server: str = ""
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES
    timeout_s: float = 0.0

    def to_message(self) -> Message:
        h = {
            "protocol": self.protocol,
            "server": self.server,
            "max_message_bytes": self.max_message_bytes,
            "timeout_s": self.timeout_s,
        }
        return Message(MsgType.WELCOME, h)

    @classmethod
    def from_message(cls, msg: Message) -> Welcome:
        _expect(msg, MsgType.WELCOME)
        f = _Fields(msg.header, "WELCOME")
        if "protocol" not in msg.header:
            raise f.fail("protocol", "is missing")
        check_version(msg.header["protocol"])
        return cls(
            msg.header["protocol"],
            f.string("server", ""),
            f.integer("max_message_bytes", lo=MIN_BODY_BYTES, default=DEFAULT_MAX_MESSAGE_BYTES),
            f.number("timeout_s", default=0.0, lo=0.0),
        )


@dataclass(frozen=True)
class TrackRequest:
    """The toolkit asks the simulator to drive ``track`` for ``seconds`` at period ``dt``."""

    track_index: int
    track: Track
    seconds: float
    dt: float

    def to_message(self) -> Message:
        h = {"track_index": self.track_index, "dt": self.dt, "seconds": self.seconds}
        h |= road_header(self.track)
        return Message(MsgType.TRACK_REQUEST, h)

    @classmethod
    def from_message(cls, msg: Message) -> TrackRequest:
        _expect(msg, MsgType.TRACK_REQUEST)
        f = _Fields(msg.header, "TRACK_REQUEST")
        return cls(
            f.integer("track_index"),
            track_from_header(f, f.string("track_id")),
            f.number("seconds", lo=1e-6),
            f.number("dt", lo=1e-6),
        )


@dataclass(frozen=True)
class TrackStart:
    """The simulator starts a track; ``track`` is the road it drives (None: as requested)."""

    track_index: int
    track_id: str
    track: Track | None = None

    def to_message(self) -> Message:
        h: dict[str, Any] = {"track_index": self.track_index, "track_id": self.track_id}
        if self.track is not None:
            road = road_header(self.track)
            del road["track_id"]
            h["road"] = road
        return Message(MsgType.TRACK, h)

    @classmethod
    def from_message(cls, msg: Message) -> TrackStart:
        _expect(msg, MsgType.TRACK)
        f = _Fields(msg.header, "TRACK")
        track_id = f.string("track_id")
        road = f.obj("road", optional=True)
        track = None if road is None else track_from_header(road, track_id)
        return cls(f.integer("track_index"), track_id, track)


SIGNAL_KEYS = (
    "boundary_distance",
    "lateral_offset",
    "heading_error",
    "signal_lane",
    "signal_orient",
)
"""Keys of an observation's ``signals`` object (each optional)."""
_SIGNAL_RANGE = {
    "signal_lane": (0.0, 1.0),
    "signal_orient": (0.0, 1.0),
    "heading_error": (-math.pi - 1e-9, math.pi + 1e-9),
}


@dataclass(frozen=True, slots=True)
class RoadPose:
    """The car's foot point on the centreline: arclength, nearest point, road direction."""

    s: float
    index: int
    road_heading: float


@dataclass(frozen=True, slots=True)
class ImageInfo:
    """How an observation's payload encodes the camera frame."""

    format: str
    width: int
    height: int


@dataclass(frozen=True)
class ObservationMsg:
    """The simulator's state at one step (after reset: step 0), with its camera frame."""

    track_index: int
    step: int
    time: float
    state: VehicleState
    fall: bool = False
    done: bool = False
    signals: dict[str, float] = field(default_factory=dict)
    """Any of :data:`SIGNAL_KEYS`; the toolkit computes the missing ones from the road."""
    road: RoadPose | None = None
    expert_steer: float | None = None
    steer: float | None = None
    fall_state: VehicleState | None = None
    done_reason: str | None = None
    image: ImageInfo | None = None
    payload: bytes = b""

    def to_message(self) -> Message:
        h: dict[str, Any] = {
            "track_index": self.track_index,
            "step": self.step,
            "time": self.time,
            "state": _state_header(self.state),
            "fall": self.fall,
            "done": self.done,
        }
        if self.signals:
            h["signals"] = dict(self.signals)
        if self.road is not None:
            r = self.road
            h["road"] = {"s": r.s, "index": r.index, "road_heading": r.road_heading}
        for key in ("expert_steer", "steer", "done_reason"):
            value = getattr(self, key)
            if value is not None:
                h[key] = value
        if self.fall_state is not None:
            h["fall_state"] = _state_header(self.fall_state)
        if self.image is not None:
            i = self.image
            h["image"] = {"format": i.format, "width": i.width, "height": i.height}
        return Message(MsgType.OBSERVATION, h, self.payload)

    @classmethod
    def from_message(cls, msg: Message) -> ObservationMsg:
        _expect(msg, MsgType.OBSERVATION)
        f = _Fields(msg.header, "OBSERVATION")
        signals = {}
        sf = f.obj("signals", optional=True)
        if sf is not None:
            for key in SIGNAL_KEYS:
                if sf.has(key):
                    lo, hi = _SIGNAL_RANGE.get(key, (-math.inf, math.inf))
                    signals[key] = sf.number(key, lo=lo, hi=hi)
        rf = f.obj("road", optional=True)
        road = None
        if rf is not None:
            road = RoadPose(rf.number("s"), rf.integer("index"), rf.number("road_heading"))
        ff = f.obj("fall_state", optional=True)
        image = None
        inf = f.obj("image", optional=True)
        if inf is not None:
            image = ImageInfo(
                inf.string("format", choices=IMAGE_FORMATS),
                inf.integer("width", lo=1),
                inf.integer("height", lo=1),
            )
            if image.width * image.height > MAX_FRAME_PIXELS:
                raise inf.fail("width", f"x height exceeds {MAX_FRAME_PIXELS} pixels")
        done = f.boolean("done")
        if image is None and not done:
            raise f.fail("image", "is missing (only a done observation may leave it out)")
        if image is None and msg.payload:
            raise f.fail("image", "is missing but the message carries a payload")
        if image is not None and image.format == "rgb":
            want = image.width * image.height * 3
            if len(msg.payload) != want:
                raise f.fail(
                    "image",
                    f"says rgb {image.width}x{image.height} ({want} bytes), "
                    f"the payload has {len(msg.payload)}",
                )
        return cls(
            track_index=f.integer("track_index"),
            step=f.integer("step"),
            time=f.number("time", lo=0.0),
            state=_state_from(f.obj("state")),  # type: ignore[arg-type]
            fall=f.boolean("fall", False),
            done=done,
            signals=signals,
            road=road,
            expert_steer=f.opt_number("expert_steer", -1.0, 1.0),
            steer=f.opt_number("steer", -1.0, 1.0),
            fall_state=None if ff is None else _state_from(ff),
            done_reason=f.string("done_reason") if f.has("done_reason") else None,
            image=image,
            payload=msg.payload,
        )


_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""JPEG start-of-frame markers (the others in C0-CF are tables and reserved)."""


def encoded_image_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame segment, without
    decoding (to refuse a frame whose decoded size would not match or not fit); None when
    the bytes are neither or too short to tell."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return w, h
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers
            i += 2
            continue
        (seg,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF:
            if i + 9 > len(data):
                return None
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return w, h
        i += 2 + seg
    return None


@dataclass(frozen=True)
class Command:
    """The toolkit's steering for the step after observation ``step``, and who chose it."""

    track_index: int
    step: int
    steer: float
    controller: str | None = None

    def to_message(self) -> Message:
        h = {
            "track_index": self.track_index,
            "step": self.step,
            "steer": self.steer,
            "controller": self.controller,
        }
        return Message(MsgType.COMMAND, h)

    @classmethod
    def from_message(cls, msg: Message) -> Command:
        _expect(msg, MsgType.COMMAND)
        f = _Fields(msg.header, "COMMAND")
        controller = f.string("controller", choices=CONTROLLERS) if f.has("controller") else None
        return cls(
            f.integer("track_index"),
            f.integer("step"),
            f.number("steer", None, -1.0, 1.0),
            controller,
        )


@dataclass(frozen=True)
class Bye:
    """The session is over (normal end)."""

    reason: str = "complete"
    summary: dict[str, Any] = field(default_factory=dict)

    def to_message(self) -> Message:
        return Message(MsgType.BYE, {"reason": self.reason, "summary": self.summary})

    @classmethod
    def from_message(cls, msg: Message) -> Bye:
        _expect(msg, MsgType.BYE)
        f = _Fields(msg.header, "BYE")
        summary = msg.header.get("summary") or {}
        if not isinstance(summary, dict):
            raise f.fail("summary", "must be a JSON object")
        return cls(f.string("reason", "complete"), summary)


@dataclass(frozen=True)
class ErrorMsg:
    """A fault; the sender closes the connection after it."""

    code: str
    message: str

    def to_message(self) -> Message:
        return Message(MsgType.ERROR, {"code": self.code, "message": self.message})

    @classmethod
    def from_message(cls, msg: Message) -> ErrorMsg:
        _expect(msg, MsgType.ERROR)
        code, text = msg.header.get("code"), msg.header.get("message")
        return cls(str(code or "internal"), str(text or ""))

    def exception(self) -> RemoteError:
        """This error as a :class:`RemoteError` to raise."""
        return RemoteError(self.code, f"peer reported {self.code}: {self.message}")
