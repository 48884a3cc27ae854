"""Modbus RTU framing and a minimal RTU slave on a pty or a serial port: the device end of the wire.

Backends talk to their devices with pymodbus; this module is the other end of the wire in tests and in the
``flexcell emulate`` commands: an :class:`RtuSlave` owns the master side of a pseudo-terminal (``port`` is
the device path a client opens) or a real serial device (``serial_device=``), and answers function 04
(read input registers), 03 (read holding registers), 06 (write single register) and 16 (write multiple
registers) with CRC-16/MODBUS framing, from callables the caller provides. Anything else gets exception 1
(illegal function); a register range the device does not have gets exception 2 (illegal data address).

:class:`PtyBridge` is a null-modem cable between two ptys, for two programs that both open a serial
device (a pymodbus server and a backend; a python-can ``slcan`` node and its master).
"""

from __future__ import annotations

import os
import select
import struct
import termios
import threading
import tty
from collections.abc import Callable

#: (start register, count) -> register values (0..65535), or None if the device has no such registers
RegisterSource = Callable[[int, int], list[int] | None]
#: (register, value) -> True if written, False if the device has no such register
RegisterSink = Callable[[int, int], bool]
#: (start register, values) -> True if written, False if the device has no such registers
RegistersSink = Callable[[int, list[int]], bool]

_BAUDS = {9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400, 57600: termios.B57600,
          115200: termios.B115200}


def crc16(data: bytes) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF), as appended little-endian to RTU frames."""
    crc = 0xFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def open_serial_fd(device: str, baud: int) -> int:
    """A real serial device opened raw at ``baud`` 8N1 (for an emulator on the device side of a cable)."""
    if baud not in _BAUDS:
        raise ValueError(f"baud {baud}: expected one of {sorted(_BAUDS)}")
    fd = os.open(device, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    attrs = termios.tcgetattr(fd)
    attrs[4] = attrs[5] = _BAUDS[baud]
    attrs[2] = (attrs[2] & ~(termios.PARENB | termios.CSTOPB | termios.CSIZE)) | termios.CS8 | termios.CLOCAL | termios.CREAD
    termios.tcsetattr(fd, termios.TCSANOW, attrs)
    return fd


def raw_pty() -> tuple[int, int, str]:
    """A pty pair with the slave side raw (no echo, no line editing): (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


class RtuSlave:
    """One RTU slave on the master side of a pty (``port`` is the path a client opens) or on a serial device."""

    def __init__(self, slave: int, input_registers: RegisterSource, holding_registers: RegisterSource | None = None,
                 write_register: RegisterSink | None = None, name: str = "rtu-slave",
                 write_registers: RegistersSink | None = None, serial_device: str | None = None,
                 baud: int = 19200) -> None:
        self.slave = slave
        self._inputs, self._holding, self._write = input_registers, holding_registers, write_register
        self._write_many = write_registers
        if serial_device is not None:
            self._master = open_serial_fd(serial_device, baud)
            self._slave_fd: int | None = None
            self.port = serial_device
        else:
            self._master, self._slave_fd, self.port = raw_pty()
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self.requests = 0
        self.bad_frames = 0
        self.function_codes: list[int] = []  # every function code asked, in order (tests check FC03 vs FC04)
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def write_raw(self, data: bytes) -> None:
        with self._wlock:
            try:
                os.write(self._master, data)
            except OSError:
                pass  # nobody has the pty open: the bytes are lost, as on an unplugged cable

    def _reply(self, pdu: bytes) -> None:
        frame = bytes([self.slave]) + pdu
        self.write_raw(frame + struct.pack("<H", crc16(frame)))

    def _answer(self, fn: int, reg: int, value: int, data: bytes = b"") -> None:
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
        elif fn == 16 and (self._write_many is not None or self._write is not None):
            vals = list(struct.unpack(f">{value}H", data[:2 * value])) if len(data) >= 2 * value else []
            if len(vals) != value:
                self._reply(bytes([fn | 0x80, 3]))  # illegal data value: byte count and quantity disagree
                return
            ok = self._write_many(reg, vals) if self._write_many is not None else \
                all(self._write(reg + i, v) for i, v in enumerate(vals))  # type: ignore[misc]
            self._reply(struct.pack(">BHH", fn, reg, value) if ok else bytes([fn | 0x80, 2]))
        else:
            self._reply(bytes([fn | 0x80, 1]))

    def _on_bytes(self, data: bytes) -> bool:
        """Subclass hook: True when the bytes were consumed outside Modbus (e.g. a stream's jam signal)."""
        return False

    def _loop(self) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                r, _, _ = select.select([self._master], [], [], 0.05)
            except (OSError, ValueError):
                return
            if not r:
                buf = b""  # an RTU frame ends with >= 3.5 character times of silence
                continue
            try:
                data = os.read(self._master, 512)
            except OSError:
                if self._stop.wait(0.05):  # EIO while no client has the pty open
                    return
                continue
            if self._on_bytes(data):
                buf = b""
                continue
            buf += data
            while len(buf) >= 8:
                fn = buf[1]
                n = 9 + buf[6] if fn == 16 else 8
                if len(buf) < n:
                    break
                frame, buf = buf[:n], buf[n:]
                if crc16(frame[:-2]) != struct.unpack("<H", frame[-2:])[0]:
                    self.bad_frames += 1
                    buf = b""
                    break
                addr, fn, reg, value = struct.unpack(">BBHH", frame[:6])
                if addr != self.slave:
                    continue
                self.requests += 1
                self.function_codes.append(fn)
                self._answer(fn, reg, value, frame[7:-2] if fn == 16 else b"")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        os.close(self._master)
        if self._slave_fd is not None:
            os.close(self._slave_fd)


class PtyBridge:
    """Two ptys joined like a null-modem cable: what one side writes, the other reads.

    ``a`` and ``b`` are the device paths; each side opens one (e.g. a pymodbus RTU server on ``a`` and
    the backend under test on ``b``)."""

    def __init__(self, name: str = "pty-bridge") -> None:
        self._ma, self._sa, self.a = raw_pty()
        self._mb, self._sb, self.b = raw_pty()
        self._stop = threading.Event()
        self.bytes_a_to_b = self.bytes_b_to_a = 0
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        peers = {self._ma: self._mb, self._mb: self._ma}
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select(list(peers), [], [], 0.05)
            except (OSError, ValueError):
                return
            for fd in ready:
                try:
                    data = os.read(fd, 4096)
                except OSError:
                    continue
                try:
                    os.write(peers[fd], data)
                except OSError:
                    continue
                if fd == self._ma:
                    self.bytes_a_to_b += len(data)
                else:
                    self.bytes_b_to_a += len(data)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self._ma, self._sa, self._mb, self._sb):
            os.close(fd)
