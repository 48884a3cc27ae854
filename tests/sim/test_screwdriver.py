"""Screwdriver: the bit picks a screw from the feeder and drives it into a door hole until the clutch."""

from __future__ import annotations

import numpy as np

from drivers.sim.motion import go_linear, go_to


def _flange_for_tip(rig, tip_xyz: np.ndarray) -> np.ndarray:
    """Flange pose with the bit pointing straight down and its tip at ``tip_xyz``."""
    tcp = rig.world.cell.tools["screwdriver"].flange_T_tcp
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = tip_xyz
    return T @ np.linalg.inv(tcp)


def test_pick_and_drive_a_screw(rig) -> None:
    w = rig.world
    door = w.cell.door
    rig.mount("screwdriver")
    head = w.object_pose("screw_1")[:3, 3]
    go_to(w, rig.arm, _flange_for_tip(rig, head + [0, 0, 0.05]), 2.0, kin=rig.kin)
    go_linear(w, rig.arm, _flange_for_tip(rig, head), 1.0, kin=rig.kin)
    assert w.tools.screw_on_bit == 1
    go_linear(w, rig.arm, _flange_for_tip(rig, head + [0, 0, 0.08]), 1.0, kin=rig.kin)
    assert w.object_pose("screw_1")[2, 3] > head[2] + 0.07  # the screw came along on the bit
    D = w.object_pose("door")
    hole = D[:3, :3] @ door.screw_holes[0] + D[:3, 3]
    tip = hole + [0, 0, door.screw_head_height + door.screw_shaft_length]  # screw tip at the hole mouth
    go_to(w, rig.arm, _flange_for_tip(rig, tip + [0, 0, 0.05]), 2.0, kin=rig.kin)
    go_linear(w, rig.arm, _flange_for_tip(rig, tip), 1.0, kin=rig.kin)
    st = rig.tc.screwdriver_run(torque_nm=1.5)
    assert st.screwdriver_running
    w.advance(6.0)
    st = rig.tc.state()
    assert not st.screwdriver_running and abs(st.screwdriver_torque_nm - 1.5) < 1e-6
    assert st.screwdriver_turns >= door.screw_shaft_length / 0.0005
    assert w.tools.screw_fastened[0] and w.tools.screw_on_bit is None
    go_linear(w, rig.arm, _flange_for_tip(rig, tip + [0, 0, 0.05]), 1.0, kin=rig.kin)
    seat = w.object_pose("screw_1")[:3, 3]
    assert np.linalg.norm(seat[:2] - hole[:2]) < 1e-3 and abs(seat[2] - (hole[2] + door.screw_head_height)) < 1e-3


def test_free_run_without_a_hole(rig) -> None:
    rig.mount("screwdriver")
    rig.tc.screwdriver_run(turns=5)
    rig.world.advance(1.5)
    st = rig.tc.state()
    assert not st.screwdriver_running and st.screwdriver_turns >= 5 and st.screwdriver_torque_nm < 0.1
