"""Moving an eye-in-hand camera by a displacement in its own frame (PBVS, Eq. 16 of the paper).

Vision's servoing loop measures ``c_T_target`` (the pose of the camera frame it wants, expressed in the
current camera frame; Eq. 15) and asks for that motion. The camera rides on the flange at the fixed
``flange_T_camera`` of the cell description, so the flange must go to

    world_T_flange_goal = world_T_flange_now @ flange_T_camera @ c_T_target @ inv(flange_T_camera)

(:func:`flange_goal`). :class:`CameraMover` turns that into an arm motion with the planning service's own
pieces: the nearest analytic IK solution, a collision-checked joint path (the straight joint segment when
it is free, RRT-Connect otherwise), toppra timing, execution on the arm, and a wait until the arm has come
to rest at the goal, so that the next frame the camera takes is the new view.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.planning import api
from shared.errors import DeviceError, InCollision, NotFound, Unreachable, ValidationFailed
from shared.messages import Ack


def _rigid(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValidationFailed(f"{what}: expected a finite 4x4 pose, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0 or not np.allclose(T[3], [0, 0, 0, 1]):
        raise ValidationFailed(f"{what}: expected a rigid transform (rotation + translation, last row 0 0 0 1)")
    return T


def flange_goal(world_T_flange: np.ndarray, flange_T_camera: np.ndarray, c_T_target: np.ndarray) -> np.ndarray:
    """Flange pose that puts the camera at ``c_T_target`` (given in the current camera frame)."""
    F = _rigid(world_T_flange, "world_T_flange")
    M = _rigid(flange_T_camera, "flange_T_camera")
    C = _rigid(c_T_target, "c_T_target")
    return F @ M @ C @ np.linalg.inv(M)


@dataclass
class MoveResult:
    q_goal: np.ndarray
    path_kind: str  # "straight" or "rrt"
    duration_s: float
    settle_error_rad: float
    settled: bool


class CameraMover:
    """Serves ``move_camera`` (``services.vision.api.MoveCameraRequest -> Ack``) with a PlanningService.

    ``max_joint_step_rad``: a displacement whose nearest IK solution needs a larger joint change is refused
    as Unreachable (it would be a reconfiguration, not a servoing step). ``settle_tol_rad`` and
    ``settle_timeout_s``: after the trajectory the arm must report a configuration this close to the goal
    (0.05 mrad is ~0.06 mm at the flange of a 1.2 m arm) before the reply; if it does not in time the Ack
    says so (ok = False) with the remaining error."""

    def __init__(self, svc, max_joint_step_rad: float = 1.0, settle_tol_rad: float = 5e-5,
                 settle_timeout_s: float = 3.0, speed_scale: float = 1.0) -> None:
        self.svc = svc
        self.max_joint_step_rad = max_joint_step_rad
        self.settle_tol_rad = settle_tol_rad
        self.settle_timeout_s = settle_timeout_s
        self.speed_scale = speed_scale

    def _flange_T_camera(self, camera: str) -> np.ndarray:
        cams = self.svc.cell.cameras
        if camera not in cams:
            raise NotFound(f"no camera {camera!r} in the cell; expected one of {sorted(cams)}", camera=camera)
        spec = cams[camera]
        if spec.mount != "flange" or spec.flange_T_camera is None:
            flange = sorted(n for n, c in cams.items() if c.mount == "flange")
            raise ValidationFailed(f"camera {camera!r} is fixed in the world: the arm cannot move it; expected a "
                                   f"flange-mounted camera ({flange})", camera=camera)
        return spec.flange_T_camera

    def _q_now(self) -> np.ndarray:
        st = self.svc.arm_state
        if st is None:
            raise DeviceError("no arm state received yet; is the arm driver running?")
        return np.asarray(st.q[:6], dtype=float)

    def plan(self, camera: str, c_T_target: np.ndarray) -> tuple[str, np.ndarray, str]:
        """(plan id, goal configuration, path kind) for moving ``camera`` by ``c_T_target``."""
        svc = self.svc
        M = self._flange_T_camera(camera)
        C = _rigid(c_T_target, "c_T_target")
        q0 = self._q_now()
        with svc._geometry_lock:
            tool = svc._tool(None)
            goal = flange_goal(svc.kin.fk_world(q0), M, C)
            cc = svc.checker(tool)
            if cc.in_collision(q0):
                raise InCollision(f"the arm's current configuration is in collision: {cc.contacts(q0)}",
                                  contacts=cc.contacts(q0))
            qg, _ = svc.solve_ik(goal, q0, None, cc)  # tool=None: the goal is the flange pose itself
            step = float(np.max(np.abs(qg - q0)))
            if step > self.max_joint_step_rad:
                raise Unreachable(f"the camera displacement needs a joint change of {step:.2f} rad (more than "
                                  f"{self.max_joint_step_rad} rad: a reconfiguration, not a servo step)", residual=step)
            t0 = time.perf_counter()
            if cc.segment_free(q0, qg, 0.005):
                path, kind = np.vstack([q0, qg]), "straight"
                traj = svc._traj_msg([path], time.perf_counter() - t0)
                return traj.plan_id, qg, kind
        reply = svc.plan(api.PlanRequest(q_start=q0.tolist(), q_goal=qg.tolist(), timeout_s=2.0))
        return reply.trajectory.plan_id, qg, "rrt"

    def move(self, camera: str, c_T_target: np.ndarray) -> MoveResult:
        """Plan, execute and wait until the arm rests at the goal."""
        t0 = time.perf_counter()
        pid, qg, kind = self.plan(camera, c_T_target)
        rep = self.svc.execute(api.ExecuteRequest(plan_id=pid, speed_scale=self.speed_scale))
        if not rep.completed:
            raise DeviceError(f"the arm did not complete the camera motion (final error {rep.final_error_rad} rad)")
        err, settled = self._settle(qg)
        return MoveResult(qg, kind, time.perf_counter() - t0, err, settled)

    def _settle(self, qg: np.ndarray) -> tuple[float, bool]:
        deadline = time.perf_counter() + self.settle_timeout_s
        err = float("inf")
        while True:
            st = self.svc.arm_state
            if st is not None:
                err = float(np.max(np.abs(np.asarray(st.q[:6]) - qg)))
                still = float(np.max(np.abs(np.asarray(st.dq[:6])))) < 1e-3 if st.dq else True
                if err <= self.settle_tol_rad and still:
                    return err, True
            if time.perf_counter() > deadline:
                return err, False
            time.sleep(0.005)

    def move_camera(self, req) -> Ack:
        """RPC handler: ``services.vision.api.MoveCameraRequest`` -> ``shared.messages.Ack``."""
        res = self.move(req.camera, np.asarray(req.c_T_target, dtype=float).reshape(4, 4))
        detail = (f"{res.path_kind} motion in {res.duration_s:.2f} s; "
                  f"{'settled' if res.settled else 'NOT settled'} to {res.settle_error_rad * 1e3:.3f} mrad")
        return Ack(ok=res.settled, detail=detail)
