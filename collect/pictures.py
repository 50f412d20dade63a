"""Pictures for people: contact sheets of driver-view frames and top-down maps of a drive.

Every file is written atomically (a temporary name in the same folder, then a rename), so an
interrupted run never leaves a half-written picture under its final name.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import matplotlib
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from rgdagger.atomic import atomic_write, write_bytes_atomic
from rgdagger.datasets.track import Track

CONTROLLER_COLOURS = {"expert": "#1f77b4", "novice": "#ff7f0e"}
"""Path colours by who had control (matplotlib colour strings)."""


def contact_sheet(
    frames: Sequence[np.ndarray],
    labels: Sequence[str] | None = None,
    cols: int = 4,
    pad: int = 4,
    scale: int | None = None,
) -> np.ndarray:
    """Frames (RGB uint8, resized to the first one's size) on a grid with optional captions.

    ``scale`` enlarges every tile by an integer factor (nearest neighbour, so small 66x200
    frames stay sharp); by default tiles under 120 px high are doubled. Labels are drawn
    with cv2.putText on a strip under each tile. Returns an RGB uint8 image of
    ``rows * (tile_h + label_h + pad) + pad`` by ``cols * (tile_w + pad) + pad`` pixels.
    """
    if not frames:
        raise ValueError("contact_sheet needs at least one frame")
    if cols < 1:
        raise ValueError(f"contact_sheet: cols must be >= 1, got {cols}")
    if labels is not None and len(labels) != len(frames):
        raise ValueError(f"contact_sheet: {len(labels)} labels for {len(frames)} frames")
    h0, w0 = frames[0].shape[:2]
    if scale is None:
        scale = 2 if h0 < 120 else 1
    th_, tw = h0 * scale, w0 * scale
    label_h = 0 if labels is None else max(14, round(th_ * 0.12))
    rows = (len(frames) + cols - 1) // cols
    sheet = np.full((rows * (th_ + label_h + pad) + pad, cols * (tw + pad) + pad, 3), 24, np.uint8)
    font_scale = max(0.35, label_h / 32.0)
    for i, frame in enumerate(frames):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(f"contact_sheet: frame {i} is not (H, W, 3) uint8: {frame.shape}")
        tile = frame
        if tile.shape[:2] != (th_, tw):
            interp = cv2.INTER_NEAREST if tile.shape[:2] == (h0, w0) else cv2.INTER_AREA
            tile = cv2.resize(tile, (tw, th_), interpolation=interp)
        r, c = divmod(i, cols)
        y0 = pad + r * (th_ + label_h + pad)
        x0 = pad + c * (tw + pad)
        sheet[y0 : y0 + th_, x0 : x0 + tw] = tile
        if labels is not None:
            cv2.putText(
                sheet,
                str(labels[i]),
                (x0 + 2, y0 + th_ + label_h - 4),
                cv2.FONT_HERSHEY_SIMPLEX,
                font_scale,
                (235, 235, 235),
                1,
                cv2.LINE_AA,
            )
    return sheet


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB (H, W, 3) or grey (H, W) uint8 image as PNG, atomically."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"save_png: expected a uint8 image, got {image.dtype} {image.shape}")
    data = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", data)
    if not ok:
        raise OSError(f"save_png: could not encode {path}")
    return write_bytes_atomic(path, buf.tobytes())


def plot_track_topdown(
    track: Track,
    path_xy: np.ndarray | None,
    controller: np.ndarray | None,
    out_path: str | Path,
    falls_xy: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """A top-down PNG of the road (both edges) with the driven path.

    ``path_xy`` (M, 2) is the car's position per step; ``controller`` (M,) of "expert" /
    "novice" (or booleans, True = expert) colours each path segment by who had control;
    ``falls_xy`` (F, 2) marks where the car left the road. Written atomically.
    """
    matplotlib.use("Agg")

    fig = Figure(figsize=(7, 7), dpi=110)
    ax = fig.add_subplot()
    left, right = track.edges()
    for edge in (left, right):
        ax.plot(edge[:, 0], edge[:, 1], color="0.35", lw=0.8)
    ax.plot(*track.points[0], marker="o", color="green", ms=6, ls="none")
    handles = [Line2D([], [], color="0.35", lw=0.8, label="road edges")]
    if path_xy is not None and len(path_xy) > 1:
        path_xy = np.asarray(path_xy, float)
        segs = np.stack([path_xy[:-1], path_xy[1:]], axis=1)
        if controller is not None:
            ctl = np.asarray(controller)
            if len(ctl) != len(path_xy):
                raise ValueError(
                    f"plot_track_topdown: {len(ctl)} controller values for {len(path_xy)} points"
                )
            is_expert = ctl.astype(bool) if ctl.dtype == bool else ctl == "expert"
            colours = np.where(
                is_expert[:-1], CONTROLLER_COLOURS["expert"], CONTROLLER_COLOURS["novice"]
            )
            handles += [
                Line2D([], [], color=c, lw=2, label=k) for k, c in CONTROLLER_COLOURS.items()
            ]
        else:
            colours = np.full(len(segs), CONTROLLER_COLOURS["expert"])
            handles.append(Line2D([], [], color=colours[0], lw=2, label="path"))
        # The stub wants a sequence of segments; matplotlib documents an (N, 2, 2) array too.
        ax.add_collection(LineCollection(segs, colors=list(colours), linewidths=1.6))  # type: ignore[arg-type]  # stubs: a list; an array works
    if falls_xy is not None and len(falls_xy):
        falls = np.asarray(falls_xy, float).reshape(-1, 2)
        ax.plot(falls[:, 0], falls[:, 1], "x", color="red", ms=8, mew=2)
        handles.append(Line2D([], [], marker="x", color="red", ls="none", mew=2, label="fall"))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"{track.track_id} ({track.theme}, {track.length:.0f} m)")
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.grid(True, lw=0.3, alpha=0.5)
    fig.tight_layout()
    with atomic_write(out_path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(out_path)
