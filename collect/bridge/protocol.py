"""The bridge's wire format: framing, message types, error codes, versions, header reads.

The protocol is described in ``docs/BRIDGE_PROTOCOL.md``; the typed messages are in
:mod:`rgdagger.collect.bridge.messages`. Everything here is pure: bytes in, messages out.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from rgdagger.collect.encoded_frames import MAX_FRAME_PIXELS as MAX_FRAME_PIXELS  # re-export
from rgdagger.errors import RgDaggerError

PROTOCOL_VERSION = "1.1"
"""The protocol version this module speaks (1.1: a simulator's own roads, ROADS)."""
PROTOCOL_MAJOR = 1
OWN_ROADS_MINOR = 1
"""The first minor version with ROADS (HELLO ``roads``): a 1.1 simulator checks that the
toolkit's WELCOME says at least 1.1 before it sends its roads."""
MAX_ROADS = 1000
"""Most roads one ROADS message may list."""
DEFAULT_MAX_MESSAGE_BYTES = 16 * 2**20
"""Largest message (N) a receiver accepts by default: a 1080p raw frame fits."""
LENGTH_BYTES = 4
MIN_BODY_BYTES = 5
"""type (1) + header length (4)."""
IMAGE_FORMATS = ("jpeg", "png", "rgb")
CONTROLLERS = ("expert", "novice")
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
    ROADS = 8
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


class HeaderFields:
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

    def obj(self, key: str, optional: bool = False) -> HeaderFields | None:
        v = self.h.get(key)
        if v is None and optional:
            return None
        if not isinstance(v, dict):
            raise self.fail(key, f"must be a JSON object, got {v!r}")
        return HeaderFields(v, f"{self.where}.{key}")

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
