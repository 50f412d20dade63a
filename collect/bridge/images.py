"""The camera frame an OBSERVATION carries: the checked decode (the size, read from the
encoded bytes by ``rgdagger.collect.encoded_frames``, is checked before decoding: no
decompression bombs)."""

from __future__ import annotations

import numpy as np

from rgdagger.collect.bridge.messages import ImageInfo
from rgdagger.collect.bridge.protocol import ProtocolError
from rgdagger.collect.encoded_frames import EncodedFrameError, check_jpeg
from rgdagger.collect.encoded_frames import encoded_image_size as encoded_image_size  # re-export
from rgdagger.datasets.imagecodec import decode_frame, sniff_format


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
    if found == "jpeg":
        try:
            check_jpeg(payload)  # markers and size limit (the declared size: just below)
        except EncodedFrameError as exc:
            raise ProtocolError("bad_message", f"camera frame: {exc}") from None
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
