"""2D template matching for screws and screw holes (end of Sec. 3.2.2), in image and cell coordinates.

A template is a small image of one screw head or hole, cropped from a taught view (:func:`crop_template`)
or drawn (:func:`hole_template`). Every occurrence above a normalised-correlation threshold is returned
(multi-scale, non-maximum suppression, sub-pixel peak), then back-projected to the cell with a depth image
(sampled robustly around the hit) or by intersecting the viewing ray with a known plane (table, door face).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.errors import NotFound, ValidationFailed
from services.vision.camera import PinholeCamera
from services.vision.features import check_frame, to_gray


@dataclass(frozen=True)
class TemplateHit:
    """One occurrence: pixel centre (u, v), NCC score, the template scale, and its cell position if known."""

    u: float
    v: float
    score: float
    scale: float
    xyz: np.ndarray | None = None


def crop_template(image: np.ndarray, center_uv: tuple[float, float], half_px: int) -> np.ndarray:
    """A square template of side 2*half_px+1 around a pixel (e.g. one screw an operator pointed at)."""
    g = to_gray(image)
    u, v = int(round(center_uv[0])), int(round(center_uv[1]))
    if half_px < 3 or u - half_px < 0 or v - half_px < 0 or u + half_px >= g.shape[1] or v + half_px >= g.shape[0]:
        raise ValidationFailed(f"expected a template window of half size >= 3 inside the image around ({u}, {v}), got half {half_px}")
    return g[v - half_px:v + half_px + 1, u - half_px:u + half_px + 1].copy()


def hole_template(radius_px: float, ring_px: float = 0.0, size_factor: float = 2.2, hole: int = 15,
                  ring: int = 120, face: int = 215) -> np.ndarray:
    """A drawn template of a dark hole (optionally in a ring) on a light face."""
    if radius_px < 2:
        raise ValidationFailed(f"expected a hole radius of at least 2 px, got {radius_px}")
    outer = max(radius_px, ring_px)
    half = int(np.ceil(outer * size_factor / 2 * 2))
    t = np.full((2 * half + 1, 2 * half + 1), face, np.uint8)
    c = (half, half)
    if ring_px > radius_px:
        cv2.circle(t, c, int(round(ring_px)), ring, -1, cv2.LINE_AA)
    cv2.circle(t, c, int(round(radius_px)), hole, -1, cv2.LINE_AA)
    return t


def _subpixel(res: np.ndarray, x: int, y: int) -> tuple[float, float]:
    def peak(a: float, b: float, c: float) -> float:
        d = a - 2 * b + c
        return 0.0 if abs(d) < 1e-12 else float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))
    ox = peak(res[y, x - 1], res[y, x], res[y, x + 1]) if 0 < x < res.shape[1] - 1 else 0.0
    oy = peak(res[y - 1, x], res[y, x], res[y + 1, x]) if 0 < y < res.shape[0] - 1 else 0.0
    return x + ox, y + oy


def match_all(image: np.ndarray, template: np.ndarray, threshold: float = 0.75, max_hits: int = 50,
              scales: tuple[float, ...] = (0.85, 1.0, 1.15), min_distance_px: float | None = None) -> list[TemplateHit]:
    """All occurrences of ``template`` with NCC >= threshold, strongest first, centres in pixels."""
    gray = to_gray(image)
    template = to_gray(template)
    if not 0.0 < threshold < 1.0:
        raise ValidationFailed(f"expected a threshold in (0, 1), got {threshold}")
    if float(template.std()) < 2.0:
        raise ValidationFailed("expected a template with contrast, got a flat patch")
    check_frame(gray, "frame")
    cands: list[TemplateHit] = []
    for s in scales:
        t = cv2.resize(template, None, fx=s, fy=s, interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
        th, tw = t.shape
        if th >= gray.shape[0] or tw >= gray.shape[1]:
            continue
        res = cv2.matchTemplate(gray, t, cv2.TM_CCOEFF_NORMED)
        res[~np.isfinite(res)] = -1
        # local maxima above threshold
        dil = cv2.dilate(res, np.ones((5, 5), np.uint8))
        ys, xs = np.nonzero((res >= threshold) & (res >= dil))
        for x, y in zip(xs, ys):
            sx, sy = _subpixel(res, int(x), int(y))
            cands.append(TemplateHit(sx + (tw - 1) / 2, sy + (th - 1) / 2, float(res[y, x]), s))
    cands.sort(key=lambda h: -h.score)
    md = min_distance_px if min_distance_px is not None else 0.6 * max(template.shape)
    hits: list[TemplateHit] = []
    for c in cands:
        if all((c.u - h.u) ** 2 + (c.v - h.v) ** 2 >= md ** 2 for h in hits):
            hits.append(c)
            if len(hits) >= max_hits:
                break
    return hits


def locate_hits(hits: list[TemplateHit], camera: PinholeCamera, depth: np.ndarray | None = None,
                plane: tuple[np.ndarray, np.ndarray] | None = None, window: int = 2) -> list[TemplateHit]:
    """Cell (world) coordinates of template hits: from a depth image registered to ``camera`` (median of a
    small window, ignoring invalid pixels) or from a plane (point, normal) in world coordinates."""
    if depth is None and plane is None:
        raise ValidationFailed("expected a depth image or a plane (point, normal) to place the hits in the cell")
    out = []
    for h in hits:
        if depth is not None:
            if depth.shape != (camera.height, camera.width):
                raise ValidationFailed(f"expected a depth image of {camera.height}x{camera.width}, got {depth.shape}")
            u, v = int(round(h.u)), int(round(h.v))
            win = depth[max(v - window, 0):v + window + 1, max(u - window, 0):u + window + 1]
            win = win[np.isfinite(win) & (win > 0)]
            if win.size == 0:
                raise NotFound(f"expected valid depth around the hit at ({h.u:.1f}, {h.v:.1f}), got none", reason="depth")
            xyz = camera.backproject(np.array([[h.u, h.v]]), np.array([np.median(win)]))[0]
        else:
            xyz = camera.intersect_plane(np.array([[h.u, h.v]]), plane[0], plane[1])[0]  # type: ignore[index]
        out.append(TemplateHit(h.u, h.v, h.score, h.scale, xyz))
    return out


def find_templates(image: np.ndarray, template: np.ndarray, camera: PinholeCamera, depth: np.ndarray | None = None,
                   plane: tuple[np.ndarray, np.ndarray] | None = None, threshold: float = 0.75,
                   max_hits: int = 50, expected: int | None = None) -> list[TemplateHit]:
    """Template occurrences in image and cell coordinates; NotFound if fewer than ``expected`` (or none)."""
    hits = match_all(image, template, threshold, max_hits)
    need = 1 if expected is None else expected
    if len(hits) < need:
        raise NotFound(f"expected at least {need} template occurrence(s) with NCC >= {threshold:.2f}, found {len(hits)}",
                       reason="template", found=len(hits))
    if expected is not None:
        hits = hits[:expected]
    return locate_hits(hits, camera, depth, plane)
