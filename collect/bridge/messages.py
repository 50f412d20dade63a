"""The bridge's messages as typed values, each with its header codec (no sockets).

Every message class has ``to_message()`` and ``from_message(msg)``; ``from_message`` checks
the type and every field (ProtocolError ``bad_message`` naming message and field). Roads
travel as header fields too (:func:`road_header`, :func:`track_from_header`). The fields are
described in ``docs/BRIDGE_PROTOCOL.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rgdagger.collect.bridge.protocol import (
    CONTROLLERS,
    DEFAULT_MAX_MESSAGE_BYTES,
    IMAGE_FORMATS,
    MAX_FRAME_PIXELS,
    MAX_ROADS,
    MIN_BODY_BYTES,
    PROTOCOL_VERSION,
    HeaderFields,
    Message,
    MsgType,
    ProtocolError,
    RemoteError,
    check_version,
)
from rgdagger.collect.encoded_frames import EncodedFrameError, check_jpeg
from rgdagger.collect.vehicle import VehicleState
from rgdagger.datasets.track import Track

RESAMPLE_SPACING_M = 0.5
"""Spacing a road without one (or unevenly sampled) is resampled to."""


def _state_header(st: VehicleState) -> dict[str, float]:
    return {"x": st.x, "y": st.y, "yaw": st.yaw, "speed": st.speed}


def _state_from(f: HeaderFields) -> VehicleState:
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


def track_from_header(f: HeaderFields, track_id: str) -> Track:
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
    assert spacing is not None  # given (uniform) or set by the resampling above
    kind = f.string("kind", default="train", choices=("base", "train", "test"))
    try:
        return Track(
            track_id=track_id,
            kind=kind,  # type: ignore[arg-type]  # checked against the choices above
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
    own_roads: bool = False
    """The simulator drives roads of its own and lists them in a ROADS message right after
    WELCOME (protocol 1.1; header ``roads``, left out when false)."""

    def to_message(self) -> Message:
        h: dict[str, Any] = {
            "protocol": self.protocol,
            "simulator": self.simulator,
            "expert": self.sends_expert,
        }
        if self.own_roads:
            h["roads"] = True
        return Message(MsgType.HELLO, h)

    @classmethod
    def from_message(cls, msg: Message) -> Hello:
        """Checks the type and the version (ProtocolError ``unsupported_version``)."""
        _expect(msg, MsgType.HELLO)
        f = HeaderFields(msg.header, "HELLO")
        if "protocol" not in msg.header:
            raise f.fail("protocol", "is missing")
        check_version(msg.header["protocol"])
        return cls(
            msg.header["protocol"],
            f.string("simulator", ""),
            f.boolean("expert", False),
            f.boolean("roads", False),
        )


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
        f = HeaderFields(msg.header, "WELCOME")
        if "protocol" not in msg.header:
            raise f.fail("protocol", "is missing")
        check_version(msg.header["protocol"])
        return cls(
            msg.header["protocol"],
            f.string("server", ""),
            f.integer("max_message_bytes", lo=MIN_BODY_BYTES, default=DEFAULT_MAX_MESSAGE_BYTES),
            f.number("timeout_s", default=0.0, lo=0.0),
        )


MAX_TRACK_ID = 128
"""Longest track id a ROADS road may have (it names the road in the log and its files)."""


@dataclass(frozen=True)
class Roads:
    """The simulator's own roads (sent after WELCOME when HELLO said ``roads``): the drive's
    plan, in order; each with its drive time (None: the config's time for the drive)."""

    tracks: tuple[tuple[Track, float | None], ...]

    def to_message(self) -> Message:
        roads = []
        for track, seconds in self.tracks:
            road = road_header(track)
            if seconds is not None:
                road["seconds"] = float(seconds)
            roads.append(road)
        return Message(MsgType.ROADS, {"tracks": roads})

    @classmethod
    def from_message(cls, msg: Message) -> Roads:
        _expect(msg, MsgType.ROADS)
        f = HeaderFields(msg.header, "ROADS")
        roads = msg.header.get("tracks")
        if not isinstance(roads, list) or not roads:
            raise f.fail("tracks", "must be a non-empty JSON array of roads")
        if len(roads) > MAX_ROADS:
            raise f.fail("tracks", f"lists {len(roads)} roads, more than {MAX_ROADS}")
        out = []
        for i, road in enumerate(roads):
            if not isinstance(road, dict):
                raise f.fail("tracks", f"[{i}] must be a JSON object, got {road!r}")
            rf = HeaderFields(road, f"ROADS.tracks[{i}]")
            track_id = rf.string("track_id")
            if not track_id or len(track_id) > MAX_TRACK_ID or not track_id.isprintable():
                raise rf.fail("track_id", f"must be 1..{MAX_TRACK_ID} printable characters")
            seconds = rf.opt_number("seconds", lo=1e-6)
            out.append((track_from_header(rf, track_id), seconds))
        return cls(tuple(out))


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
        f = HeaderFields(msg.header, "TRACK_REQUEST")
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
        f = HeaderFields(msg.header, "TRACK")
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
        f = HeaderFields(msg.header, "OBSERVATION")
        signals = _signals_of(f.obj("signals", optional=True))
        rf = f.obj("road", optional=True)
        road = None
        if rf is not None:
            road = RoadPose(rf.number("s"), rf.integer("index"), rf.number("road_heading"))
        ff = f.obj("fall_state", optional=True)
        image = _image_info(f.obj("image", optional=True))
        done = f.boolean("done")
        _check_payload(f, image, done, msg.payload)
        return cls(
            track_index=f.integer("track_index"),
            step=f.integer("step"),
            time=f.number("time", lo=0.0),
            state=_state_from(f.obj("state")),  # type: ignore[arg-type]  # obj() is never None here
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


def _signals_of(sf: HeaderFields | None) -> dict[str, float]:
    """The signals an observation sends (each optional, each range-checked)."""
    signals: dict[str, float] = {}
    if sf is not None:
        for key in SIGNAL_KEYS:
            if sf.has(key):
                lo, hi = _SIGNAL_RANGE.get(key, (-math.inf, math.inf))
                signals[key] = sf.number(key, lo=lo, hi=hi)
    return signals


def _image_info(inf: HeaderFields | None) -> ImageInfo | None:
    """An observation's ``image`` header (None when left out); refuses oversized frames."""
    if inf is None:
        return None
    image = ImageInfo(
        inf.string("format", choices=IMAGE_FORMATS),
        inf.integer("width", lo=1),
        inf.integer("height", lo=1),
    )
    if image.width * image.height > MAX_FRAME_PIXELS:
        raise inf.fail("width", f"x height exceeds {MAX_FRAME_PIXELS} pixels")
    return image


def _check_payload(f: HeaderFields, image: ImageInfo | None, done: bool, payload: bytes) -> None:
    """Only a done observation may leave the image out, a payload needs an image, a raw rgb
    payload must be exactly width x height x 3 bytes, and a jpeg one pass the cheap checks
    of ``check_jpeg`` (SOI/EOI markers, the declared size, a size limit; no decode)."""
    if image is None and not done:
        raise f.fail("image", "is missing (only a done observation may leave it out)")
    if image is None and payload:
        raise f.fail("image", "is missing but the message carries a payload")
    if image is not None and image.format == "jpeg":  # it may go to the log as it is
        try:
            check_jpeg(payload, image.width, image.height)
        except EncodedFrameError as exc:
            raise f.fail("image", f"says jpeg, but {exc}") from None
    if image is not None and image.format == "rgb":
        want = image.width * image.height * 3
        if len(payload) != want:
            raise f.fail(
                "image",
                f"says rgb {image.width}x{image.height} ({want} bytes), "
                f"the payload has {len(payload)}",
            )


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
        f = HeaderFields(msg.header, "COMMAND")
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
        f = HeaderFields(msg.header, "BYE")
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
