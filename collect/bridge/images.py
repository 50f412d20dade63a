"""The camera frame an OBSERVATION carries: its size read from the encoded bytes and the
checked decode (the size is checked before decoding: no decompression bombs)."""

from __future__ import annotations

import struct

import numpy as np

from rgdagger.collect.bridge.messages import ImageInfo
from rgdagger.collect.bridge.protocol import ProtocolError
from rgdagger.datasets.imagecodec import decode_frame, sniff_format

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


def decode_image(info: ImageInfo | None, payload: bytes, out: np.ndarray | None = None):
    """The RGB uint8 (H, W, 3) frame of an observation (into ``out`` when it fits)."""
    if info is None:
        raise ProtocolError("bad_message", "the observation carries no camera frame")
    shape = (info.height, info.width, 3)
    if info.format == "rgb":
        if out is None or out.shape != shape:
            out = np.empty(shape, np.uint8)
        out[...] = np.frombuffer(payload, np.uint8).reshape(shape)
        return out
    found = sniff_format(payload)
    if found != info.format:
        raise ProtocolError(
            "bad_message", f"image says {info.format}, the payload is {found or 'neither'}"
        )
    size = encoded_image_size(payload)
    if size != (info.width, info.height):  # checked before decoding: no decompression bombs
        raise ProtocolError(
            "bad_message",
            f"image says {info.width}x{info.height}, the {info.format} data is "
            f"{'unreadable' if size is None else '{}x{}'.format(*size)}",
        )
    try:
        frame = decode_frame(payload)
    except ValueError as exc:
        raise ProtocolError("bad_message", f"camera frame: {exc}") from None
    if frame.shape != shape:
        raise ProtocolError(
            "bad_message",
            f"image says {info.width}x{info.height}, the frame is "
            f"{frame.shape[1]}x{frame.shape[0]}",
        )
    if out is None or out.shape != shape:
        return frame
    out[...] = frame
    return out
