"""The planning service's RPC logic without the bus: typed errors, joint/pose goals, winding, execute."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning import api
from services.planning.pole_demos import LAB_PATHS, generate_demo
from services.planning.rrt import path_is_free
from services.planning.service import PlanningService, tool_down_pose
from services.planning.timing import check_limits
from shared.errors import InCollision, NotFound, Unreachable, ValidationFailed


@pytest.fixture(scope="module")
def svc(cell):
    return PlanningService(cell)


def test_ik_rpc(svc, cell):
    r = svc.ik(api.IkRequest(pose=tool_down_pose(0.6, 0.2, 1.0), tool="winding_nozzle"))
    q = np.array(r.q)
    T = svc.kin.fk_world(q, cell.tools["winding_nozzle"].flange_T_tcp)
    assert np.allclose(T[:3, 3], (0.6, 0.2, 1.0), atol=1e-6) and r.n_solutions >= 1
    assert not svc.checker("winding_nozzle").in_collision(q)
    with pytest.raises(Unreachable):
        svc.ik(api.IkRequest(pose=tool_down_pose(2.5, 0.0, 1.0)))
    with pytest.raises(InCollision):
        svc.ik(api.IkRequest(pose=tool_down_pose(0.6, 0.2, 0.70), tool="winding_nozzle"))  # inside the table
    with pytest.raises(NotFound, match="unknown tool"):
        svc.ik(api.IkRequest(pose=tool_down_pose(0.6, 0.2, 1.0), tool="hammer"))
    with pytest.raises(ValidationFailed, match="rotation"):
        svc.ik(api.IkRequest(pose=np.diag([2.0, 1.0, 1.0, 1.0])))


def test_plan_joint_and_pose_goal(svc, cell, kin):
    q0 = cell.home_q
    r = svc.plan(api.PlanRequest(q_start=q0.tolist(), q_goal=(q0 + [0.8, 0.2, -0.3, 0.1, 0.2, 0.5]).tolist()))
    tr = r.trajectory
    assert np.allclose(tr.q[0], q0) and tr.duration_s > 0
    goal = tool_down_pose(0.7, 0.4, 0.86)
    r = svc.plan(api.PlanRequest(q_start=q0.tolist(), pose_goal=goal, tool="vacuum_gripper", approach_m=0.1))
    tcp = cell.tools["vacuum_gripper"].flange_T_tcp
    end = kin.fk_world(r.trajectory.q[-1], tcp)
    assert np.allclose(end[:3, 3], goal[:3, 3], atol=1e-5)
    # the last 10 cm are a straight line down
    tail = np.array([kin.fk_world(q, tcp)[:3, 3] for q in r.trajectory.waypoints[-15:]])
    assert np.allclose(tail[:, :2], goal[:2, 3], atol=1e-5)
    with pytest.raises(ValidationFailed, match="exactly one"):
        svc.plan(api.PlanRequest(q_start=q0.tolist()))


def test_plan_winding_follows_the_poles(svc, cell, kin):
    r = svc.plan_winding(api.PlanWindingRequest(q_start=cell.home_q.tolist(), poles=[7, 13, 9]))
    tr = r.trajectory
    tcp = cell.tools["winding_nozzle"].flange_T_tcp
    from services.planning.timing import TimedTrajectory

    check_limits(TimedTrajectory(tr.t, tr.q, tr.qd, np.zeros_like(tr.q)), kin.vel_limits, np.full(6, np.inf))
    P = np.array([kin.fk_world(q, tcp)[:3, 3] for q in tr.q])
    low = P[:, 2] < cell.peg_grid.plane_z
    assert low.sum() > 100  # winds below the peg tops
    # while low, the TCP stays within 2 mm of the planned winding path
    d = np.min(np.linalg.norm(P[low, None, :2] - r.xy[None], axis=2), axis=1)
    assert d.max() < 0.002
    # two turns around each chosen pole
    for pole in (7, 13, 9):
        c = svc.grid.pole_xy(pole)
        near = P[low][np.linalg.norm(P[low, :2] - c, axis=1) < 0.5 * svc.grid.pitch, :2]
        a = np.unwrap(np.arctan2(near[:, 1] - c[1], near[:, 0] - c[0]))
        assert abs(a[-1] - a[0]) / (2 * np.pi) > 1.8
    assert path_is_free(svc.checker("winding_nozzle", svc.winding_margin), tr.q, step=0.005)
    with pytest.raises(ValidationFailed, match="not on the 5x5 grid"):
        svc.plan_winding(api.PlanWindingRequest(q_start=cell.home_q.tolist(), poles=[26]))


def test_plan_winding_routes_between_the_pegs_on_a_lab_path(svc, cell, kin):
    """Lab path 3: straight transits 8 -> 12 -> 14 would cross peg 13 (and 12 -> 18 ...): the plan goes
    through the lanes between the pegs, keeps every limit (it rests at the path's sharp corners) and
    stays collision-free with the winding margin along the whole timed trajectory."""
    poles = [3, 8, 12, 14, 18, 23]
    r = svc.plan_winding(api.PlanWindingRequest(q_start=cell.home_q.tolist(), poles=poles))
    tr = r.trajectory
    from services.planning.timing import TimedTrajectory

    check_limits(TimedTrajectory(tr.t, tr.q, tr.qd, np.zeros_like(tr.q)), kin.vel_limits, np.full(6, np.inf))
    assert path_is_free(svc.checker("winding_nozzle", svc.winding_margin), tr.q, step=0.005)
    pegs = np.array([svc.grid.pole_xy(k) for k in range(1, 26)])
    assert np.linalg.norm(r.xy[:, None] - pegs[None], axis=2).min() >= 0.25 * svc.grid.pitch - 1e-9


def test_corner_indices():
    from services.planning.winding import corner_indices

    xy = np.array([[0, 0], [1, 0], [2, 0], [2, 1], [2, 1], [2.1, 2.0]], float)
    assert corner_indices(xy) == [2]  # the right angle; repeated points and a 6 degree bend are not
    assert corner_indices(xy, max_turn_deg=3.0) == [2, 4]


def test_select_poles_rpc(svc):
    d = generate_demo(LAB_PATHS[0], np.random.default_rng(2))
    r = svc.select_poles(api.SelectPolesRequest(xy=d.xy, rows=5, cols=5, pitch=0.06, origin_xy=[0, 0]))
    assert tuple(r.poles) == d.sequence and len(r.counts) == 25 and r.threshold <= 40
    # the cell's own grid by default: the same demo shifted onto it
    shifted = d.xy + svc.grid.origin_xy
    assert tuple(svc.select_poles(api.SelectPolesRequest(xy=shifted, method="circling")).poles) == d.sequence
    with pytest.raises(ValidationFailed):
        svc.select_poles(api.SelectPolesRequest(xy=np.zeros((3, 3))))


def test_execute_sends_one_goal_to_the_arm_and_reports(cell):
    from shared.errors import SafetyStop
    from shared.messages import SafetyState
    from tests.fake_arm import FakeArm

    progress: list[api.ExecuteProgress] = []
    q0 = cell.home_q
    arm = FakeArm(q0)
    try:
        s = PlanningService(cell, arm_rpc=arm.rpc, publish_progress=progress.append)
        r = s.plan(api.PlanRequest(q_start=q0.tolist(), q_goal=(q0 + [0.3, 0, 0, 0, 0, 0.3]).tolist()))
        pid = r.trajectory.plan_id
        rep = s.execute(api.ExecuteRequest(plan_id=pid))
        assert rep.completed and rep.outcome == "succeeded" and rep.samples_sent == 0
        assert len(arm.goals) == 1 and np.allclose(arm.goals[0].q, r.trajectory.q)  # the whole plan, once
        assert np.allclose(arm.q, r.trajectory.q[-1], atol=0.02)
        assert rep.duration_s >= r.trajectory.duration_s * 0.9
        assert progress[-1].state == "done" and progress[-1].fraction == 1.0
        # the arm is elsewhere: the driver refuses the goal, naming the joint
        back = s.plan(api.PlanRequest(q_start=q0.tolist(), q_goal=(q0 + [0.05, 0, 0, 0, 0, 0]).tolist()))
        with pytest.raises(ValidationFailed, match="from the trajectory's start on shoulder_pan_joint"):
            s.execute(api.ExecuteRequest(plan_id=back.trajectory.plan_id))
        # an arm that stops following: the goal aborts on its path tolerance, not reported as completed
        arm.refuse_after = 0.2
        ret = s.plan(api.PlanRequest(q_start=arm.q.tolist(), q_goal=q0.tolist()))
        rep = s.execute(api.ExecuteRequest(plan_id=ret.trajectory.plan_id))
        assert not rep.completed and rep.outcome == "aborted" and "path tolerance" in rep.reason
        arm.refuse_after = None
        with pytest.raises(NotFound):
            s.execute(api.ExecuteRequest(plan_id="nope"))
        s.on_safety(SafetyState(stop=True, zone_clear=False))
        with pytest.raises(SafetyStop):
            s.execute(api.ExecuteRequest(plan_id=pid))
        s.on_safety(SafetyState(stop=False, zone_clear=True))
        # a safety stop while executing: the goal is canceled and the execution reported as stopped
        home = s.plan(api.PlanRequest(q_start=arm.q.tolist(), q_goal=q0.tolist()))
        import threading

        stopper = threading.Timer(0.2, lambda: s.on_safety(SafetyState(stop=True, zone_clear=False)))
        stopper.start()
        rep = s.execute(api.ExecuteRequest(plan_id=home.trajectory.plan_id, speed_scale=0.2))
        assert not rep.completed and rep.outcome == "canceled" and progress[-1].state == "stopped"
    finally:
        arm.close()


def test_coil_layout_rpc(svc):
    from shared.errors import NotFound
    from shared.motors import coil_spec

    r = svc.coil_layout(api.CoilLayoutRequest(motor="M3"))
    spec = coil_spec("M3", layout="orthocyclic")  # the motor's layout in deploy/cell.toml
    assert r.layout == "orthocyclic"
    assert r.turns == spec.turns and abs(r.cff - spec.cff) < 1e-12 and r.tension_range_n[0] < r.tension_range_n[1]
    assert r.path.shape == (spec.turns * 64, 3) and r.layers * r.turns_per_layer >= r.turns
    sq = svc.coil_layout(api.CoilLayoutRequest(motor="M3", layout="orthogonal"))
    assert sq.layout == "orthogonal" and sq.turns == coil_spec("M3").turns < r.turns
    r2 = svc.coil_layout(api.CoilLayoutRequest(motor="M3", turns=10))
    assert r2.turns == 10 and r2.layers == 1
    with pytest.raises(NotFound, match="did you mean"):
        svc.coil_layout(api.CoilLayoutRequest(motor="M9"))
    with pytest.raises(ValidationFailed, match="needs 'height'"):
        svc.coil_layout(api.CoilLayoutRequest(turns=3))
    with pytest.raises(ValidationFailed, match="at most"):
        svc.coil_layout(api.CoilLayoutRequest(motor="M1", turns=10000))


def test_held_part_is_checked(svc, cell):
    """A long bar held under the gripper makes a low goal collide that is free without it."""
    q0 = cell.home_q
    goal = tool_down_pose(0.45, 0.3, 0.95)
    free = svc.plan(api.PlanRequest(q_start=q0.tolist(), pose_goal=goal, tool="vacuum_gripper"))
    assert free.trajectory.duration_s > 0
    bar_pose = np.eye(4)
    bar_pose[2, 3] = 0.08 + 0.15  # below the TCP, 30 cm long: reaches into the table
    bar = api.HeldPrimitive(name="bar", shape="cylinder", size=[0.02, 0.15], pose=bar_pose)
    with pytest.raises(InCollision):
        svc.plan(api.PlanRequest(q_start=q0.tolist(), pose_goal=goal, tool="vacuum_gripper", held=[bar]))
