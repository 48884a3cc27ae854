"""The planning service over a real Zenoh router on loopback: RPCs, typed errors, execute as an arm goal.

A wiring test: the service runs in this process (shared.testing_bus.in_process) on the session's router."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.planning import api
from services.planning.pole_demos import LAB_PATHS, generate_demo
from services.planning.service import tool_down_pose
from shared.bus import Bus
from shared.cell import load_cell
from shared.errors import InCollision, Unreachable, ValidationFailed
from shared.messages import ArmState, keys
from shared.settings import load_deployment
from shared.testing_bus import in_process, rpc_caller, wait_until

CELL = "plantest"
_call = rpc_caller("planning", api.RPC_METHODS, timeout=30.0)


@pytest.fixture
def deployment(deployment_with) -> Path:
    return deployment_with([{"name": "planning", "kind": "planning"}], cell=CELL, shared_router=True)


def test_planning_process_over_the_bus(deployment: Path):
    dep = load_deployment(deployment)
    cell = load_cell()
    home = cell.home_q
    with in_process(deployment, "planning"), Bus.open(dep.zenoh, cell=CELL, process="fake-arm", alive=False) as bus:
        from tests.fake_arm import FakeArm

        progress: list[api.ExecuteProgress] = []
        bus.subscribe(api.progress_key(CELL), api.ExecuteProgress, progress.append)
        n = {"i": 0}

        def publish_state(st: ArmState) -> None:  # the stand-in driver's stream, 50 Hz
            n["i"] += 1
            if n["i"] % 10 == 0:
                bus.publish(keys.arm_state(CELL), st)

        arm = FakeArm(home, tool="winding_nozzle", on_state=publish_state)
        arm.serve(bus, CELL)

        def up() -> bool:
            try:
                _call(bus, "ik", api.IkRequest(pose=tool_down_pose(0.6, 0.2, 1.0)), timeout=2.0)
                return True
            except Exception:  # noqa: BLE001 - not up yet
                return False

        assert wait_until(up, 90, 0.3), "planning process did not come up"
        ik = _call(bus, "ik", api.IkRequest(pose=tool_down_pose(0.6, 0.2, 1.0)))
        assert len(ik.q) == 6
        with pytest.raises(Unreachable, match="residual"):
            _call(bus, "ik", api.IkRequest(pose=tool_down_pose(2.5, 0.0, 1.0)))
        with pytest.raises(InCollision):
            _call(bus, "ik", api.IkRequest(pose=tool_down_pose(0.6, 0.2, 0.7)))
        with pytest.raises(ValidationFailed):
            _call(bus, "plan", api.PlanRequest(q_start=home.tolist()))

        d = generate_demo(LAB_PATHS[3], np.random.default_rng(4))
        sel = _call(bus, "select_poles", api.SelectPolesRequest(xy=d.xy, rows=5, cols=5, pitch=0.06, origin_xy=[0, 0]))
        assert tuple(sel.poles) == d.sequence

        goal = (home + np.array([0.4, 0.1, -0.1, 0.0, 0.1, 0.3])).tolist()
        plan = _call(bus, "plan", api.PlanRequest(q_start=home.tolist(), q_goal=goal))
        tr = plan.trajectory
        assert tr.q.shape[1] == 6 and np.allclose(tr.q[-1], goal, atol=1e-6)
        rep = _call(bus, "execute", api.ExecuteRequest(plan_id=tr.plan_id), timeout=tr.duration_s + 20)
        assert rep.completed and rep.outcome == "succeeded"
        assert len(arm.goals) == 1 and np.allclose(arm.goals[0].q, tr.q)
        assert np.allclose(arm.q, goal, atol=0.02)
        assert wait_until(lambda: any(p.state == "done" for p in progress), 5)
        arm.close()

def test_the_jobs_tool_motions_are_served_over_the_bus(deployment: Path):
    """fk and lift as the scheduler calls them (its clients resolve planning's TOOL_RPC_METHODS)."""
    from services.scheduler.clients import resolve

    dep = load_deployment(deployment)
    cell = load_cell()
    with in_process(deployment, "planning"), Bus.open(dep.zenoh, cell=CELL, process="job", alive=False) as bus:
        def call(method: str, **fields):
            req, rep = resolve("planning", method)
            return bus.call(keys.rpc(CELL, "planning", method), req(**fields), rep, timeout=30.0)

        assert wait_until(lambda: _answers(lambda: call("fk", q=cell.home_q.tolist())), 60, 0.5)
        T = call("fk", q=cell.home_q.tolist(), tool="winding_nozzle").poses[0]
        assert T.shape == (4, 4) and abs(T[3, 3] - 1.0) < 1e-12
        line = call("lift", q_start=cell.home_q.tolist(), dz_m=0.05)
        assert line.q.shape[1] == 6 and line.t[-1] > 0
        with pytest.raises(ValidationFailed, match="unknown tool"):
            call("fk", q=cell.home_q.tolist(), tool="hammer")


def _answers(fn) -> bool:
    try:
        fn()
        return True
    except Exception:  # noqa: BLE001 - not up yet
        return False
