"""The vision process with the simulated cell's drivers process over a real router: the sim's depth camera
feeds the safety monitor and a person walking into the danger zone puts the arm into a protective stop."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from services.vision import api
from shared import testing_bus
from shared.bus import Bus
from shared.messages import Ack, ArmState, SafetyState, keys
from shared.settings import load_deployment

CELL = "visioncell"
pytest.importorskip("drivers.node")


@pytest.mark.slow
def test_person_walking_in_stops_the_simulated_arm(tmp_path: Path):
    from drivers.api import PersonMoveRequest
    from shared.cell import load_cell

    cell = load_cell()
    port = testing_bus.free_port()
    devices = {"arm": "sim://ur10", "camera_depth": "sim://camera/depth"}
    path = testing_bus.write_deployment(tmp_path / "deploy.toml", port, [
        {"name": "sim", "kind": "drivers", "devices": ["arm", "camera_depth"], "seed": 0, "camera_fps": 15},
        {"name": "vision", "kind": "vision"},
    ], cell=CELL, devices=devices, data_dir=tmp_path / "data")
    with testing_bus.router_process(port):
        dep = load_deployment(path)
        procs = [testing_bus.start_process(path, "sim"), testing_bus.start_process(path, "vision")]
        try:
            with Bus.open(dep.zenoh, cell=CELL, process="probe", alive=False) as bus:
                states: list[SafetyState] = []
                arm: list[ArmState] = []
                bus.subscribe(keys.safety(CELL), SafetyState, states.append)
                bus.subscribe(keys.arm_state(CELL), ArmState, arm.append)
                assert testing_bus.wait_until(lambda: any(s.source_frame_stamp_ns for s in states), 90), \
                    f"no safety decision from depth frames: {states[-1:] or 'no SafetyState'}"
                assert testing_bus.wait_until(lambda: len(arm) > 0, 30)
                time.sleep(1.0)
                assert not states[-1].stop, states[-1]
                assert arm[-1].safety_mode == "normal"
                c = np.asarray(cell.danger_zone.center_xy)
                bus.call(keys.rpc(CELL, "sim", "person_move"),
                         PersonMoveRequest(x=float(c[0] + 0.5), y=float(c[1] + 0.4), speed_mps=1.5), Ack, timeout=10)
                assert testing_bus.wait_until(lambda: states[-1].stop, 30), "the person never stopped the cell"
                assert testing_bus.wait_until(lambda: arm[-1].safety_mode == "protective_stop", 10), arm[-1].safety_mode
                assert "person" in next(s.reason for s in reversed(states) if s.stop and s.source_frame_stamp_ns)
                # resume is refused while the person is there
                assert not bus.call(keys.rpc(CELL, "vision", "resume_safety"), api.ResumeSafetyRequest(), Ack).ok
        finally:
            for p in procs:
                testing_bus.stop_process(p)
