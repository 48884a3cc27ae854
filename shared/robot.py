"""The one model of the robot: example-robot-data's UR10 URDF in Pinocchio, loaded once per process.

Every part that needs the arm's kinematics or limits takes them from here: the drivers' limit checks and
trajectory controller, the MuJoCo cell (which imports the same URDF), the simulated operator, planning
and vision. :class:`Kinematics` (FK, Jacobians, limits and the arm's placement in the world) is the one
kinematic model planning plans with and vision's self-filter masks the arm with. Joint position, velocity
and effort limits are the URDF's; acceleration limits are not in the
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

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from shared.errors import ValidationFailed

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


@lru_cache(maxsize=1)
def _pinocchio() -> Any:
    """Pinocchio, imported on first use: the drivers' limit checks and pose7 need none of it."""
    import pinocchio

    return pinocchio


@dataclass
class Kinematics:
    """Forward kinematics, Jacobians and limits of one arm, plus its placement in the world."""

    robot_name: str = "ur10"
    world_T_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    # planned motions: MOTION_ACC_SCALING of the robot's limits (the module's note)
    acc_limits: np.ndarray = field(default_factory=lambda: ACC_LIMITS["ur10"] * MOTION_ACC_SCALING)

    def __post_init__(self) -> None:
        robot = load_robot(self.robot_name)
        self.model: Any = robot.model
        self.data: Any = self.model.createData()
        self.urdf_path = Path(robot.urdf) if hasattr(robot, "urdf") else None
        if not self.model.existFrame(FLANGE_FRAME):
            raise ValidationFailed(f"robot {self.robot_name!r} has no {FLANGE_FRAME!r} frame")
        self.flange_id = self.model.getFrameId(FLANGE_FRAME)
        self.nq = self.model.nq
        self.lower = np.array(self.model.lowerPositionLimit, dtype=float)
        self.upper = np.array(self.model.upperPositionLimit, dtype=float)
        self.vel_limits = np.array(self.model.velocityLimit, dtype=float)
        self.acc_limits = np.asarray(self.acc_limits, dtype=float)
        self.world_T_base = np.asarray(self.world_T_base, dtype=float)
        if self.world_T_base.shape != (4, 4):
            raise ValidationFailed(f"expected world_T_base as a 4x4 matrix, got shape {self.world_T_base.shape}")
        self.base_T_world = np.linalg.inv(self.world_T_base)
        self.joint_names = [str(n) for n in self.model.names[1:]]

    # ------------------------------------------------------------------ checks
    def check_q(self, q: np.ndarray) -> np.ndarray:
        """Return q as a float array of shape (nq,), or raise ValidationFailed saying what was expected."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,):
            raise ValidationFailed(f"expected {self.nq} joint positions, got shape {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValidationFailed(f"joint positions must be finite, got {q.tolist()}")
        return q

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower - tol) and np.all(q <= self.upper + tol))

    def random_q(self, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
        """Uniform random configurations within the joint limits, shape (nq,) or (n, nq)."""
        shape = (self.nq,) if n is None else (n, self.nq)
        return rng.uniform(self.lower, self.upper, size=shape)

    # ------------------------------------------------------------------ kinematics
    def fk(self, q: np.ndarray, frame: str | int = FLANGE_FRAME) -> np.ndarray:
        """4x4 pose of ``frame`` (default the flange) in the base frame."""
        pin = _pinocchio()
        fid = frame if isinstance(frame, int) else self.model.getFrameId(frame)
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous

    def fk_world(self, q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
        """World pose of the flange, or of the TCP when ``tcp`` (flange_T_tcp) is given."""
        T = self.world_T_base @ self.fk(q)
        return T if tcp is None else T @ tcp

    def jacobian(self, q: np.ndarray, frame: str | int = FLANGE_FRAME, local: bool = False) -> np.ndarray:
        """6 x nq frame Jacobian, [v; w], in LOCAL_WORLD_ALIGNED (default) or LOCAL coordinates."""
        pin = _pinocchio()
        fid = frame if isinstance(frame, int) else self.model.getFrameId(frame)
        ref = pin.ReferenceFrame.LOCAL if local else pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return pin.computeFrameJacobian(self.model, self.data, np.asarray(q, dtype=float), fid, ref)

    def to_base(self, world_T: np.ndarray) -> np.ndarray:
        return self.base_T_world @ world_T

    def to_world(self, base_T: np.ndarray) -> np.ndarray:
        return self.world_T_base @ base_T
