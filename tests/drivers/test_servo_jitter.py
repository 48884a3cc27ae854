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
