"""Register maps of Modbus RTU wire-tension transmitters (load-cell amplifiers on the wire's pulley).

Tension amplifiers on winding machines publish the measured tension, a status word (wire-break alarm,
overload) and, where a spool encoder is wired in, the paid-out count. Vendors differ in the function code,
the start register, the data type and word order, the scaling and the status bits, so all of it is a
:class:`TensionRegisterMap`, given in the address (``function=3&register=40&type=float32&...``) or in a
TOML file named by ``map=`` (a deployment keeps it next to its other files); address options override the
file.

The default map (a generic int32 amplifier):

| register | content |
|---|---|
| ``register`` + 0-1 | tension, signed int32, high word first (``word_order=big``), N = count x ``scale`` (0.001) + ``offset`` (0) |
| + 2 | status: bit 0 wire break (latched by the transmitter until it is power-cycled), bit 1 overload |
| + 3-4 | spool encoder count, unsigned int32 in the same word order; wire out = count x ``m_per_count`` |

read with function 04 (input registers). ``status=none`` / ``encoder=none`` for a transmitter without
them; ``type`` is one of int16, uint16, int32, uint32, float32 (IEEE 754, N = value x scale + offset).

:class:`TensionTransmitterEmulator` is the transmitter's end of the wire (a :class:`drivers.modbus_rtu.RtuSlave`
on a pty or a serial device) for any map, fed from any source.
"""

from __future__ import annotations

import struct
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from drivers.modbus_rtu import RtuSlave
from shared.errors import ConfigError

N_REGS = 5  # the default map's block
BREAK_BIT = 0x0001
OVERLOAD_BIT = 0x0002
DataType = Literal["int16", "uint16", "int32", "uint32", "float32"]
_WORDS = {"int16": 1, "uint16": 1, "int32": 2, "uint32": 2, "float32": 2}
_FMT = {"int16": ">h", "uint16": ">H", "int32": ">i", "uint32": ">I", "float32": ">f"}


class TensionRegisterMap(BaseModel):
    """Where a transmitter keeps its values and how they are coded."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)

    function: Literal[3, 4] = Field(4, description="03 holding registers or 04 input registers")
    start: int = Field(0, ge=0, le=65535, alias="register", description="the first register of the tension value")
    type: DataType = Field("int32", description="the tension value's data type")
    word_order: Literal["big", "little"] = Field("big", description="big: high word first (32-bit types)")
    scale: float = Field(0.001, description="N per count (x value for float32)")
    offset: float = Field(0.0, description="N added after scaling")
    status: int | None = Field(2, ge=0, le=120, description="status register, offset from `register`; None: none")
    break_bit: int | None = Field(0, ge=0, le=15, description="wire-break bit of the status register")
    overload_bit: int | None = Field(1, ge=0, le=15, description="overload bit of the status register")
    encoder: int | None = Field(3, ge=0, le=120, description="spool encoder uint32, offset from `register`; None")
    m_per_count: float = Field(1e-4, gt=0, description="metres of wire per encoder count")

    @model_validator(mode="after")
    def _check(self) -> TensionRegisterMap:
        if self.scale == 0:
            raise ValueError("scale must not be 0")
        spans = [(0, _WORDS[self.type], "tension")]
        if self.status is not None:
            spans.append((self.status, 1, "status"))
        if self.encoder is not None:
            spans.append((self.encoder, 2, "encoder"))
        for i, (a, n, what) in enumerate(spans):
            for b, m, other in spans[i + 1:]:
                if a < b + m and b < a + n:
                    raise ValueError(f"the {what} and {other} registers overlap")
        if self.start + self.count > 65536:
            raise ValueError("the block runs past register 65535")
        return self

    @property
    def count(self) -> int:
        """Registers in the block read at once."""
        ends = [_WORDS[self.type]]
        if self.status is not None:
            ends.append(self.status + 1)
        if self.encoder is not None:
            ends.append(self.encoder + 2)
        return max(ends)

    # the 32-bit values in this map's word order
    def _words(self, raw: bytes) -> list[int]:
        w = list(struct.unpack(f">{len(raw) // 2}H", raw))
        return w[::-1] if self.word_order == "little" else w

    def _bytes(self, words: list[int]) -> bytes:
        w = words[::-1] if self.word_order == "little" else words
        return struct.pack(f">{len(w)}H", *w)

    def encode(self, tension_n: float, broken: bool, overload: bool, wire_out_m: float) -> list[int]:
        regs = [0] * self.count
        value = (tension_n - self.offset) / self.scale
        if self.type == "float32":
            raw = struct.pack(">f", value)
        else:
            lo, hi = {"int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-(2**31), 2**31 - 1),
                      "uint32": (0, 2**32 - 1)}[self.type]
            raw = struct.pack(_FMT[self.type], max(lo, min(hi, round(value))))
        n = _WORDS[self.type]
        regs[:n] = self._words(raw)
        if self.status is not None:
            regs[self.status] = ((1 << self.break_bit) if broken and self.break_bit is not None else 0) | \
                ((1 << self.overload_bit) if overload and self.overload_bit is not None else 0)
        if self.encoder is not None:
            c = max(0, min(2**32 - 1, round(wire_out_m / self.m_per_count)))
            regs[self.encoder:self.encoder + 2] = self._words(struct.pack(">I", c))
        return regs

    def decode(self, regs: list[int]) -> tuple[float, bool, bool, float]:
        """(tension N, wire break, overload, wire out m) from the block's registers."""
        if len(regs) != self.count:
            raise ValueError(f"expected {self.count} registers, got {len(regs)}")
        n = _WORDS[self.type]
        (value,) = struct.unpack(_FMT[self.type], self._bytes(regs[:n]))
        tension = value * self.scale + self.offset
        broken = overload = False
        if self.status is not None:
            s = regs[self.status]
            broken = self.break_bit is not None and bool(s >> self.break_bit & 1)
            overload = self.overload_bit is not None and bool(s >> self.overload_bit & 1)
        out = 0.0
        if self.encoder is not None:
            (c,) = struct.unpack(">I", self._bytes(regs[self.encoder:self.encoder + 2]))
            out = c * self.m_per_count
        return float(tension), broken, overload, out


DEFAULT_MAP = TensionRegisterMap()

#: address options that set map fields, -> field name
ADDRESS_KEYS = {"function": "function", "register": "start", "type": "type", "word_order": "word_order",
                "scale": "scale", "resolution_n": "scale", "offset": "offset", "status": "status",
                "break_bit": "break_bit", "overload_bit": "overload_bit", "encoder": "encoder",
                "m_per_count": "m_per_count"}


def load_map(path: str | None, overrides: dict[str, str]) -> TensionRegisterMap:
    """The map of a TOML file (``[tension_map]`` table or top level) with address options on top."""
    data: dict[str, Any] = {}
    if path:
        p = Path(path)
        try:
            doc = tomllib.loads(p.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"tension register map {p}: no such file") from exc
        except (tomllib.TOMLDecodeError, OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"tension register map {p}: expected a TOML file: {exc}") from exc
        data = dict(doc.get("tension_map", doc))
        if "register" in data:
            data["start"] = data.pop("register")
    ints, floats = {"function", "start", "status", "break_bit", "overload_bit", "encoder"}, {"scale", "offset",
                                                                                             "m_per_count"}
    for k, v in overrides.items():
        field = ADDRESS_KEYS[k]
        text = str(v).strip()
        try:
            data[field] = None if text.lower() == "none" else int(text, 0) if field in ints else \
                float(text) if field in floats else text
        except ValueError as exc:
            raise ConfigError(f"tension register map: option {k}={text!r}: expected "
                              f"{'an integer' if field in ints else 'a number'}{' or none' if field in ints else ''}"
                              ) from exc
    try:
        return TensionRegisterMap.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"]) or "map"
        raise ConfigError(f"tension register map{' ' + path if path else ''}: {where}: {first['msg']} "
                          f"(got {first.get('input')!r})") from exc


def encode(tension_n: float, broken: bool, overload: bool, wire_out_m: float, resolution_n: float = 0.001,
           m_per_count: float = 1e-4) -> list[int]:
    """The default map's 5 registers (kept for callers of the old fixed map)."""
    return TensionRegisterMap(scale=resolution_n, m_per_count=m_per_count).encode(tension_n, broken, overload,
                                                                                   wire_out_m)


def decode(regs: list[int], resolution_n: float = 0.001, m_per_count: float = 1e-4) -> tuple[float, bool, bool, float]:
    return TensionRegisterMap(scale=resolution_n, m_per_count=m_per_count).decode(regs)


class TensionTransmitterEmulator(RtuSlave):
    """``source() -> (tension N, broken, wire out m)``; overload is set above ``max_n``; answers the map's
    function code only (a real transmitter answers one of 03/04 for its values)."""

    def __init__(self, source: Callable[[], tuple[float, bool, float]], slave: int = 1, register: int = 0,
                 max_n: float = 100.0, resolution_n: float = 0.001, m_per_count: float = 1e-4,
                 register_map: TensionRegisterMap | None = None, serial_device: str | None = None) -> None:
        m = register_map or TensionRegisterMap(register=register, scale=resolution_n, m_per_count=m_per_count)
        self.map = m

        def block(reg: int, count: int) -> list[int] | None:
            if not (m.start <= reg and reg + count <= m.start + m.count):
                return None
            t, broken, out = source()
            regs = m.encode(t, broken, t > max_n, out)
            return regs[reg - m.start:reg - m.start + count]

        def none(_reg: int, _count: int) -> list[int] | None:
            return None

        super().__init__(slave, block if m.function == 4 else none, holding_registers=block if m.function == 3 else none,
                         name="tension-emu", serial_device=serial_device)
