"""The wire-tension sensor in the shared world (``sim://tension``): reads :class:`drivers.sim.wire.Wire`.

The wire model is driven every physics step by the winding nozzle's tip (see drivers/sim/wire.py for the
physics: braked spool, compliance, wrapping around poles, breaking load).
"""

from __future__ import annotations

from drivers.sim.hub import SimBacked
from drivers.tension.base import TensionFeatures, TensionSensor


class SimTension(SimBacked, TensionSensor):
    address_form = "sim://tension[?rate_hz=100]"

    def _features(self) -> TensionFeatures:
        wire = self.sim_cell.wire
        return TensionFeatures(rate_hz=self.options["rate_hz"], max_tension_n=2 * wire.breaking_load_n,
                               breaking_load_n=wire.breaking_load_n, default_range_n=wire.default_range_n)

    def _send_range(self, range_n: tuple[float, float]) -> None:
        assert self.world is not None
        self.world.wire.range_n = range_n

    def _read_raw(self) -> tuple[float, bool, float, float]:
        w = self.world
        assert w is not None
        with w.lock:
            st = w.wire.status()
            return st.tension_n, st.state == "broken", st.wire_out_m, w.time
