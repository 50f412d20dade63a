"""Camera frames <-> JPEG/PNG bytes. Frames are RGB uint8 (H, W, 3); BGR only inside OpenCV."""

from __future__ import annotations

import cv2
import numpy as np

FORMATS = ("jpeg", "png")
JPEG_MAX_SIDE = 65_500
"""The most pixels a JPEG frame may have a side (libjpeg's JPEG_MAX_DIMENSION)."""
_MAGIC = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}


def sniff_format(data: bytes | memoryview) -> str | None:
    """'jpeg' or 'png' from the leading bytes, or None."""
    head = bytes(data[:8])
    for name, magic in _MAGIC.items():
        if head.startswith(magic):
            return name
    return None


class FrameEncoder:
    """Encodes RGB frames; reuses its BGR buffer across frames of the same size."""

    def __init__(self, fmt: str = "jpeg", jpeg_quality: int = 90, png_compression: int = 3):
        if fmt not in FORMATS:
            raise ValueError(f"image format must be one of {FORMATS}, got {fmt!r}")
        self.format = fmt
        self._ext = ".jpg" if fmt == "jpeg" else ".png"
        self._params = (
            [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
            if fmt == "jpeg"
            else [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        )
        self._bgr: np.ndarray | None = None

    @staticmethod
    def check_frame(rgb: np.ndarray) -> None:
        """ValueError unless ``rgb`` is an RGB uint8 (H, W, 3) array."""
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(
                f"a frame must be RGB uint8 (H, W, 3), got {rgb.dtype} {tuple(rgb.shape)}"
            )

    def check_pixels(self, rgb: np.ndarray) -> None:
        """ValueError unless ``rgb`` is a frame this encoder can encode: RGB uint8 (H, W, 3),
        at least 1x1, and for JPEG at most 65,500 pixels a side (the format's limit)."""
        self.check_frame(rgb)
        h, w = rgb.shape[:2]
        if h < 1 or w < 1:
            raise ValueError(f"a frame must have pixels, got {h}x{w}")
        if self.format == "jpeg" and max(h, w) > JPEG_MAX_SIDE:
            raise ValueError(f"a JPEG frame is at most {JPEG_MAX_SIDE} pixels a side, got {w}x{h}")

    @staticmethod
    def to_bgr(rgb: np.ndarray, out: np.ndarray) -> np.ndarray:
        """``rgb`` converted into ``out`` (same shape): OpenCV's channel order, and a copy."""
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR, dst=out)

    def encode_bgr(self, bgr: np.ndarray) -> bytes:
        """The encoded bytes of a BGR uint8 frame."""
        try:
            ok, buf = cv2.imencode(self._ext, bgr, self._params)
        except cv2.error as exc:
            raise ValueError(f"OpenCV could not encode a {tuple(bgr.shape)} frame: {exc}") from None
        if not ok:
            raise ValueError(f"OpenCV could not encode a {tuple(bgr.shape)} frame as {self.format}")
        return buf.tobytes()

    def encode(self, rgb: np.ndarray) -> bytes:
        """The encoded bytes of one RGB uint8 (H, W, 3) frame."""
        self.check_pixels(rgb)
        bgr = self._bgr
        if bgr is None or bgr.shape != rgb.shape:
            bgr = self._bgr = np.empty(rgb.shape, np.uint8)
        return self.encode_bgr(self.to_bgr(rgb, bgr))

    def check_format(self, data: bytes | memoryview) -> None:
        """ValueError unless already-encoded bytes are in this encoder's format."""
        found = sniff_format(data)
        if found != self.format:
            raise ValueError(
                f"encoded frame is {found or 'not JPEG or PNG'}, the log writes {self.format}"
            )

    def check_encoded(self, data: bytes | memoryview) -> bytes:
        """Already-encoded bytes, checked to be in this encoder's format."""
        self.check_format(data)
        return bytes(data)


def decode_frame(data: bytes | memoryview, out: np.ndarray | None = None) -> np.ndarray:
    """RGB uint8 (H, W, 3) from JPEG/PNG bytes (into ``out`` when given and of that shape)."""
    arr = np.frombuffer(data, dtype=np.uint8)
    bgr = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("frame bytes do not decode as an image")
    if out is not None:
        if out.shape != bgr.shape or out.dtype != np.uint8:
            raise ValueError(f"out must be uint8 {bgr.shape}, got {out.dtype} {out.shape}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
