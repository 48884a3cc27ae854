"""Camera models: pinhole intrinsics + extrinsics (OpenCV convention), and a calibrated stereo rig with
rectification, epipolar checks and triangulation.

Frames: a camera frame is OpenCV's (x right, y down, z forward); ``world_T_camera`` maps camera
coordinates to world coordinates. For a stereo rig, the *left* camera frame is the rig frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import cv2
import numpy as np

from services.vision import se3
from shared.errors import ValidationFailed


def _as_K(K: np.ndarray | list[float]) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape == (9,):
        K = K.reshape(3, 3)
    if K.shape != (3, 3) or K[2, 2] != 1.0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValidationFailed(f"expected a 3x3 intrinsics matrix [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K.tolist()}")
    return K


def _as_T(T: np.ndarray | list[float]) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape == (16,):
        T = T.reshape(4, 4)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValidationFailed(f"expected a 4x4 rigid transform with last row [0,0,0,1], got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5):
        raise ValidationFailed("expected the rotation part of the 4x4 transform to be orthonormal")
    return T


@dataclass(frozen=True)
class PinholeCamera:
    """One calibrated camera: intrinsics ``K``, distortion ``dist`` (OpenCV 5-vector), image size and pose."""

    name: str
    K: np.ndarray
    width: int
    height: int
    world_T_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", _as_K(self.K))
        object.__setattr__(self, "world_T_camera", _as_T(self.world_T_camera))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=float).reshape(-1))
        if self.width <= 0 or self.height <= 0:
            raise ValidationFailed(f"expected a positive image size, got {self.width}x{self.height}")

    @classmethod
    def from_frame(cls, frame: object) -> PinholeCamera:
        """From a ``shared.messages.CameraFrame`` (K and world_T_camera travel with every frame)."""
        data = frame.data  # type: ignore[attr-defined]
        h, w = data.shape[:2]
        return cls(frame.camera, np.asarray(frame.K).reshape(3, 3), w, h,  # type: ignore[attr-defined]
                   np.asarray(frame.world_T_camera).reshape(4, 4))  # type: ignore[attr-defined]

    def moved(self, world_T_camera: np.ndarray) -> PinholeCamera:
        """The same camera at another pose."""
        return PinholeCamera(self.name, self.K, self.width, self.height, world_T_camera, self.dist)

    @cached_property
    def camera_T_world(self) -> np.ndarray:
        return se3.inv(self.world_T_camera)

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2) of world points (N, 3); points behind the camera give NaN."""
        P = np.asarray(points_world, dtype=float).reshape(-1, 3)
        Pc = P @ self.camera_T_world[:3, :3].T + self.camera_T_world[:3, 3]
        return self.project_camera(Pc)

    def project_camera(self, points_camera: np.ndarray) -> np.ndarray:
        """Pixel coordinates of points given in this camera's frame (distortion applied)."""
        Pc = np.asarray(points_camera, dtype=float).reshape(-1, 3)
        out = np.full((len(Pc), 2), np.nan)
        ok = Pc[:, 2] > 1e-9
        if ok.any():
            img, _ = cv2.projectPoints(Pc[ok], np.zeros(3), np.zeros(3), self.K, self.dist)
            out[ok] = img.reshape(-1, 2)
        return out

    def rays_camera(self, pixels: np.ndarray) -> np.ndarray:
        """Unit-z rays (x, y, 1) in the camera frame through the pixels (distortion removed)."""
        px = np.asarray(pixels, dtype=float).reshape(-1, 1, 2)
        n = cv2.undistortPoints(px, self.K, self.dist).reshape(-1, 2)
        return np.column_stack([n, np.ones(len(n))])

    def backproject(self, pixels: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """World points of pixels with known depth (z along the optical axis, metres)."""
        Pc = self.rays_camera(pixels) * np.asarray(depth, dtype=float).reshape(-1, 1)
        return Pc @ self.world_T_camera[:3, :3].T + self.world_T_camera[:3, 3]

    def intersect_plane(self, pixels: np.ndarray, point: np.ndarray, normal: np.ndarray) -> np.ndarray:
        """World points where the pixels' rays hit the plane through ``point`` with ``normal``."""
        d = self.rays_camera(pixels) @ self.world_T_camera[:3, :3].T
        o = self.world_T_camera[:3, 3]
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        denom = d @ n
        if np.any(np.abs(denom) < 1e-9):
            raise ValidationFailed("expected the viewing rays to cross the plane, some are parallel to it")
        s = ((np.asarray(point, float) - o) @ n) / denom
        return o + d * s[:, None]

    def depth_to_points_camera(self, depth: np.ndarray, mask: np.ndarray | None = None,
                               stride: int = 1) -> np.ndarray:
        """Vectorised back-projection of a depth image (no distortion) to camera-frame points."""
        if depth.shape != (self.height, self.width):
            raise ValidationFailed(f"expected a {self.height}x{self.width} depth image, got {depth.shape}")
        d = depth[::stride, ::stride]
        vs, us = np.nonzero(mask[::stride, ::stride] if mask is not None else np.isfinite(d) & (d > 0))
        z = d[vs, us]
        u, v = us * stride, vs * stride
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        return np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z])


@dataclass(frozen=True)
class Rectification:
    """Output of cv2.stereoRectify plus the remap tables for both views."""

    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    maps_left: tuple[np.ndarray, np.ndarray]
    maps_right: tuple[np.ndarray, np.ndarray]

    def rectify(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both images remapped so that epipolar lines are image rows."""
        return (cv2.remap(left, *self.maps_left, cv2.INTER_LINEAR),
                cv2.remap(right, *self.maps_right, cv2.INTER_LINEAR))


@dataclass(frozen=True)
class StereoRig:
    """Two calibrated cameras; geometry is expressed in the left camera frame."""

    left: PinholeCamera
    right: PinholeCamera

    def __post_init__(self) -> None:
        if self.baseline_m < 1e-4:
            raise ValidationFailed(f"expected two distinct camera centres for a stereo rig, baseline is {self.baseline_m:.6f} m")

    @property
    def right_T_left(self) -> np.ndarray:
        return self.right.camera_T_world @ self.left.world_T_camera

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.right_T_left[:3, 3]))

    def moved(self, world_T_left: np.ndarray) -> StereoRig:
        """The same rig (same relative geometry) with its left camera at ``world_T_left``."""
        left_T_right = se3.inv(self.right_T_left)
        return StereoRig(self.left.moved(world_T_left), self.right.moved(world_T_left @ left_T_right))

    @cached_property
    def projections(self) -> tuple[np.ndarray, np.ndarray]:
        """3x4 projection matrices of left and right in the left camera frame."""
        P1 = self.left.K @ np.hstack([np.eye(3), np.zeros((3, 1))])
        T = self.right_T_left
        P2 = self.right.K @ T[:3, :]
        return P1, P2

    @cached_property
    def fundamental(self) -> np.ndarray:
        """F with x_right^T F x_left = 0 (pixels, distortion-free)."""
        T = self.right_T_left
        t = T[:3, 3]
        tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
        E = tx @ T[:3, :3]
        return np.linalg.inv(self.right.K).T @ E @ np.linalg.inv(self.left.K)

    def epipolar_distance(self, pts_left: np.ndarray, pts_right: np.ndarray) -> np.ndarray:
        """Distance [px] of each right point from the epipolar line of its left point."""
        pl = np.column_stack([pts_left, np.ones(len(pts_left))])
        pr = np.column_stack([pts_right, np.ones(len(pts_right))])
        lines = pl @ self.fundamental.T
        return np.abs(np.sum(lines * pr, axis=1)) / np.linalg.norm(lines[:, :2], axis=1).clip(1e-12)

    def undistort_left_right(self, pts_left: np.ndarray, pts_right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates with lens distortion removed (identity for distortion-free cameras)."""
        def und(cam: PinholeCamera, p: np.ndarray) -> np.ndarray:
            if not np.any(cam.dist):
                return np.asarray(p, float)
            return cv2.undistortPoints(np.asarray(p, float).reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K).reshape(-1, 2)
        return und(self.left, pts_left), und(self.right, pts_right)

    def triangulate(self, pts_left: np.ndarray, pts_right: np.ndarray) -> np.ndarray:
        """3D points (N, 3) in the left camera frame from matched pixels (cv2.triangulatePoints)."""
        pl, pr = self.undistort_left_right(pts_left, pts_right)
        P1, P2 = self.projections
        X = cv2.triangulatePoints(P1, P2, pl.T.astype(float), pr.T.astype(float))
        return (X[:3] / X[3]).T

    def rectification(self, alpha: float = 0.0) -> Rectification:
        """cv2.stereoRectify + initUndistortRectifyMap for this rig."""
        T = self.right_T_left
        size = (self.left.width, self.left.height)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(self.left.K, self.left.dist, self.right.K, self.right.dist,
                                                    size, np.ascontiguousarray(T[:3, :3]),
                                                    np.ascontiguousarray(T[:3, 3]).reshape(3, 1), alpha=alpha)
        ml = cv2.initUndistortRectifyMap(self.left.K, self.left.dist, R1, P1, size, cv2.CV_32FC1)
        mr = cv2.initUndistortRectifyMap(self.right.K, self.right.dist, R2, P2, size, cv2.CV_32FC1)
        return Rectification(R1, R2, P1, P2, Q, ml, mr)
