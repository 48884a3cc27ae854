"""A CAN tool-changer device emulator: speaks :mod:`.protocol` on a python-can bus, backed by any
ToolChanger driver (e.g. the sim one), so that the CAN backend can be tested against the real protocol.

    with CanToolChangerEmulator(SimToolChanger("sim://toolchanger", world=w).connect(), "cell0", 0x21):
        tc = CanToolChanger("can://virtual/cell0?node=0x21").connect()
"""

from __future__ import annotations

import threading

from drivers.toolchanger.base import ToolChanger
from drivers.toolchanger.protocol import (
    COMMAND_BASE,
    EMCY_BASE,
    STATUS_BASE,
    Cmd,
    decode_command,
    encode_status,
)
from shared.errors import FlexcellError, LimitViolation, ValidationFailed


class CanToolChangerEmulator:
    def __init__(self, device: ToolChanger, channel: str, node: int, interface: str = "virtual",
                 period_s: float = 0.05) -> None:
        import can

        self.device, self.node, self.period = device, node, period_s
        self.bus = can.Bus(interface=interface, channel=channel)
        self.bus.set_filters([{"can_id": COMMAND_BASE + node, "can_mask": 0x7FF}])
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._counter = 0
        self.commands = 0
        self._rx = threading.Thread(target=self._receive, name="can-emu-rx", daemon=True)
        self._tx = threading.Thread(target=self._periodic, name="can-emu-tx", daemon=True)
        self._rx.start()
        self._tx.start()

    def _send(self, arb: int, data: bytes) -> None:
        import can

        with self._lock:
            self.bus.send(can.Message(arbitration_id=arb, data=data, is_extended_id=False))

    def _status(self) -> None:
        s = self.device.state()
        self._counter += 1
        self._send(STATUS_BASE + self.node, encode_status(s.locked, s.tool_present, s.vacuum_on, s.part_held,
                                                          s.screwdriver_running, s.tool, s.vacuum_level,
                                                          s.screwdriver_torque_nm, s.screwdriver_turns, self._counter))

    def _emcy(self, cmd: int, code: int) -> None:
        self._send(EMCY_BASE + self.node, bytes([cmd & 0xFF, code, 0, 0, 0, 0, 0, 0]))

    def _handle(self, data: bytes) -> None:
        try:
            cmd, a, b = decode_command(data)
        except ValueError:
            self._emcy(0, 3)
            return
        self.commands += 1
        try:
            if cmd == Cmd.LOCK:
                self.device.lock()
            elif cmd == Cmd.UNLOCK:
                self.device.unlock()
            elif cmd == Cmd.UNLOCK_FORCE:
                self.device.unlock(force=True)
            elif cmd == Cmd.VACUUM_ON:
                self.device.vacuum(True)
            elif cmd == Cmd.VACUUM_OFF:
                self.device.vacuum(False)
            elif cmd == Cmd.SCREW_RUN:
                self.device.screwdriver_run(a / 10.0 if a else None, b / 1000.0 if b else None)
            elif cmd != Cmd.STATUS:
                self._emcy(cmd, 2)
                return
        except LimitViolation:
            self._emcy(cmd, 3)
            return
        except ValidationFailed:
            self._emcy(cmd, 1 if cmd in (Cmd.VACUUM_ON, Cmd.SCREW_RUN) else 4)
            return
        except FlexcellError:
            self._emcy(cmd, 4)
            return
        self._status()

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None and msg.arbitration_id == COMMAND_BASE + self.node:
                self._handle(msg.data)

    def _periodic(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self._status()
            except Exception:  # noqa: BLE001 - bus shut down while stopping
                if self._stop.is_set():
                    return

    def close(self) -> None:
        self._stop.set()
        self._rx.join(timeout=1.0)
        self._tx.join(timeout=1.0)
        self.bus.shutdown()

    def __enter__(self) -> CanToolChangerEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
