"""Training phase (Sec. 3.2.2): a sparse 3D model of an object region from one stereo pair, no CAD.

1. stereo template: the region of interest (ROI) of the left image (kept for the query's template match);
2. FAST keypoints with ORB descriptors in the left ROI and the right image;
3. left-right matching: ratio test + mutual check + epipolar distance, then sub-pixel NCC refinement of
   the right points;
4. triangulation (cv2.triangulatePoints) into the desired camera frame ``cd`` (left camera at training);
5. object frame: origin at the centroid of the dominant plane's points (RANSAC), z = plane normal
   towards the camera, x = the camera's x axis projected on that plane;
6. virtual visual servoing: the pose ``cd_T_o`` refined by Gauss-Newton/LM on the reprojection error of the
   model in both training views (:func:`vvs_stereo`), the residual reported.

Teaching an unknown object is this step again on a new ROI.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from services.vision import se3
from services.vision.camera import StereoRig
from services.vision.features import OrbFast, check_frame, match_ratio, rect_mask, refine_subpixel, to_gray
from shared.errors import DecodeError, NotConverged, NotFound, TooFewMatches, ValidationFailed

MIN_MODEL_POINTS = 30
EPIPOLAR_TOL_PX = 1.5
REPROJ_TOL_PX = 1.0
MAX_DEPTH_SPREAD = 0.25  # fraction of the median depth a model point may deviate from it


@dataclass
class ObjectModel:
    """A trained object: 3D points in the object frame with their ORB descriptors, and the template."""

    name: str
    points_o: np.ndarray  # (N, 3) object frame
    desc: np.ndarray  # (N, 32) uint8
    pts_left: np.ndarray  # (N, 2) pixels in the training left image
    cd_T_o: np.ndarray  # object pose in the desired (training) camera frame
    roi: tuple[int, int, int, int]  # (x, y, w, h) in the training left image
    train_gray: np.ndarray  # training left image, mono (template = its ROI)
    K: np.ndarray  # left intrinsics at training
    vvs_rms_px: float = 0.0
    world_T_cd: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def template(self) -> np.ndarray:
        x, y, w, h = self.roi
        return self.train_gray[y:y + h, x:x + w]

    @property
    def points_cd(self) -> np.ndarray:
        """Model points in the training camera frame."""
        return self.points_o @ self.cd_T_o[:3, :3].T + self.cd_T_o[:3, 3]

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        np.savez_compressed(buf, name=np.array(self.name), points_o=self.points_o, desc=self.desc,
                            pts_left=self.pts_left, cd_T_o=self.cd_T_o, roi=np.array(self.roi),
                            train_gray=self.train_gray, K=self.K, vvs_rms_px=np.array(self.vvs_rms_px),
                            world_T_cd=self.world_T_cd)
        Path(path).write_bytes(buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> ObjectModel:
        try:
            z = np.load(Path(path), allow_pickle=False)
            return cls(str(z["name"]), z["points_o"], z["desc"], z["pts_left"], z["cd_T_o"],
                       tuple(int(v) for v in z["roi"]), z["train_gray"], z["K"], float(z["vvs_rms_px"]), z["world_T_cd"])
        except (OSError, KeyError, ValueError) as exc:
            raise DecodeError(f"expected a trained object model (.npz written by ObjectModel.save) at {path}: {exc}") from exc


def _check_roi(roi: tuple[int, int, int, int], shape: tuple[int, ...]) -> tuple[int, int, int, int]:
    x, y, w, h = (int(v) for v in roi)
    H, W = shape[:2]
    if w < 32 or h < 32 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ValidationFailed(f"expected an ROI (x, y, w, h) of at least 32x32 px inside the {W}x{H} image, got {roi}")
    return x, y, w, h


def fit_plane_ransac(P: np.ndarray, tol_m: float = 0.002, iters: int = 200, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centroid, unit normal, inlier mask) of the dominant plane, refined by SVD on the inliers."""
    rng = np.random.default_rng(seed)
    best = np.zeros(len(P), bool)
    for _ in range(iters):
        a, b, c = P[rng.choice(len(P), 3, replace=False)]
        n = np.cross(b - a, c - a)
        if np.linalg.norm(n) < 1e-12:
            continue
        n /= np.linalg.norm(n)
        inl = np.abs((P - a) @ n) < tol_m
        if inl.sum() > best.sum():
            best = inl
    Q = P[best]
    c = Q.mean(axis=0)
    n = np.linalg.svd(Q - c)[2][2]
    return c, n, best


def plane_tolerance(z_m: float) -> float:
    """Plane-fit tolerance for points at depth ``z_m``: stereo depth noise grows with z squared
    (2 mm at 0.6 m, about 9 mm at 1.3 m for the rigs here)."""
    return max(0.002, 0.002 * (z_m / 0.6) ** 2 * 2.0)


def object_frame(P_cd: np.ndarray, inliers: np.ndarray | None = None) -> np.ndarray:
    """cd_T_o from the dominant plane of the points: origin at its centroid, z towards the camera."""
    c, n, inl = fit_plane_ransac(P_cd, tol_m=plane_tolerance(float(np.median(P_cd[:, 2]))))
    if inliers is not None:
        inliers[:] = inl
    if n @ c > 0:  # camera at the origin: the normal must point back towards it
        n = -n
    x = np.array([1.0, 0.0, 0.0]) - n[0] * n
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return se3.make_T(np.column_stack([x, y, n]), c)


def _residuals(x: np.ndarray, P_o: np.ndarray, views: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    T = se3.from_rvec(x[:3], x[3:])
    out = []
    for K, cam_T_cd, uv in views:
        M = cam_T_cd @ T
        Pc = P_o @ M[:3, :3].T + M[:3, 3]
        proj = Pc[:, :2] / Pc[:, 2:3] @ K[:2, :2].T + K[:2, 2]
        out.append((proj - uv).ravel())
    return np.concatenate(out)


def vvs_stereo(P_o: np.ndarray, uv_left: np.ndarray, uv_right: np.ndarray, rig: StereoRig,
               T0: np.ndarray) -> tuple[np.ndarray, float]:
    """Virtual visual servoing: the pose cd_T_o minimising the model's reprojection error in both views.

    Levenberg-Marquardt (scipy least_squares, Huber loss) over the 6 pose parameters; returns the pose and
    the RMS reprojection error in pixels.
    """
    views = [(rig.left.K, np.eye(4), uv_left), (rig.right.K, rig.right_T_left, uv_right)]
    r0, t0 = se3.to_rvec(T0)
    sol = least_squares(_residuals, np.concatenate([r0, t0]), args=(P_o, views), loss="huber", f_scale=1.0,
                        method="trf", x_scale="jac", max_nfev=100)
    if not sol.success:
        raise NotConverged(f"expected the stereo VVS to converge, it stopped with: {sol.message}")
    rms = float(np.sqrt(np.mean(sol.fun ** 2)))
    return se3.from_rvec(sol.x[:3], sol.x[3:]), rms


def train_object(name: str, left: np.ndarray, right: np.ndarray, rig: StereoRig,
                 roi: tuple[int, int, int, int], detector: OrbFast | None = None,
                 plane_only: bool = False) -> ObjectModel:
    """Train an object model from one stereo pair (the robot at the desired pose ``rig.left.world_T_camera``).

    ``plane_only`` keeps only the points of the dominant plane: use it when the ROI also shows things that
    do not move with the object (a tray or table around a small part).
    """
    gl, gr = to_gray(left), to_gray(right)
    if gl.shape != (rig.left.height, rig.left.width) or gr.shape != (rig.right.height, rig.right.width):
        raise ValidationFailed(f"expected images of {rig.left.width}x{rig.left.height}, got {gl.shape[::-1]} and {gr.shape[::-1]}")
    x, y, w, h = _check_roi(roi, gl.shape)
    check_frame(gl[y:y + h, x:x + w], "training region")
    det = detector or OrbFast(n_features=2500)
    kl = det(gl, rect_mask(gl.shape, (x, y, w, h)))
    kr = det(gr)
    if len(kl) < MIN_MODEL_POINTS or len(kr) < MIN_MODEL_POINTS:
        raise TooFewMatches(f"expected at least {MIN_MODEL_POINTS} keypoints in each view, got {len(kl)} left and {len(kr)} right",
                            left=len(kl), right=len(kr))
    pairs = match_ratio(kl.desc, kr.desc, ratio=0.8)
    if len(pairs) == 0:
        raise TooFewMatches("expected left-right keypoint matches in the training region, got none")
    pl, pr = kl.pts[pairs[:, 0]], kr.pts[pairs[:, 1]]
    epi = rig.epipolar_distance(pl, pr)
    keep = epi < 3.0 * EPIPOLAR_TOL_PX
    pairs, pl, pr = pairs[keep], pl[keep], pr[keep]
    pr, ok = refine_subpixel(gl, pl, gr, pr)
    ok &= rig.epipolar_distance(pl, pr) < EPIPOLAR_TOL_PX
    pairs, pl, pr = pairs[ok], pl[ok], pr[ok]
    if len(pairs) < MIN_MODEL_POINTS:
        raise TooFewMatches(f"expected at least {MIN_MODEL_POINTS} left-right matches passing the ratio, epipolar and "
                            f"NCC checks, got {len(pairs)}", matches=len(pairs))
    P = rig.triangulate(pl, pr)
    P_right = P @ rig.right_T_left[:3, :3].T + rig.right_T_left[:3, 3]
    err_l = np.linalg.norm(rig.left.project_camera(P) - pl, axis=1)
    err_r = np.linalg.norm(rig.right.project_camera(P_right) - pr, axis=1)
    good = (P[:, 2] > 0.05) & (err_l < REPROJ_TOL_PX) & (err_r < REPROJ_TOL_PX)
    # repeated texture along an epipolar line yields consistent but wrong matches far off the object's depth
    z_med = np.median(P[good, 2]) if good.any() else 0.0
    good &= np.abs(P[:, 2] - z_med) < MAX_DEPTH_SPREAD * z_med
    P, pl, pr, desc = P[good], pl[good], pr[good], kl.desc[pairs[good, 0]]
    if len(P) < MIN_MODEL_POINTS:
        raise TooFewMatches(f"expected at least {MIN_MODEL_POINTS} triangulated points, got {len(P)}", points=len(P))
    # snap each point onto its left viewing ray (keeping the stereo depth): the model then reprojects exactly
    # onto the training keypoints, so the single-camera query at the desired pose reads a zero residual
    P = rig.left.rays_camera(pl) * P[:, 2:3]
    on_plane = np.zeros(len(P), bool)
    T0 = object_frame(P, on_plane)
    if plane_only:
        if on_plane.sum() < MIN_MODEL_POINTS:
            raise TooFewMatches(f"expected at least {MIN_MODEL_POINTS} points on the object's face, got {int(on_plane.sum())}",
                                points=int(on_plane.sum()))
        P, pl, pr, desc = P[on_plane], pl[on_plane], pr[on_plane], desc[on_plane]
        T0 = object_frame(P)
    P_o = (P - T0[:3, 3]) @ T0[:3, :3]
    cd_T_o, rms = vvs_stereo(P_o, pl, pr, rig, T0)
    return ObjectModel(name, P_o, desc, pl, cd_T_o, (x, y, w, h), gl.copy(), rig.left.K.copy(), rms,
                       rig.left.world_T_camera.copy())


def roi_of_points(camera: object, points_world: np.ndarray, margin_px: int = 4) -> tuple[int, int, int, int]:
    """Bounding box (x, y, w, h) of projected world points, shrunk by ``margin_px`` (for ROIs inside an object)."""
    uv = camera.project(points_world)  # type: ignore[attr-defined]
    if np.isnan(uv).any():
        raise NotFound("expected the region's corners in front of the camera")
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) + margin_px
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) - margin_px
    W, H = camera.width, camera.height  # type: ignore[attr-defined]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    return int(x0), int(y0), int(x1 - x0), int(y1 - y0)
