"""The scheduler's motion helpers against the real planning service logic and a stand-in arm driver."""

from __future__ import annotations

import logging
import types

import numpy as np
import pytest

from services.planning import api
from services.planning.service import PlanningService
from services.planning.tool_motion import ToolMotion
from services.scheduler import motions
from services.scheduler.clients import resolve
from shared.cell import load_cell
from shared.errors import SafetyStop
from shared.messages import SafetyState
from tests.fake_arm import FakeArm


class Ctx:
    """What motions need of a JobContext: checkpoint, call, the arm's state, log, safety check."""

    log = logging.getLogger("test.motions")

    job_id = 1

    def __init__(self, arm: FakeArm) -> None:
        self.arm = arm
        self.clients = types.SimpleNamespace(latest=self.latest, call=self.call, cell="test")  # keys: the name
        self.cell = load_cell()  # JobContext.cell: the cell description
        self.safety_stop = False
        self.heal = False  # the arm follows again after the first execution

    def checkpoint(self) -> None:
        pass

    def check_safety(self) -> None:
        if self.safety_stop:
            raise SafetyStop("the danger zone is not clear")

    def latest(self, key, type_, timeout=3.0):
        return self.arm.state()

    def call(self, service, method, /, timeout=30.0, **fields):
        if service == "arm":  # the scheduler's own goals (play_open_loop)
            fn, req = FakeArm.METHODS[method]
            return getattr(self.arm, fn)(req(**fields))
        assert service == "planning"
        if method == "execute":
            rep = svc.execute(api.ExecuteRequest(**fields))
            if self.heal:
                self.arm.refuse_after = None
            return rep
        req, _ = resolve("planning", method)  # plan, lift, ...: the service's handlers, as the bus serves them
        handler = getattr(svc, method, None) or getattr(ToolMotion(svc), method)
        return handler(req(**fields))


svc: PlanningService


@pytest.fixture
def rig():
    global svc
    cell = load_cell()
    svc = PlanningService(cell)
    arm = FakeArm(cell.home_q, on_state=svc.on_arm_state)
    svc.arm_rpc = arm.rpc
    svc.on_arm_state(arm.state())
    yield cell, arm, Ctx(arm)
    arm.close()


def test_a_motion_the_arm_stopped_in_is_planned_again_from_where_it_stopped(rig) -> None:
    cell, arm, ctx = rig
    goal = cell.home_q + [0.5, -0.2, 0.3, 0.0, 0.2, 0.4]
    arm.refuse_after, ctx.heal = 0.3, True  # the first execution: the arm stops following after 0.3 s
    out = motions.move_joints(ctx, goal, "test motion")
    assert out["replans"] == 1
    assert np.abs(arm.q - goal).max() < 0.02


def test_a_motion_that_never_completes_fails_naming_it(rig, monkeypatch) -> None:
    cell, arm, ctx = rig
    monkeypatch.setattr(motions, "REPLANS", 1)
    arm.refuse_after = 0.0  # the arm never follows
    with pytest.raises(motions.MotionIncomplete, match=r"test motion: the arm is 0\.\d+ rad from the end"):
        motions.move_joints(ctx, cell.home_q + [0.3, 0, 0, 0, 0, 0], "test motion")


def test_a_safety_stop_is_not_planned_around(rig) -> None:
    cell, arm, ctx = rig
    arm.refuse_after = 0.05
    ctx.safety_stop = True
    svc.on_safety(SafetyState(stop=True, zone_clear=False))
    with pytest.raises(SafetyStop):
        motions.move_joints(ctx, cell.home_q + [0.3, 0, 0, 0, 0, 0], "test motion")


def test_a_tool_left_among_the_pegs_is_lifted_out_before_planning(rig) -> None:
    """A failed lab winding leaves the nozzle between the pegs: the next job's first motion must not fail
    on 'start configuration is in collision' (every later job of the demo did)."""
    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics
    from services.scheduler.motions import TOOL_DOWN
    from shared.errors import InCollision

    cell, arm, ctx = rig
    g = cell.peg_grid
    tip = np.eye(4)
    tip[:3, :3] = TOOL_DOWN
    tip[:3, 3] = [*(0.5 * (g.pole_xy(13) + g.pole_xy(14))), g.plane_z - 0.3 * g.peg_height]
    kin = Kinematics(world_T_base=cell.robot_base)
    arm.q = UrAnalyticIK(kin).solve_world(tip, cell.home_q, cell.tools["winding_nozzle"].flange_T_tcp)
    arm.tool = "winding_nozzle"
    svc.on_arm_state(arm.state())
    with pytest.raises(InCollision, match="start configuration"):
        svc.plan(api.PlanRequest(q_start=arm.q.tolist(), q_goal=cell.home_q.tolist()))
    z0 = kin.fk_world(arm.q)[2, 3]
    lifted: list[float] = []
    orig = motions.lift_straight_up

    def spy(ctx, what, **kw):
        out = orig(ctx, what, **kw)
        lifted.append(kin.fk_world(arm.q)[2, 3] - z0)
        return out

    motions.lift_straight_up = spy
    try:
        motions.home(ctx)
    finally:
        motions.lift_straight_up = orig
    assert lifted and lifted[0] > 0.09, "the tool went straight up out of the peg field first"
    assert np.abs(arm.q - cell.home_q).max() < 1e-6
