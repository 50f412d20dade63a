"""Pictures for people: contact sheets of driver-view frames and top-down maps of a drive.

Every file is written atomically (a temporary name in the same folder, then a rename), so an
interrupted run never leaves a half-written picture under its final name.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from rgdagger.atomic import atomic_write, write_bytes_atomic
from rgdagger.datasets.track import Track

CONTROLLER_COLOURS = {"expert": "#E69F00", "novice": "#56B4E9"}
"""Path colours by who had control: the replay's (``rgdagger.view.entities``: Okabe-Ito orange
for the expert, sky blue for the novice), so a map and a replay read alike."""
ROAD_COLOUR = "0.35"
START_COLOUR = "#009E73"
PATH_COLOUR = "0.15"
FALL_COLOUR = "#D62728"
EXPERT_MARK_PT = 4.5
"""Diameter (points) of the dot every expert-driven step gets on a drive map: the smallest
expert stint (one step) is at least this big."""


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


@dataclass(frozen=True)
class DrivenTrack:
    """One track of a drive for :func:`plot_drive_map`: the road, the car's position per step
    (M, 2), who controlled each step (M,) of "expert"/"novice" or booleans (True = expert),
    and where the car left the road (F, 2)."""

    track: Track
    path_xy: np.ndarray | None = None
    controller: np.ndarray | None = None
    falls_xy: np.ndarray | None = None
    label: str | None = None
    """The panel's title (default: the track's id, theme and length)."""


def _is_expert(controller: np.ndarray, n: int) -> np.ndarray:
    ctl = np.asarray(controller)
    if len(ctl) != n:
        raise ValueError(f"plot_track_topdown: {len(ctl)} controller values for {n} points")
    return ctl.astype(bool) if ctl.dtype == bool else ctl == "expert"


VIEW_MARGIN_M = 8.0
"""Room around the driven path (or the whole road, without a path) in a map panel, m."""


def _extent(driven: DrivenTrack) -> tuple[np.ndarray, np.ndarray]:
    """(lower left, upper right) of a panel's view: the driven path with its falls, or the
    whole road without a path, plus :data:`VIEW_MARGIN_M`."""
    if driven.path_xy is not None and len(driven.path_xy) > 1:
        parts = [np.asarray(driven.path_xy, float)]
        if driven.falls_xy is not None and len(driven.falls_xy):
            parts.append(np.asarray(driven.falls_xy, float).reshape(-1, 2))
        xy = np.concatenate(parts)
    else:
        xy = np.concatenate(driven.track.edges())
    return xy.min(axis=0) - VIEW_MARGIN_M, xy.max(axis=0) + VIEW_MARGIN_M


def _panel(ax, driven: DrivenTrack) -> set[str]:
    """One track's road, path and falls on ``ax``; returns the marks drawn (legend keys)."""
    track = driven.track
    drawn = {"road"}
    left, right = track.edges()
    for edge in (left, right):
        ax.plot(edge[:, 0], edge[:, 1], color=ROAD_COLOUR, lw=0.8)
    ax.plot(*track.points[0], marker="o", color=START_COLOUR, ms=6, ls="none", zorder=4)
    drawn.add("start")
    path_xy = driven.path_xy
    if path_xy is not None and len(path_xy) > 1:
        path_xy = np.asarray(path_xy, float)
        segs = np.stack([path_xy[:-1], path_xy[1:]], axis=1)
        if driven.controller is not None:
            expert = _is_expert(driven.controller, len(path_xy))
            colours = np.where(
                expert[:-1], CONTROLLER_COLOURS["expert"], CONTROLLER_COLOURS["novice"]
            )
            widths = np.where(expert[:-1], 2.6, 1.6)
            drawn.add("novice" if (~expert).any() else "expert")
            if expert.any():
                # Every expert step also gets a dot of at least EXPERT_MARK_PT: a one-step
                # stint (0.2 s, a few cm of path) is otherwise thinner than a pixel.
                ax.plot(path_xy[expert, 0], path_xy[expert, 1], ls="none", marker="o",
                        ms=EXPERT_MARK_PT, mew=0, color=CONTROLLER_COLOURS["expert"],
                        zorder=3)  # fmt: skip
                drawn.add("expert")
        else:
            colours = np.full(len(segs), PATH_COLOUR)
            widths = np.full(len(segs), 1.6)
            drawn.add("path")
        # The stub wants a sequence of segments; matplotlib documents an (N, 2, 2) array too.
        ax.add_collection(LineCollection(segs, colors=list(colours), linewidths=list(widths)))  # type: ignore[arg-type]  # stubs: a list; an array works
    if driven.falls_xy is not None and len(driven.falls_xy):
        falls = np.asarray(driven.falls_xy, float).reshape(-1, 2)
        ax.plot(falls[:, 0], falls[:, 1], "x", color=FALL_COLOUR, ms=8, mew=2, zorder=5)
        drawn.add("fall")
    # The view is the driven part (the road runs on past where a short drive ended), and
    # adjustable="datalim" keeps the panel's box and widens the data range to equal scales,
    # so a long thin road fills the canvas instead of a strip in a square.
    # (The extent replaces the data limits rather than fixing the view limits: the aspect may
    # then widen either axis.)
    ax.ignore_existing_data_limits = True
    ax.update_datalim(np.stack(_extent(driven)))
    ax.autoscale_view(tight=True)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(driven.label or f"{track.track_id} ({track.theme}, {track.length:.0f} m)",
                 fontsize=9)  # fmt: skip
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.tick_params(labelsize=7)
    return drawn


def _legend_handles(drawn: set[str]) -> list[Line2D]:
    marks = {
        "road": Line2D([], [], color=ROAD_COLOUR, lw=0.8, label="road edges"),
        "start": Line2D([], [], marker="o", color=START_COLOUR, ms=6, ls="none",
                        label="track start"),
        "expert": Line2D([], [], color=CONTROLLER_COLOURS["expert"], lw=2.6, marker="o",
                         ms=EXPERT_MARK_PT, label="expert drives (a dot per step)"),
        "novice": Line2D([], [], color=CONTROLLER_COLOURS["novice"], lw=1.6,
                         label="novice drives"),
        "path": Line2D([], [], color=PATH_COLOUR, lw=1.6, label="path"),
        "fall": Line2D([], [], marker="x", color=FALL_COLOUR, ls="none", mew=2, ms=8,
                       label="fall (left the road)"),
    }  # fmt: skip
    return [h for key, h in marks.items() if key in drawn]


def drive_map_figure(
    tracks: Sequence[DrivenTrack], title: str | None = None, cols: int = 3
) -> Figure:
    """Small multiples: one panel per track of a drive (every track, in order), each at equal
    x/y scale filling its box; one legend of every mark drawn, in a band under the panels."""
    if not tracks:
        raise ValueError("drive_map_figure needs at least one track")
    cols = max(1, min(cols, len(tracks)))
    rows = (len(tracks) + cols - 1) // cols
    aspects = []
    for d in tracks:
        (x0, y0), (x1, y1) = _extent(d)
        aspects.append((y1 - y0) / (x1 - x0))
    aspect = float(np.clip(np.median(aspects), 0.45, 1.2))
    panel_w = 9.0 / cols if cols > 1 else 7.0
    fig = Figure(figsize=(panel_w * cols, panel_w * aspect * rows + 1.1), dpi=110,
                 layout="constrained")  # fmt: skip
    FigureCanvasAgg(fig)
    drawn: set[str] = set()
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, d in zip(axes.flat, tracks, strict=False):
        drawn |= _panel(ax, d)
    for ax in axes.flat[len(tracks) :]:
        ax.set_axis_off()
    for ax in axes[-1]:
        ax.set_xlabel("x [m]", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("y [m]", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    handles = _legend_handles(drawn)
    fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8,
               frameon=False)  # fmt: skip
    return fig


def plot_drive_map(
    tracks: Sequence[DrivenTrack], out_path: str | Path, title: str | None = None
) -> Path:
    """:func:`drive_map_figure` as a PNG, written atomically."""
    fig = drive_map_figure(tracks, title)
    with atomic_write(out_path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(out_path)


def plot_track_topdown(
    track: Track,
    path_xy: np.ndarray | None,
    controller: np.ndarray | None,
    out_path: str | Path,
    falls_xy: np.ndarray | None = None,
    title: str | None = None,
) -> Path:
    """A top-down PNG of one track (both road edges) with the driven path: the one-panel
    :func:`plot_drive_map`.

    ``path_xy`` (M, 2) is the car's position per step; ``controller`` (M,) of "expert" /
    "novice" (or booleans, True = expert) colours each path segment by who had control;
    ``falls_xy`` (F, 2) marks where the car left the road. Written atomically.
    """
    driven = DrivenTrack(track, path_xy, controller, falls_xy)
    return plot_drive_map([driven], out_path, title)
