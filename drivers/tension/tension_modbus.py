"""A wire-tension transmitter over Modbus RTU (``modbus-tension://dev/ttyUSB1?slave=1&baud=19200``).

Polls the transmitter's input registers (map and scaling in :mod:`drivers.tension.modbus_protocol`) with
pymodbus, imported only here. The wire-break alarm is latched here as well: once the transmitter has
reported a break, the wire stays ``broken`` until the driver is reconnected (a broken wire is re-threaded
by a person, who then restarts the device). The breaking load and the default range come from the cell's
wire (deploy/cell.toml ``[wire]``) unless given as options. A Modbus error or timeout is a DeviceError
naming the port and slave.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

from drivers.arm.base import positive_float
from drivers.base import Option, parse_int
from drivers.modbus_link import ModbusBackend, ModbusSerialLink
from drivers.tension.base import TensionFeatures, TensionSensor
from drivers.tension.modbus_protocol import N_REGS, decode
from shared.errors import ConfigError


def _register(v: str) -> int:
    n = parse_int(v)
    if not 0 <= n <= 65535 - 5:
        raise ValueError(f"{n} is not a register address 0..65530")
    return n


class ModbusTension(ModbusBackend, TensionSensor):
    address_form = ("modbus-tension://dev/ttyUSB1[?slave=1&baud=19200&register=0&resolution_n=0.001"
                    "&m_per_count=0.0001&max_n=100&breaking_load_n=<cell wire>&rate_hz=100]")
    options_spec: ClassVar[dict[str, Option]] = {
        **TensionSensor.options_spec,
        "slave": Option(parse_int, 1, "a Modbus slave id 1..247"),
        "baud": Option(parse_int, 19200, "a baud rate, e.g. 9600, 19200, 115200"),
        "register": Option(_register, 0, "the first input register of the tension block (0..65530)"),
        "resolution_n": Option(positive_float, 0.001, "N per count of the tension registers (> 0)"),
        "m_per_count": Option(positive_float, 1e-4, "metres of wire per spool-encoder count (> 0)"),
        "max_n": Option(positive_float, 100.0, "the transmitter's measuring range in N (> 0)"),
        "breaking_load_n": Option(positive_float, None, "the wire's breaking load in N (default: the cell's wire)"),
    }

    def __init__(self, address: Any, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        if not self.address.target:
            raise ConfigError(f"{self.address}: expected a serial device path, {self.address_form}")
        if not 1 <= self.options["slave"] <= 247:
            raise ConfigError(f"{self.address}: option slave={self.options['slave']}: expected a Modbus slave id 1..247")
        self.port = "/" + self.address.target.lstrip("/")
        self._link: ModbusSerialLink | None = None
        self._broken = False

    def _features(self) -> TensionFeatures:
        from shared.cell import load_cell

        wire = load_cell().wire
        bl = self.options["breaking_load_n"] or wire.breaking_load_n
        lo, hi = wire.default_range_n
        if hi >= bl:
            lo, hi = 0.1 * bl, 0.5 * bl
        return TensionFeatures(rate_hz=self.options["rate_hz"], max_tension_n=self.options["max_n"],
                               breaking_load_n=float(bl), default_range_n=(float(lo), float(hi)))

    def _connect(self) -> None:
        self._broken = False  # a reconnect is how a re-threaded wire is acknowledged
        super()._connect()

    def _read_raw(self) -> tuple[float, bool, float, float]:
        assert self._link is not None
        regs = self._link.read_input_registers(self.options["register"], N_REGS)
        t, broken, _overload, out = decode(regs, self.options["resolution_n"], self.options["m_per_count"])
        self._broken = self._broken or broken
        return t, self._broken, out, time.monotonic()
