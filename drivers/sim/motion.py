"""Scripted arm motions in the sim (for the simulated operator, macros and tests).

:func:`go_to` plans a joint-space move to a flange pose with the sim kinematics (IK seeded at the
current joints) and runs it through an arm driver while stepping the world, so it works on a world
that nobody else steps (tests) and -- with ``step=False`` -- on one a runner thread steps.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.arm.base import Arm
from drivers.sim.kin import ArmKinematics
from drivers.sim.world import World
from shared.cell import make_pose


def flange_down(xyz: np.ndarray | list[float], yaw_deg: float = 0.0) -> np.ndarray:
    """A flange pose at ``xyz`` with the tool axis (flange z) pointing straight down."""
    return make_pose(xyz, [180.0, 0.0, yaw_deg])


def go_to(world: World, arm: Arm, world_T_flange: np.ndarray, duration: float = 2.0, *,
          kin: ArmKinematics | None = None, step: bool = True, settle: float = 0.1, timeout: float = 30.0) -> np.ndarray:
    """Move the flange to ``world_T_flange`` in ``duration`` s; returns the goal joint positions."""
    kin = kin or ArmKinematics(world.cell)
    q0 = arm.read_state().q
    q = kin.ik_near(world_T_flange, q0, world.cell.home_q)
    arm.move_joints([duration], [q])
    if step:
        world.advance(duration + settle)
    else:
        arm.wait_until_idle(timeout=timeout)
        time.sleep(settle)
    return q


def go_linear(world: World, arm: Arm, world_T_flange: np.ndarray, duration: float = 2.0, n: int = 10, *,
              kin: ArmKinematics | None = None, step: bool = True, settle: float = 0.1) -> np.ndarray:
    """Move the flange along a straight line (``n`` IK waypoints) to ``world_T_flange``."""
    kin = kin or ArmKinematics(world.cell)
    q = arm.read_state().q
    T0 = kin.fk(q)
    qs, ts = [], []
    for i in range(1, n + 1):
        s = i / n
        s = 3 * s * s - 2 * s * s * s  # smooth start and stop along the line
        T = world_T_flange.copy()
        T[:3, 3] = (1 - s) * T0[:3, 3] + s * world_T_flange[:3, 3]
        q = kin.ik(T, q)
        qs.append(q)
        ts.append(duration * i / n)
    arm.move_joints(ts, qs)
    if step:
        world.advance(duration + settle)
    else:
        arm.wait_until_idle()
        time.sleep(settle)
    return q
