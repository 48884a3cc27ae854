"""Straight-line Cartesian segments (approach, insertion): the TCP moves on a line with its orientation
slerped, every sample is solved by the analytic IK seeded with the previous configuration, and the
result is refused (Unreachable) if IK fails or jumps (a branch change or a singularity passes between
samples), or refused (InCollision) if any sample or the joint motion between samples collides.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from services.planning.collision import CollisionChecker
from services.planning.ik_ur import UrAnalyticIK
from shared.errors import InCollision, Unreachable, ValidationFailed


def interpolate_poses(T_a: np.ndarray, T_b: np.ndarray, step_m: float = 0.005, step_rad: float = 0.02) -> np.ndarray:
    """Poses along the straight line a->b (slerped orientation), spaced at most step_m / step_rad. (n,4,4)."""
    T_a, T_b = np.asarray(T_a, float), np.asarray(T_b, float)
    dist = float(np.linalg.norm(T_b[:3, 3] - T_a[:3, 3]))
    rots = Rotation.from_matrix(np.stack([T_a[:3, :3], T_b[:3, :3]]))
    ang = float((rots[0].inv() * rots[1]).magnitude())
    n = max(1, int(np.ceil(max(dist / step_m, ang / step_rad))))
    s = np.linspace(0.0, 1.0, n + 1)
    out = np.tile(np.eye(4), (n + 1, 1, 1))
    out[:, :3, :3] = Slerp([0.0, 1.0], rots)(s).as_matrix()
    out[:, :3, 3] = T_a[:3, 3] + s[:, None] * (T_b[:3, 3] - T_a[:3, 3])
    return out


def cartesian_line(ik: UrAnalyticIK, checker: CollisionChecker | None, q_start: np.ndarray,
                   world_T_goal: np.ndarray, flange_T_tcp: np.ndarray | None = None, step_m: float = 0.005,
                   max_joint_step: float = 0.1, collision_step: float = 0.01) -> np.ndarray:
    """Joint path (n, 6) moving the TCP in a straight line from FK(q_start) to ``world_T_goal``."""
    kin = ik.kin
    q_start = kin.check_q(q_start)
    tcp = np.eye(4) if flange_T_tcp is None else np.asarray(flange_T_tcp, float)
    goal = np.asarray(world_T_goal, float)
    if goal.shape != (4, 4) or not np.all(np.isfinite(goal)):
        raise ValidationFailed(f"expected a finite 4x4 goal pose, got shape {goal.shape}")
    start = kin.fk_world(q_start, tcp)
    poses = interpolate_poses(start, goal, step_m)
    tcp_inv = np.linalg.inv(tcp)
    qs = [q_start]
    for k, T in enumerate(poses[1:], start=1):
        s = k / (len(poses) - 1)
        try:
            q = ik.solve(kin.base_T_world @ T @ tcp_inv, qs[-1])
        except Unreachable as exc:
            raise Unreachable(f"straight line leaves the workspace at {s:.0%} of the way: {exc}",
                              fraction=s, residual=exc.details.get("residual", float("nan"))) from exc
        jump = float(np.max(np.abs(q - qs[-1])))
        if jump > max_joint_step:
            raise Unreachable(f"straight line needs a joint jump of {jump:.3f} rad at {s:.0%} of the way "
                              f"(singularity or branch change); expected at most {max_joint_step}", fraction=s,
                              residual=jump)
        qs.append(q)
    path = np.array(qs)
    if checker is not None:
        for k, (a, b) in enumerate(itertools.pairwise(path)):
            if not checker.segment_free(a, b, collision_step):
                s = (k + 1) / (len(path) - 1)
                raise InCollision(f"straight line collides at {s:.0%} of the way: {checker.contacts(b)}", fraction=s)
    return path
