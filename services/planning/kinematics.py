"""The arm's kinematics for planning: :class:`shared.robot.Kinematics` (the one robot model, also used by
vision's self-filter) and pose comparisons.

Everything is expressed in the robot's ``base_link`` frame (the URDF root; ``world_joint`` is the
identity). A cell places the robot with ``world_T_base`` (``shared.cell``); :meth:`Kinematics.to_base`
and :meth:`Kinematics.to_world` convert poses. The flange is the URDF ``tool0`` frame; a tool's TCP is
``tool0_T_tcp`` (``flange_T_tcp`` in the cell description). Acceleration limits: see shared.robot.
"""

from __future__ import annotations

import numpy as np

from shared.robot import ACC_LIMITS, FLANGE_FRAME, HOME_Q, Kinematics, load_robot  # noqa: F401 - re-exported


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in rad) between two 4x4 poses."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    R = T_a[:3, :3].T @ T_b[:3, :3]
    s = 0.5 * float(np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    return dp, float(np.arctan2(s, c))  # atan2 form: accurate near 0, unlike arccos
