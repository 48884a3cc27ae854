"""The wire-tension sensor in the shared world (``sim://tension``): reads :class:`drivers.sim.wire.Wire`.

The wire model is driven every physics step by the winding nozzle's tip (see drivers/sim/wire.py for the
physics: braked spool, compliance, wrapping around poles, breaking load).
"""

from __future__ import annotations

from typing import Any

from drivers.sim.hub import shared_world
from drivers.sim.world import World
from drivers.tension.base import TensionFeatures, TensionSensor
from shared.cell import load_cell


class SimTension(TensionSensor):
    address_form = "sim://tension[?rate_hz=100]"

    def __init__(self, address: Any, world: World | None = None, **kwargs: Any) -> None:
        self._world_arg = world
        self.world: World | None = None
        super().__init__(address, **kwargs)

    def _features(self) -> TensionFeatures:
        wire = (self._world_arg.cell if self._world_arg is not None else load_cell()).wire
        return TensionFeatures(rate_hz=self.options["rate_hz"], max_tension_n=2 * wire.breaking_load_n,
                               breaking_load_n=wire.breaking_load_n, default_range_n=wire.default_range_n)

    def _connect(self) -> None:
        self.world = self._world_arg or shared_world()

    def _close(self) -> None:
        pass

    def _send_range(self, range_n: tuple[float, float]) -> None:
        assert self.world is not None
        self.world.wire.range_n = range_n

    def _read_raw(self) -> tuple[float, bool, float, float]:
        w = self.world
        assert w is not None
        with w.lock:
            st = w.wire.status()
            return st.tension_n, st.state == "broken", st.wire_out_m, w.time
