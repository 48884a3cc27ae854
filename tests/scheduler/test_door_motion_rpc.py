"""planning's ``door_motion`` RPC handler (services/planning/main.py) on the real kinematics and collision
models, without a bus: the learned segment is carried rigidly from the part's nominal pose to the observed
one, preceded by a collision-free transfer to the approach pose in the part's frame; bad input is refused."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.api import DoorMotionRequest
from services.planning.main import door_motion
from services.planning.service import PlanningService
from shared.cell import load_cell, make_pose
from shared.errors import ValidationFailed

TOOL = "vacuum_gripper"
DOWN = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def svc() -> PlanningService:
    return PlanningService(load_cell())


def _segment(svc: PlanningService, nominal: np.ndarray) -> np.ndarray:
    """A 'demonstrated' insertion: the TCP 6 cm down onto the module mount of the door at ``nominal``."""
    cell = svc.cell
    tcp = cell.tools[TOOL].flange_T_tcp
    mount = nominal @ cell.door.door_T_module_mount @ DOWN
    q = np.asarray(cell.home_q, dtype=float)
    out = []
    for h in np.linspace(0.06, 0.0, 25):
        T = mount.copy()
        T[2, 3] += h
        q = svc.ik_solver.solve(svc.kin.to_base(T) @ np.linalg.inv(tcp), q)
        out.append(q)
    return np.array(out)


def test_learned_segment_is_transposed_to_the_observed_door(svc: PlanningService) -> None:
    cell = svc.cell
    nominal = cell.door.door_nominal_pose
    observed = nominal @ make_pose([0.02, -0.015, 0.0], [0.5, -0.5, 3.0])
    q_learned = _segment(svc, nominal)
    approach = cell.door.door_T_module_mount @ make_pose([0.0, 0.0, 0.12]) @ DOWN
    req = DoorMotionRequest(q_start=list(cell.home_q), q_learned=q_learned, world_T_nominal=nominal,
                            world_T_observed=observed, obj_T_approach=approach, tool=TOOL)
    rep = door_motion(svc, req)
    tr = rep.trajectory
    assert rep.n_learned == len(q_learned) and tr.plan_id and tr.duration_s > 0
    tcp = cell.tools[TOOL].flange_T_tcp
    end = svc.kin.fk_world(np.asarray(tr.q)[-1], tcp)
    want = observed @ np.linalg.inv(nominal) @ svc.kin.fk_world(q_learned[-1], tcp)
    assert np.linalg.norm(end[:3, 3] - want[:3, 3]) < 1e-5
    assert np.allclose(end[:3, :3], want[:3, :3], atol=1e-5)
    assert np.abs(np.asarray(tr.q)[0] - np.asarray(cell.home_q)).max() < 1e-9
    # the learned end is where the observed door's mount is (the demonstration moved with the door)
    mount_obs = observed @ cell.door.door_T_module_mount
    assert np.linalg.norm(end[:3, 3] - mount_obs[:3, 3]) < 1e-4


@pytest.mark.parametrize("bad", [np.zeros((1, 6)), np.zeros((5, 5)), np.full((3, 6), np.nan)])
def test_bad_learned_segment_is_refused(svc: PlanningService, bad: np.ndarray) -> None:
    cell = svc.cell
    req = DoorMotionRequest(q_start=list(cell.home_q), q_learned=bad, world_T_nominal=np.eye(4),
                            world_T_observed=np.eye(4), obj_T_approach=np.eye(4), tool=TOOL)
    with pytest.raises(ValidationFailed, match=r"q_learned: expected \(N >= 2, 6\)"):
        door_motion(svc, req)
