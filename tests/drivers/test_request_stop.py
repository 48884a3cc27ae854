"""A watchdog's stop request reaches the simulated arm at the next physics step, without waiting for a
lock another thread holds (the physics thread catching up with the wall clock, a camera's scene update)."""

from __future__ import annotations

import threading
import time

import numpy as np

from drivers.arm.arm_sim import PROTECTIVE_DECEL, SimArm
from drivers.sim.world import World


def test_a_requested_stop_brakes_from_the_next_physics_step() -> None:
    world = World(seed=3)
    arm = SimArm("sim://ur10", world=world)
    arm.connect()
    try:
        q0 = np.asarray(arm.read_state().q, dtype=float)
        arm.move_joints([2.0], [(q0 + np.r_[0.8, 0, 0, 0, 0, 0]).tolist()])
        world.step(int(0.6 / world.dt))  # well into the move
        v0 = float(np.max(np.abs(world.arm.dq())))
        assert v0 > 0.2, v0
        held, release = threading.Event(), threading.Event()

        def hold_the_lock() -> None:
            with world.lock:
                held.set()
                release.wait(5.0)

        th = threading.Thread(target=hold_the_lock, daemon=True)
        th.start()
        assert held.wait(5.0)
        t0 = time.monotonic()
        arm.request_stop()
        assert time.monotonic() - t0 < 0.05, "request_stop waited for the world's lock"
        release.set()
        th.join(5.0)
        world.step(1)
        assert arm._mode == "braking"
        # at rest within the protective stop's braking time plus the joint servo's settling
        brake_s = v0 / float(np.min(PROTECTIVE_DECEL))
        world.step(int((brake_s + 0.08) / world.dt))
        assert float(np.max(np.abs(world.arm.dq()))) < 0.01
        assert np.abs(np.asarray(arm.read_state().q) - q0).max() < 0.8 - 0.05, "stopped short of the move's end"
    finally:
        arm.close()
        world.close()
