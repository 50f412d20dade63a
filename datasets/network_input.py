"""The novice network's input: one (66, 200, 3) uint8 RGB frame (thesis Fig. 3.3).

The training-set contract owns it: ``frames.npy`` rows have this shape, the camera renders it
(or a larger frame cut down to it here) and the network takes it. A frame of another size keeps
the network's pixels per radian: the full width and a centred band of rows (a frame too wide
for that keeps its height and crops the sides), resized with OpenCV's area filter.
"""

from __future__ import annotations

import cv2
import numpy as np

INPUT_SHAPE: tuple[int, int, int] = (66, 200, 3)
"""(height, width, channels) of every frame the network sees."""

Crop = tuple[int, int, int, int]
"""(top, bottom, left, right) pixel box of a frame."""


def network_crop(height: int, width: int) -> Crop:
    """The box of a ``height`` x ``width`` frame that a 66x200 camera with the same field of
    view and pitch would see: the full width and a band of rows around the optical centre (the
    sky and the bonnet-side rows outside it are cropped away)."""
    net_h, net_w, _ = INPUT_SHAPE
    if (height, width) == (net_h, net_w):
        return 0, height, 0, width
    rows = width * net_h / net_w  # same pixels per radian as the 66x200 view
    if rows <= height:
        top = (height - rows) / 2
        return round(top), round(top + rows), 0, width
    cols = height * net_w / net_h  # frame too wide: keep the height, crop the sides
    left = (width - cols) / 2
    return 0, height, round(left), round(left + cols)


def to_network_input(frame: np.ndarray, crop: Crop | None = None) -> np.ndarray:
    """Crop (default: :func:`network_crop` of the frame's size) and resize an (H, W, 3) uint8
    frame to :data:`INPUT_SHAPE`; a frame already that shape is returned as it is."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 frame, got {frame.shape} {frame.dtype}")
    net_h, net_w, _ = INPUT_SHAPE
    if frame.shape == INPUT_SHAPE and crop is None:
        return frame
    top, bottom, left, right = crop or network_crop(*frame.shape[:2])
    part = frame[top:bottom, left:right]
    if part.shape[:2] == (net_h, net_w):
        return np.ascontiguousarray(part)
    return cv2.resize(part, (net_w, net_h), interpolation=cv2.INTER_AREA)
