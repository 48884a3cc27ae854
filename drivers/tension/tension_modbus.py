"""A wire-tension transmitter over Modbus RTU (``modbus-tension://dev/ttyUSB1?slave=1&baud=19200``).

Polls the transmitter's registers with pymodbus (imported only here) as its register map says -- function
code, start register, data type, word order, scale, offset, status bits, encoder -- given in the address
or in a TOML file named by ``map=`` (see :mod:`drivers.tension.modbus_protocol`; the default map is
documented there). The wire-break alarm is latched here as well: once the transmitter has reported a
break, the wire stays ``broken`` until the driver is reconnected (a broken wire is re-threaded by a person,
who then restarts the device). A tared load cell reads a little below zero when unloaded: readings down to
``-zero_band_n`` are reported as 0 N with ``below_zero`` set (see the base class), not as a fault. The
breaking load and the default range come from the cell's wire (deploy/cell.toml ``[wire]``) unless given
as options. A Modbus error or timeout is a DeviceError naming the port and slave.
"""
from __future__ import annotations

import time
from typing import Any, ClassVar

from drivers.arm.base import positive_float
from drivers.base import Option, parse_int
from drivers.modbus_link import ModbusBackend, ModbusSerialLink
from drivers.tension.base import TensionFeatures, TensionSensor
from drivers.tension.modbus_protocol import ADDRESS_KEYS, load_map
from shared.errors import ConfigError


def _register(v: str) -> int:
    n = parse_int(v)
    if not 0 <= n <= 65535 - 5:
        raise ValueError(f"{n} is not a register address 0..65530")
    return n


class ModbusTension(ModbusBackend, TensionSensor):
    address_form = ("modbus-tension://dev/ttyUSB1[?slave=1&baud=19200&map=<file.toml>&function=4&register=0"
                    "&type=int32&word_order=big&scale=0.001&offset=0&status=2&break_bit=0&overload_bit=1&encoder=3"
                    "&m_per_count=0.0001&max_n=100&zero_band_n=<1 % of max_n>&breaking_load_n=<cell wire>&rate_hz=100]")
    options_spec: ClassVar[dict[str, Option]] = {
        **TensionSensor.options_spec,
        "slave": Option(parse_int, 1, "a Modbus slave id 1..247"),
        "baud": Option(parse_int, 19200, "a baud rate, e.g. 9600, 19200, 115200"),
        "map": Option(str, None, "a TOML file with the register map (keys as the address options below)"),
        "function": Option(str, None, "3 (holding registers) or 4 (input registers, the default)"),
        "register": Option(_register, None, "the first register of the tension value (0..65530; default 0)"),
        "type": Option(str, None, "the tension's data type: int16, uint16, int32 (default), uint32, float32"),
        "word_order": Option(str, None, "big (high word first, the default) or little"),
        "scale": Option(float, None, "N per count (default 0.001)"),
        "resolution_n": Option(positive_float, None, "N per count (> 0), the old name of scale"),
        "offset": Option(float, None, "N added after scaling (default 0)"),
        "status": Option(str, None, "the status register's offset from register (default 2) or none"),
        "break_bit": Option(str, None, "the wire-break bit of the status register (default 0) or none"),
        "overload_bit": Option(str, None, "the overload bit of the status register (default 1) or none"),
        "encoder": Option(str, None, "the spool encoder's offset from register (default 3) or none"),
        "m_per_count": Option(positive_float, None, "metres of wire per spool-encoder count (> 0; default 1e-4)"),
        "zero_band_n": Option(positive_float, None, "readings down to -zero_band_n N are a tared cell's zero "
                              "(default 1 % of max_n)"),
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
        self.map = load_map(self.options["map"], {k: v for k, v in self.address.options.items() if k in ADDRESS_KEYS})
        self._link: ModbusSerialLink | None = None
        self._broken = False

    def _features(self) -> TensionFeatures:
        from shared.cell import process_cell

        wire = process_cell().wire  # the driver process's cell (its deployment's [cell] file)
        bl = self.options["breaking_load_n"] or wire.breaking_load_n
        lo, hi = wire.default_range_n
        if hi >= bl:
            lo, hi = 0.1 * bl, 0.5 * bl
        band = self.options["zero_band_n"] or 0.01 * self.options["max_n"]
        return TensionFeatures(rate_hz=self.options["rate_hz"], max_tension_n=self.options["max_n"],
                               breaking_load_n=float(bl), default_range_n=(float(lo), float(hi)), zero_band_n=band)

    def _connect(self) -> None:
        self._broken = False  # a reconnect is how a re-threaded wire is acknowledged
        super()._connect()

    def _read_raw(self) -> tuple[float, bool, float, float]:
        assert self._link is not None
        m = self.map
        t, broken, _overload, out = m.decode(self._link.read_registers(m.function, m.start, m.count))
        self._broken = self._broken or broken
        return t, self._broken, out, time.monotonic()
