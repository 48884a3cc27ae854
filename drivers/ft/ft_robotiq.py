"""Robotiq FT 300 force-torque sensor over Modbus RTU (``robotiq-ft://dev/ttyUSB0?slave=9&baud=19200``).

Polls input registers 180..185 with pymodbus (imported only here) at the reading rate; the register
map and scaling are in :mod:`drivers.ft.robotiq_protocol`. A Modbus error or timeout is a DeviceError
naming the port.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import numpy as np

from drivers.arm.base import positive_float
from drivers.base import Option, parse_int
from drivers.ft.base import FTFeatures, FTSensor
from drivers.ft.robotiq_protocol import FORCE_REG, N_REGS, registers_to_wrench
from drivers.modbus_link import ModbusBackend, ModbusSerialLink
from shared.errors import ConfigError


class RobotiqFT(ModbusBackend, FTSensor):
    address_form = "robotiq-ft://dev/ttyUSB0[?slave=9&baud=19200&rate_hz=100]"
    options_spec: ClassVar[dict[str, Option]] = {
        **FTSensor.options_spec,
        "slave": Option(parse_int, 9, "a Modbus slave id 1..247 (the FT 300 ships as 9)"),
        "baud": Option(parse_int, 19200, "a baud rate (the FT 300 uses 19200)"),
        "rate_hz": Option(positive_float, 100.0, "a positive polling rate in Hz"),
    }

    def __init__(self, address: Any, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        if not self.address.target:
            raise ConfigError(f"{self.address}: expected a serial device path, {self.address_form}")
        self.port = "/" + self.address.target.lstrip("/")
        self._link: ModbusSerialLink | None = None

    def _features(self) -> FTFeatures:
        return FTFeatures(rate_hz=self.options["rate_hz"], force_range_n=300.0, torque_range_nm=30.0)

    def _between_samples(self) -> None:
        time.sleep(1.0 / self.features.rate_hz)

    def _read_raw(self) -> tuple[np.ndarray, float]:
        assert self._link is not None
        return registers_to_wrench(self._link.read_input_registers(FORCE_REG, N_REGS)), time.monotonic()
