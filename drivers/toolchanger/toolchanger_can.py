"""The tool changer over CAN (``can://<interface>/<channel>?node=0x21``), protocol in :mod:`.protocol`.

``interface`` is a python-can interface name (``socketcan``, ``virtual``, ``pcan`` ...), ``channel`` its
channel (``can0``; for ``virtual`` any name shared with the device or its emulator). A receiver thread
(python-can Notifier) keeps the latest status frame; commands wait for the status that follows them.
python-can is imported only here.
"""

from __future__ import annotations

import threading
import time
from typing import Any, ClassVar

from drivers.base import Option, parse_int
from drivers.toolchanger.base import ToolChanger, ToolChangerStatus
from drivers.toolchanger.protocol import (
    COMMAND_BASE,
    EMCY_BASE,
    EMCY_CODES,
    STATUS_BASE,
    Cmd,
    decode_status,
    encode_command,
)
from shared.errors import ConfigError, DeviceError, ValidationFailed


def _node(v: str) -> int:
    n = parse_int(v)
    if not 1 <= n <= 127:
        raise ValueError("a CAN node id 1..127 (e.g. 0x21)")
    return n


class CanToolChanger(ToolChanger):
    address_form = "can://<interface>/<channel>?node=0x21[&bitrate=500000&status_timeout_s=0.5]"
    options_spec: ClassVar[dict[str, Option]] = {
        "node": Option(_node, None, "a CAN node id 1..127 (e.g. 0x21)"),
        "bitrate": Option(parse_int, 500000, "a bit rate in bit/s"),
        "status_timeout_s": Option(float, 0.5, "seconds after which a missing status frame is a fault"),
    }

    def __init__(self, address: Any, **kwargs: Any) -> None:
        super().__init__(address, **kwargs)
        if len(self.address.segments) != 2:
            raise ConfigError(f"{self.address}: expected {self.address_form}")
        if self.options["node"] is None:
            raise ConfigError(f"{self.address}: the node= option is required ({self.address_form})")
        self._status: dict[str, Any] | None = None
        self._status_t = 0.0
        self._emcy: tuple[int, int] | None = None
        self._cv = threading.Condition()
        self._bus: Any = None
        self._notifier: Any = None

    def _connect(self) -> None:
        import can

        interface, channel = self.address.segments
        kw = {} if interface == "virtual" else {"bitrate": self.options["bitrate"]}
        self._bus = can.Bus(interface=interface, channel=channel, **kw)
        node = self.options["node"]
        self._bus.set_filters([{"can_id": STATUS_BASE + node, "can_mask": 0x7FF},
                               {"can_id": EMCY_BASE + node, "can_mask": 0x7FF}])
        self._notifier = can.Notifier(self._bus, [self._on_frame], timeout=0.05)
        self._send(Cmd.STATUS)
        self._await(lambda: self._status is not None, "the first status frame")

    def _close(self) -> None:
        if self._notifier is not None:
            self._notifier.stop()
        if self._bus is not None:
            self._bus.shutdown()
        self._bus = self._notifier = None
        self._status = None

    # ------------------------------------------------------------------------------------------- frames
    def _on_frame(self, msg: Any) -> None:
        node = self.options["node"]
        with self._cv:
            if msg.arbitration_id == STATUS_BASE + node:
                try:
                    self._status = decode_status(msg.data)
                except ValueError:
                    return  # a corrupt frame is dropped; the next one comes within 50 ms
                self._status_t = time.monotonic()
            elif msg.arbitration_id == EMCY_BASE + node and len(msg.data) >= 2:
                self._emcy = (msg.data[0], msg.data[1])
            self._cv.notify_all()

    def _send(self, cmd: Cmd, a: int = 0, b: int = 0) -> None:
        import can

        self._bus.send(can.Message(arbitration_id=COMMAND_BASE + self.options["node"], data=encode_command(cmd, a, b),
                                   is_extended_id=False))

    def _await(self, pred: Any, what: str, timeout: float | None = None) -> None:
        end = time.monotonic() + (self.timeout_s if timeout is None else timeout)
        with self._cv:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    raise DeviceError(f"tool changer {self.address}: no answer within {self.timeout_s} s ({what})")
                self._cv.wait(left)

    def _command(self, cmd: Cmd, a: int = 0, b: int = 0) -> None:
        with self._cv:
            self._emcy = None
            t_sent = time.monotonic()
        self._send(cmd, a, b)
        self._await(lambda: self._emcy is not None or self._status_t > t_sent, f"the status after {cmd.name}")
        if self._emcy is not None and self._emcy[0] == cmd:
            raise ValidationFailed(f"tool changer {self.address} refused {cmd.name}: "
                                   f"{EMCY_CODES.get(self._emcy[1], f'code {self._emcy[1]}')}")

    # --------------------------------------------------------------------------------------- interface
    def _read_state(self) -> ToolChangerStatus:
        with self._cv:
            st, t = self._status, self._status_t
        if st is None or time.monotonic() - t > self.options["status_timeout_s"]:
            raise DeviceError(f"tool changer {self.address}: no status frame for more than "
                              f"{self.options['status_timeout_s']} s (cable, power or node id?)")
        return ToolChangerStatus(**{k: v for k, v in st.items() if k != "counter"}, time_s=t)

    def _send_lock(self, lock: bool) -> None:
        self._command(Cmd.LOCK if lock else Cmd.UNLOCK_FORCE)

    def _send_vacuum(self, on: bool) -> None:
        self._command(Cmd.VACUUM_ON if on else Cmd.VACUUM_OFF)

    def _send_screwdriver(self, turns: float | None, torque_nm: float | None) -> None:
        self._command(Cmd.SCREW_RUN, 0 if turns is None else round(turns * 10),
                      0 if torque_nm is None else round(torque_nm * 1000))
