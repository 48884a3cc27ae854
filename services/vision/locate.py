"""Query phase (Sec. 3.2.2): where is the trained object in the current frame, and how must the camera move.

1. template matching (cv2.matchTemplate, normalised cross-correlation over a few scales, on a half-size
   image) of the training template against the current frame finds the *valid area*;
2. FAST/ORB keypoints in the valid area are matched to the model's descriptors;
3. PnP RANSAC gives the current camera pose relative to the object ``c_T_o``; the inliers are refined to
   sub-pixel by NCC against the training image and the pose polished with Levenberg-Marquardt;
4. Eq. 15: the displacement to the desired pose ``c_T_cd = c_T_o * (cd_T_o)^-1``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.vision import se3
from services.vision.features import OrbFast, check_frame, match_ratio, rect_mask, refine_subpixel, to_gray
from services.vision.stereo_model import ObjectModel
from shared.errors import NotFound, TooFewMatches, ValidationFailed

MIN_TEMPLATE_SCORE = 0.4
MIN_INLIERS = 20
REFINE_HALF_PX = 7  # half size of the NCC patch refining query keypoints against the training image
TEMPLATE_SCALES = (0.8, 0.9, 1.0, 1.12, 1.25)
TEMPLATE_ANGLES = (0.0, -3.0, 3.0, -6.0, 6.0, -9.0, 9.0, -12.0, 12.0)


@dataclass
class Location:
    """Result of one query: the pose, the displacement of Eq. 15 and how well it is supported."""

    c_T_o: np.ndarray
    c_T_cd: np.ndarray
    n_matches: int
    n_inliers: int
    rms_px: float
    template_score: float
    valid_area: tuple[int, int, int, int]

    @property
    def residual(self) -> tuple[float, float]:
        """(|translation| [m], rotation [deg]) still to go to the desired pose."""
        return se3.magnitude(self.c_T_cd)


def find_valid_area(gray: np.ndarray, template: np.ndarray, min_score: float = MIN_TEMPLATE_SCORE,
                    scales: tuple[float, ...] = TEMPLATE_SCALES, angles: tuple[float, ...] = TEMPLATE_ANGLES,
                    margin: float = 0.25, factor: float = 0.25) -> tuple[tuple[int, int, int, int], float]:
    """Best NCC match of ``template`` in ``gray`` over scales and in-plane rotations: (area, score).

    Matching runs on images reduced by ``factor`` (faster, and tolerant to the perspective change of a
    few cm / degrees). The area is the matched box expanded by ``margin``. Raises NotFound when no
    scale/rotation reaches ``min_score`` (object absent, occluded or unrecognisable).
    """
    small = cv2.resize(gray, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
    if float(template.std()) < 1.0:
        raise ValidationFailed("expected a textured template, the trained template is flat")
    best = (-1.0, 0, 0, 0, 0)
    for s in scales:
        t = cv2.resize(template, None, fx=factor * s, fy=factor * s, interpolation=cv2.INTER_AREA)
        th, tw = t.shape
        if tw < 8 or th < 8 or tw >= small.shape[1] or th >= small.shape[0]:
            continue
        for a in angles:
            if a == 0:
                res = cv2.matchTemplate(small, t, cv2.TM_CCOEFF_NORMED)
            else:
                M = cv2.getRotationMatrix2D((tw / 2, th / 2), a, 1.0)
                tr = cv2.warpAffine(t, M, (tw, th))
                mk = cv2.warpAffine(np.full(t.shape, 255, np.uint8), M, (tw, th), flags=cv2.INTER_NEAREST)
                res = cv2.matchTemplate(small, tr, cv2.TM_CCOEFF_NORMED, mask=mk)
                res[~np.isfinite(res)] = -1.0
            _, score, _, (x, y) = cv2.minMaxLoc(res)
            if score > best[0]:
                best = (float(score), x / factor, y / factor, tw / factor, th / factor)
    score, x, y, w, h = best
    if score < min_score:
        raise NotFound(f"expected the trained template in the frame (NCC >= {min_score:.2f}), best match {score:.2f}: "
                       "object not found", reason="template", score=score)
    mx, my = w * margin, h * margin
    H, W = gray.shape[:2]
    x0, y0 = int(max(x - mx, 0)), int(max(y - my, 0))
    x1, y1 = int(min(x + w + mx, W)), int(min(y + h + my, H))
    return (x0, y0, x1 - x0, y1 - y0), score


def locate_object(image: np.ndarray, K: np.ndarray, model: ObjectModel, dist: np.ndarray | None = None,
                  detector: OrbFast | None = None, min_inliers: int = MIN_INLIERS) -> Location:
    """Current camera pose relative to the trained object and the displacement to the desired pose."""
    gray = to_gray(image)
    K = np.asarray(K, float).reshape(3, 3)
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    check_frame(gray, "frame")
    area, score = find_valid_area(gray, model.template)
    x, y, w, h = area
    check_frame(gray[y:y + h, x:x + w], "valid area")
    kp = (detector or OrbFast(n_features=2500))(gray, rect_mask(gray.shape, area))
    pairs = match_ratio(model.desc, kp.desc, ratio=0.8)
    if len(pairs) < min_inliers:
        raise TooFewMatches(f"expected at least {min_inliers} keypoint matches with the trained model, got {len(pairs)}",
                            matches=len(pairs))
    P = model.points_o[pairs[:, 0]].astype(np.float64)
    uv = kp.pts[pairs[:, 1]].astype(np.float64)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(P, uv, K, dist, iterationsCount=300, reprojectionError=3.0,
                                             confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
    n_in = 0 if inl is None else len(inl)
    if not ok or n_in < min_inliers:
        raise TooFewMatches(f"expected at least {min_inliers} PnP inliers, got {n_in} of {len(pairs)} matches",
                            matches=len(pairs), inliers=n_in)
    inl = inl.ravel()
    # sub-pixel refinement of the inliers against the training image, then LM on the refined set
    src = model.pts_left[pairs[inl, 0]]
    ref, good = refine_subpixel(model.train_gray, src, gray, uv[inl], half=REFINE_HALF_PX, search=2, min_score=0.7)
    P_in, uv_in = (P[inl][good], ref[good]) if good.sum() >= min_inliers else (P[inl], uv[inl])
    rvec, tvec = cv2.solvePnPRefineLM(P_in, uv_in, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(P_in, rvec, tvec, K, dist)
    err = np.linalg.norm(proj.reshape(-1, 2) - uv_in, axis=1)
    keep = err < 1.5
    if keep.sum() < min_inliers:
        raise TooFewMatches(f"expected at least {min_inliers} consistent inliers after refinement, got {int(keep.sum())}",
                            matches=len(pairs), inliers=int(keep.sum()))
    rvec, tvec = cv2.solvePnPRefineLM(P_in[keep], uv_in[keep], K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(P_in[keep], rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - uv_in[keep]) ** 2, axis=1))))
    c_T_o = se3.from_rvec(rvec, tvec)
    if c_T_o[2, 3] <= 0:
        raise NotFound("expected the object in front of the camera, PnP put it behind: rejected", reason="pose")
    c_T_cd = c_T_o @ se3.inv(model.cd_T_o)  # Eq. 15
    return Location(c_T_o, c_T_cd, len(pairs), int(keep.sum()), rms, score, area)
