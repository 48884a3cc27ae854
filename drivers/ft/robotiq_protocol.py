"""Robotiq FT 300 over RS-485 (19200 8N1, Modbus slave 9), as the FT 300 manual and Robotiq's own driver
(``rq_sensor_com.c``) describe it.

**Modbus mode.** Function 03 (read holding registers) from register 180, 6 registers: Fx, Fy, Fz as signed
int16 in 1/100 N, Mx, My, Mz in 1/1000 N m. Register 500.. holds the firmware version (its first character
is 'F'), 510.. the serial number, 514 the production year. Robotiq's driver and the published clients read
with function 03; function 04 reads the same registers on the sensor, but a slave that answers 03 only is
what a client must expect.

**Streaming mode.** Writing 0x0200 to register 410 (function 16) makes the sensor stream at 100 Hz:
16-byte frames ``0x20 0x4E``, the six values as little-endian int16 in the same units, and the CRC-16/MODBUS
of the first 14 bytes, low byte first. While it streams the sensor does not answer Modbus; a jam signal
(50 bytes of 0xFF) stops the stream and returns it to Modbus mode. A sensor may also be streaming from
power-up, so a client listens first and jams until the line is quiet.

The FT 300 has no zero register: zeroing is done by the host (``FTSensor.zero``, like rq_sensor_com's
offset).

:class:`FT300Emulator` is the sensor's end of the wire: a :class:`drivers.modbus_rtu.RtuSlave` on a pty
(or a serial device) answering functions 03, 04 and 16 and streaming, from any wrench source.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.modbus_rtu import RtuSlave, crc16

__all__ = ["FORCE_REG", "FRAME_HEADER", "FRAME_SIZE", "JAM", "N_REGS", "STREAM_REG", "STREAM_START", "FT300Emulator",
           "StreamDecoder", "crc16", "encode_frame", "registers_to_wrench", "wrench_to_registers"]

FORCE_REG = 180
N_REGS = 6
FORCE_SCALE = 100.0  # counts per N
TORQUE_SCALE = 1000.0  # counts per N m
STREAM_REG = 410
STREAM_START = 0x0200  # written to register 410: stream output selected
FIRMWARE_REG = 500  # 3 registers of ASCII, "FTx.y.z"-like; the first character is 'F'
SERIAL_REG = 510
YEAR_REG = 514
FRAME_HEADER = b"\x20\x4e"
FRAME_SIZE = 16
JAM = b"\xff" * 50  # rq_sensor_com's RQ_COM_JAM_SIGNAL_LENGTH bytes of RQ_COM_JAM_SIGNAL_CHAR
STREAM_HZ = 100.0


def _counts(w: np.ndarray) -> list[int]:
    vals = np.r_[np.asarray(w[:3]) * FORCE_SCALE, np.asarray(w[3:]) * TORQUE_SCALE]
    return [int(np.clip(round(v), -32768, 32767)) for v in vals]


def wrench_to_registers(w: np.ndarray) -> list[int]:
    return [c & 0xFFFF for c in _counts(w)]


def registers_to_wrench(regs: list[int]) -> np.ndarray:
    s = np.array([r - 0x10000 if r & 0x8000 else r for r in regs], dtype=float)
    return np.r_[s[:3] / FORCE_SCALE, s[3:] / TORQUE_SCALE]


def encode_frame(w: np.ndarray) -> bytes:
    """One 16-byte stream frame for wrench ``w``."""
    body = FRAME_HEADER + struct.pack("<6h", *_counts(w))
    return body + struct.pack("<H", crc16(body))


class StreamDecoder:
    """Finds the valid frames in a byte stream (frames may be split across reads; noise is skipped)."""

    def __init__(self) -> None:
        self._buf = b""
        self.frames = 0
        self.bad_crc = 0
        self.skipped_bytes = 0

    def feed(self, data: bytes) -> list[np.ndarray]:
        self._buf += data
        out: list[np.ndarray] = []
        while True:
            i = self._buf.find(FRAME_HEADER)
            if i < 0:
                keep = 1 if self._buf.endswith(FRAME_HEADER[:1]) else 0
                self.skipped_bytes += len(self._buf) - keep
                self._buf = self._buf[len(self._buf) - keep:]
                return out
            if i:
                self.skipped_bytes += i
                self._buf = self._buf[i:]
            if len(self._buf) < FRAME_SIZE:
                return out
            frame = self._buf[:FRAME_SIZE]
            if crc16(frame[:14]) != struct.unpack("<H", frame[14:])[0]:
                self.bad_crc += 1
                self.skipped_bytes += 1
                self._buf = self._buf[1:]  # a header inside noise: resynchronise on the next byte
                continue
            self._buf = self._buf[FRAME_SIZE:]
            self.frames += 1
            c = np.array(struct.unpack("<6h", frame[2:14]), dtype=float)
            out.append(np.r_[c[:3] / FORCE_SCALE, c[3:] / TORQUE_SCALE])


def _ascii_registers(text: str, n: int) -> list[int]:
    b = text.encode("ascii")[:2 * n].ljust(2 * n, b"\x00")
    return list(struct.unpack(f">{n}H", b))


class FT300Emulator(RtuSlave):
    """An FT 300 on the master side of a pty (``port`` is the device path a client opens) or on a serial device.

    Answers FC03 and FC04 of 180-185 and of the identity registers, FC16/FC06 to register 410 (0x0200
    starts streaming), streams 16-byte frames at ``stream_hz`` and stops on the jam signal.
    ``stream_at_boot`` starts it streaming, as a sensor that was left streaming does after power-up.
    """

    def __init__(self, source: Callable[[], np.ndarray], slave: int = 9, stream_at_boot: bool = False,
                 serial_device: str | None = None, stream_hz: float = STREAM_HZ, fc04: bool = True) -> None:
        self.source = source
        self.stream_hz = float(stream_hz)
        self.streaming = threading.Event()
        self.frames_sent = 0
        self.jams = 0
        self._ff_run = 0
        self._closing = threading.Event()
        ident = {FIRMWARE_REG: _ascii_registers("FT300-2.0", 3), SERIAL_REG: _ascii_registers("F-42424", 4),
                 YEAR_REG: [2019]}

        def holding(reg: int, count: int) -> list[int] | None:
            if (reg, count) == (FORCE_REG, N_REGS):
                return wrench_to_registers(self.source())
            for base, vals in ident.items():
                if base <= reg and reg + count <= base + len(vals):
                    return vals[reg - base:reg - base + count]
            return None

        def write(reg: int, values: list[int]) -> bool:
            if reg != STREAM_REG or len(values) != 1:
                return False
            if values[0] == STREAM_START:
                # the echo goes out first (RtuSlave replies after this returns); frames follow it
                threading.Timer(0.005, self.streaming.set).start()
            return True

        super().__init__(slave, holding if fc04 else (lambda _r, _c: None), holding_registers=holding,
                         write_register=lambda reg, v: write(reg, [v]), write_registers=write, name="ft300-emu",
                         serial_device=serial_device)
        if stream_at_boot:
            self.streaming.set()
        self._streamer = threading.Thread(target=self._stream_loop, name="ft300-stream", daemon=True)
        self._streamer.start()

    def _on_bytes(self, data: bytes) -> bool:
        if not self.streaming.is_set():
            return bool(data) and data.count(0xFF) == len(data)  # the tail of a jam that already stopped us
        # streaming: Modbus is ignored; a run of 0xFF (the jam signal) returns the sensor to Modbus mode
        for b in data:
            self._ff_run = self._ff_run + 1 if b == 0xFF else 0
            if self._ff_run >= 10:
                self.streaming.clear()
                self.jams += 1
                self._ff_run = 0
                break
        return True

    def _stream_loop(self) -> None:
        period = 1.0 / self.stream_hz
        next_t = time.monotonic()
        while not self._closing.is_set():
            if not self.streaming.wait(0.05):
                next_t = time.monotonic()
                continue
            self.write_raw(encode_frame(self.source()))
            self.frames_sent += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                next_t = time.monotonic()

    def close(self) -> None:
        self._closing.set()
        self.streaming.clear()
        self._streamer.join(timeout=1.0)
        super().close()
