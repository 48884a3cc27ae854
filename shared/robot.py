"""The one model of the robot: example-robot-data's UR10 URDF in Pinocchio, loaded once per process.

Every part that needs the arm's kinematics or limits takes them from here: the drivers' limit checks and
trajectory controller, the MuJoCo cell (which imports the same URDF), the simulated operator, planning
and vision. Joint position, velocity and effort limits are the URDF's; acceleration limits are not in the
URDF: the arm itself limits only torques. The values here are those Universal Robots' own ROS 2 driver
gives MoveIt for time parameterisation (ur_moveit_config/config/joint_limits.yaml: 5 rad/s^2 on every
joint, "chosen conservatively to work in most use cases"). Planned point-to-point motions (transfers,
approaches to contact, tool changes) use ``MOTION_ACC_SCALING`` of them, as MoveIt's acceleration scaling
factor does: at the full limits a vacuum cup arrived at a part still moving, and the contact failed (vacuum
levels 0.06-0.20 on 3 of 30 picks in the cell benchmark); the coil winding path, which is what sets the
cycle, runs at the full limits.

This module imports no MuJoCo: a process that drives a real arm loads Pinocchio only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

FLANGE_FRAME = "tool0"
ACC_LIMITS = {"ur10": np.full(6, 5.0)}
MOTION_ACC_SCALING = 0.6
HOME_Q = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])  # the UR's upright "home"


@lru_cache(maxsize=4)
def load_robot(name: str = "ur10") -> Any:
    """The example-robot-data wrapper (Pinocchio model, collision and visual models), once per process."""
    import example_robot_data as erd

    return erd.load(name)


@dataclass(frozen=True)
class RobotLimits:
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    max_velocity: np.ndarray
    max_effort: np.ndarray
    max_acceleration: np.ndarray


@lru_cache(maxsize=4)
def limits(name: str = "ur10") -> RobotLimits:
    """Joint names and limits of the robot, from its URDF (acceleration: see the module's note)."""
    m = load_robot(name).model
    names = tuple(m.names[i] for i in range(1, m.njoints))
    acc = ACC_LIMITS.get(name)
    if acc is None:
        raise KeyError(f"no acceleration limits for robot {name!r}: expected one of {sorted(ACC_LIMITS)}")
    return RobotLimits(names, np.array(m.lowerPositionLimit), np.array(m.upperPositionLimit),
                       np.array(m.velocityLimit), np.array(m.effortLimit), acc.copy())


def pose7(T: np.ndarray) -> list[float]:
    """4x4 -> [x, y, z, qx, qy, qz, qw]."""
    x, y, z, w = Rotation.from_matrix(np.asarray(T, dtype=float)[:3, :3]).as_quat()
    if w < 0:  # one sign for the same rotation, as MuJoCo's mju_mat2Quat gives
        x, y, z, w = -x, -y, -z, -w
    return [float(T[0, 3]), float(T[1, 3]), float(T[2, 3]), float(x), float(y), float(z), float(w)]
