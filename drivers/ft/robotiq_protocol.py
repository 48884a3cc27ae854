"""Robotiq FT 300 over Modbus RTU (RS-485, 19200 8N1, slave 9 by default), as the FT 300 manual describes.

Polling mode: function 04 (read input registers) from register 180, 6 registers: Fx, Fy, Fz as signed
int16 in 1/100 N, Mx, My, Mz in 1/1000 N m. Register 410 is the stream control register (writing 0x0200
starts the sensor's own streaming mode; this driver polls and leaves streaming off). The FT 300 has no
zero register: zeroing is done by the host (``FTSensor.zero``).

This module also holds a minimal RTU slave (:class:`FT300Emulator`) for tests, which answers function 04
on a serial port (a pty) from any wrench source, with real CRC-16/MODBUS framing.
"""

from __future__ import annotations

import os
import struct
import threading
from collections.abc import Callable

import numpy as np

FORCE_REG = 180
N_REGS = 6
FORCE_SCALE = 100.0  # counts per N
TORQUE_SCALE = 1000.0  # counts per N m
STREAM_REG = 410


def crc16(data: bytes) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF), as appended little-endian to RTU frames."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def wrench_to_registers(w: np.ndarray) -> list[int]:
    vals = np.r_[np.asarray(w[:3]) * FORCE_SCALE, np.asarray(w[3:]) * TORQUE_SCALE]
    return [int(np.clip(round(v), -32768, 32767)) & 0xFFFF for v in vals]


def registers_to_wrench(regs: list[int]) -> np.ndarray:
    s = np.array([r - 0x10000 if r & 0x8000 else r for r in regs], dtype=float)
    return np.r_[s[:3] / FORCE_SCALE, s[3:] / TORQUE_SCALE]


class FT300Emulator:
    """An FT 300 on the master side of a pty: ``port`` is the device path a client opens."""

    def __init__(self, source: Callable[[], np.ndarray], slave: int = 9) -> None:
        self.source, self.slave = source, slave
        self._master, slave_fd = os.openpty()
        self.port = os.ttyname(slave_fd)
        self._slave_fd = slave_fd
        self._stop = threading.Event()
        self.requests = 0
        self.bad_frames = 0
        self._thread = threading.Thread(target=self._loop, name="ft300-emu", daemon=True)
        self._thread.start()

    def _reply(self, pdu: bytes) -> None:
        frame = bytes([self.slave]) + pdu
        os.write(self._master, frame + struct.pack("<H", crc16(frame)))

    def _loop(self) -> None:
        import select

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
            while len(buf) >= 8:
                frame, buf = buf[:8], buf[8:]
                if crc16(frame[:6]) != struct.unpack("<H", frame[6:8])[0]:
                    self.bad_frames += 1
                    buf = b""
                    break
                addr, fn, reg, count = struct.unpack(">BBHH", frame[:6])
                if addr != self.slave:
                    continue
                self.requests += 1
                if fn == 4 and reg == FORCE_REG and count == N_REGS:
                    regs = wrench_to_registers(self.source())
                    self._reply(bytes([4, 2 * N_REGS]) + struct.pack(">6H", *regs))
                elif fn == 6 and reg == STREAM_REG:
                    self._reply(frame[1:6])  # echo of a write single register
                else:
                    self._reply(bytes([fn | 0x80, 2]))  # exception 2: illegal data address

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        os.close(self._master)
        os.close(self._slave_fd)
