"""Multi-step device routines that combine the arm and the tool changer: mount and unmount a tool.

They use the same UR10 kinematics as the sim (Pinocchio on example-robot-data's URDF) and the rack poses
of the cell description, and only the public driver APIs, so they run against real devices as well.
The approach is along the tool axis: 12 cm above the rack pose, straight down, lock, straight up.
"""

from __future__ import annotations

import numpy as np

from drivers.arm.base import Arm
from drivers.sim.kin import ArmKinematics
from drivers.toolchanger.base import ToolChanger, ToolChangerStatus
from shared.cell import Cell
from shared.errors import DeviceError

APPROACH_M = 0.12


def _move(arm: Arm, kin: ArmKinematics, target: np.ndarray, duration: float, n: int = 1) -> None:
    q = arm.read_state().q
    T0 = kin.fk(q)
    qs, ts = [], []
    for i in range(1, n + 1):
        s = i / n
        T = target.copy()
        if n > 1:
            s = 3 * s * s - 2 * s * s * s
            T[:3, 3] = (1 - s) * T0[:3, 3] + s * target[:3, 3]
        q = kin.ik(T, q)
        qs.append(q)
        ts.append(duration * i / n)
    arm.move_joints(ts, qs)
    arm.wait_until_idle(timeout=duration / arm.speed_scaling + 10.0)


def _above(cell: Cell, tool: str) -> tuple[np.ndarray, np.ndarray]:
    rack = cell.tools[tool].rack_pose
    above = rack.copy()
    above[:3, 3] -= APPROACH_M * rack[:3, 2]  # back off along the tool axis (it points down in the rack)
    return rack, above


def unmount_tool(arm: Arm, tc: ToolChanger, cell: Cell, kin: ArmKinematics, duration: float = 2.5) -> ToolChangerStatus:
    """Put the mounted tool back into its rack slot; no-op when none is mounted."""
    st = tc.state()
    if st.tool is None:
        if st.locked:
            tc.unlock()
        return tc.state()
    rack, above = _above(cell, st.tool)
    _move(arm, kin, above, duration)
    _move(arm, kin, rack, duration * 0.6, n=8)
    st = tc.unlock(force=False)
    _move(arm, kin, above, duration * 0.6, n=8)
    if st.tool_present:
        raise DeviceError(f"unmount: the tool changer still reports a tool after unlocking: {st}")
    return tc.state()


def mount_tool(arm: Arm, tc: ToolChanger, cell: Cell, kin: ArmKinematics, tool: str,
               duration: float = 2.5) -> ToolChangerStatus:
    """Fetch ``tool`` from the rack (after returning another mounted tool)."""
    st = tc.state()
    if st.tool == tool:
        return st
    if st.tool is not None or st.locked:
        unmount_tool(arm, tc, cell, kin, duration)
    rack, above = _above(cell, tool)
    _move(arm, kin, above, duration)
    _move(arm, kin, rack, duration * 0.6, n=8)
    st = tc.lock()
    if st.tool != tool:
        tc.unlock(force=True)
        raise DeviceError(f"mount: locking at the {tool} rack slot did not pick up the tool (changer reports {st.tool})")
    _move(arm, kin, above, duration * 0.6, n=8)
    return tc.state()
