"""Device addresses: ``scheme://target?option=value&...`` (as pyserial URLs / python-can interfaces).

Examples: ``sim://ur10``, ``sim://camera/left``, ``rtde://10.0.0.5``, ``robotiq-ft://dev/ttyUSB0?slave=9``,
``can://virtual/cell0?node=0x21``. The scheme picks the backend (see :mod:`drivers.registry`), the target
names the device for that backend and options tune it; each backend declares which options it takes.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from urllib.parse import parse_qsl

from shared.errors import ConfigError

_ADDR = re.compile(r"^(?P<scheme>[a-z][a-z0-9+\-.]*)://(?P<target>[^?#]*)(\?(?P<query>[^#]*))?$")


@dataclass(frozen=True)
class Address:
    scheme: str
    target: str
    options: dict[str, str] = field(default_factory=dict)
    text: str = ""

    @property
    def segments(self) -> list[str]:
        return [s for s in self.target.split("/") if s]

    def __str__(self) -> str:
        return self.text or f"{self.scheme}://{self.target}"


def parse_address(text: str) -> Address:
    """Split an address into scheme, target and options; a malformed one gets the expected form."""
    if not isinstance(text, str):
        raise ConfigError(f"expected a device address string like 'sim://ur10', got {text!r}")
    m = _ADDR.match(text.strip())
    if not m:
        raise ConfigError(f"expected a device address 'scheme://target[?option=value&...]' "
                          f"(e.g. 'sim://ur10', 'rtde://10.0.0.5'), got {text!r}")
    opts: dict[str, str] = {}
    for k, v in parse_qsl(m.group("query") or "", keep_blank_values=True, strict_parsing=False):
        if k in opts:
            raise ConfigError(f"{text}: option {k!r} is given twice")
        opts[k] = v
    return Address(scheme=m.group("scheme"), target=m.group("target"), options=opts, text=text.strip())
