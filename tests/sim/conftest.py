from __future__ import annotations

import pytest

from drivers.arm.arm_sim import SimArm
from drivers.ft.ft_sim import SimFT
from drivers.sim.kin import ArmKinematics
from drivers.sim.world import World
from drivers.tension.tension_sim import SimTension
from drivers.toolchanger.toolchanger_sim import SimToolChanger


class Rig:
    """A world with the sim arm, FT, tension sensor and tool changer connected to it."""

    def __init__(self, seed: int = 0) -> None:
        self.world = World(seed=seed)
        self.arm = SimArm("sim://ur10", world=self.world).connect()
        self.ft = SimFT("sim://ft", world=self.world).connect()
        self.tension = SimTension("sim://tension", world=self.world).connect()
        self.tc = SimToolChanger("sim://toolchanger", world=self.world).connect()
        self.kin = ArmKinematics(self.world.cell)

    def mount(self, tool: str) -> None:
        """Fetch ``tool`` from its rack slot: above it, straight down, lock, straight up."""
        from drivers.sim.motion import go_linear, go_to

        R = self.world.cell.tools[tool].rack_pose
        above = R.copy()
        above[2, 3] += 0.15
        go_to(self.world, self.arm, above, 2.0, kin=self.kin)
        go_linear(self.world, self.arm, R, 1.5, kin=self.kin)
        st = self.tc.lock()
        assert st.tool == tool, st
        go_linear(self.world, self.arm, above, 1.5, kin=self.kin)

    def close(self) -> None:
        for d in (self.arm, self.ft, self.tension, self.tc):
            d.close()
        self.world.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()
