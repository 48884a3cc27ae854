"""Driver lifecycle shared by every device backend.

A driver is built from an :class:`~drivers.address.Address` without touching the device; its static
``features`` (names, units, shapes, rates) are valid right away. ``connect()`` opens the device,
``close()`` releases it, ``is_connected`` tells which, and ``with driver:`` does both. The device-kind
base classes (``drivers/<kind>/base.py``) own what every backend must get right -- option parsing,
clamping and limit checks, timeouts, connection guards -- and leave small ``_read``/``_send`` methods to the
backends.
"""

from __future__ import annotations

import difflib
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, Self, TypeVar

from drivers.address import Address, parse_address
from shared.errors import ConfigError, DeviceError, FlexcellError

T = TypeVar("T")


class NotConnected(DeviceError):
    """A command or read on a driver that is not connected."""

    code = "device_not_connected"


@dataclass(frozen=True)
class Option:
    """One address option a backend accepts: its parser, default and a description for errors."""

    parse: Callable[[str], Any]
    default: Any
    help: str


def parse_int(text: str) -> int:
    return int(text, 0)  # accepts 0x21 as well as 33


class Driver(ABC):
    """Base of every device backend."""

    kind: ClassVar[str] = "device"
    #: the address form this backend accepts, shown in error messages
    address_form: ClassVar[str] = "scheme://target"
    #: options accepted in the address query string
    options_spec: ClassVar[dict[str, Option]] = {}

    def __init__(self, address: Address | str, **kwargs: Any) -> None:
        self.address = parse_address(address) if isinstance(address, str) else address
        self.options = self._parse_options(self.address)
        self._connected = False
        self._conn_lock = threading.RLock()
        self.timeout_s: float = float(kwargs.pop("timeout_s", 2.0))
        if kwargs:
            raise ConfigError(f"{type(self).__name__}: unexpected arguments {sorted(kwargs)}")
        self.features = self._features()

    # -------------------------------------------------------------------------------------- options
    @classmethod
    def _parse_options(cls, address: Address) -> dict[str, Any]:
        out = {k: o.default for k, o in cls.options_spec.items()}
        for k, v in address.options.items():
            spec = cls.options_spec.get(k)
            if spec is None:
                known = sorted(cls.options_spec)
                close = difflib.get_close_matches(k, known, n=1)
                hint = f"; did you mean {close[0]!r}?" if close else ""
                raise ConfigError(f"{address}: unknown option {k!r} for {cls.kind} backend {cls.__name__} "
                                  f"(expected form {cls.address_form}; options: {known or 'none'}){hint}")
            try:
                out[k] = spec.parse(v)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{address}: option {k}={v!r}: expected {spec.help}") from exc
        return out

    # ------------------------------------------------------------------------------------ lifecycle
    @abstractmethod
    def _features(self) -> Any:
        """Static description of the device (valid before connect)."""

    @abstractmethod
    def _connect(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    def connect(self) -> Driver:
        with self._conn_lock:
            if self._connected:
                return self
            try:
                self._connect()
            except FlexcellError:
                raise
            except Exception as exc:
                raise DeviceError(f"{self.address}: could not connect {self.kind}: {exc}") from exc
            self._connected = True
        return self

    def close(self) -> None:
        with self._conn_lock:
            if not self._connected:
                return
            self._connected = False
            self._close()

    @property
    def is_connected(self) -> bool:
        return self._connected

    def __enter__(self) -> Self:
        self.connect()  # type: ignore[attr-defined]
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require(self) -> None:
        """Connection guard: every public read/command of a kind base starts with it."""
        if not self._connected:
            raise NotConnected(f"{self.kind} {self.address} is not connected; call connect() first")

    def _wait(self, predicate: Callable[[], bool], timeout: float | None, what: str, poll: float = 0.005) -> None:
        """Poll ``predicate`` until it holds or ``timeout`` (default: the driver's) passes."""
        limit = self.timeout_s if timeout is None else timeout
        end = time.monotonic() + limit
        while not predicate():
            if time.monotonic() > end:
                raise DeviceError(f"{self.kind} {self.address}: timed out after {limit:.2f} s waiting for {what}")
            time.sleep(poll)

    def __repr__(self) -> str:
        state = "connected" if self._connected else "closed"
        return f"<{type(self).__name__} {self.address} {state}>"
