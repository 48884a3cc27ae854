"""Danger-zone monitor (Sec. 4.1.1): a person entering the zone around the robot stops the arm.

Depth frames from the 3D camera are compared with an empty-cell reference: pixels clearly closer than
the reference are foreground; they are back-projected to the world (vectorised, on a pixel grid
subsampled by ``stride``), points belonging to the robot itself can be excluded by a filter, and the
remaining points inside the zone (a vertical cylinder, ``shared.cell.DangerZone`` plus a height range)
are counted. Enough points -> stop.

What changed since the reference is not always a person: parts the robot moved, a held part or the
mounted tool differ from the empty-cell depth too. The self-filter (:func:`arm_filter`) removes the arm,
its mounted tool and a held part; and only foreground *blobs of human height* count: the foreground is
split into connected components (on the subsampled image, after the self-filter) and a component's
points inside the zone count only when the component spans at least ``min_height_m`` vertically (a person
standing at the cell, even one reaching in with a hand, is one tall blob; a part moved on the table, the
tool or a part left over by the self-filter are a few centimetres to decimetres tall). The stop is latched: it clears only when the zone has been empty for
``clear_frames`` frames *and* the operator resumes (or immediately on emptiness with ``auto_resume``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from services.vision.camera import PinholeCamera
from shared.errors import ValidationFailed


@dataclass(frozen=True)
class Zone:
    """Vertical cylinder around the robot: centre (x, y), radius, and the heights watched."""

    center_xy: np.ndarray
    radius: float
    z_min: float = 0.1
    z_max: float = 2.5

    @classmethod
    def from_cell(cls, danger_zone: object, z_min: float = 0.1, z_max: float = 2.5) -> Zone:
        """From ``shared.cell.Cell.danger_zone`` (center_xy, radius)."""
        return cls(np.asarray(danger_zone.center_xy, float), float(danger_zone.radius), z_min, z_max)  # type: ignore[attr-defined]

    def inside(self, P: np.ndarray) -> np.ndarray:
        d = np.hypot(P[:, 0] - self.center_xy[0], P[:, 1] - self.center_xy[1])
        return (d <= self.radius) & (P[:, 2] >= self.z_min) & (P[:, 2] <= self.z_max)


@dataclass(frozen=True)
class Decision:
    stop: bool
    zone_clear: bool
    n_points: int
    min_distance_m: float | None  # horizontal distance from the zone centre of the nearest intruding point
    reason: str
    compute_s: float
    frame_stamp_ns: int | None = None


def sphere_filter(centers: np.ndarray, radii: np.ndarray | float) -> Callable[[np.ndarray], np.ndarray]:
    """A robot self-filter: True for points inside any of the spheres (e.g. around the arm's links)."""
    C = np.asarray(centers, float).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radii, float), (len(C),))

    def f(P: np.ndarray) -> np.ndarray:
        if len(C) == 0 or len(P) == 0:
            return np.zeros(len(P), bool)
        d2 = ((P[:, None, :] - C[None, :, :]) ** 2).sum(axis=2)
        return (d2 <= r[None, :] ** 2).any(axis=1)
    return f


class SafetyMonitor:
    """Turns depth frames into stop decisions; thread-compatible (call ``update`` from one thread)."""

    def __init__(self, camera: PinholeCamera, background: np.ndarray, zone: Zone, diff_m: float = 0.08,
                 min_points: int = 40, stride: int = 2, clear_frames: int = 5, auto_resume: bool = False,
                 min_height_m: float = 0.5, filter_reach_m: float = 0.6) -> None:
        if background.shape != (camera.height, camera.width):
            raise ValidationFailed(f"expected a {camera.height}x{camera.width} background depth image, got {background.shape}")
        if min_points < 1 or stride < 1 or clear_frames < 1:
            raise ValidationFailed("expected min_points, stride and clear_frames >= 1")
        if not (min_height_m >= 0 and filter_reach_m >= 0):
            raise ValidationFailed(f"expected min_height_m and filter_reach_m >= 0, got {min_height_m}, {filter_reach_m}")
        self.min_height_m, self.filter_reach_m = float(min_height_m), float(filter_reach_m)
        self.camera, self.zone = camera, zone
        self.diff_m, self.min_points, self.stride = diff_m, min_points, stride
        self.clear_frames, self.auto_resume = clear_frames, auto_resume
        bg = np.asarray(background, np.float32)[::stride, ::stride]
        self._bg = np.where(np.isfinite(bg) & (bg > 0), bg, np.inf)
        H, W = self._bg.shape
        vs, us = np.mgrid[0:H, 0:W]
        K = camera.K
        self._xn = ((us * stride - K[0, 2]) / K[0, 0]).astype(np.float32)
        self._yn = ((vs * stride - K[1, 2]) / K[1, 1]).astype(np.float32)
        self.exclude: Callable[[np.ndarray], np.ndarray] | None = None
        self.stopped = False
        self._clear_run = 0
        self.reason = ""

    def _foreground(self, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat indices into the subsampled grid, world points) of the foreground pixels."""
        if depth.shape != (self.camera.height, self.camera.width):
            raise ValidationFailed(f"expected a {self.camera.height}x{self.camera.width} depth image, got {depth.shape}")
        d = depth[::self.stride, ::self.stride]
        fg = (d > 0) & (d < self._bg - self.diff_m)
        idx = np.flatnonzero(fg)
        z = d.ravel()[idx]
        Pc = np.column_stack([self._xn.ravel()[idx] * z, self._yn.ravel()[idx] * z, z])
        T = self.camera.world_T_camera
        return idx, Pc @ T[:3, :3].T + T[:3, 3]

    def points(self, depth: np.ndarray) -> np.ndarray:
        """World points of the foreground (closer than the empty-cell reference by ``diff_m``)."""
        return self._foreground(depth)[1]

    def intruders(self, depth: np.ndarray) -> np.ndarray:
        """World points inside the zone that belong to a person: foreground, not the robot (``exclude``,
        applied within ``filter_reach_m`` of the zone), in a connected blob at least ``min_height_m`` tall."""
        idx, P = self._foreground(depth)
        if not len(P):
            return P
        inside = self.zone.inside(P)
        if not inside.any():
            return P[:0]
        keep = np.ones(len(P), bool)
        if self.exclude is not None:
            near = np.hypot(P[:, 0] - self.zone.center_xy[0], P[:, 1] - self.zone.center_xy[1]) \
                <= self.zone.radius + self.filter_reach_m
            if near.any():
                keep[near] = ~self.exclude(P[near])
        inside &= keep
        if self.min_height_m <= 0 or not inside.any():
            return P[inside]
        mask = np.zeros(self._bg.shape, np.uint8)
        mask.ravel()[idx[keep]] = 1
        _, labels = cv2.connectedComponents(mask, connectivity=8)
        lab = labels.ravel()[idx]
        tall = [c for c in np.unique(lab[inside])
                if np.ptp(P[(lab == c) & keep, 2]) >= self.min_height_m]
        return P[inside & np.isin(lab, tall)]

    def update(self, depth: np.ndarray, frame_stamp_ns: int | None = None) -> Decision:
        """One depth frame -> the current (latched) decision."""
        t0 = time.perf_counter()
        inside = self.intruders(depth)
        n = len(inside)
        intrusion = n >= self.min_points
        dist = None
        if n:
            dist = float(np.min(np.hypot(inside[:, 0] - self.zone.center_xy[0], inside[:, 1] - self.zone.center_xy[1])))
        if intrusion:
            self.stopped, self._clear_run = True, 0
            self.reason = f"person in danger zone ({n} points, nearest {dist:.2f} m from the robot)"
        else:
            self._clear_run += 1
            if self.stopped and self.auto_resume and self._clear_run >= self.clear_frames:
                self.stopped, self.reason = False, ""
        zone_clear = not intrusion and self._clear_run >= self.clear_frames
        reason = self.reason if self.stopped else ""
        if self.stopped and zone_clear:
            reason = "zone clear, waiting for the operator to resume"
        return Decision(self.stopped, zone_clear, n, dist, reason, time.perf_counter() - t0, frame_stamp_ns)

    def resume(self) -> bool:
        """Operator resume: clears the stop only if the zone has been empty long enough; returns the result."""
        if self.stopped and self._clear_run >= self.clear_frames:
            self.stopped, self.reason = False, ""
            return True
        return not self.stopped


def _primitive_spheres(prim: object, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Spheres (centres in the primitive owner's frame, radii) covering a ``shared.cell.Primitive``."""
    T, size, shape = np.asarray(prim.pose, float), np.asarray(prim.size, float), prim.shape  # type: ignore[attr-defined]
    if shape == "sphere":
        return T[:3, 3][None], np.array([size[0]])
    if shape == "cylinder":
        r, h = float(size[0]), float(size[1])
        n = max(int(np.ceil(2 * h / spacing_m)), 1)
        c = T[:3, 3] + np.outer(np.linspace(-h, h, n + 1), T[:3, 2])
        return c, np.full(len(c), np.hypot(r, h / n))
    if shape == "box":
        half = size
        n = np.maximum(np.ceil(2 * half / spacing_m).astype(int), 1)
        axes = [np.linspace(-a, a, k + 1) if k > 1 else np.zeros(1) for a, k in zip(half, n)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        cell = np.where(n > 1, 2 * half / n, 2 * half)
        return g @ T[:3, :3].T + T[:3, 3], np.full(len(g), 0.5 * float(np.linalg.norm(cell)))
    raise ValidationFailed(f"expected a box, cylinder or sphere primitive, got {shape!r}")


def arm_filter(kinematics: object, q: np.ndarray, radius_m: float = 0.2, spacing_m: float = 0.05,
               tool_length_m: float = 0.25, tool: object | None = None, margin_m: float = 0.05,
               held_radius_m: float = 0.0) -> Callable[[np.ndarray], np.ndarray]:
    """Self-filter for the arm at joint positions ``q``: spheres along the segments joining the model's
    frame origins (and the flange plus ``tool_length_m`` along its z), in the world frame; with ``tool``
    (a ``shared.cell.Tool``: the mounted tool) spheres covering its geometry grown by ``margin_m``, and
    with ``held_radius_m`` > 0 a sphere of that radius around its TCP (a held part).

    ``kinematics`` is ``shared.robot.Kinematics`` (Pinocchio model + world_T_base).
    """
    import pinocchio as pin

    kin = kinematics
    pin.framesForwardKinematics(kin.model, kin.data, np.asarray(q, float))  # type: ignore[attr-defined]
    W = kin.world_T_base  # type: ignore[attr-defined]
    # every frame of the (serial) model in tree order: joint and link frames, so the links' lateral
    # offsets (shoulder, elbow) are covered, not only the joint axes
    pts = [W[:3, :3] @ kin.data.oMf[i].translation + W[:3, 3] for i in range(len(kin.model.frames))]  # type: ignore[attr-defined]
    F = kin.fk_world(q)  # type: ignore[attr-defined]
    pts += [F[:3, 3], F[:3, 3] + F[:3, 2] * tool_length_m]
    centers = []
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / spacing_m)), 1)
        centers.extend(a + (b - a) * s for s in np.linspace(0, 1, n + 1))
    radii = [radius_m] * len(centers)
    if tool is not None:
        for prim in tool.geometry:  # type: ignore[attr-defined]
            c, r = _primitive_spheres(prim, spacing_m)
            centers.extend(c @ F[:3, :3].T + F[:3, 3])
            radii.extend(r + margin_m)
        if held_radius_m > 0:
            tcp = F @ np.asarray(tool.flange_T_tcp, float)  # type: ignore[attr-defined]
            centers.append(tcp[:3, 3])
            radii.append(held_radius_m)
    return sphere_filter(np.array(centers), np.array(radii))
