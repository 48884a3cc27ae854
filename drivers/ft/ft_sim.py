"""The FT sensor in the shared world (``sim://ft``): MuJoCo force/torque site sensors at the flange.

The site sits on the UR10's ``tool0`` body; everything mounted on the changer hangs from tool0 through
weld constraints (tool, and the part welded to the vacuum gripper), and MuJoCo's site sensors include
constraint forces, so the reading carries the tool's and the held part's weight. The sign is turned into
"force the load exerts on the sensor" (a hanging 1 kg part reads about +9.81 N along gravity).
"""

from __future__ import annotations

from typing import Any, ClassVar

import mujoco
import numpy as np

from drivers.base import Option
from drivers.ft.base import FTSensor
from drivers.sim.hub import shared_world
from drivers.sim.world import World


class SimFT(FTSensor):
    address_form = "sim://ft[?rate_hz=100&noise_n=0]"
    options_spec: ClassVar[dict[str, Option]] = {**FTSensor.options_spec,
                    "noise_n": Option(lambda v: abs(float(v)), 0.0, "a noise level in N (>= 0)")}

    def __init__(self, address: Any, world: World | None = None, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        self._world_arg = world
        self.world: World | None = None

    def _connect(self) -> None:
        self.world = self._world_arg or shared_world()
        m = self.world.model
        self._f = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")]
        self._t = m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")]
        self._rng = np.random.default_rng(self.world.seed + 101)

    def _close(self) -> None:
        pass

    def _between_samples(self) -> None:
        pass  # the sim reads the same state within one step; averaging happens over steps in the node

    def _read_raw(self) -> tuple[np.ndarray, float]:
        w = self.world
        assert w is not None
        with w.lock:
            d = w.data
            # the site sensor reports the force the child subtree (tool side) gets from the parent;
            # the load on the sensor is its negative
            raw = -np.r_[d.sensordata[self._f:self._f + 3], d.sensordata[self._t:self._t + 3]]
            t = w.time
        if self.options["noise_n"] > 0:
            n = self.options["noise_n"]
            raw = raw + self._rng.normal(0.0, 1.0, 6) * np.r_[n, n, n, n / 10, n / 10, n / 10]
        return raw, t
