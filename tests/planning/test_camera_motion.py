"""move_camera's pose math and planning, without the bus: the flange goal puts the flange camera exactly at
the requested pose, the plan's end configuration realises it, and bad requests get typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.camera_motion import CameraMover, flange_goal
from services.planning.service import PlanningService
from shared.cell import load_cell, make_pose
from shared.errors import NotFound, Unreachable, ValidationFailed
from shared.messages import ArmState


@pytest.fixture(scope="module")
def svc() -> PlanningService:
    return PlanningService(load_cell())


def _at(svc: PlanningService, q: np.ndarray) -> None:
    svc.arm_state = ArmState(joint_names=[f"j{i}" for i in range(6)], q=list(q), dq=[0.0] * 6, tau=[0.0] * 6,
                             tcp_pose=[0.0] * 7, robot_mode="running", safety_mode="normal", speed_scaling=1.0)


def _q_over_door(svc: PlanningService) -> np.ndarray:
    door = svc.cell.door.door_nominal_pose
    F = make_pose(door[:3, 3] + [0.0, 0.11, 0.45], [180.0, 0.0, 0.0])
    return svc.ik_solver.solve_world(F, svc.cell.home_q, np.eye(4))


def test_flange_goal_moves_the_camera_by_the_displacement() -> None:
    rng = np.random.default_rng(0)
    M = make_pose([0.035, 0.11, 0.0], [3.0, -2.0, 10.0])
    for _ in range(20):
        F = make_pose(rng.uniform(-1, 1, 3), rng.uniform(-180, 180, 3))
        C = make_pose(rng.uniform(-0.1, 0.1, 3), rng.uniform(-10, 10, 3))
        G = flange_goal(F, M, C)
        assert np.allclose(G @ M, F @ M @ C, atol=1e-12)  # new camera pose = old camera pose * c_T_target
    assert np.allclose(flange_goal(F, M, np.eye(4)), F)
    with pytest.raises(ValidationFailed, match="rigid"):
        flange_goal(F, M, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValidationFailed, match="4x4"):
        flange_goal(F, M, np.eye(3))


def test_plan_reaches_the_camera_target(svc: PlanningService) -> None:
    q0 = _q_over_door(svc)
    _at(svc, q0)
    mover = CameraMover(svc)
    M = svc.cell.cameras["hand_left"].flange_T_camera
    C = make_pose([0.02, -0.015, 0.01], [1.0, -0.5, 4.0])
    pid, qg, kind = mover.plan("hand_left", C)
    assert kind == "straight" and pid
    cam_goal = svc.kin.fk_world(qg) @ M
    want = svc.kin.fk_world(q0) @ M @ C
    assert np.abs(cam_goal - want).max() < 1e-6
    traj = svc._plans[pid]
    assert np.allclose(traj.q[0], q0) and np.allclose(traj.q[-1], qg, atol=1e-9)


def test_typed_errors(svc: PlanningService) -> None:
    _at(svc, _q_over_door(svc))
    mover = CameraMover(svc)
    with pytest.raises(NotFound, match="no camera"):
        mover.plan("nope", np.eye(4))
    with pytest.raises(ValidationFailed, match="fixed in the world"):
        mover.plan("left", np.eye(4))
    with pytest.raises(Unreachable):
        mover.plan("hand_left", make_pose([0.0, 0.0, 3.0]))  # 3 m further along the view: out of reach
