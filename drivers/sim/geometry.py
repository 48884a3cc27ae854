"""Small pose helpers between MuJoCo's arrays (pos + wxyz quaternion, 3x3 xmat) and 4x4 matrices."""

from __future__ import annotations

import mujoco
import numpy as np

from shared.robot import pose7  # noqa: F401 - re-exported: one conversion for every pose on the wire


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R, dtype=float).reshape(9))
    return q


def pose_from(pos: np.ndarray, quat_or_mat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    a = np.asarray(quat_or_mat, dtype=float)
    if a.size == 4:
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, a)
        T[:3, :3] = R.reshape(3, 3)
    else:
        T[:3, :3] = a.reshape(3, 3)
    T[:3, 3] = pos
    return T


def pose_of_body(data: mujoco.MjData, body: int) -> np.ndarray:
    """World pose of a body frame (valid after mj_forward / a step)."""
    return pose_from(data.xpos[body], data.xmat[body])


def rel_pose_to_eq(model: mujoco.MjModel, eq: int, body1_T_body2: np.ndarray) -> None:
    """Set the relative pose of weld ``eq`` (pose of body2 in body1's frame).

    For a weld to the world (body2 = world) the anchor is moved to body1's origin as well, so that the
    constraint acts at the body and not at the world origin.
    MuJoCo stores the anchor (a point in body2's frame, ``eq_data[0:3]``) and that same point in body1's
    frame (``eq_data[3:6]``), plus the relative orientation ``R1^T R2`` (``eq_data[6:10]``).
    """
    if model.eq_obj2id[eq] == 0:
        model.eq_data[eq, 0:3] = np.linalg.inv(body1_T_body2)[:3, 3]
    anchor = model.eq_data[eq, 0:3]
    model.eq_data[eq, 3:6] = body1_T_body2[:3, :3] @ anchor + body1_T_body2[:3, 3]
    model.eq_data[eq, 6:10] = quat_wxyz(body1_T_body2[:3, :3])


def rot_angle(R: np.ndarray) -> float:
    """Rotation angle of a 3x3 rotation matrix [rad]."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
