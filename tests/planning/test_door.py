"""Door motions: approach by IK + RRT, learned GMR segment (fitted by the learning package) transposed."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.collision import CollisionChecker
from services.planning.door import DoorMotionPlanner, learned_joints, transpose_segment
from services.planning.timing import check_limits
from shared.errors import Unreachable


def _down(x, y, z, yaw=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture(scope="module")
def insertion_model(cell, kin, ik):
    """A GMR over time fitted on 8 noisy demonstrations of a 12 cm descent onto the nominal door pose."""
    from services.learning.gmm import fit_gmm
    from services.learning.gmr import GMR

    tcp = cell.tools["vacuum_gripper"].flange_T_tcp
    door = cell.door.door_nominal_pose
    top = door[:3, 3] + np.array([0.0, 0.0, 0.08])
    rng = np.random.default_rng(0)
    rows = []
    for _ in range(8):
        q = cell.home_q
        for t in np.linspace(0, 1, 60):
            p = top + np.array([0.04 * (1 - t), 0.0, 0.12 * (1 - t)]) + rng.normal(0, 0.001, 3)
            q = ik.solve_world(_down(*p), q, tcp)
            rows.append(np.r_[t, q])
    model = fit_gmm(np.array(rows), 5, time_dim=0, rng=1).model
    return GMR(model, in_dims=[0]), tcp, door


def test_learned_segment_follows_the_observed_door(cell, kin, ik, insertion_model):
    gmr, tcp, nominal = insertion_model
    q_nom = learned_joints(gmr, 50)
    observed = nominal.copy()
    observed[:3, 3] += (0.03, -0.02, 0.0)
    yaw = np.deg2rad(5)
    Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    observed[:3, :3] = Rz @ nominal[:3, :3]
    moved = transpose_segment(ik, q_nom, tcp, nominal, observed, q_nom[0])
    for a, b in zip(q_nom, moved):
        rel_nom = np.linalg.inv(nominal) @ kin.fk_world(a, tcp)
        rel_obs = np.linalg.inv(observed) @ kin.fk_world(b, tcp)
        assert np.allclose(rel_nom, rel_obs, atol=1e-6)  # same motion relative to the part
    # the GMR reproduces the demonstrated end point (Eq. 13 mean) within a few millimetres
    end = kin.fk_world(q_nom[-1], tcp)[:3, 3]
    assert np.linalg.norm(end - (nominal[:3, 3] + [0, 0, 0.08])) < 0.005


def test_door_plan_end_to_end(cell, kin, ik, insertion_model):
    gmr, tcp, nominal = insertion_model
    cc = CollisionChecker(kin, cell.obstacles, cell.tools["vacuum_gripper"].geometry, margin=0.01)
    planner = DoorMotionPlanner(ik, cc)
    observed = nominal.copy()
    observed[:3, 3] += (-0.02, 0.03, 0.0)
    obj_T_approach = _down(0.04, 0.0, 0.30)  # 30 cm above the door, in the door frame
    obj_T_approach[:3, :3] = np.linalg.inv(nominal[:3, :3]) @ obj_T_approach[:3, :3]
    m = planner.plan(cell.home_q, gmr, tcp, nominal, observed, obj_T_approach)
    assert np.allclose(m.trajectory.q[0], cell.home_q)
    assert np.allclose(m.trajectory.q[-1], m.learned[-1])
    check_limits(m.trajectory, kin.vel_limits, kin.acc_limits)
    app = kin.fk_world(m.to_approach[-1], tcp)
    assert np.allclose(app[:3, 3], (observed @ obj_T_approach)[:3, 3], atol=1e-6)
    far = nominal.copy()
    far[:3, 3] += (1.5, 0, 0)
    with pytest.raises(Unreachable):
        planner.plan(cell.home_q, gmr, tcp, nominal, far, obj_T_approach)


def _pick_insert_joints(cell, ik, tcp, pick, place, hover=0.10, n=240):
    """Joint samples of a demonstrated pick and insert: start, down to pick, up, across, down to place, up."""
    start = pick + np.array([-0.15, 0.10, 0.25])
    way = [start, pick + [0, 0, hover], pick, pick, pick + [0, 0, hover], 0.5 * (pick + place) + [0, 0, 0.2],
           place + [0, 0, hover], place, place, place + [0, 0, hover]]
    s = np.linspace(0, len(way) - 1, n)
    pts = np.array([np.interp(s, np.arange(len(way)), np.array(way)[:, k]) for k in range(3)]).T
    q, out = cell.home_q, []
    for p in pts:
        q = ik.solve_world(_down(*p), q, tcp)
        out.append(q)
    return np.array(out)


def test_the_insertion_is_the_last_descent_of_the_taught_motion(cell, kin, ik):
    from services.planning.door import insertion_segment
    from shared.errors import NotConverged

    tcp = cell.tools["vacuum_gripper"].flange_T_tcp
    pick = cell.door.module_nominal_pose[:3, 3] + [0, 0, 0.002]
    place = (cell.door.door_nominal_pose @ cell.door.door_T_module_mount)[:3, 3] + [0, 0, 0.002]
    q = _pick_insert_joints(cell, ik, tcp, pick, place)
    seg, end = insertion_segment(kin, q, tcp)
    p = np.array([kin.fk_world(x, tcp)[:3, 3] for x in seg])
    assert np.linalg.norm(end[:3, 3] - place) < 1e-6, "it ends where the module was seated"
    assert p[0, 2] - place[2] > 0.08, "it starts at the hover pose above the seat"
    assert np.max(np.linalg.norm(p[:, :2] - place[:2], axis=1)) <= 0.02, "a straight descent, not the transfer"
    assert np.all(np.diff(p[:, 2]) <= 1e-9), "it only goes down"
    with pytest.raises(NotConverged, match="no insertion descent"):
        insertion_segment(kin, np.repeat(q[:1], 20, axis=0), tcp)
