"""Robotiq FT 300 force-torque sensor over RS-485 (``robotiq-ft://dev/ttyUSB0?slave=9&baud=19200&mode=stream``).

As Robotiq's ``rq_sensor_com.c`` does it (the protocol is in :mod:`drivers.ft.robotiq_protocol`):

1. listen on the line first: a sensor that is streaming (it may do so from power-up) gets the jam signal
   until the line is quiet;
2. over Modbus (pymodbus, imported only here) read registers 180-185 with function 03 -- the device must
   answer now, not at the first reading;
3. ``mode=stream`` (the default): write 0x0200 to register 410 (function 16) and decode the sensor's own
   100 Hz stream of 16-byte frames in a reader thread; each :meth:`read` returns the newest frame not returned yet, or waits for the next one.
   At 19200 baud a polled FC03 round trip takes ~14 ms, so polling cannot reach 100 Hz; the stream can.
   ``mode=poll`` reads 180-185 with function 03 on every reading instead.
4. closing jams the stream, so the sensor is back in Modbus mode for the next client.

Every Modbus error, timeout, or a stream that stops is a DeviceError naming the port.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, ClassVar

import numpy as np

from drivers.arm.base import positive_float
from drivers.base import Option, parse_int
from drivers.ft.base import FTFeatures, FTSensor
from drivers.ft.robotiq_protocol import (
    FORCE_REG,
    JAM,
    N_REGS,
    STREAM_REG,
    STREAM_START,
    StreamDecoder,
    registers_to_wrench,
)
from drivers.modbus_link import ModbusSerialLink
from shared.errors import ConfigError, DeviceError

log = logging.getLogger(__name__)
QUIET_S = 0.1  # a line silent this long is not streaming (rq_sensor_com waits 80 ms)
JAM_TRIES = 10


def _mode(text: str) -> str:
    if text not in ("stream", "poll"):
        raise ValueError("stream or poll")
    return text


class RobotiqFT(FTSensor):
    address_form = "robotiq-ft://dev/ttyUSB0[?slave=9&baud=19200&mode=stream|poll&rate_hz=100]"
    options_spec: ClassVar[dict[str, Option]] = {
        **FTSensor.options_spec,
        "slave": Option(parse_int, 9, "a Modbus slave id 1..247 (the FT 300 ships as 9)"),
        "baud": Option(parse_int, 19200, "a baud rate (the FT 300 uses 19200)"),
        "rate_hz": Option(positive_float, 100.0, "a positive rate in Hz (the sensor streams at 100)"),
        "mode": Option(_mode, "stream", "stream (the sensor's 100 Hz stream) or poll (function 03 per reading)"),
    }

    def __init__(self, address: Any, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        if not self.address.target:
            raise ConfigError(f"{self.address}: expected a serial device path, {self.address_form}")
        self.port = "/" + self.address.target.lstrip("/")
        self._link: ModbusSerialLink | None = None
        self._serial: Any = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._latest: tuple[np.ndarray, float] | None = None
        self._count = 0
        self._returned = 0
        self._stream_error: DeviceError | None = None
        self.decoder = StreamDecoder()
        self.jams_sent = 0

    def _features(self) -> FTFeatures:
        return FTFeatures(rate_hz=self.options["rate_hz"], force_range_n=300.0, torque_range_nm=30.0)

    @property
    def _what(self) -> str:
        return f"ft {self.address}"

    # ---------------------------------------------------------------------------------- lifecycle
    def _open_serial(self) -> Any:
        import serial

        try:
            return serial.Serial(self.port, baudrate=self.options["baud"], bytesize=8, parity="N", stopbits=1,
                                 timeout=0.02)
        except (serial.SerialException, OSError) as exc:
            raise DeviceError(f"{self._what}: cannot open serial port {self.port}: {exc}") from exc

    def _quiet_line(self) -> None:
        """Jam a stream left running (e.g. from power-up) until the line is quiet."""
        s = self._open_serial()
        try:
            for _ in range(JAM_TRIES):
                s.reset_input_buffer()
                end, heard = time.monotonic() + QUIET_S, b""
                while time.monotonic() < end:
                    heard += s.read(256)
                if not heard:
                    return
                s.write(JAM)
                s.flush()
                self.jams_sent += 1
                time.sleep(0.02)
            raise DeviceError(f"{self._what}: the line on {self.port} keeps sending after {JAM_TRIES} jam signals; "
                              "expected an FT 300 that stops streaming when jammed")
        finally:
            s.close()

    def _connect(self) -> None:
        self._stop.clear()
        self._latest, self._count, self._returned, self._stream_error = None, 0, 0, None
        self._quiet_line()
        link = ModbusSerialLink(self._what, self.port, self.options["baud"], self.options["slave"], self.timeout_s)
        link.open()
        try:
            registers_to_wrench(link.read_holding_registers(FORCE_REG, N_REGS))  # FC03: it answers now
            if self.options["mode"] == "poll":
                self._link = link
                return
            link.write_registers(STREAM_REG, [STREAM_START])
        except BaseException:
            link.close()
            raise
        link.close()
        self._serial = self._open_serial()
        self._reader = threading.Thread(target=self._read_loop, name=f"ft300-reader-{self.port}", daemon=True)
        self._reader.start()
        try:
            self._wait_frame(max(self.timeout_s, 0.5))
        except DeviceError:
            self._close()
            raise

    def _close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=1.0)
            self._reader = None
        if self._serial is not None:
            try:
                self._serial.write(JAM)  # back to Modbus mode for the next client
                self._serial.flush()
                self.jams_sent += 1
            except Exception as exc:  # noqa: BLE001 - a dead port cannot be jammed; closing must not fail
                log.debug("%s: no jam on close: %s", self._what, exc)
            self._serial.close()
            self._serial = None

    # -------------------------------------------------------------------------------------- stream
    def _read_loop(self) -> None:
        s = self._serial
        while not self._stop.is_set():
            try:
                data = s.read(max(1, s.in_waiting))  # what has arrived: read(256) would wait out its timeout
            except Exception as exc:  # noqa: BLE001 - pyserial raises SerialException or OSError
                with self._cond:
                    self._stream_error = DeviceError(f"{self._what}: serial port {self.port} failed: {exc}")
                    self._cond.notify_all()
                return
            if not data:
                continue
            t = time.monotonic()
            frames = self.decoder.feed(data)
            if frames:
                with self._cond:
                    self._latest = (frames[-1], t)
                    self._count += len(frames)
                    self._cond.notify_all()

    def _wait_frame(self, timeout: float) -> tuple[np.ndarray, float]:
        """The newest frame not returned yet if it is younger than one stream period; otherwise the next one
        to arrive (an older frame may predate a load change)."""
        period = 1.0 / self.features.rate_hz
        with self._cond:
            fresh = (self._latest is not None and self._count > self._returned
                     and time.monotonic() - self._latest[1] < period)
            start = self._count - 1 if fresh else self._count
            ok = self._cond.wait_for(lambda: self._count > start or self._stream_error is not None, timeout)
            if self._stream_error is not None:
                raise self._stream_error
            if not ok or self._latest is None:
                raise DeviceError(f"{self._what}: no stream frame from {self.port} within {timeout:.2f} s "
                                  f"({self.decoder.frames} frames so far, {self.decoder.bad_crc} with a bad CRC)")
            self._returned = self._count
            return self._latest

    def _between_samples(self) -> None:
        if self.options["mode"] == "poll":
            time.sleep(1.0 / self.features.rate_hz)  # streaming: _read_raw already waits for the next frame

    def _read_raw(self) -> tuple[np.ndarray, float]:
        if self.options["mode"] == "poll":
            assert self._link is not None
            return registers_to_wrench(self._link.read_holding_registers(FORCE_REG, N_REGS)), time.monotonic()
        return self._wait_frame(max(self.timeout_s, 5.0 / self.features.rate_hz))
