"""Parameter pieces several jobs share: coil parameters, motor types, and small step helpers."""

from __future__ import annotations

import difflib
import time
from functools import lru_cache
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.scheduler.context import JobContext, ServiceMissing


@lru_cache(maxsize=1)
def motor_names() -> tuple[str, ...]:
    """Motor types of the cell description (deploy/cell.toml, Table 1 of the paper: M1..M5)."""
    from shared.cell import load_cell

    return tuple(load_cell().winding.motors)


def check_motor(name: str) -> str:
    names = motor_names()
    if name not in names:
        upper = {n.upper(): n for n in names}
        close = [upper[name.upper()]] if name.upper() in upper else difflib.get_close_matches(name, names, n=1)
        raise ValueError(f"unknown motor type {name!r}; expected one of {list(names)} (Table 1)"
                         + (f"; did you mean {close[0]!r}?" if close else ""))
    return name


class CoilParams(BaseModel):
    """Explicit coil parameters (Sec. 4.1.3): the frame (pole) size, turns, wire, allowed tension."""

    model_config = ConfigDict(extra="forbid")
    height_mm: float = Field(gt=0, le=500, description="coil frame height along the pole axis")
    width_mm: float = Field(gt=0, le=500, description="coil frame width (tangential)")
    depth_mm: float = Field(gt=0, le=500, description="coil frame depth (radial)")
    turns: int = Field(gt=0, le=10000, description="number of turns")
    wire_diameter_mm: float = Field(gt=0, le=5, description="copper wire diameter")
    tension_min_n: float = Field(ge=0, description="lower end of the allowed wire tension [N]")
    tension_max_n: float = Field(gt=0, description="upper end of the allowed wire tension [N]")
    slot_base_mm: float | None = Field(default=None, gt=0, description="b of CFF = nS/(bh); default: from the frame")

    @model_validator(mode="after")
    def _tension(self) -> "CoilParams":
        if self.tension_min_n >= self.tension_max_n:
            raise ValueError(f"tension range inverted or empty: expected tension_min_n < tension_max_n, got "
                             f"[{self.tension_min_n}, {self.tension_max_n}] N")
        return self


def coil_for_motor(motor: str) -> CoilParams:
    """The coil parameters of a motor type, from the planning package's motor table (shared.motors)."""
    try:
        from shared import motors  # written by the planning engineer: Table 1 motors and their coil specs
    except ImportError:
        raise ServiceMissing("shared.motors (the motor table with coil specs) does not exist yet: give the "
                             "coil parameters explicitly (params.coil)") from None
    spec = motors.coil_spec(motor) if hasattr(motors, "coil_spec") else motors.MOTORS[motor]
    fields = {k: getattr(spec, k) for k in CoilParams.model_fields if hasattr(spec, k)}
    return CoilParams.model_validate(fields)


class MotorOrCoil(BaseModel):
    """Either a motor type (M1..M5) or explicit coil parameters."""

    model_config = ConfigDict(extra="forbid")
    motor: str | None = Field(default=None, description="motor type of Table 1, e.g. M3")
    coil: CoilParams | None = None

    @field_validator("motor")
    @classmethod
    def _motor(cls, v: str | None) -> str | None:
        return None if v is None else check_motor(v)

    @model_validator(mode="after")
    def _one(self) -> "MotorOrCoil":
        if self.motor is None and self.coil is None:
            raise ValueError("expected a motor type (motor = 'M1'..'M5') or explicit coil parameters (coil = {...})")
        return self

    def resolved_coil(self) -> CoilParams:
        return self.coil if self.coil is not None else coil_for_motor(self.motor or "")


class Stopwatch:
    """Time a block in wall-clock seconds (and, if the sim reports it, simulated seconds)."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()

    @property
    def s(self) -> float:
        return time.monotonic() - self.t0


def reply_dict(reply: Any) -> dict[str, Any]:
    """A reply model as a JSON-friendly dict without envelope fields (for step results)."""
    d = reply.model_dump(mode="json") if hasattr(reply, "model_dump") else dict(reply)
    d.pop("stamp_ns", None)
    d.pop("seq", None)
    return d


def call(ctx: JobContext, service: str, method: str, timeout: float = 60.0, **fields: Any) -> Any:
    """ctx.call with the step name in the log."""
    ctx.log.debug("job %d %s: %s.%s", ctx.job_id, ctx.step_name, service, method)
    return ctx.call(service, method, timeout=timeout, **fields)
