"""Register map of a Modbus RTU wire-tension transmitter (load-cell amplifier on the wire's pulley).

Tension amplifiers on winding machines (load-cell transmitters with an RS-485 port) publish the measured
tension, a status word with the wire-break alarm and, where a spool encoder is wired in, the paid-out
count. Maps differ between vendors only in the start register and the scaling, so both are options of
the backend (``register``, ``resolution_n``, ``m_per_count``). Function 04 (read input registers) from
``register``, 5 registers:

| offset | content |
|---|---|
| 0-1 | tension, signed int32, high word first, in units of ``resolution_n`` (default 0.001 N) |
| 2 | status: bit 0 wire break (latched by the transmitter until it is power-cycled), bit 1 overload |
| 3-4 | spool encoder count, unsigned int32, high word first; wire out = count * ``m_per_count`` |

:class:`TensionTransmitterEmulator` is the transmitter's end of the wire for tests (a
:class:`drivers.modbus_rtu.RtuSlave` on a pty), fed from any source (the simulated wire in the tests).
"""

from __future__ import annotations

from collections.abc import Callable

from drivers.modbus_rtu import RtuSlave

N_REGS = 5
BREAK_BIT = 0x0001
OVERLOAD_BIT = 0x0002


def encode(tension_n: float, broken: bool, overload: bool, wire_out_m: float, resolution_n: float = 0.001,
           m_per_count: float = 1e-4) -> list[int]:
    t = int(round(tension_n / resolution_n))
    t = max(-(2**31), min(2**31 - 1, t)) & 0xFFFFFFFF
    c = max(0, min(2**32 - 1, int(round(wire_out_m / m_per_count))))
    status = (BREAK_BIT if broken else 0) | (OVERLOAD_BIT if overload else 0)
    return [t >> 16, t & 0xFFFF, status, c >> 16, c & 0xFFFF]


def decode(regs: list[int], resolution_n: float = 0.001, m_per_count: float = 1e-4) -> tuple[float, bool, bool, float]:
    """(tension N, wire break, overload, wire out m) from the 5 registers."""
    if len(regs) != N_REGS:
        raise ValueError(f"expected {N_REGS} registers, got {len(regs)}")
    raw = (regs[0] << 16) | regs[1]
    if raw & 0x80000000:
        raw -= 1 << 32
    count = (regs[3] << 16) | regs[4]
    return raw * resolution_n, bool(regs[2] & BREAK_BIT), bool(regs[2] & OVERLOAD_BIT), count * m_per_count


class TensionTransmitterEmulator(RtuSlave):
    """``source() -> (tension N, broken, wire out m)``; overload is set above ``max_n``."""

    def __init__(self, source: Callable[[], tuple[float, bool, float]], slave: int = 1, register: int = 0,
                 max_n: float = 100.0, resolution_n: float = 0.001, m_per_count: float = 1e-4) -> None:
        def inputs(reg: int, count: int) -> list[int] | None:
            if (reg, count) != (register, N_REGS):
                return None
            t, broken, out = source()
            return encode(t, broken, t > max_n, out, resolution_n, m_per_count)

        super().__init__(slave, inputs, name="tension-emu")
