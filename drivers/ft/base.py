"""The force-torque sensor at the flange: wrench in the sensor frame, bias (zero), rate >= 100 Hz.

The base class keeps the bias: :meth:`FTSensor.zero` averages a few raw samples and subtracts them from
every later reading (UR/Robotiq "zero sensor"). It also rejects readings that are not finite or exceed the
sensor's range (a broken cable or an overload), raising DeviceError. Backends implement ``_read_raw``.
"""

from __future__ import annotations

import time
from abc import abstractmethod
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from drivers.arm.base import positive_float
from drivers.base import Driver, Option
from shared.errors import DeviceError


@dataclass(frozen=True)
class FTFeatures:
    rate_hz: float
    frame: str = "ft_sensor"  # coincides with the flange (tool0): z out of the flange
    force_range_n: float = 150.0  # FT150
    torque_range_nm: float = 15.0
    units: dict[str, str] = field(default_factory=lambda: {"force": "N", "torque": "N m"})
    shape: tuple[int, ...] = (6,)


@dataclass
class WrenchData:
    force: np.ndarray  # (3,) N, sensor frame: the force the tool exerts on the sensor
    torque: np.ndarray  # (3,) N m
    time_s: float = 0.0


class FTSensor(Driver):
    kind = "ft"
    options_spec: ClassVar[dict[str, Option]] = {"rate_hz": Option(positive_float, 100.0, "a positive rate in Hz")}

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._bias = np.zeros(6)

    def _features(self) -> FTFeatures:
        return FTFeatures(rate_hz=self.options["rate_hz"])

    def read(self) -> WrenchData:
        self._require()
        raw, t = self._read_raw()
        raw = np.asarray(raw, dtype=float)
        if raw.shape != (6,) or not np.all(np.isfinite(raw)):
            raise DeviceError(f"ft {self.address}: expected 6 finite wrench values, got {raw!r}")
        f = self.features
        if np.any(np.abs(raw[:3]) > 2 * f.force_range_n) or np.any(np.abs(raw[3:]) > 2 * f.torque_range_nm):
            raise DeviceError(f"ft {self.address}: reading {raw.round(2).tolist()} is beyond twice the sensor range "
                              f"({f.force_range_n} N, {f.torque_range_nm} N m): overload or fault")
        w = raw - self._bias
        return WrenchData(force=w[:3], torque=w[3:], time_s=t)

    def zero(self, samples: int = 10) -> np.ndarray:
        """Take the current load as the bias (mean of ``samples`` raw readings); returns the bias."""
        self._require()
        vals = []
        for _ in range(max(1, samples)):
            raw, _t = self._read_raw()
            vals.append(np.asarray(raw, dtype=float))
            if samples > 1:
                self._between_samples()
        self._bias = np.mean(vals, axis=0)
        return self._bias.copy()

    @property
    def bias(self) -> np.ndarray:
        return self._bias.copy()

    def _between_samples(self) -> None:
        time.sleep(1.0 / self.features.rate_hz)

    @abstractmethod
    def _read_raw(self) -> tuple[np.ndarray, float]:
        """Raw (fx, fy, fz, tx, ty, tz) in the sensor frame and the time stamp of the sample."""
