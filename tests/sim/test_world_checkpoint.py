"""The simulated world's checkpoint: a world restored from it is the world that was saved (the arm, the
tool rig, the wire), so a drivers process killed mid-winding comes back to the same cell."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from drivers.address import parse_address
from drivers.registry import open_device
from drivers.sim.world import World
from shared.errors import ValidationFailed


def test_a_restored_world_is_the_saved_one_and_holds_still() -> None:
    w = World()
    arm = open_device(parse_address("sim://ur10"), kind="arm", world=w)
    arm.connect()
    q0 = arm.read_state().q
    arm.move_joints([1.0], [q0 + 0.3])
    w.advance(0.5)  # mid-motion
    w.wire.max_tension = 12.5  # plain state beside MuJoCo's: the wire's and the tool rig's
    w.tools.screw_fastened = [True, False, True]
    saved = pickle.loads(pickle.dumps(w.checkpoint()))
    q_saved, t_saved = w.arm_q().copy(), w.time
    w.advance(0.5)

    back = World()
    back.restore(saved)
    assert np.abs(back.arm_q() - q_saved).max() == 0.0 and back.time == pytest.approx(t_saved)
    assert (back.tools.screw_fastened, back.wire.max_tension) == ([True, False, True], 12.5)
    arm2 = open_device(parse_address("sim://ur10"), kind="arm", world=back)
    arm2.connect()  # a new driver on the restored world: the arm stays where it was
    back.advance(0.5)
    assert np.abs(back.arm_q() - q_saved).max() < 1e-6
    assert np.abs(arm2.read_state().dq).max() < 1e-4


def test_a_checkpoint_of_another_format_is_refused() -> None:
    with pytest.raises(ValidationFailed, match="format 1"):
        World().restore({"format": 99})
