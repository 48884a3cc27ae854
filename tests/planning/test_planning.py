"""RRT-Connect plans are collision-free at fine resolution and within limits after time scaling;
Cartesian lines are reachable and collision-checked."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.cartesian import cartesian_line
from services.planning.collision import CollisionChecker
from services.planning.rrt import RrtConnectPlanner, path_is_free
from services.planning.scenes import blocked_queries, pillar_scene
from services.planning.timing import check_limits, time_parameterize
from shared.errors import InCollision, LimitViolation, PlanningTimeout, Unreachable, ValidationFailed


@pytest.fixture(scope="module")
def scene(cell, kin, nozzle):
    obs = pillar_scene(cell)
    return (CollisionChecker(kin, obs, nozzle.geometry, margin=0.01),
            CollisionChecker(kin, obs, nozzle.geometry, convex_links=False))


@pytest.fixture(scope="module")
def queries(scene, ik, cell, nozzle):
    return blocked_queries(scene[0], ik, cell.home_q, nozzle.flange_T_tcp, 6, seed=11)


def test_plans_are_free_at_fine_resolution_and_timed_within_limits(scene, queries, kin):
    planner_cc, exact = scene
    planner = RrtConnectPlanner(planner_cc, seed=5)
    for qs, qg in queries:
        assert not exact.segment_free(qs, qg, 0.02)  # the straight path really is blocked
        res = planner.plan(qs, qg, timeout_s=5.0)
        assert np.allclose(res.path[0], qs) and np.allclose(res.path[-1], qg)
        assert path_is_free(exact, res.path, step=0.005)
        traj = time_parameterize(res.path, kin.vel_limits, kin.acc_limits)
        check_limits(traj, kin.vel_limits, kin.acc_limits)  # the real limits, not the tightened ones
        assert np.allclose(traj.q[0], qs, atol=1e-6) and np.allclose(traj.q[-1], qg, atol=1e-6)
        assert np.allclose(traj.qd[0], 0, atol=1e-6) and np.allclose(traj.qd[-1], 0, atol=1e-6)
        # the timed trajectory (spline through the densified path) is collision-free too
        assert path_is_free(exact, traj.q, step=0.005)
        assert np.all(traj.q >= kin.lower - 1e-9) and np.all(traj.q <= kin.upper + 1e-9)


def test_free_straight_line_is_returned_directly(checker, cell):
    q2 = cell.home_q + np.array([0.3, 0.1, -0.1, 0.0, 0.0, 0.2])
    res = RrtConnectPlanner(checker).plan(cell.home_q, q2)
    assert len(res.path) == 2


def test_start_in_collision_and_out_of_limits(checker, cell):
    planner = RrtConnectPlanner(checker)
    folded = np.array([0.0, -1.57, 3.1, -1.57, -1.57, 0.0])
    with pytest.raises(InCollision, match="start"):
        planner.plan(folded, cell.home_q)
    with pytest.raises(LimitViolation):
        planner.plan(cell.home_q, cell.home_q + np.array([0, 0, 4.0, 0, 0, 0]))
    with pytest.raises(ValidationFailed):
        planner.plan(cell.home_q, cell.home_q[:5])


def test_timeout_is_typed(scene, queries):
    planner = RrtConnectPlanner(scene[0])
    qs, qg = queries[0]
    with pytest.raises(PlanningTimeout):
        planner.plan(qs, qg, timeout_s=1e-5)


def test_acc_limits_are_tightened_for_toppra(kin):
    path = np.array([[0, 0, 0, 0, 0, 0], [1.0, 0.5, 0, 0, 0, 0], [1.0, 1.5, 1.0, -1.0, 0, 2.0]])
    traj = time_parameterize(path, kin.vel_limits, kin.acc_limits)
    check_limits(traj, kin.vel_limits, kin.acc_limits)
    peak = np.max(np.abs(traj.qdd) / kin.acc_limits)
    assert 0.6 < peak <= 1.0  # uses the limits, without exceeding them
    with pytest.raises(LimitViolation, match="acceleration"):
        check_limits(traj, kin.vel_limits, kin.acc_limits * 0.5)


def test_cartesian_line_down_and_blocked(ik, checker, kin, nozzle, cell):
    q0 = ik.solve_world(_down(0.6, -0.2, 1.05), cell.home_q, nozzle.flange_T_tcp)
    path = cartesian_line(ik, checker, q0, _down(0.6, -0.2, 0.95), nozzle.flange_T_tcp)
    tcp = np.array([kin.fk_world(q, nozzle.flange_T_tcp)[:3, 3] for q in path])
    # the TCP stays on the line
    assert np.allclose(tcp[:, :2], [0.6, -0.2], atol=1e-6)
    assert np.all(np.diff(tcp[:, 2]) < 0)
    with pytest.raises(InCollision, match="collides"):
        cartesian_line(ik, checker, q0, _down(0.6, -0.2, 0.70), nozzle.flange_T_tcp)  # into the table
    with pytest.raises(Unreachable):
        cartesian_line(ik, checker, q0, _down(1.9, -0.2, 1.0), nozzle.flange_T_tcp)


def _down(x, y, z):
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = (x, y, z)
    return T
