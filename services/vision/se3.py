"""Rigid transforms as 4x4 numpy arrays: build, invert, compare, perturb (OpenCV rvec convention)."""

from __future__ import annotations

import cv2
import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (no general matrix inversion)."""
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def from_rvec(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """4x4 transform from an OpenCV Rodrigues vector and a translation."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=float).reshape(3, 1))
    return make_T(R, tvec)


def to_rvec(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rvec, tvec) of a 4x4 transform, as OpenCV's solvePnP returns them."""
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))
    return rvec.reshape(3), T[:3, 3].copy()


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees (robust near 0 and 180)."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(translation error [m], rotation error [deg]) between two poses of the same frame."""
    D = inv(A) @ B
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), rotation_angle_deg(D[:3, :3])


def magnitude(T: np.ndarray) -> tuple[float, float]:
    """(|translation| [m], rotation angle [deg]) of a displacement."""
    return float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])


def random_displacement(rng: np.random.Generator, max_trans_m: float, max_rot_deg: float) -> np.ndarray:
    """A displacement with uniformly random direction, translation up to ``max_trans_m`` and rotation up
    to ``max_rot_deg``."""
    d = rng.normal(size=3)
    d *= rng.uniform(0.3, 1.0) * max_trans_m / np.linalg.norm(d)
    a = rng.normal(size=3)
    a *= np.radians(rng.uniform(0.3, 1.0) * max_rot_deg) / np.linalg.norm(a)
    return from_rvec(a, d)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """world_T_camera of an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``
    (``up`` defaults to world z)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), eye)
