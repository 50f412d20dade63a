"""Contact sheets, atomic PNG writes and the top-down track map."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rgdagger import atomic
from rgdagger.collect.pictures import contact_sheet, plot_track_topdown, save_png
from rgdagger.datasets.track import Track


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
    blue = (np.abs(img - [31, 119, 180]).sum(axis=2) < 40).sum()
    orange = (np.abs(img - [255, 127, 14]).sum(axis=2) < 40).sum()
    assert blue > 50 and orange > 50
    assert [p.name for p in tmp_path.iterdir()] == ["map.png"]
    with pytest.raises(ValueError, match="controller values"):
        plot_track_topdown(track, pts, ctl[:10], tmp_path / "bad.png")
    plain = plot_track_topdown(track, None, None, tmp_path / "plain.png")
    assert plain.exists()
