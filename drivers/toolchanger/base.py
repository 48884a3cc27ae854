"""The tool changer (Schunk SWS-like) and the tools it carries: vacuum gripper and screwdriver.

The base class guards tool-specific commands: vacuum only with the vacuum gripper mounted, the
screwdriver only with the screwdriver mounted, torque limits within the tool's maximum, and no unlock
while the vacuum holds a part (it would drop). Backends implement ``_read_state``, ``_send_lock``,
``_send_vacuum`` and ``_send_screwdriver``.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass

from drivers.base import Driver
from shared.errors import LimitViolation, ValidationFailed

TOOLS = ("vacuum_gripper", "screwdriver", "winding_nozzle")


@dataclass(frozen=True)
class ToolChangerFeatures:
    tools: tuple[str, ...] = TOOLS
    screwdriver_max_torque_nm: float = 2.0
    rate_hz: float = 50.0
    units: tuple[tuple[str, str], ...] = (("vacuum_level", "0..1"), ("screwdriver_torque", "N m"),
                                          ("screwdriver_turns", "turns"))


@dataclass
class ToolChangerStatus:
    locked: bool
    tool_present: bool
    tool: str | None
    vacuum_on: bool = False
    vacuum_level: float = 0.0
    part_held: bool = False
    screwdriver_running: bool = False
    screwdriver_torque_nm: float = 0.0
    screwdriver_turns: float = 0.0
    time_s: float = 0.0


class ToolChanger(Driver):
    kind = "toolchanger"

    def _features(self) -> ToolChangerFeatures:
        return ToolChangerFeatures()

    def state(self) -> ToolChangerStatus:
        self._require()
        return self._read_state()

    def lock(self) -> ToolChangerStatus:
        self._require()
        self._send_lock(True)
        return self._read_state()

    def unlock(self, force: bool = False) -> ToolChangerStatus:
        self._require()
        st = self._read_state()
        if st.part_held and not force:
            raise ValidationFailed("the vacuum gripper holds a part; release it (vacuum off) before unlocking")
        self._send_lock(False)
        return self._read_state()

    def vacuum(self, on: bool) -> ToolChangerStatus:
        self._require()
        st = self._read_state()
        if on and st.tool != "vacuum_gripper":
            raise ValidationFailed(f"vacuum needs the vacuum gripper mounted; mounted: {st.tool}")
        self._send_vacuum(bool(on))
        return self._read_state()

    def screwdriver_run(self, turns: float | None = None, torque_nm: float | None = None) -> ToolChangerStatus:
        """Start the screwdriver (``turns`` free turns, or drive until the clutch torque is reached)."""
        self._require()
        st = self._read_state()
        if st.tool != "screwdriver":
            raise ValidationFailed(f"the screwdriver is not mounted; mounted: {st.tool}")
        tmax = self.features.screwdriver_max_torque_nm
        if torque_nm is not None and not (0 < torque_nm <= tmax):
            raise LimitViolation(f"screwdriver torque {torque_nm} N m outside (0, {tmax}]")
        if turns is not None and not (0 < turns <= 200):
            raise ValidationFailed(f"screwdriver turns: expected 0 < turns <= 200, got {turns}")
        self._send_screwdriver(turns, torque_nm)
        return self._read_state()

    @abstractmethod
    def _read_state(self) -> ToolChangerStatus: ...

    @abstractmethod
    def _send_lock(self, lock: bool) -> None: ...

    @abstractmethod
    def _send_vacuum(self, on: bool) -> None: ...

    @abstractmethod
    def _send_screwdriver(self, turns: float | None, torque_nm: float | None) -> None: ...
