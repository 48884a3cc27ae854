"""End to end: the planning process plans and streams a trajectory to the MuJoCo arm driver process."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from services.planning import api
from services.planning.service import tool_down_pose
from shared import testing_bus
from shared.bus import Bus
from shared.messages import ArmState, keys
from shared.settings import load_deployment

CELL = "plansim"


@pytest.mark.slow
def test_plan_and_execute_on_the_sim_arm(tmp_path: Path):
    port = testing_bus.free_port()
    dep_path = testing_bus.write_deployment(tmp_path / "deploy.toml", port,
                                [{"name": "drivers", "kind": "drivers", "devices": ["arm"]},
                                 {"name": "planning", "kind": "planning"}],
                                cell=CELL, devices={"arm": "sim://ur10"}, data_dir=tmp_path / "data")
    with testing_bus.router_process(port):
        dep = load_deployment(dep_path)
        procs = [testing_bus.start_process(dep_path, "drivers"), testing_bus.start_process(dep_path, "planning")]
        try:
            with Bus.open(dep.zenoh, cell=CELL, process="tester", alive=False) as bus:
                states: list[ArmState] = []
                bus.subscribe(keys.arm_state(CELL), ArmState, states.append)
                assert testing_bus.wait_until(lambda: len(states) > 10, 90, 0.2), "no arm state from the sim"

                def call(method, req, timeout=30.0):
                    return bus.call(keys.rpc(CELL, "planning", method), req, api.RPC_METHODS[method][1], timeout=timeout)

                def up() -> bool:
                    try:
                        call("ik", api.IkRequest(pose=tool_down_pose(0.6, 0.2, 1.1)), timeout=2.0)
                        return True
                    except Exception:  # noqa: BLE001 - not up yet
                        return False

                assert testing_bus.wait_until(up, 90, 0.3), "planning process did not come up"
                q0 = np.array(states[-1].q)
                goal = call("ik", api.IkRequest(pose=tool_down_pose(0.55, -0.25, 1.05), q_seed=q0.tolist())).q
                plan = call("plan", api.PlanRequest(q_start=q0.tolist(), q_goal=goal))
                tr = plan.trajectory
                rep = call("execute", api.ExecuteRequest(plan_id=tr.plan_id), timeout=tr.duration_s + 30)
                assert rep.completed
                time.sleep(0.5)
                err = np.max(np.abs(np.array(states[-1].q) - np.array(goal)))
                assert err < 0.02, f"arm ended {err:.4f} rad from the goal"
        finally:
            for p in procs:
                testing_bus.stop_process(p)
