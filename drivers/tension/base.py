"""The wire-tension sensor: tension in N and the wire's state against a prescribed range.

The base class decides the state from the raw tension so that every backend classifies alike:
``broken`` (the backend saw the wire break; latched by the backend), ``over_limit`` (above the range),
``in_range``, ``slack`` (below the range). A reading slightly below zero (a tared load cell, unloaded,
within the backend's ``zero_band_n``) is reported as 0 N with ``below_zero`` set and the raw value kept;
further below zero is a fault. :meth:`TensionSensor.set_range` validates the range against the
wire's breaking load. Backends implement ``_read_raw`` (tension, broken flag, wire paid out).
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from drivers.arm.base import positive_float
from drivers.base import Driver, Option
from shared.errors import DeviceError, ValidationFailed

STATES = ("slack", "in_range", "over_limit", "broken")


@dataclass(frozen=True)
class TensionFeatures:
    rate_hz: float
    max_tension_n: float
    breaking_load_n: float
    default_range_n: tuple[float, float]
    zero_band_n: float = 0.0  # a tared cell's noise below zero: readings down to -zero_band_n are 0 N
    units: dict[str, str] = field(default_factory=lambda: {"tension": "N", "wire_out": "m"})
    states: tuple[str, ...] = STATES


@dataclass
class TensionData:
    tension_n: float
    state: str
    wire_out_m: float
    range_n: tuple[float, float]
    time_s: float = 0.0
    below_zero: bool = False  # the device read below 0 N (within the zero band): reported as 0 N
    raw_tension_n: float | None = None  # what the device read, when it was below zero


def classify(tension: float, broken: bool, range_n: tuple[float, float]) -> str:
    if broken:
        return "broken"
    if tension > range_n[1]:
        return "over_limit"
    if tension >= range_n[0]:
        return "in_range"
    return "slack"


class TensionSensor(Driver):
    kind = "tension"
    options_spec: ClassVar[dict[str, Option]] = {"rate_hz": Option(positive_float, 100.0, "a positive rate in Hz")}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._range = self.features.default_range_n

    def read(self) -> TensionData:
        self._require()
        t, broken, out, stamp = self._read_raw()
        band = self.features.zero_band_n
        if not np.isfinite(t) or t < -band - 1e-6 or t > 2 * self.features.max_tension_n:
            raise DeviceError(f"tension {self.address}: reading {t!r} N is outside {-band:g}..{2 * self.features.max_tension_n} "
                              "N (a cell read far below zero is miswired or was tared under load)")
        below = float(t) < 0.0
        raw = float(t)
        t = max(raw, 0.0)  # a tared cell reads a little below zero unloaded: that is 0 N, flagged
        return TensionData(t, classify(t, broken, self._range), float(out), self._range, stamp, below_zero=below,
                           raw_tension_n=raw if below else None)

    def set_range(self, low: float, high: float) -> None:
        self._require()
        lo, hi = float(low), float(high)
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi):
            raise ValidationFailed(f"tension range: expected 0 <= low < high, got ({low}, {high})")
        if hi >= self.features.breaking_load_n:
            raise ValidationFailed(f"tension range: high {hi} N must stay below the wire's breaking load "
                                   f"{self.features.breaking_load_n} N")
        self._range = (lo, hi)
        self._send_range(self._range)

    @property
    def range_n(self) -> tuple[float, float]:
        return self._range

    def _send_range(self, range_n: tuple[float, float]) -> None:
        """Tell the device (if it alarms by itself)."""

    @abstractmethod
    def _read_raw(self) -> tuple[float, bool, float, float]:
        """(tension N, broken, wire paid out m, time stamp s)."""
