"""UR10 kinematics for the sim side (operator, tests): Pinocchio on example-robot-data's URDF.

The drivers layer may not import the planning service, so the few things the simulated operator and
the physics tests need -- forward kinematics of the flange and a damped-least-squares IK -- live here,
on the same URDF and the same base placement (``cell.robot_base``) as the MuJoCo model.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from shared.cell import Cell
from shared.errors import NotConverged
from shared.robot import load_robot as _robot


class ArmKinematics:
    """Flange FK/IK in the world frame of ``cell``."""

    def __init__(self, cell: Cell) -> None:
        robot = _robot(cell.robot_model)
        self.model = robot.model
        self.data = self.model.createData()
        self.flange = self.model.getFrameId("tool0")
        self.world_T_base = cell.robot_base
        self.base_T_world = np.linalg.inv(cell.robot_base)
        self.lower = np.array(self.model.lowerPositionLimit)
        self.upper = np.array(self.model.upperPositionLimit)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """world_T_flange at joint positions ``q``."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.world_T_base @ self.data.oMf[self.flange].homogeneous

    def ik(self, world_T_flange: np.ndarray, q0: np.ndarray, iters: int = 200, tol: float = 1e-6,
           damping: float = 1e-4) -> np.ndarray:
        """Joint positions near ``q0`` putting the flange at ``world_T_flange`` (DLS on the SE(3) log)."""
        target = pin.SE3(self.base_T_world @ np.asarray(world_T_flange, dtype=float))
        q = np.asarray(q0, dtype=float).copy()
        for _ in range(iters):
            pin.framesForwardKinematics(self.model, self.data, q)
            cur = self.data.oMf[self.flange]
            err = pin.log6(cur.actInv(target)).vector
            if np.linalg.norm(err) < tol:
                return q
            J = pin.computeFrameJacobian(self.model, self.data, q, self.flange, pin.ReferenceFrame.LOCAL)
            dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
            q = np.clip(pin.integrate(self.model, q, dq), self.lower, self.upper)
        raise NotConverged(f"IK did not converge to the flange pose within {iters} iterations "
                           f"(residual {np.linalg.norm(err):.2e})")

    def ik_near(self, world_T_flange: np.ndarray, q0: np.ndarray, home: np.ndarray) -> np.ndarray:
        """IK seeded at ``q0``, else at ``home`` turned towards the target (far moves need a better seed)."""
        try:
            return self.ik(world_T_flange, q0)
        except NotConverged:
            p = self.base_T_world @ np.asarray(world_T_flange)[:, 3]
            seed = np.asarray(home, dtype=float).copy()
            seed[0] = np.arctan2(p[1], p[0])
            return self.ik(world_T_flange, seed, iters=400)
