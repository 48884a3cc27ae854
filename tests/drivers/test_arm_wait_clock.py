"""An arm's wait for the end of a motion counts on the arm's clock: a sim that a loaded machine runs slower
than real time finishes its moves instead of timing out on the wall clock."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.registry import open_device
from drivers.sim.runner import WorldRunner
from drivers.sim.world import World
from shared.errors import DeviceError


@pytest.fixture
def slow_sim_arm():
    """The simulated UR10 in a world stepped at a fifth of real time (a CPU-starved sim)."""
    world = World(seed=0)
    runner = WorldRunner(world, rtf=0.2).start()
    arm = open_device("sim://ur10", kind="arm", world=world)
    arm.connect()
    try:
        yield arm, world, runner
    finally:
        arm.close()
        runner.stop()
        world.close()


def test_a_move_of_a_sim_slower_than_real_time_ends_within_its_sim_time_limit(slow_sim_arm) -> None:
    arm, _, _ = slow_sim_arm
    q = np.asarray(arm.read_state().q)
    goal = q + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    dur = arm.move_joints([0.5], [goal])
    t0 = time.monotonic()
    arm.wait_until_idle(timeout=dur + 1.0)  # 1.5 s of arm time: ~2.5 s of wall time at a fifth of real time
    wall = time.monotonic() - t0
    assert wall > dur + 1.0, f"the sim ran at real time ({wall:.2f} s), so this tested nothing"
    assert np.allclose(arm.read_state().q, goal, atol=0.01)


def test_a_sim_whose_clock_stopped_times_out_on_the_wall_clock(slow_sim_arm) -> None:
    arm, _, runner = slow_sim_arm
    q = np.asarray(arm.read_state().q)
    arm.move_joints([0.5], [q + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])])
    runner.stop()  # the world stops stepping: the arm stays "moving" and its clock stands still
    t0 = time.monotonic()
    with pytest.raises(DeviceError, match="clock stopped"):
        arm.wait_until_idle(timeout=0.2)
    assert 1.5 < time.monotonic() - t0 < 6.0  # ten times the limit on the wall clock
