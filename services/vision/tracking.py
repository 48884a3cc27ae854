"""Marker-free tool tracking for winding demonstrations (Sec. 4.2.1): stereo frames -> (t, x, y) rows.

Per view: the tool is the moving foreground above the static cell. Background subtraction runs on a
frame subsampled by ``1/scale`` to find the foreground box cheaply; inside that box, at full resolution,
the foreground pixels nearest the peg-grid plane (extreme along the image direction of world "down")
form the tool tip. Left and right tips are triangulated and the point is projected onto the peg-grid
plane, giving (t, x, y) in cell coordinates, ready for pole selection.

Streams from two free-running cameras are not synchronised (each camera renders or exposes on its own
clock, and frame counters of different cameras do not correspond): :class:`TipSync` pairs the tip of
every frame of either view with the other view's tip *interpolated* to that frame's time stamp from the
two frames around it, so a moving tool is triangulated from image points of the same instant (and the
trajectory gets a sample per frame of either camera).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from services.vision.camera import PinholeCamera, StereoRig
from shared.errors import NotFound, ValidationFailed


@dataclass(frozen=True)
class TrackerConfig:
    scale: float = 0.25  # detection resolution factor
    diff_threshold: int = 40  # summed |RGB - background| that counts as foreground
    min_pixels: int = 20  # full-resolution foreground pixels needed in a view
    tip_radius_m: float = 0.012  # size of the tool's tip (sets the band of "lowest" pixels used)
    max_epipolar_px: float = 6.0  # left/right tip consistency; above: the frame's sample is dropped
    blob_gap_px: int = 2  # subsampled pixels: foreground parts this close are one blob (tool behind a peg)


_SUM3 = np.ones((1, 3), np.float32)


def _diff_sum(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel sum over channels of |a - b| (float32), with OpenCV's vectorised kernels."""
    return cv2.transform(cv2.absdiff(a, b), _SUM3)


def _subsample(img: np.ndarray, step: int) -> np.ndarray:
    """Every ``step``-th pixel (nearest-neighbour resize: OpenCV's kernel beats a strided numpy copy)."""
    h, w = img.shape[:2]
    return cv2.resize(img, ((w + step - 1) // step, (h + step - 1) // step), interpolation=cv2.INTER_NEAREST)


def _fg_small(img: np.ndarray, bg_small: np.ndarray, step: int, thr: int) -> np.ndarray:
    return _diff_sum(_subsample(img, step), bg_small) > thr


class ToolTracker:
    """Tracks the demonstration tool seen by a fixed stereo pair against empty-cell background frames."""

    def __init__(self, rig: StereoRig, background_left: np.ndarray, background_right: np.ndarray,
                 plane_point: np.ndarray, plane_normal: np.ndarray | None = None,
                 config: TrackerConfig | None = None) -> None:
        self.rig, self.cfg = rig, config or TrackerConfig()
        for name, bg, cam in (("left", background_left, rig.left), ("right", background_right, rig.right)):
            if bg.shape != (cam.height, cam.width, 3) or bg.dtype != np.uint8:
                raise ValidationFailed(f"expected a {cam.width}x{cam.height} RGB uint8 {name} background, got {bg.shape} {bg.dtype}")
        self.bg = (background_left, background_right)
        self.step = max(1, int(round(1.0 / self.cfg.scale)))
        self.bg_small = tuple(_subsample(b, self.step) for b in self.bg)
        self.plane_point = np.asarray(plane_point, float)
        n = np.array([0.0, 0.0, 1.0]) if plane_normal is None else np.asarray(plane_normal, float)
        self.plane_normal = n / np.linalg.norm(n)
        self.world_T_left = rig.left.world_T_camera
        self._prev_tip: list[np.ndarray | None] = [None, None]  # per view, for choosing among blobs

    def _foreground(self, img: np.ndarray, view: int, cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray] | None:
        """Full-resolution foreground pixel coordinates (us, vs), found via the subsampled mask's box."""
        cfg = self.cfg
        fg = _fg_small(img, self.bg_small[view], self.step, cfg.diff_threshold)
        ys, xs = np.nonzero(fg)
        if len(xs) < 2:
            return None
        ys, xs = self._tool_blob(fg, ys, xs, view)
        inv, pad = self.step, 3
        x0, x1 = int(max((xs.min() - pad) * inv, 0)), int(min((xs.max() + 1 + pad) * inv, cam.width))
        y0, y1 = int(max((ys.min() - pad) * inv, 0)), int(min((ys.max() + 1 + pad) * inv, cam.height))
        roi = _diff_sum(img[y0:y1, x0:x1], self.bg[view][y0:y1, x0:x1])  # row-strided views: no copies
        vs, us = np.nonzero(roi > cfg.diff_threshold)
        if len(us) < cfg.min_pixels:
            return None
        return (us + x0).astype(float), (vs + y0).astype(float)

    def _tool_blob(self, fg: np.ndarray, ys: np.ndarray, xs: np.ndarray, view: int) -> tuple[np.ndarray, np.ndarray]:
        """The subsampled foreground pixels of the tool when the foreground has several blobs (something
        else changed since the background was taken, e.g. the arm settled after the previous job): the
        blob nearest the tip of the previous frame in this view, else the largest. Blobs are taken on the
        mask dilated by ``blob_gap_px`` so a tool cut in two by a peg in front of it stays one."""
        g = self.cfg.blob_gap_px
        grown = cv2.dilate(fg.astype(np.uint8), np.ones((2 * g + 1, 2 * g + 1), np.uint8)) if g else fg.astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(grown, connectivity=8)
        if n <= 2:
            return ys, xs
        lab = labels[ys, xs]
        prev = self._prev_tip[view]
        if prev is not None:
            p = prev / self.step
            x0, y0 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_TOP]
            x1, y1 = x0 + stats[1:, cv2.CC_STAT_WIDTH], y0 + stats[1:, cv2.CC_STAT_HEIGHT]
            dx = np.maximum(np.maximum(x0 - p[0], p[0] - x1), 0)
            dy = np.maximum(np.maximum(y0 - p[1], p[1] - y1), 0)
            best = 1 + int(np.argmin(np.hypot(dx, dy)))
        else:
            counts = np.bincount(lab, minlength=n)
            best = int(np.argmax(counts[1:])) + 1
        sel = lab == best
        return ys[sel], xs[sel]

    def _tip_band(self, us: np.ndarray, vs: np.ndarray, cam: PinholeCamera) -> np.ndarray:
        """Mask of the foreground pixels nearest the plane: within one tip size of the extreme pixel along
        the image direction of world "down" near the blob."""
        c = np.array([[us.mean(), vs.mean()]])
        p = cam.intersect_plane(c, self.plane_point, self.plane_normal)[0]
        a, b = cam.project(np.stack([p + 0.1 * self.plane_normal, p]))
        down = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        depth = float((cam.camera_T_world[:3, :3] @ p + cam.camera_T_world[:3, 3])[2])
        band = 2.0 * self.cfg.tip_radius_m * cam.K[0, 0] / max(depth, 1e-3)
        proj = us * down[0] + vs * down[1]
        return proj >= proj.max() - band

    def _tip(self, img: np.ndarray, view: int, cam: PinholeCamera) -> np.ndarray | None:
        """Image position of the tool tip in one view (centroid of the band nearest the plane)."""
        fg = self._foreground(img, view, cam)
        if fg is None:
            self._prev_tip[view] = None
            return None
        us, vs = fg
        sel = self._tip_band(us, vs, cam)
        tip = np.array([us[sel].mean(), vs[sel].mean()])
        self._prev_tip[view] = tip
        return tip

    def tip(self, img: np.ndarray, view: int) -> np.ndarray | None:
        """Image position (u, v) of the tool tip in view 0 (left) or 1 (right), None when no tool is seen."""
        if view not in (0, 1):
            raise ValidationFailed(f"expected view 0 (left) or 1 (right), got {view}")
        return self._tip(img, view, self.rig.left if view == 0 else self.rig.right)

    def locate(self, left: np.ndarray, right: np.ndarray) -> np.ndarray | None:
        """Tool point (x, y, z) in the world for one stereo pair, or None when not seen in both views."""
        pl = self._tip(left, 0, self.rig.left)
        pr = self._tip(right, 1, self.rig.right) if pl is not None else None
        return self.triangulate_tips(pl, pr)

    def triangulate_tips(self, pl: np.ndarray | None, pr: np.ndarray | None) -> np.ndarray | None:
        """World point of a left and a right tip position (None if either is missing or they are not
        consistent with the epipolar geometry)."""
        if pl is None or pr is None:
            return None
        if self.rig.epipolar_distance(pl[None], pr[None])[0] > self.cfg.max_epipolar_px:
            return None
        P = self.rig.triangulate(pl[None], pr[None])[0]
        return self.world_T_left[:3, :3] @ P + self.world_T_left[:3, 3]

    def project_to_plane(self, xyz: np.ndarray) -> np.ndarray:
        """Orthogonal projection onto the peg-grid plane; returns the world (x, y) of the projected point."""
        n = self.plane_normal
        q = xyz - ((xyz - self.plane_point) @ n) * n
        return q[:2]

    def track(self, frames: Iterable[tuple[float, np.ndarray, np.ndarray]]) -> np.ndarray:
        """(N, 3) rows (t, x, y) for the stereo pairs in which the tool was seen."""
        rows = []
        for t, left, right in frames:
            p = self.locate(left, right)
            if p is not None:
                rows.append((t, *self.project_to_plane(p)))
        if not rows:
            raise NotFound("expected the tool in the demonstration frames, no stereo pair showed a foreground tool",
                           reason="tool")
        return np.asarray(rows, float)


@dataclass
class TipSync:
    """Pairs the tips of two free-running views by time: every frame of either view gives a sample at
    its own stamp, with the other view's tip interpolated to that stamp.

    ``add(view, stamp_ns, tip)`` takes each view's tip (None when the tool was not seen) in arrival order
    and returns the samples it could resolve as ``(stamp_ns, left_tip, right_tip)``. The other view's tip
    is linear in time between its two samples around the stamp, or that view's own sample when one is
    within ``exact_ns`` (then the two frames make one sample, not two); it is None when the tool was
    missing in one of them or they are more than ``max_gap_ns`` apart. A sample is resolved as soon as the
    other view has a sample at or after its stamp; one that falls out of the ``keep`` most recent samples
    before that (the other stream stalled) is resolved as unmatched. Samples can be returned slightly out
    of time order (sort by stamp).
    """

    max_gap_ns: int = 400_000_000
    exact_ns: int = 2_000_000
    keep: int = 16
    _buf: tuple = field(default_factory=lambda: ([], []))  # per view: [stamp, tip, resolved]

    def add(self, view: int, stamp_ns: int, tip: np.ndarray | None) -> list[tuple[int, np.ndarray | None, np.ndarray | None]]:
        if view not in (0, 1):
            raise ValidationFailed(f"expected view 0 (left) or 1 (right), got {view}")
        buf = self._buf[view]
        buf.append([int(stamp_ns), None if tip is None else np.asarray(tip, float), False])
        buf.sort(key=lambda e: e[0])  # out-of-order delivery
        out: list[tuple[int, np.ndarray | None, np.ndarray | None]] = []
        for v in (0, 1):
            for e in self._buf[v]:
                if e[2]:
                    continue
                other = self._other_at(1 - v, e[0])
                if other is False:
                    break  # later samples of this view wait too
                e[2] = True
                if isinstance(other, list):  # the other view's own frame at (almost) the same instant
                    if other[2]:
                        continue  # already paired with this one or resolved on its own: one sample
                    other[2] = True
                    other = other[1]
                out.append((e[0], e[1], other) if v == 0 else (e[0], other, e[1]))
        for v in (0, 1):
            b = self._buf[v]
            while len(b) > self.keep:
                e = b.pop(0)
                if not e[2]:
                    out.append((e[0], e[1], None) if v == 0 else (e[0], None, e[1]))
        return out

    def _other_at(self, view: int, t: int) -> np.ndarray | None | bool | list:
        """The other view at time t: its sample entry within ``exact_ns`` (a list), an interpolated tip,
        None (unmatched), or False while that view has no sample at or after t yet."""
        R = self._buf[view]
        if not R:
            return False
        near = min(R, key=lambda e: abs(e[0] - t))
        if abs(near[0] - t) <= self.exact_ns:
            return near
        if R[-1][0] < t:
            return False
        after = next(i for i, e in enumerate(R) if e[0] >= t)
        if after == 0:
            return None  # older than every buffered sample of the other view
        (t0, p0, _), (t1, p1, _) = R[after - 1], R[after]
        if p0 is None or p1 is None or t1 - t0 > self.max_gap_ns:
            return None
        a = (t - t0) / (t1 - t0)
        return (1 - a) * p0 + a * p1
