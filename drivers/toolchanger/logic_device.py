"""A tool changer without physics: the device behind ``flexcell emulate toolchanger`` when no sim is asked.

Lock/unlock, a configurable mounted tool, the vacuum level ramping to full in 0.2 s, and a screwdriver
that turns at 5 turns/s up to the asked turns (its torque rising to the clutch torque in the last turn).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from drivers.toolchanger.base import TOOLS, ToolChanger, ToolChangerStatus


class LogicToolChanger(ToolChanger):
    address_form = "logic://toolchanger"

    def __init__(self, tool: str | None = None, locked: bool = True, **kwargs: Any) -> None:
        if tool is not None and tool not in TOOLS:
            raise ValueError(f"tool {tool!r}: expected one of {TOOLS} or none")
        super().__init__("logic://toolchanger", **kwargs)
        self._tool, self._locked = tool, locked and tool is not None
        self._vacuum_on, self._vacuum_t = False, 0.0
        self._screw: tuple[float, float, float] | None = None  # start time, turns, torque
        self._lk = threading.Lock()

    def _connect(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _read_state(self) -> ToolChangerStatus:
        now = time.monotonic()
        with self._lk:
            level = min(1.0, (now - self._vacuum_t) / 0.2) if self._vacuum_on else 0.0
            running, torque, turns = False, 0.0, 0.0
            if self._screw is not None:
                t0, want, tmax = self._screw
                turns = min(want, 5.0 * (now - t0))
                running = turns < want
                torque = tmax * max(0.0, 1.0 - (want - turns)) if want - turns < 1.0 else 0.1 * tmax
            return ToolChangerStatus(locked=self._locked, tool_present=self._tool is not None, tool=self._tool,
                                     vacuum_on=self._vacuum_on, vacuum_level=level, part_held=False,
                                     screwdriver_running=running, screwdriver_torque_nm=torque,
                                     screwdriver_turns=turns, time_s=now)

    def _send_lock(self, lock: bool) -> None:
        with self._lk:
            self._locked = lock
            if not lock:
                self._tool, self._vacuum_on = None, False  # unlocked: the tool stays in its rack

    def _send_vacuum(self, on: bool) -> None:
        with self._lk:
            if on and not self._vacuum_on:
                self._vacuum_t = time.monotonic()
            self._vacuum_on = on

    def _send_screwdriver(self, turns: float | None, torque_nm: float | None) -> None:
        with self._lk:
            self._screw = (time.monotonic(), turns if turns is not None else 10.0,
                           torque_nm if torque_nm is not None else self.features.screwdriver_max_torque_nm)
