"""Contact sheets, atomic PNG writes and the top-down track map."""

from __future__ import annotations

import cv2
import numpy as np
import polars as pl
import pytest

from rgdagger import atomic
from rgdagger.algorithms import ALGORITHMS
from rgdagger.collect.pictures import (
    CONTROLLER_COLOURS,
    EXPERT_MARK_PT,
    DrivenTrack,
    contact_sheet,
    drive_map_figure,
    plot_drive_map,
    plot_track_topdown,
    save_png,
)
from rgdagger.datasets.track import Track
from rgdagger.evaluate import plots


def frames(n: int, h: int = 66, w: int = 200) -> list[np.ndarray]:
    return [np.full((h, w, 3), 40 * i, np.uint8) for i in range(n)]


def test_contact_sheet_size_and_tiles():
    sheet = contact_sheet(frames(5), None, cols=3, pad=4, scale=1)
    assert sheet.shape == (2 * (66 + 4) + 4, 3 * (200 + 4) + 4, 3)
    assert (sheet[4 : 4 + 66, 4 + 204 : 4 + 204 + 200] == 40).all()  # second tile
    assert (sheet[4 + 70 : 4 + 70 + 66, 4 + 408 : 4 + 408 + 200] == 24).all()  # empty slot


def test_contact_sheet_labels_are_drawn_under_tiles():
    plain = contact_sheet(frames(2), None, cols=2, scale=2)
    labelled = contact_sheet(frames(2), ["expert", "novice"], cols=2, scale=2)
    assert labelled.shape[0] > plain.shape[0]
    strip = labelled[4 + 132 :, :]
    assert strip.max() > 200  # white text


def test_contact_sheet_bad_input():
    with pytest.raises(ValueError, match="at least one"):
        contact_sheet([], None, 2)
    with pytest.raises(ValueError, match="labels"):
        contact_sheet(frames(2), ["a"], 2)
    with pytest.raises(ValueError, match="not \\(H, W, 3\\) uint8"):
        contact_sheet([np.zeros((4, 4, 3), np.float32)], None, 1)


def test_save_png_round_trip_and_atomic(tmp_path):
    img = np.zeros((10, 20, 3), np.uint8)
    img[..., 0] = 200  # red in RGB
    path = save_png(tmp_path / "sub" / "a.png", img)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, img)
    assert [p.name for p in path.parent.iterdir()] == ["a.png"]  # no temporary left


def test_save_png_failure_leaves_no_file(tmp_path, monkeypatch):
    def broken_replace(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", broken_replace)
    with pytest.raises(OSError, match="disk full"):
        save_png(tmp_path / "b.png", np.zeros((4, 4, 3), np.uint8))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="uint8"):
        save_png(tmp_path / "c.png", np.zeros((4, 4, 3), np.float64))


def test_plot_track_topdown_colours_by_controller(tmp_path):
    n = 200
    t = np.linspace(0, np.pi, n)
    pts = np.stack([30 * np.sin(t), 30 * (1 - np.cos(t))], axis=1)
    track = Track("t", "test", 0, pts, t, 3.1, "fields")
    ctl = np.where(np.arange(n) < 100, "expert", "novice")
    out = plot_track_topdown(
        track, pts + 0.3, ctl, tmp_path / "map.png", falls_xy=np.array([[10.0, 5.0]])
    )
    img = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB).astype(int)
    orange = (np.abs(img - [0xE6, 0x9F, 0x00]).sum(axis=2) < 40).sum()  # the expert
    blue = (np.abs(img - [0x56, 0xB4, 0xE9]).sum(axis=2) < 40).sum()  # the novice
    assert blue > 50 and orange > 50
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]
    with pytest.raises(ValueError, match="controller values"):
        plot_track_topdown(track, pts, ctl[:10], tmp_path / "bad.png")
    plain = plot_track_topdown(track, None, None, tmp_path / "plain.png")
    assert plain.exists()


# ---------------------------------------------- Figures 4.1 and 4.3: nothing hidden

ALL = list(ALGORITHMS)


def _coinciding(values: dict[str, str], iterations=(0, 1, 2)) -> pl.DataFrame:
    """One seed; every algorithm the same numbers (the worst case for hiding lines)."""
    rows = [
        {"algorithm": a, "iteration": i, "seed": 0, "t_full": 3.0 * i, "t_limited": 3.0 * i,
         "falls": 0}
        for a in ALL for i in iterations
    ]  # fmt: skip
    return pl.DataFrame(rows)


def _marker_lines(fig) -> list:
    ax = fig.axes[0]
    return [ln for ln in ax.get_lines() if ln.get_marker() not in (None, "None", "", " ")]


def _visible_and_apart(fig, expected: int) -> None:
    """Every algorithm has its own marker shape, and at every data point no two markers sit
    on each other (centres at least a marker size apart in pixels)."""
    fig.canvas.draw()
    ax = fig.axes[0]
    lines = _marker_lines(fig)
    assert len(lines) == expected
    by_label: dict[str, list] = {}
    for ln in lines:
        by_label.setdefault(ln.get_color(), []).append(ln)
    assert len(by_label) == len(ALL)  # one colour per algorithm
    shapes = {ln.get_marker() for ln in lines}
    assert len(shapes) == len(ALL)  # one marker shape per algorithm
    px_per_pt = fig.dpi / 72.0
    centres = []
    for ln in lines:
        xy = ax.transData.transform(np.column_stack([ln.get_xdata(), ln.get_ydata()]))
        centres.append((ln, xy))
        # inside the axes: not clipped away
        box = ax.get_window_extent()
        assert (xy[:, 0] > box.x0).all() and (xy[:, 0] < box.x1).all()
        half = ln.get_markersize() * px_per_pt / 2  # whole markers, not cut by the axes
        assert (xy[:, 1] - half >= box.y0).all() and (xy[:, 1] + half <= box.y1).all()
    for i, (a, xa) in enumerate(centres):
        for b, xb in centres[i + 1 :]:
            if a.get_color() == b.get_color():
                continue  # one algorithm's t_full and t_limited: ring around the dot
            gap = np.hypot(*(xa - xb).T).min()
            size = max(a.get_markersize(), b.get_markersize()) * px_per_pt
            assert gap >= size, (a.get_label(), b.get_label(), gap, size)


def _legend_off_the_data(fig) -> None:
    fig.canvas.draw()
    ax = fig.axes[0]
    legend = ax.get_legend()
    assert legend is not None
    lb, ab, fb = legend.get_window_extent(), ax.get_window_extent(), fig.bbox
    assert not lb.overlaps(ab), (lb, ab)
    assert lb.x0 >= fb.x0 and lb.x1 <= fb.x1 and lb.y0 >= fb.y0 and lb.y1 <= fb.y1  # not cut
    names = [t.get_text() for t in legend.get_texts()]
    for a in ALL:
        assert ALGORITHMS[a].title in names


def test_fig_4_1_shows_every_algorithm_when_all_coincide():
    fig = plots.figure_expert_time_per_iteration(_coinciding({}))
    _visible_and_apart(fig, expected=2 * len(ALL))  # t_full and t_limited per algorithm
    _legend_off_the_data(fig)
    limited = [ln for ln in _marker_lines(fig) if ln.get_linestyle() == "--"]
    assert len(limited) == len(ALL)
    assert all(ln.get_markerfacecolor() == "none" for ln in limited)  # hollow rings


def test_fig_4_3_shows_every_algorithm_when_all_coincide():
    fig = plots.figure_falls_per_model(_coinciding({}))
    _visible_and_apart(fig, expected=len(ALL))
    _legend_off_the_data(fig)


def test_dodge_keeps_thesis_sized_runs_inside_an_iteration():
    """Ten iterations and four algorithms: offsets stay within the span; one algorithm none."""
    frame = pl.DataFrame({"algorithm": ["a", "b", "c", "d"]})
    offs = [plots._dodge(k, frame) for k in range(4)]
    assert offs == pytest.approx([-0.225, -0.075, 0.075, 0.225])
    assert plots._dodge(0, pl.DataFrame({"algorithm": ["a"]})) == 0.0
    seven = pl.DataFrame({"algorithm": ALL})
    spread = plots._dodge(6, seven) - plots._dodge(0, seven)
    assert spread == pytest.approx(6 * plots.DODGE_SPAN / 7)


# ---------------------------------------------------------------- drive maps


def _road(i: int, n: int = 120, length: float = 150.0) -> Track:
    """A long, gently bending road (much wider than high, like the quick run's)."""
    t = np.linspace(0.0, 1.0, n)
    pts = np.stack([length * t, 25.0 * t**2 + 40.0 * i], axis=1)
    heading = np.arctan2(np.gradient(pts[:, 1]), np.gradient(pts[:, 0]))
    return Track(f"train-{i:04d}-x", "train", i, pts, heading, 3.5, "fields")


def _driven(i: int, expert_steps: tuple[int, ...] = (), falls: bool = False) -> DrivenTrack:
    road = _road(i)
    path = road.points[:80] + 0.2
    ctl = np.full(len(path), "novice")
    ctl[list(expert_steps)] = "expert"
    return DrivenTrack(road, path, ctl, path[[40]] if falls else None)


def test_drive_map_has_every_track_every_mark_and_fills_the_canvas():
    tracks = [_driven(0, (10,)), _driven(1, (5, 6, 7), falls=True), _driven(2)]
    fig = drive_map_figure(tracks, title="RG-DAgger, iteration 2")
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.axison]
    assert len(panels) == 3
    assert [ax.get_title().split(" ")[0] for ax in panels] == [t.track.track_id for t in tracks]
    legend = fig.legends[0]
    names = [t.get_text() for t in legend.get_texts()]
    assert names == ["road edges", "track start", "expert drives (a dot per step)",
                     "novice drives", "fall (left the road)"]  # fmt: skip
    # the legend sits in its own band, over no panel
    lb = legend.get_window_extent()
    assert not any(lb.overlaps(ax.get_window_extent()) for ax in panels)
    # each panel's view is its driven path: the path spans most of one axis, at equal scales
    for ax, d in zip(panels, tracks, strict=True):
        (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
        pts = d.path_xy
        assert np.ptp(pts[:, 0]) / (x1 - x0) > 0.75 or np.ptp(pts[:, 1]) / (y1 - y0) > 0.75
        assert x0 <= pts[:, 0].min() and pts[:, 0].max() <= x1
        assert y0 <= pts[:, 1].min() and pts[:, 1].max() <= y1
        assert x1 < d.track.points[:, 0].max()  # the road runs on; the view stops after the path
        box = ax.get_window_extent()
        scale_x, scale_y = box.width / (x1 - x0), box.height / (y1 - y0)
        assert scale_x == pytest.approx(scale_y, rel=0.02)  # 1 m is 1 m both ways
        box = ax.get_window_extent()
        assert box.width * box.height > 0.15 * fig.bbox.width * fig.bbox.height
    # a one-step expert stint is a dot of at least EXPERT_MARK_PT
    dots = [ln for ln in panels[0].get_lines() if ln.get_color() == CONTROLLER_COLOURS["expert"]]
    assert len(dots) == 1 and len(dots[0].get_xdata()) == 1
    assert dots[0].get_markersize() >= EXPERT_MARK_PT
    # no expert, no fall: a panel draws and the legend still lists what other panels have
    assert not [ln for ln in panels[2].get_lines()
                if ln.get_color() == CONTROLLER_COLOURS["expert"]]  # fmt: skip


def test_drive_map_one_step_stint_shows_in_the_png(tmp_path):
    out = plot_drive_map([_driven(0, (30,))], tmp_path / "m.png", title="one step")
    img = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB).astype(int)
    orange = (np.abs(img - [0xE6, 0x9F, 0x00]).sum(axis=2) < 60).sum()
    legend_only = plot_drive_map([_driven(0, ())], tmp_path / "n.png")
    img2 = cv2.cvtColor(cv2.imread(str(legend_only)), cv2.COLOR_BGR2RGB).astype(int)
    none = (np.abs(img2 - [0xE6, 0x9F, 0x00]).sum(axis=2) < 60).sum()
    assert none == 0  # no expert: not even in the legend
    assert orange >= 20  # the one step's dot plus its legend entry
    with pytest.raises(ValueError, match="at least one track"):
        drive_map_figure([])


def test_map_colours_are_the_replays():
    from rgdagger.view import entities

    for who, rgba in (("expert", entities.EXPERT_COLOUR), ("novice", entities.NOVICE_COLOUR)):
        assert CONTROLLER_COLOURS[who].lower() == f"#{rgba >> 8:06x}"
