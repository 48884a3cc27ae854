"""Servo targets delivered in a bunch (a busy host, a congested link) are judged by the sender's spacing,
not by their arrival: a bunch is accepted, a real jump is still refused."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.arm.arm_sim import SimArm
from drivers.sim.world import World
from shared.errors import LimitViolation


@pytest.fixture
def arm():
    world = World(seed=3)
    a = SimArm("sim://ur10", world=world)
    a.connect()
    yield a
    a.close()
    world.close()


def test_bunched_targets_with_sender_stamps_are_accepted(arm: SimArm) -> None:
    q0 = arm.read_state().q
    t0 = time.time()
    step = 0.8 * 2.16 * 0.002  # 80 % of the shoulder's velocity limit at 500 Hz
    arm.servo(q0, stamp_s=t0)
    for i in range(1, 30):  # 29 targets the sender spaced 2 ms apart, arriving at once
        arm.servo(q0 + np.r_[step * i, 0, 0, 0, 0, 0], stamp_s=t0 + 0.002 * i)


def test_a_jump_is_refused_even_with_a_late_stamp(arm: SimArm) -> None:
    q0 = arm.read_state().q
    t0 = time.time()
    arm.servo(q0, stamp_s=t0)
    with pytest.raises(LimitViolation, match="servo target jumps"):
        arm.servo(q0 + np.r_[0.3, 0, 0, 0, 0, 0], stamp_s=t0 + 10.0)  # a bogus stamp cannot excuse it


def test_without_stamps_a_bunch_within_the_jitter_window_is_accepted(arm: SimArm) -> None:
    q0 = arm.read_state().q
    arm.servo(q0)
    arm.servo(q0 + np.r_[0.03, 0, 0, 0, 0, 0])  # 30 mrad at once: within 25 ms at the limit
    with pytest.raises(LimitViolation):
        arm.servo(q0 + np.r_[0.3, 0, 0, 0, 0, 0])


def test_a_speed_change_just_before_a_gap_in_the_stream_does_not_throw_the_arm_off_its_path() -> None:
    """Two targets a physics step apart with different speeds (a tension controller slowing the nozzle),
    then 80 ms without targets (a busy sender): the arm stays on the path within 2 mrad. Before the
    feed-forward acceleration was bounded and dropped on a stalled stream it went 79 mrad off."""
    world = World(seed=3)
    arm = SimArm("sim://ur10", world=world)
    arm.connect()
    try:
        q0 = np.array([-1.21, -1.21, 1.89, -2.25, -1.57, -2.78])
        world.set_arm_q(q0)
        shape = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])

        def at(tau: float) -> tuple[np.ndarray, np.ndarray]:
            return (q0 + 0.03 * shape * np.array([np.sin(5 * tau), np.cos(5 * tau) - 1, np.sin(5 * tau), 0, 0, 0]),
                    0.15 * shape * np.array([np.cos(5 * tau), -np.sin(5 * tau), np.cos(5 * tau), 0, 0, 0]))

        tau, worst = 0.0, 0.0
        for k in range(200):
            if k == 100:
                for scale in (0.3, 1.2, 0.3):
                    tau += 0.008 * scale
                    q, dq = at(tau)
                    arm.servo(q, dq * scale)
                    world.step(1)
                steps = 40  # the sender's gap
            else:
                tau += 0.008 * 1.2
                q, dq = at(tau)
                arm.servo(q, dq * 1.2)
                steps = 4  # 125 Hz stream, 500 Hz physics
            for _ in range(steps):
                world.step(1)
                worst = max(worst, float(np.abs(world.arm_q() - at(tau)[0]).max()))
        assert worst < 0.002, f"the arm went {worst * 1e3:.1f} mrad off the streamed path"
    finally:
        arm.close()
        world.close()
