"""UR10 kinematics from the example-robot-data URDF with Pinocchio: FK, Jacobians and joint limits.

Everything is expressed in the robot's ``base_link`` frame (the URDF root; ``world_joint`` is the
identity). A cell places the robot with ``world_T_base`` (``shared.cell``); :meth:`Kinematics.to_base`
and :meth:`Kinematics.to_world` convert poses. The flange is the URDF ``tool0`` frame; a tool's TCP is
``tool0_T_tcp`` (``flange_T_tcp`` in the cell description).

Acceleration limits are not in the URDF. UR does not publish per-joint accelerations for the UR10
(the controller clamps joint accelerations well above what a heavy payload tolerates), so we use
conservative values in rad/s^2: 2.5 for the two big shoulder joints, 3.0 for the elbow and 4.0 for
the wrists. They are a parameter of :class:`Kinematics` where another arm or payload needs others.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from shared.errors import ValidationFailed
from shared.robot import ACC_LIMITS, FLANGE_FRAME, HOME_Q, MOTION_ACC_SCALING, load_robot  # noqa: F401 - re-exported

UR10_ACC_LIMITS = ACC_LIMITS["ur10"] * MOTION_ACC_SCALING  # planned motions (shared.robot)


@dataclass
class Kinematics:
    """Forward kinematics, Jacobians and limits of one arm, plus its placement in the world."""

    robot_name: str = "ur10"
    world_T_base: np.ndarray = field(default_factory=lambda: np.eye(4))
    acc_limits: np.ndarray = field(default_factory=lambda: UR10_ACC_LIMITS.copy())

    def __post_init__(self) -> None:
        robot = load_robot(self.robot_name)
        self.model: pin.Model = robot.model
        self.data: pin.Data = self.model.createData()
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
        fid = frame if isinstance(frame, int) else self.model.getFrameId(frame)
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous

    def fk_world(self, q: np.ndarray, tcp: np.ndarray | None = None) -> np.ndarray:
        """World pose of the flange, or of the TCP when ``tcp`` (flange_T_tcp) is given."""
        T = self.world_T_base @ self.fk(q)
        return T if tcp is None else T @ tcp

    def jacobian(self, q: np.ndarray, frame: str | int = FLANGE_FRAME, local: bool = False) -> np.ndarray:
        """6 x nq frame Jacobian, [v; w], in LOCAL_WORLD_ALIGNED (default) or LOCAL coordinates."""
        fid = frame if isinstance(frame, int) else self.model.getFrameId(frame)
        ref = pin.ReferenceFrame.LOCAL if local else pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        return pin.computeFrameJacobian(self.model, self.data, np.asarray(q, dtype=float), fid, ref)

    def to_base(self, world_T: np.ndarray) -> np.ndarray:
        return self.base_T_world @ world_T

    def to_world(self, base_T: np.ndarray) -> np.ndarray:
        return self.world_T_base @ base_T


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(position error in m, rotation error in rad) between two 4x4 poses."""
    dp = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    R = T_a[:3, :3].T @ T_b[:3, :3]
    s = 0.5 * float(np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]))
    c = 0.5 * (float(np.trace(R)) - 1.0)
    return dp, float(np.arctan2(s, c))  # atan2 form: accurate near 0, unlike arccos
