"""Image checks, FAST keypoints with ORB descriptors, descriptor matching and sub-pixel match refinement.

Frame checks turn dark, blurred or featureless frames into a clear :class:`shared.errors.NotFound`
instead of letting them produce a wrong pose downstream.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from shared.errors import NotFound, ValidationFailed

MIN_MEAN_INTENSITY = 20.0  # below: the frame is too dark to trust
MIN_SHARPNESS = 30.0  # variance of the Laplacian inside the region; below: too blurred


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 mono view of an RGB (HxWx3) or mono (HxW) uint8 image; anything else is rejected."""
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise ValidationFailed(f"expected a uint8 image, got {type(image).__name__} {getattr(image, 'dtype', '')}")
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2:
        return image
    raise ValidationFailed(f"expected an HxWx3 RGB or HxW mono image, got shape {image.shape}")


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian: a standard focus measure (low for blurred or flat images)."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def check_frame(gray: np.ndarray, what: str = "frame") -> None:
    """Raise NotFound when a frame (or region) is too dark or too blurred to locate anything in it."""
    mean = float(gray.mean())
    if mean < MIN_MEAN_INTENSITY:
        raise NotFound(f"expected a lit {what} (mean intensity >= {MIN_MEAN_INTENSITY:.0f}), got {mean:.1f}: too dark",
                       reason="dark", mean_intensity=mean)
    s = sharpness(gray)
    if s < MIN_SHARPNESS:
        raise NotFound(f"expected a sharp {what} (Laplacian variance >= {MIN_SHARPNESS:.0f}), got {s:.1f}: blurred or empty",
                       reason="blurred", sharpness=s)


@dataclass
class Keypoints:
    """Pixel positions (N, 2) and ORB descriptors (N, 32) uint8."""

    pts: np.ndarray
    desc: np.ndarray
    octave: np.ndarray

    def __len__(self) -> int:
        return len(self.pts)


class OrbFast:
    """FAST detection (ORB's FAST-score mode) with ORB descriptors on a small pyramid."""

    def __init__(self, n_features: int = 1500, fast_threshold: int = 12, n_levels: int = 3, scale: float = 1.2) -> None:
        self.orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=scale, nlevels=n_levels, edgeThreshold=19,
                                  patchSize=19, scoreType=cv2.ORB_FAST_SCORE, fastThreshold=fast_threshold)

    def __call__(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Keypoints:
        kps, desc = self.orb.detectAndCompute(gray, mask)
        if desc is None or not kps:
            return Keypoints(np.zeros((0, 2)), np.zeros((0, 32), np.uint8), np.zeros(0, int))
        return Keypoints(np.array([k.pt for k in kps], float), desc, np.array([k.octave for k in kps], int))


def rect_mask(shape: tuple[int, ...], roi: tuple[int, int, int, int]) -> np.ndarray:
    """uint8 mask that is 255 inside roi = (x, y, w, h), clipped to the image."""
    m = np.zeros(shape[:2], np.uint8)
    x, y, w, h = roi
    m[max(y, 0):max(y + h, 0), max(x, 0):max(x + w, 0)] = 255
    return m


def match_ratio(desc_a: np.ndarray, desc_b: np.ndarray, ratio: float = 0.8) -> np.ndarray:
    """(M, 2) index pairs a->b passing Lowe's ratio test and a mutual (cross) check, Hamming distance."""
    if len(desc_a) < 2 or len(desc_b) < 2:
        return np.zeros((0, 2), int)
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    knn = bf.knnMatch(desc_a, desc_b, k=2)
    fwd = {}
    for m in knn:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance:
            fwd[m[0].queryIdx] = m[0].trainIdx
    back = bf.match(desc_b, desc_a)
    best_back = {m.queryIdx: m.trainIdx for m in back}
    pairs = [(a, b) for a, b in fwd.items() if best_back.get(b) == a]
    return np.array(pairs, int).reshape(-1, 2)


def refine_subpixel(src: np.ndarray, src_pts: np.ndarray, dst: np.ndarray, dst_pts: np.ndarray,
                    half: int = 7, search: int = 3, min_score: float = 0.8) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``dst_pts`` to sub-pixel accuracy by NCC of the patch around each ``src_pts`` in ``src``.

    Returns (refined dst points, ok mask); a match is dropped when its best NCC is below ``min_score``
    or its peak lies on the search border (the patch did not really match there).
    """
    out = np.asarray(dst_pts, float).copy()
    ok = np.zeros(len(out), bool)
    H, W = dst.shape[:2]
    h2, w2 = src.shape[:2]
    for i, ((su, sv), (du, dv)) in enumerate(zip(src_pts, dst_pts)):
        su, sv, du, dv = int(round(su)), int(round(sv)), int(round(du)), int(round(dv))
        if not (half <= su < w2 - half and half <= sv < h2 - half and half + search <= du < W - half - search
                and half + search <= dv < H - half - search):
            continue
        patch = src[sv - half:sv + half + 1, su - half:su + half + 1]
        win = dst[dv - half - search:dv + half + search + 1, du - half - search:du + half + search + 1]
        res = cv2.matchTemplate(win, patch, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(res)
        if best < min_score or not (0 < bx < res.shape[1] - 1 and 0 < by < res.shape[0] - 1):
            continue
        def peak(a: float, b: float, c: float) -> float:
            d = a - 2 * b + c
            return 0.0 if abs(d) < 1e-12 else 0.5 * (a - c) / d
        ox = peak(res[by, bx - 1], res[by, bx], res[by, bx + 1])
        oy = peak(res[by - 1, bx], res[by, bx], res[by + 1, bx])
        # the patch centre sits at (su, sv); a sub-pixel src point shifts the correspondence with it
        out[i] = (du - search + bx + ox + (src_pts[i][0] - su), dv - search + by + oy + (src_pts[i][1] - sv))
        ok[i] = True
    return out, ok
