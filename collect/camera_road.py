"""The road in a frame: the window of road near the car, projected, clipped and filled.

Per frame, only a window of centreline points around the car's nearest index is drawn (never
the whole track): its offset polylines are moved into the camera frame, cut at the near line,
projected and filled with ``cv2.fillPoly``: kerbs, the asphalt (looked up through the road
mask), the edge lines, then the centre-line dashes. :class:`RoadPainter` owns the road mask
and the asphalt buffer it draws with.
"""

from __future__ import annotations

import bisect
import math

import cv2
import numpy as np

from rgdagger.collect.camera_clip import clip
from rgdagger.collect.camera_scene import Scene
from rgdagger.collect.camera_view import SHIFT, ViewGeometry, to_camera

_DASH_CORNERS = np.array([0, 1, 3, 2])


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


class RoadPainter:
    """Draws a scene's road near the car into a frame, for one camera's view geometry."""

    def __init__(self, view: ViewGeometry) -> None:
        self.view = view
        self.mask = np.zeros((view.height, view.width), np.uint8)
        """The last frame's road-surface mask (255 = road)."""
        self._asphalt = np.zeros((view.height - view.r_ground, view.width, 3), np.uint8)

    def window(self, sc: Scene, idx: int, yaw: float) -> np.ndarray:
        """Indices of the centreline points worth drawing, ahead of the car along the way it
        faces: every point near the car, sparser further away (never the whole track)."""
        track = sc.track
        err = _wrap(yaw - float(track.heading[idx]))
        reach = 1.25 * self.view.view
        margin = 6.0 + track.width
        ahead = (margin + reach * max(math.cos(err), 0.0)) / track.spacing
        behind = (margin + reach * max(-math.cos(err), 0.0)) / track.spacing
        n = len(track.points)
        offs = sc.window_offsets
        lo = bisect.bisect_left(sc.window_offset_list, max(-behind, -idx))
        hi = bisect.bisect_right(sc.window_offset_list, min(ahead, n - 1 - idx))
        sel = idx + offs[lo:hi]
        if len(sel) < 2:
            sel = np.array([max(0, idx - 1), min(n - 1, max(idx, 1))])
        return sel

    def draw(
        self,
        sc: Scene,
        pose: tuple[float, float, float, float],
        sel: np.ndarray,
        out: np.ndarray,
        ground: np.ndarray,
    ) -> None:
        """The ground and the road of window ``sel`` seen from ``pose`` (x, y, cos yaw,
        sin yaw) into ``out`` (``ground`` its ground rows, the view's ground maps already set
        for the pose): ground texture, kerbs, asphalt, edge lines, centre dashes."""
        v = self.view
        n, k = len(sel), sc.n_lines
        a = b = 0
        if sc.centre is not None:
            i0, i1 = int(sel[0]), int(sel[-1]) + 1
            a = bisect.bisect_left(sc.dash_start_list, i0)
            b = bisect.bisect_left(sc.dash_start_list, i1)
        # The window's offset polylines and the dashes beside it in one move to the camera.
        world = sc.lines[sel].reshape(n * k, 2)
        if b > a:
            world = np.concatenate((world, sc.dash_corners[4 * a : 4 * b]))
        fwd_all, left_all = to_camera(world, *pose)
        kept = None  # the dashes drawn (see cut_dashes)
        if b > a:
            dash_f, dash_l = fwd_all[n * k :], left_all[n * k :]
            kept = self.cut_dashes(dash_f.reshape(-1, 2, 2), dash_l.reshape(-1, 2, 2))
        polys, tail = self.polygons(sc, fwd_all, left_all, n)
        mask = self.mask
        mask.fill(0)
        if polys["road"]:
            cv2.fillPoly(mask, polys["road"], 255, cv2.LINE_8, SHIFT)
        if sc.atlas is not None:
            # Ground and asphalt in one lookup; the kerbs are drawn under the asphalt, so
            # the road pixels are kept aside while the kerb strip (kerb to kerb) is filled.
            road = mask[v.r_ground :] if polys["road"] else None
            v.sample_atlas(sc.atlas, road, ground)
            if polys["kerb"]:
                assert sc.kerb is not None  # kerb polygons are only made when the road has kerbs
                if road is not None:
                    np.copyto(self._asphalt, ground)
                cv2.fillPoly(out, polys["kerb"], sc.kerb, cv2.LINE_AA, SHIFT)
                if road is not None:
                    cv2.copyTo(self._asphalt, road, ground)
        else:
            v.sample_ground(sc.terrain, ground)
            if polys["kerb"]:
                assert sc.kerb is not None  # kerb polygons are only made when the road has kerbs
                cv2.fillPoly(out, polys["kerb"], sc.kerb, cv2.LINE_AA, SHIFT)
            if polys["road"]:
                top = min(int(p[:, 1].min()) for p in polys["road"]) >> SHIFT
                v.sample_ground(sc.asphalt, self._asphalt, max(0, top - v.r_ground))
                cv2.copyTo(self._asphalt, mask[v.r_ground :], ground)
        if polys["line"]:
            cv2.fillPoly(out, polys["line"], sc.marking, cv2.LINE_AA, SHIFT)
            cv2.polylines(out, polys["thin"], True, sc.marking, 1, cv2.LINE_AA, SHIFT)
        if kept is not None:
            if tail is None:  # the road took a path that projects its points apart
                tail = v.project_ground(fwd_all[n * k :], left_all[n * k :])
            dashes = tail.reshape(-1, 4, 2)
            if kept is not True:
                dashes = dashes[kept]
            # (side, end) order to the vertex order: left start, left end, right end, right start
            dashes = np.take(dashes, _DASH_CORNERS, axis=1)
            # The stub wants a sequence of polygons; cv2 takes an (m, 4, 2) array as one.
            cv2.fillPoly(out, dashes, sc.centre, cv2.LINE_AA, SHIFT)  # type: ignore[call-overload]  # cv2 stubs

    def polygons(
        self, sc: Scene, fwd_all: np.ndarray, left_all: np.ndarray, n: int
    ) -> tuple[dict[str, list[np.ndarray]], np.ndarray | None]:
        """Projected, near-clipped road/marking/kerb polygons by role from the window's
        ``n`` rows of offset polylines in camera coordinates: the first ``n * K`` values of
        ``fwd_all`` and ``left_all`` (which may be changed); the points after them (the
        dashes, already cut) are projected with the road's when the road's fast path
        projects its points in one call, and returned (else None).

        Fast paths: along each polyline the points go from behind the near line to in front
        of it at most once (the usual case), so each polyline is clipped by one interpolated
        point; when every polyline crosses it between the same two window points (nearly
        always), the polygons are one gather of the projected points. Otherwise every
        polygon goes through the general clipper.
        """
        k = sc.n_lines
        fwd, left = fwd_all[: n * k].reshape(n, k), left_all[: n * k].reshape(n, k)
        v = self.view
        valid = fwd >= v.f_near
        col = valid[:, 0]
        first = int(col.argmax())
        if col[first] and all(col[first:].tolist()) and (valid == col[:, None]).all():
            return self._crossing_once(sc, fwd_all, left_all, n, first)
        roles = sc.roles
        polys: dict[str, list[np.ndarray]] = {"road": [], "line": [], "thin": [], "kerb": []}
        if n > 1 and not (valid[1:] >= valid[:-1]).all():
            layout = sc.layout(n)
            flat = np.stack([fwd.ravel()[layout.gather], left.ravel()[layout.gather]], axis=1)
            verts, counts = clip(flat, flat[:, 0] - v.f_near, layout)
            pts = v.project_ground(verts[:, 0], verts[:, 1])
            starts = np.concatenate([[0], np.cumsum(counts)])
            for role, a, b in zip(roles, starts[:-1], starts[1:], strict=True):
                if b - a >= 3:
                    polys[role].append(pts[a:b])
            return polys, None
        first = np.argmax(valid, axis=0)  # first point in front of the near line, per line
        alive = valid[-1]
        f_cut, l_cut = np.where(valid, fwd, v.f_near), left
        cut = np.flatnonzero(alive & (first > 0))
        if cut.size:  # move the last point behind the line onto it, along the polyline
            a = first[cut]
            f0, f1 = fwd[a - 1, cut], fwd[a, cut]
            t = (v.f_near - f0) / (f1 - f0)
            l_cut = left.copy()
            l_cut[a - 1, cut] = left[a - 1, cut] + t * (left[a, cut] - left[a - 1, cut])
        pts = v.project_ground(f_cut.ravel(), l_cut.ravel()).reshape(n, k, 2)
        begin = np.maximum(first - 1, 0)
        lines = [pts[begin[j] :, j] if alive[j] else None for j in range(k)]
        for role, (ja, jb) in zip(roles, sc.strips, strict=True):
            la, lb = lines[ja], lines[jb]
            if la is None or lb is None:
                continue
            poly = np.concatenate([la, lb[::-1]])
            if len(poly) >= 3:
                polys[role].append(poly)
        return polys, None

    def _crossing_once(
        self, sc: Scene, fwd_all: np.ndarray, left_all: np.ndarray, n: int, first: int
    ) -> tuple[dict[str, list[np.ndarray]], np.ndarray | None]:
        """The polygons when every polyline's points ``first:`` are in front of the near line
        and those before it behind: point ``first - 1`` of each is moved onto the line (as
        the per-polyline path does), the rest projected (with the points after the window's
        ``n`` rows, returned), and the strips gathered at once."""
        v = self.view
        k = sc.n_lines
        fwd, left = fwd_all[: n * k].reshape(n, k), left_all[: n * k].reshape(n, k)
        if first > 0:
            a = first - 1
            f0, f1 = fwd[a], fwd[first]
            t = (v.f_near - f0) / (f1 - f0)
            left[a] = left[a] + t * (left[first] - left[a])
            fwd[a] = v.f_near
        begin = max(first - 1, 0)
        m = n - begin
        polys: dict[str, list[np.ndarray]] = {"road": [], "line": [], "thin": [], "kerb": []}
        if m < 2:  # every strip would have fewer than three vertices
            return polys, None
        pts = v.project_ground(fwd_all[begin * k :], left_all[begin * k :])
        gather, bounds = sc.strip_gather(m)
        flat = pts[gather]
        for role, (a, b) in zip(sc.roles, bounds, strict=True):
            polys[role].append(flat[a:b])
        return polys, pts[m * k :]

    def cut_dashes(self, fwd: np.ndarray, left: np.ndarray) -> np.ndarray | bool | None:
        """Cut the dashes (m, 2 sides, 2 ends) in camera coordinates at the near line, in
        place: a side crossing it has its end behind moved onto it, along the side. Returns
        which dashes are drawn (a mask, True for all, None for none); those not drawn are
        moved onto the near line, so they project to finite points."""
        if len(fwd) == 0:
            return None
        f_near = self.view.f_near
        ahead = fwd >= f_near
        keep = np.logical_or.reduce(ahead.reshape(len(ahead), 4), axis=1)
        kept = keep.tolist()  # a handful: Python's any/all cost less than numpy's here
        if not any(kept):
            fwd.fill(f_near)
            return None
        part = ahead[..., 0] != ahead[..., 1]  # (m, 2) side crossing the near line
        if any(part.ravel().tolist()):
            f0, f1 = fwd[..., 0], fwd[..., 1]
            t = np.where(part, (f_near - f0) / np.where(part, f1 - f0, 1.0), 0.0)
            behind = ~ahead & part[..., None]
            lcut = left[..., 0] + t * (left[..., 1] - left[..., 0])
            np.copyto(left, lcut[..., None], where=behind)
            np.maximum(fwd, f_near, out=fwd)  # the ends behind (and nothing else) onto the line
        elif not all(kept):
            fwd[~keep] = f_near
        return True if all(kept) else keep
