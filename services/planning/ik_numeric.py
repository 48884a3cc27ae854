"""Numeric IK fallback for arms without a closed form: damped least squares with random restarts.

Iterates ``dq = J^T (J J^T + lambda^2 I)^-1 e`` on the SE(3) log error ``e = log6(F(q)^-1 T)`` (Pinocchio's
``Jlog6`` maps the local frame Jacobian to the log space), clamps to the joint limits, and restarts from
random configurations when it stalls. Raises :class:`shared.errors.Unreachable` carrying the best
residual reached when the budget (restarts or wall time) is spent.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin

from services.planning.kinematics import Kinematics
from shared.errors import Unreachable, ValidationFailed


class DlsIK:
    """Damped-least-squares IK on the flange frame of any Pinocchio arm model."""

    def __init__(self, kin: Kinematics | None = None, tol: float = 1e-5, damping: float = 1e-3,
                 max_iter: int = 200, restarts: int = 20, time_budget_s: float = 0.05, seed: int = 0) -> None:
        self.kin = kin if kin is not None else Kinematics()
        self.tol, self.damping, self.max_iter = tol, damping, max_iter
        self.restarts, self.time_budget_s = restarts, time_budget_s
        self.rng = np.random.default_rng(seed)

    def _descend(self, q: np.ndarray, target: pin.SE3) -> tuple[np.ndarray, float]:
        m, d, fid = self.kin.model, self.kin.data, self.kin.flange_id
        lam2 = self.damping ** 2
        res = np.inf
        for _ in range(self.max_iter):
            pin.forwardKinematics(m, d, q)
            cur = pin.updateFramePlacement(m, d, fid)
            dM = cur.actInv(target)
            e = pin.log6(dM).vector
            res = float(max(np.linalg.norm(e[:3]), np.linalg.norm(e[3:])))
            if res < self.tol:
                break
            J = pin.Jlog6(dM) @ pin.computeFrameJacobian(m, d, q, fid, pin.ReferenceFrame.LOCAL)
            # J maps dq to the log error of cur^-1 * target moving towards zero: e' = e - J dq
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), e)
            q = np.clip(q + dq, self.kin.lower, self.kin.upper)
        return q, res

    def solve(self, base_T_flange: np.ndarray, q_current: np.ndarray | None = None) -> np.ndarray:
        """Flange pose in base_link -> joint configuration, starting from ``q_current`` then restarts."""
        T = np.asarray(base_T_flange, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValidationFailed(f"expected a finite 4x4 pose, got shape {T.shape}")
        target = pin.SE3(T[:3, :3], T[:3, 3])
        q0 = np.zeros(self.kin.nq) if q_current is None else np.clip(np.asarray(q_current, float),
                                                                        self.kin.lower, self.kin.upper)
        t_end = time.perf_counter() + self.time_budget_s
        best_res = np.inf
        for attempt in range(self.restarts + 1):
            start = q0 if attempt == 0 else self.kin.random_q(self.rng)
            q, res = self._descend(start.copy(), target)
            best_res = min(best_res, res)
            if res < self.tol:
                return q
            if time.perf_counter() > t_end:
                break
        raise Unreachable(f"numeric IK did not reach the pose: best residual {best_res:.3e} after "
                          f"{attempt + 1} starts", residual=best_res)
