"""Modbus RTU framing and a minimal RTU slave on a pty, for testing serial backends against real bytes.

Backends talk to their devices with pymodbus; this module is the other end of the wire in tests: an
:class:`RtuSlave` owns the master side of a pseudo-terminal (``port`` is the device path a client opens)
and answers function 04 (read input registers), 03 (read holding registers) and 06 (write single
register) with CRC-16/MODBUS framing, from callables the test provides. Anything else gets exception 1
(illegal function); a register range the device does not have gets exception 2 (illegal data address).
"""

from __future__ import annotations

import os
import select
import struct
import threading
from collections.abc import Callable

#: (start register, count) -> register values (0..65535), or None if the device has no such registers
RegisterSource = Callable[[int, int], list[int] | None]
#: (register, value) -> True if written, False if the device has no such register
RegisterSink = Callable[[int, int], bool]


def crc16(data: bytes) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF), as appended little-endian to RTU frames."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


class RtuSlave:
    """One RTU slave on the master side of a pty."""

    def __init__(self, slave: int, input_registers: RegisterSource, holding_registers: RegisterSource | None = None,
                 write_register: RegisterSink | None = None, name: str = "rtu-slave") -> None:
        self.slave = slave
        self._inputs, self._holding, self._write = input_registers, holding_registers, write_register
        self._master, self._slave_fd = os.openpty()
        self.port = os.ttyname(self._slave_fd)
        self._stop = threading.Event()
        self.requests = 0
        self.bad_frames = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _reply(self, pdu: bytes) -> None:
        frame = bytes([self.slave]) + pdu
        os.write(self._master, frame + struct.pack("<H", crc16(frame)))

    def _answer(self, fn: int, reg: int, value: int) -> None:
        if fn in (3, 4):
            src = self._inputs if fn == 4 else self._holding
            regs = src(reg, value) if src is not None else None
            if regs is None or len(regs) != value:
                self._reply(bytes([fn | 0x80, 2]))
                return
            self._reply(bytes([fn, 2 * value]) + struct.pack(f">{value}H", *regs))
        elif fn == 6 and self._write is not None:
            if self._write(reg, value):
                self._reply(struct.pack(">BHH", fn, reg, value))  # a write is answered by its echo
            else:
                self._reply(bytes([fn | 0x80, 2]))
        else:
            self._reply(bytes([fn | 0x80, 1]))

    def _loop(self) -> None:
        buf = b""
        while not self._stop.is_set():
            r, _, _ = select.select([self._master], [], [], 0.05)
            if not r:
                buf = b""  # an RTU frame ends with >= 3.5 character times of silence
                continue
            try:
                buf += os.read(self._master, 256)
            except OSError:
                return
            while len(buf) >= 8:  # every request this slave serves is 8 bytes long
                frame, buf = buf[:8], buf[8:]
                if crc16(frame[:6]) != struct.unpack("<H", frame[6:8])[0]:
                    self.bad_frames += 1
                    buf = b""
                    break
                addr, fn, reg, value = struct.unpack(">BBHH", frame[:6])
                if addr != self.slave:
                    continue
                self.requests += 1
                self._answer(fn, reg, value)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        os.close(self._master)
        os.close(self._slave_fd)
