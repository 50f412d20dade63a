"""Camera frames that arrive already encoded (``World.encoded_frame()``, a bridge payload):
their size read from the bytes, and the cheap checks a JPEG passes before it is logged as is.

Nothing here decodes: the size comes from a PNG's IHDR or a JPEG's start-of-frame segment,
so a frame whose decoded size would not match or not fit is refused before any decoder
sees it (no decompression bombs), and a JPEG passed through to the log is checked without
being decoded at all.
"""

from __future__ import annotations

import struct

MAX_FRAME_PIXELS = 4096 * 4096
"""Largest camera frame (width * height) accepted, whatever its encoding."""
JPEG_HEADER_SLACK = 64 * 1024
"""Bytes a JPEG may have beyond its raw pixels (tables, EXIF, ICC): width * height * 3 plus
this is the most a frame's JPEG may hold (a real one is far smaller)."""
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
"""JPEG start-of-frame markers (the others in C0-CF are tables and reserved)."""
JPEG_SOI = b"\xff\xd8"
JPEG_EOI = b"\xff\xd9"


class EncodedFrameError(ValueError):
    """Already-encoded frame bytes that are not what they claim (the message says why)."""


def encoded_image_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from a PNG's IHDR or a JPEG's start-of-frame segment, without
    decoding; None when the bytes are neither or too short to tell."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return w, h
    if data[:2] != JPEG_SOI:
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


def jpeg_max_bytes(width: int, height: int) -> int:
    """The most bytes a width x height JPEG frame may have (:data:`JPEG_HEADER_SLACK`)."""
    return width * height * 3 + JPEG_HEADER_SLACK


def check_jpeg(
    data: bytes | memoryview, width: int | None = None, height: int | None = None
) -> tuple[int, int]:
    """(width, height) of a JPEG frame to be logged as it is, after the cheap checks: it
    starts with SOI and ends with EOI, its start-of-frame size is readable, at most
    :data:`MAX_FRAME_PIXELS`, equal to ``width`` x ``height`` when they are given, and the
    bytes are at most :func:`jpeg_max_bytes` of that size. EncodedFrameError says which
    check failed. The entropy-coded data is not looked at (that would be a decode)."""
    n = len(data)
    if n < 4 or bytes(data[:2]) != JPEG_SOI:
        raise EncodedFrameError(
            f"a JPEG frame must start with SOI (ff d8); got {bytes(data[:4])!r}"
        )
    if bytes(data[-2:]) != JPEG_EOI:
        last = bytes(data[-2:]).hex(" ")
        raise EncodedFrameError(
            f"a JPEG frame must end with EOI (ff d9); its last bytes are {last} (truncated?)"
        )
    size = encoded_image_size(data)
    if size is None:
        raise EncodedFrameError("the JPEG frame has no readable start-of-frame segment")
    w, h = size
    if w < 1 or h < 1 or w * h > MAX_FRAME_PIXELS:
        raise EncodedFrameError(f"the JPEG frame is {w}x{h}: not in 1..{MAX_FRAME_PIXELS} pixels")
    if width is not None and height is not None and (w, h) != (width, height):
        raise EncodedFrameError(f"the JPEG frame is {w}x{h}, declared {width}x{height}")
    if n > jpeg_max_bytes(w, h):
        raise EncodedFrameError(
            f"the {w}x{h} JPEG frame has {n} bytes, more than the {jpeg_max_bytes(w, h)} "
            f"a frame of that size may have"
        )
    return w, h
