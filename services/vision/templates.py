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

from services.vision.camera import PinholeCamera
from services.vision.features import check_frame, to_gray
from shared.errors import NotFound, ValidationFailed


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


def projected_disc_template(camera: PinholeCamera, center: np.ndarray, normal: np.ndarray, radius_m: float,
                            margin_px: int = 3, inside: int = 15, outside: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A drawn template of a circular hole as the camera sees it (an ellipse under perspective).

    Returns (template, offset) where offset is the pixel of the hole centre inside the template.
    """
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    a = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    rim = center + radius_m * (np.outer(np.cos(ang), a) + np.outer(np.sin(ang), b))
    uv = camera.project(rim)
    c_uv = camera.project(center[None])[0]
    if np.isnan(uv).any():
        raise ValidationFailed("expected the hole in front of the camera")
    lo = np.floor(uv.min(axis=0)).astype(int) - margin_px
    hi = np.ceil(uv.max(axis=0)).astype(int) + margin_px
    size = hi - lo + 1
    t = np.full((size[1], size[0]), outside, np.uint8)
    # 8x supersampled polygon for a smooth rim
    S = 8
    big = np.full((size[1] * S, size[0] * S), outside, np.uint8)
    pts = np.round((uv - lo + 0.5) * S - 0.5).astype(np.int32)
    cv2.fillPoly(big, [pts], inside, cv2.LINE_AA)
    t = cv2.resize(big, (size[0], size[1]), interpolation=cv2.INTER_AREA)
    return t, c_uv - lo


def refine_near(image: np.ndarray, template: np.ndarray, offset: np.ndarray, predicted_uv: np.ndarray,
                search_px: int = 8, threshold: float = 0.6) -> TemplateHit:
    """Best NCC match of ``template`` within ``search_px`` of a predicted position (coarse-to-fine:
    the object pose predicts where a screw or hole is, the template fixes it to sub-pixel)."""
    gray = to_gray(image)
    th, tw = template.shape
    x0 = int(round(predicted_uv[0] - offset[0])) - search_px
    y0 = int(round(predicted_uv[1] - offset[1])) - search_px
    if x0 < 0 or y0 < 0 or x0 + tw + 2 * search_px > gray.shape[1] or y0 + th + 2 * search_px > gray.shape[0]:
        raise NotFound(f"expected the predicted feature at ({predicted_uv[0]:.0f}, {predicted_uv[1]:.0f}) inside the image",
                       reason="outside")
    win = gray[y0:y0 + th + 2 * search_px, x0:x0 + tw + 2 * search_px]
    res = cv2.matchTemplate(win, template, cv2.TM_CCOEFF_NORMED)
    _, score, _, (bx, by) = cv2.minMaxLoc(res)
    if score < threshold:
        raise NotFound(f"expected the template near ({predicted_uv[0]:.0f}, {predicted_uv[1]:.0f}) with NCC >= "
                       f"{threshold:.2f}, best {score:.2f}", reason="template", score=float(score))
    sx, sy = _subpixel(res, bx, by)
    return TemplateHit(x0 + sx + offset[0], y0 + sy + offset[1], float(score), 1.0)


def find_holes_on_object(image: np.ndarray, camera: PinholeCamera, world_T_object: np.ndarray,
                         holes_local: np.ndarray, radius_m: float, search_px: int = 8,
                         threshold: float = 0.6) -> list[TemplateHit]:
    """Screw holes of a located object: predicted from its pose, fixed by a drawn hole template, placed in
    the cell on the object's face (holes_local: (N, 3) in the object frame, on its z = const face)."""
    T = np.asarray(world_T_object, float)
    n = T[:3, 2]
    out = []
    for h in np.asarray(holes_local, float).reshape(-1, 3):
        c = T[:3, :3] @ h + T[:3, 3]
        tmpl, off = projected_disc_template(camera, c, n, radius_m)
        hit = refine_near(image, tmpl, off, camera.project(c[None])[0], search_px, threshold)
        out.extend(locate_hits([hit], camera, plane=(c, n)))
    return out
