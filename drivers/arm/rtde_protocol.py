"""The Universal Robots RTDE wire protocol (TCP 30004), protocol version 2, both directions.

As documented in UR's "Real-Time Data Exchange (RTDE) Guide": every packet is a 3-byte header --
``uint16`` big-endian size *including* the header, ``uint8`` type -- followed by a type-specific payload::

    'V' REQUEST_PROTOCOL_VERSION   client: uint16 version             robot: uint8 accepted
    'v' GET_URCONTROL_VERSION      client: -                          robot: uint32 major, minor, bugfix, build
    'M' TEXT_MESSAGE               robot (v2): uint8 n, msg[n], uint8 m, source[m], uint8 level
    'O' CONTROL_PACKAGE_SETUP_OUTPUTS  client (v2): double frequency, "name,name,..."
                                       robot: uint8 recipe id, "TYPE,TYPE,..." (NOT_FOUND for unknown names)
    'I' CONTROL_PACKAGE_SETUP_INPUTS   client: "name,name,..."   robot: uint8 recipe id, "TYPE,..." (IN_USE ...)
    'S' CONTROL_PACKAGE_START      client: -                          robot: uint8 accepted
    'P' CONTROL_PACKAGE_PAUSE      client: -                          robot: uint8 accepted
    'U' DATA_PACKAGE               uint8 recipe id, then the recipe's fields packed big-endian

Everything here is plain bytes in, bytes out (no sockets), shared by the backend
(:mod:`drivers.arm.arm_rtde`) and the emulator (:mod:`drivers.arm.ur_emulator`). Every malformed packet
raises :class:`shared.errors.DecodeError` saying what was expected.
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

from shared.errors import DecodeError

PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
HEADER_SIZE = HEADER.size  # 3
MAX_PACKET = 0xFFFF


class PacketType(IntEnum):
    REQUEST_PROTOCOL_VERSION = ord("V")
    GET_URCONTROL_VERSION = ord("v")
    TEXT_MESSAGE = ord("M")
    DATA_PACKAGE = ord("U")
    CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
    CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
    CONTROL_PACKAGE_START = ord("S")
    CONTROL_PACKAGE_PAUSE = ord("P")


KNOWN_TYPES = {int(t) for t in PacketType}


class RobotMode(IntEnum):
    """RTDE ``robot_mode`` (INT32)."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(IntEnum):
    """RTDE ``safety_mode`` (INT32)."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(IntEnum):
    """RTDE ``runtime_state`` (UINT32): the state of the running URScript program."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class MessageLevel(IntEnum):
    EXCEPTION = 0
    ERROR = 1
    WARNING = 2
    INFO = 3


#: struct format of each RTDE data type (big-endian, no padding)
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}

#: the robot outputs this package knows (the RTDE guide's table for e-Series 5.x), name -> type
OUTPUT_VARIABLES: dict[str, str] = {
    "timestamp": "DOUBLE",
    **{n: "VECTOR6D" for n in ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
                               "actual_qd", "actual_current", "joint_control_output", "actual_TCP_pose",
                               "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose", "target_TCP_speed",
                               "joint_temperatures", "actual_joint_voltage", "tcp_offset", "ft_raw_wrench",
                               "payload_inertia", "actual_current_window", "actual_current_as_torque")},
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE",
    "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE",
    "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE",
    "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D",
    "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE",
    "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE",
    "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE",
    "payload": "DOUBLE",
    "payload_cog": "VECTOR3D",
    "script_control_line": "UINT32",
    "joint_position_deviation_ratio": "DOUBLE",
    "collision_detection_ratio": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    **{f"output_bit_register_{i}": "BOOL" for i in range(64, 128)},
    **{f"output_int_register_{i}": "INT32" for i in range(48)},
    **{f"output_double_register_{i}": "DOUBLE" for i in range(48)},
    # the input registers can be read back as outputs (how a client checks what the robot holds)
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
}

#: outputs only e-Series controllers (major version 5) provide
E_SERIES_ONLY = {"safety_status", "tcp_offset", "ft_raw_wrench", "payload", "payload_cog", "payload_inertia",
                 "script_control_line", "joint_position_deviation_ratio", "collision_detection_ratio",
                 "actual_current_window", "actual_current_as_torque", "elbow_position", "elbow_velocity"}

#: the robot inputs this package knows, name -> type
INPUT_VARIABLES: dict[str, str] = {
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8",
    "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8",
    "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8",
    "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8",
    "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
}


# ------------------------------------------------------------------------------------------- framing


def pack(ptype: int, payload: bytes = b"") -> bytes:
    """One framed packet: size (incl. the 3-byte header), type, payload."""
    size = HEADER_SIZE + len(payload)
    if size > MAX_PACKET:
        raise ValueError(f"RTDE packet of {size} bytes exceeds the 65535-byte limit")
    return HEADER.pack(size, int(ptype)) + payload


def type_name(ptype: int) -> str:
    try:
        return f"{PacketType(ptype).name} ({chr(ptype)!r})"
    except ValueError:
        return f"unknown type {ptype} ({chr(ptype)!r})" if 32 <= ptype < 127 else f"unknown type {ptype}"


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError(f"connection closed by peer after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def read_packet(sock: socket.socket) -> tuple[int, bytes]:
    """Read one framed packet from ``sock`` -> (type, payload).

    A header whose size is below 3 cannot be framed: :class:`DecodeError` is raised after consuming the
    3 header bytes (the stream continues at the next byte). A packet of an unknown type is consumed
    whole, then reported with :class:`DecodeError`, so the framing stays intact. Socket errors and a
    closed connection propagate as :class:`OSError` / :class:`ConnectionError`.
    """
    size, ptype = HEADER.unpack(_recv_exact(sock, HEADER_SIZE))
    if size < HEADER_SIZE:
        raise DecodeError(f"RTDE packet header gives size {size}; expected at least {HEADER_SIZE} "
                          "(the size includes the 3-byte header)", size=size, ptype=ptype)
    payload = _recv_exact(sock, size - HEADER_SIZE) if size > HEADER_SIZE else b""
    if ptype not in KNOWN_TYPES:
        raise DecodeError(f"RTDE packet of {type_name(ptype)}, {size} bytes: expected one of "
                          f"{[chr(t) for t in sorted(KNOWN_TYPES)]}", size=size, ptype=ptype)
    return ptype, payload


def split_packets(data: bytes) -> tuple[list[tuple[int, bytes]], bytes]:
    """Frame as many whole packets as ``data`` holds -> (packets, remainder); for tests and tools."""
    out, i = [], 0
    while len(data) - i >= HEADER_SIZE:
        size, ptype = HEADER.unpack_from(data, i)
        if size < HEADER_SIZE:
            raise DecodeError(f"RTDE packet at byte {i} gives size {size}; expected at least {HEADER_SIZE}")
        if len(data) - i < size:
            break
        out.append((ptype, data[i + HEADER_SIZE:i + size]))
        i += size
    return out, data[i:]


# -------------------------------------------------------------------------------------- small payloads


def _expect_len(payload: bytes, n: int, what: str) -> None:
    if len(payload) != n:
        raise DecodeError(f"{what}: expected a {n}-byte payload, got {len(payload)} bytes")


def encode_u8(value: int) -> bytes:
    return struct.pack(">B", value)


def decode_accepted(payload: bytes, what: str) -> bool:
    """The uint8 'accepted' reply of V, S and P."""
    _expect_len(payload, 1, f"{what} reply")
    return bool(payload[0])


def encode_protocol_version(version: int = PROTOCOL_VERSION) -> bytes:
    return struct.pack(">H", version)


def decode_protocol_version(payload: bytes) -> int:
    _expect_len(payload, 2, "REQUEST_PROTOCOL_VERSION request")
    return struct.unpack(">H", payload)[0]


def encode_urcontrol_version(major: int, minor: int, bugfix: int, build: int) -> bytes:
    return struct.pack(">IIII", major, minor, bugfix, build)


def decode_urcontrol_version(payload: bytes) -> tuple[int, int, int, int]:
    _expect_len(payload, 16, "GET_URCONTROL_VERSION reply")
    return struct.unpack(">IIII", payload)


@dataclass(frozen=True)
class TextMessage:
    message: str
    source: str
    level: MessageLevel


def encode_text_message(message: str, source: str = "flexcell", level: MessageLevel = MessageLevel.INFO) -> bytes:
    m, s = message.encode()[:255], source.encode()[:255]
    return struct.pack(">B", len(m)) + m + struct.pack(">B", len(s)) + s + struct.pack(">B", int(level))


def decode_text_message(payload: bytes) -> TextMessage:
    """A protocol-v2 TEXT_MESSAGE: length-prefixed message and source, then a level byte."""
    try:
        n = payload[0]
        msg = payload[1:1 + n]
        m = payload[1 + n]
        src = payload[2 + n:2 + n + m]
        level = payload[2 + n + m]
        if len(msg) != n or len(src) != m or len(payload) != 3 + n + m:
            raise IndexError
        return TextMessage(msg.decode(errors="replace"), src.decode(errors="replace"), MessageLevel(level))
    except (IndexError, ValueError) as exc:
        raise DecodeError(f"TEXT_MESSAGE: expected uint8 length + message, uint8 length + source and a level "
                          f"byte 0-3, got {len(payload)} bytes {payload[:32]!r}") from exc


def _names(payload: bytes, what: str) -> list[str]:
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError as exc:
        raise DecodeError(f"{what}: expected comma-separated ASCII variable names") from exc
    names = [n.strip() for n in text.split(",")]
    if len(names) > 1 and not names[-1]:
        names.pop()  # a trailing comma (ur_rtde sends one): a controller ignores it
    if not text or any(not n for n in names):
        raise DecodeError(f"{what}: expected comma-separated variable names, got {text!r}")
    return names


def encode_setup_outputs(frequency: float, names: list[str]) -> bytes:
    return struct.pack(">d", frequency) + ",".join(names).encode("ascii")


def decode_setup_outputs(payload: bytes) -> tuple[float, list[str]]:
    if len(payload) < 9:
        raise DecodeError(f"CONTROL_PACKAGE_SETUP_OUTPUTS (v2): expected a double frequency and variable names, "
                          f"got {len(payload)} bytes")
    return struct.unpack_from(">d", payload)[0], _names(payload[8:], "CONTROL_PACKAGE_SETUP_OUTPUTS")


def encode_setup_inputs(names: list[str]) -> bytes:
    return ",".join(names).encode("ascii")


def decode_setup_inputs(payload: bytes) -> list[str]:
    return _names(payload, "CONTROL_PACKAGE_SETUP_INPUTS")


def encode_setup_reply(recipe_id: int, types: list[str]) -> bytes:
    return struct.pack(">B", recipe_id) + ",".join(types).encode("ascii")


def decode_setup_reply(payload: bytes, what: str) -> tuple[int, list[str]]:
    """(recipe id, types) of a setup reply; the types may contain NOT_FOUND or IN_USE (checked by callers)."""
    if len(payload) < 1:
        raise DecodeError(f"{what} reply: expected a recipe id byte and variable types, got an empty payload")
    types = payload[1:].decode("ascii", errors="replace").split(",") if len(payload) > 1 else []
    return payload[0], types


# --------------------------------------------------------------------------------------------- recipes


@dataclass(frozen=True)
class Recipe:
    """A negotiated set of variables: its id, names and types, and the struct that packs them."""

    id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        if len(self.names) != len(self.types):
            raise DecodeError(f"recipe {self.id}: {len(self.names)} names but {len(self.types)} types")
        bad = [t for t in self.types if t not in TYPE_FORMATS]
        if bad:
            raise DecodeError(f"recipe {self.id}: unsupported RTDE types {bad}; expected some of {sorted(TYPE_FORMATS)}")
        object.__setattr__(self, "_struct", struct.Struct(">B" + "".join(TYPE_FORMATS[t] for t in self.types)))

    @property
    def struct(self) -> struct.Struct:
        return self._struct  # type: ignore[attr-defined]

    @property
    def size(self) -> int:
        """Payload bytes of a DATA_PACKAGE of this recipe (recipe id byte included)."""
        return self.struct.size

    def encode(self, values: dict[str, Any]) -> bytes:
        """The DATA_PACKAGE payload (recipe id + fields) for ``values`` (every name must be present)."""
        flat: list[Any] = [self.id]
        for n, t in zip(self.names, self.types):
            if n not in values:
                raise KeyError(f"recipe {self.id}: no value for {n!r}")
            v = values[n]
            if t.startswith("VECTOR"):
                flat.extend(v)
            else:
                flat.append(v)
        return self.struct.pack(*flat)

    def decode(self, payload: bytes) -> dict[str, Any]:
        """Fields of a DATA_PACKAGE payload; a wrong recipe id or size raises :class:`DecodeError`."""
        if not payload:
            raise DecodeError(f"DATA_PACKAGE: empty payload; expected recipe {self.id} with {self.size} bytes")
        if payload[0] != self.id:
            raise DecodeError(f"DATA_PACKAGE of recipe {payload[0]}: expected recipe {self.id} "
                              f"({', '.join(self.names[:4])}{', ...' if len(self.names) > 4 else ''})",
                              recipe=payload[0])
        if len(payload) != self.size:
            raise DecodeError(f"DATA_PACKAGE of recipe {self.id}: expected {self.size} payload bytes for "
                              f"{len(self.names)} variables, got {len(payload)}", recipe=self.id)
        flat = self.struct.unpack(payload)
        out: dict[str, Any] = {}
        i = 1
        for n, t in zip(self.names, self.types):
            k = 6 if t.startswith("VECTOR6") else 3 if t.startswith("VECTOR3") else 1
            out[n] = tuple(flat[i:i + k]) if k > 1 else flat[i]
            i += k
        return out


__all__ = [
    "E_SERIES_ONLY",
    "INPUT_VARIABLES",
    "OUTPUT_VARIABLES",
    "PROTOCOL_VERSION",
    "TYPE_FORMATS",
    "MessageLevel",
    "PacketType",
    "Recipe",
    "RobotMode",
    "RuntimeState",
    "SafetyMode",
    "TextMessage",
    "decode_accepted",
    "decode_protocol_version",
    "decode_setup_inputs",
    "decode_setup_outputs",
    "decode_setup_reply",
    "decode_text_message",
    "decode_urcontrol_version",
    "encode_protocol_version",
    "encode_setup_inputs",
    "encode_setup_outputs",
    "encode_setup_reply",
    "encode_text_message",
    "encode_u8",
    "encode_urcontrol_version",
    "pack",
    "read_packet",
    "split_packets",
    "type_name",
]
