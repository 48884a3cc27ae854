"""A UR controller's Dashboard server client (TCP 29999): power on, brake release, protective-stop unlock.

Line based: one command, one reply line, after the server's banner. :func:`open_tcp` is the TCP connection
every UR interface client of :mod:`drivers.arm.arm_rtde` opens, with errors that name the interface.
"""

from __future__ import annotations

import socket
import threading

from shared.errors import DeviceError


class Dashboard:
    """A line-based Dashboard server connection: one command, one reply line."""

    BANNER = "Connected: Universal Robots Dashboard Server"

    def __init__(self, host: str, port: int, timeout: float, where: str) -> None:
        self.where = f"{where} dashboard server {host}:{port}"
        self.lock = threading.Lock()
        self.sock = open_tcp(host, port, timeout, f"{where} dashboard server")
        self.file = self.sock.makefile("rb")
        banner = self._line()
        if not banner.startswith(self.BANNER):
            self.close()
            raise DeviceError(f"{self.where}: expected the banner {self.BANNER!r}, got {banner!r}")

    def _line(self) -> str:
        try:
            raw = self.file.readline()
        except TimeoutError as exc:
            raise DeviceError(f"{self.where}: no reply within {self.sock.gettimeout():.1f} s") from exc
        except OSError as exc:
            raise DeviceError(f"{self.where}: link dropped: {exc}") from exc
        if not raw:
            raise DeviceError(f"{self.where}: connection closed by the robot")
        return raw.decode("utf-8", errors="replace").strip()

    def command(self, text: str) -> str:
        with self.lock:
            try:
                self.sock.sendall(text.encode() + b"\n")
            except OSError as exc:
                raise DeviceError(f"{self.where}: could not send {text!r}: {exc}") from exc
            return self._line()

    def close(self) -> None:
        try:
            self.file.close()
            self.sock.close()
        except OSError:
            pass


def open_tcp(host: str, port: int, timeout: float, what: str) -> socket.socket:
    """A TCP connection, with errors that name the interface, host and port."""
    try:
        s = socket.create_connection((host, port), timeout=timeout)
    except ConnectionRefusedError as exc:
        raise DeviceError(f"{what} {host}:{port}: connection refused (is the robot on, in remote control, and "
                          "is this its address?)", host=host, port=port) from exc
    except TimeoutError as exc:
        raise DeviceError(f"{what} {host}:{port}: no answer within {timeout:.1f} s", host=host, port=port) from exc
    except OSError as exc:
        raise DeviceError(f"{what} {host}:{port}: {exc}", host=host, port=port) from exc
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s
