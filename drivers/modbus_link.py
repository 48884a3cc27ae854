"""A Modbus RTU serial link for device backends: pymodbus (imported only here) with our errors.

Backends of serial devices (the Robotiq FT 300, the tension transmitter) share the same link handling:
open the port, poll a block of input registers, turn every Modbus failure into a DeviceError that names
the device, port and slave, and release the port (pymodbus locks it exclusively) when the link closes.
"""

from __future__ import annotations

import threading
from typing import Any

from shared.errors import DeviceError


class ModbusSerialLink:
    def __init__(self, what: str, port: str, baud: int, slave: int, timeout_s: float) -> None:
        self.what, self.port, self.baud, self.slave, self.timeout_s = what, port, baud, slave, timeout_s
        self._client: Any = None
        self._io = threading.Lock()

    def open(self) -> None:
        from pymodbus.client import ModbusSerialClient

        self._client = ModbusSerialClient(self.port, baudrate=self.baud, bytesize=8, parity="N", stopbits=1,
                                          timeout=min(self.timeout_s, 1.0), retries=1)
        if not self._client.connect():
            self._client = None
            raise DeviceError(f"{self.what}: cannot open serial port {self.port}")

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def read_input_registers(self, register: int, count: int) -> list[int]:
        """``count`` input registers from ``register`` (function 04), or a DeviceError saying what came back."""
        return self._read(4, register, count)

    def read_holding_registers(self, register: int, count: int) -> list[int]:
        """``count`` holding registers from ``register`` (function 03), or a DeviceError saying what came back."""
        return self._read(3, register, count)

    def read_registers(self, function: int, register: int, count: int) -> list[int]:
        """Function 03 or 04, as the device's register map says."""
        if function not in (3, 4):
            raise ValueError(f"function code {function}: expected 3 or 4")
        return self._read(function, register, count)

    def _client_or_fail(self) -> Any:
        if self._client is None:
            raise DeviceError(f"{self.what}: the serial link to {self.port} is not open")
        return self._client

    def _read(self, fn: int, register: int, count: int) -> list[int]:
        from pymodbus.exceptions import ModbusException

        client = self._client_or_fail()
        call = client.read_input_registers if fn == 4 else client.read_holding_registers
        kind = "input" if fn == 4 else "holding"
        with self._io:
            try:
                rr = call(register, count=count, device_id=self.slave)
            except ModbusException as exc:
                raise DeviceError(f"{self.what}: no Modbus answer from slave {self.slave} on {self.port}: {exc}") from exc
        if rr.isError() or len(getattr(rr, "registers", [])) != count:
            raise DeviceError(f"{self.what}: expected {count} {kind} registers (function {fn:02d}) from {register} of "
                              f"slave {self.slave}, got the reply {rr}")
        return list(rr.registers)

    def write_registers(self, register: int, values: list[int]) -> None:
        """Function 16 (write multiple registers), or a DeviceError saying what came back."""
        from pymodbus.exceptions import ModbusException

        client = self._client_or_fail()
        with self._io:
            try:
                rr = client.write_registers(register, values, device_id=self.slave)
            except ModbusException as exc:
                raise DeviceError(f"{self.what}: no Modbus answer from slave {self.slave} on {self.port}: {exc}") from exc
        if rr.isError():
            raise DeviceError(f"{self.what}: writing {values} to register {register} of slave {self.slave} (function "
                              f"16) was refused: {rr}")


class ModbusBackend:
    """Mixin for a Driver on a serial Modbus device (options ``baud`` and ``slave``, attribute ``port``):
    connecting opens the link and reads once (the device must answer now, not at the first reading);
    closing releases the port."""

    port: str
    _link: ModbusSerialLink | None = None

    def _connect(self) -> None:
        self._link = ModbusSerialLink(f"{self.kind} {self.address}", self.port, self.options["baud"],  # type: ignore[attr-defined]
                                      self.options["slave"], self.timeout_s)  # type: ignore[attr-defined]
        self._link.open()
        try:
            self._read_raw()  # type: ignore[attr-defined]
        except DeviceError:
            self._close()
            raise

    def _close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
