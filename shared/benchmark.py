"""Helpers shared by every `flexcell bench <area>` command.

A benchmark area is a module with ``run(quick: bool = False) -> dict[str, Figure]``. The CLI pins BLAS
threads to one before importing it (2-core machines: two BLAS threads oversubscribe and double the
variance), then prints a rich table or, with ``--json``, one object in the DESIGN.md shape.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
               "VECLIB_MAXIMUM_THREADS")

BENCH_AREAS: dict[str, str] = {
    "bus": "shared.bench_bus:run",
    "learning": "services.learning.bench:run",
    "planning": "services.planning.bench:run",
    "vision": "services.vision.bench:run",
    "sim": "drivers.sim.bench:run",
    "cell": "services.scheduler.bench:run",
    "console": "services.console.bench:run",
    "faults": "shared.faults.bench:run",
}


@dataclass
class Figure:
    value: float
    unit: str
    anchor: str | None = None
    anchor_value: float | None = None
    goal: str | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        if self.anchor_value in (None, 0) or self.value is None:
            return None
        return float(self.value) / float(self.anchor_value)  # type: ignore[arg-type]

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"value": self.value, "unit": self.unit}
        if self.anchor is not None:
            d.update(anchor=self.anchor, anchor_value=self.anchor_value, ratio=self.ratio)
        if self.goal is not None:
            d["goal"] = self.goal
        if self.notes:
            d["notes"] = self.notes
        return d


def pin_threads(n: int = 1) -> None:
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
    except ImportError:
        pass


def machine_info() -> dict[str, Any]:
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "blas_threads": int(os.environ.get("OPENBLAS_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "0")) or 0),
        "platform": platform.platform(),
    }


def timeit(fn: Callable[[], Any], repeat: int = 5, warmup: int = 1) -> list[float]:
    """Wall-clock seconds of ``repeat`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def percentile(xs: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs, dtype=float), q))
