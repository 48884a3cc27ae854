"""Robotiq FT 300 over Modbus RTU (RS-485, 19200 8N1, slave 9 by default), as the FT 300 manual describes.

Polling mode: function 04 (read input registers) from register 180, 6 registers: Fx, Fy, Fz as signed
int16 in 1/100 N, Mx, My, Mz in 1/1000 N m. Register 410 is the stream control register (writing 0x0200
starts the sensor's own streaming mode; this driver polls and leaves streaming off). The FT 300 has no
zero register: zeroing is done by the host (``FTSensor.zero``).

:class:`FT300Emulator` is the sensor's end of the wire for tests: a :class:`drivers.modbus_rtu.RtuSlave`
on a pty answering function 04 from any wrench source.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from drivers.modbus_rtu import RtuSlave, crc16

__all__ = ["FORCE_REG", "N_REGS", "STREAM_REG", "FT300Emulator", "crc16", "registers_to_wrench", "wrench_to_registers"]

FORCE_REG = 180
N_REGS = 6
FORCE_SCALE = 100.0  # counts per N
TORQUE_SCALE = 1000.0  # counts per N m
STREAM_REG = 410


def wrench_to_registers(w: np.ndarray) -> list[int]:
    vals = np.r_[np.asarray(w[:3]) * FORCE_SCALE, np.asarray(w[3:]) * TORQUE_SCALE]
    return [int(np.clip(round(v), -32768, 32767)) & 0xFFFF for v in vals]


def registers_to_wrench(regs: list[int]) -> np.ndarray:
    s = np.array([r - 0x10000 if r & 0x8000 else r for r in regs], dtype=float)
    return np.r_[s[:3] / FORCE_SCALE, s[3:] / TORQUE_SCALE]


class FT300Emulator(RtuSlave):
    """An FT 300 on the master side of a pty: ``port`` is the device path a client opens."""

    def __init__(self, source: Callable[[], np.ndarray], slave: int = 9) -> None:
        def inputs(reg: int, count: int) -> list[int] | None:
            return wrench_to_registers(source()) if (reg, count) == (FORCE_REG, N_REGS) else None

        super().__init__(slave, inputs, write_register=lambda reg, _v: reg == STREAM_REG, name="ft300-emu")
