"""The tool changer's CAN protocol (CANopen-style PDOs on an 11-bit bus), shared by backend and emulator.

Node id ``N`` (1..127, the ``node=`` option of the address):

* command frame, id ``0x200 + N`` (RPDO1), 8 bytes: ``[cmd, a0, a1, b0, b1, 0, 0, 0]``
  with ``cmd`` one of :class:`Cmd`; for ``SCREW_RUN`` ``a`` = turns x 10 (uint16 LE, 0 = until seated)
  and ``b`` = clutch torque in mN m (uint16 LE, 0 = the tool's maximum).
* status frame, id ``0x180 + N`` (TPDO1), 8 bytes, sent by the device after every command and at 20 Hz:
  ``[flags, tool, vacuum, torque0, torque1, turns0, turns1, counter]`` with ``flags`` bits
  0 locked, 1 tool present, 2 vacuum on, 3 part held, 4 screwdriver running; ``tool`` a :data:`TOOL_CODES`
  code; ``vacuum`` the level x 255; torque in mN m, turns x 10 (uint16 LE); ``counter`` increments per frame.
* a command the device refuses is answered with an error frame, id ``0x080 + N`` (EMCY):
  ``[cmd, code, 0, ...]`` (code 1: tool not mounted, 2: unknown command, 3: value out of range).
"""

from __future__ import annotations

import enum
import struct

STATUS_BASE = 0x180
COMMAND_BASE = 0x200
EMCY_BASE = 0x080

TOOL_CODES = {0: None, 1: "vacuum_gripper", 2: "screwdriver", 3: "winding_nozzle"}
TOOL_IDS = {v: k for k, v in TOOL_CODES.items()}


class Cmd(enum.IntEnum):
    LOCK = 1
    UNLOCK = 2
    VACUUM_ON = 3
    VACUUM_OFF = 4
    SCREW_RUN = 5
    STATUS = 6
    UNLOCK_FORCE = 7


EMCY_CODES = {1: "tool not mounted", 2: "unknown command", 3: "value out of range", 4: "refused"}


def encode_command(cmd: Cmd, a: int = 0, b: int = 0) -> bytes:
    return struct.pack("<BHHxxx", int(cmd), a, b)


def decode_command(data: bytes) -> tuple[int, int, int]:
    if len(data) != 8:
        raise ValueError(f"expected an 8-byte command frame, got {len(data)} bytes")
    cmd, a, b = struct.unpack("<BHHxxx", bytes(data))
    return cmd, a, b


def encode_status(locked: bool, present: bool, vacuum_on: bool, held: bool, running: bool, tool: str | None,
                  vacuum: float, torque_nm: float, turns: float, counter: int) -> bytes:
    flags = int(locked) | int(present) << 1 | int(vacuum_on) << 2 | int(held) << 3 | int(running) << 4
    return struct.pack("<BBBHHB", flags, TOOL_IDS.get(tool, 0), max(0, min(255, round(vacuum * 255))),
                       max(0, min(65535, round(torque_nm * 1000))), max(0, min(65535, round(turns * 10))),
                       counter & 0xFF)


def decode_status(data: bytes) -> dict[str, object]:
    if len(data) != 8:
        raise ValueError(f"expected an 8-byte status frame, got {len(data)} bytes")
    flags, tool, vac, torque, turns, counter = struct.unpack("<BBBHHB", bytes(data))
    if tool not in TOOL_CODES:
        raise ValueError(f"unknown tool code {tool}")
    return {"locked": bool(flags & 1), "tool_present": bool(flags & 2), "vacuum_on": bool(flags & 4),
            "part_held": bool(flags & 8), "screwdriver_running": bool(flags & 16), "tool": TOOL_CODES[tool],
            "vacuum_level": vac / 255.0, "screwdriver_torque_nm": torque / 1000.0, "screwdriver_turns": turns / 10.0,
            "counter": counter}
