"""The five outer-rotor frameless motors of the paper's industrial scenario (Table 1) and the coil each
stator needs.

Table 1 is kept verbatim as data (:data:`TABLE_1`, :class:`MotorSpec`). The coil parameters are not in
the paper; :func:`coil_spec` derives them from the table as follows (all documented assumptions):

- **slots**: a three-phase concentrated (tooth) winding with the classic slot/pole combination for
  the pole count: 12 slots for 14 poles, 18 slots for 20 poles (winding factors 0.933 and 0.945);
  other pole counts take the multiple of 3 nearest to 0.9 x poles. One coil per tooth.
- **radial space**: the stator lamination lies between the inner diameter D_in and the air gap; we
  take the coil height ``h = 0.6 (D_ext - D_in) / 2`` (the remaining 40 % are yoke, tooth tips, air gap,
  magnets and rotor back iron), the same fraction the cell description uses for its coil frames.
- **tooth width** from the inner diameter and slot count: half of the slot pitch at the tooth root,
  ``w_t = 0.5 pi D_in / Q``; the slot there is ``pi D_in / Q - w_t`` wide and holds two coil sides,
  so the section base available to one coil is ``b = (pi D_in / Q - w_t) / 2``.
- **depth** = the active (stack) length.
- **wire diameter** from the slot: the largest IEC 60317 standard diameter that gives at least
  4 layers in the base b (so that the build-up can be controlled), capped at 1.0 mm.
- **turns**: the turn count for a copper fill factor of 0.45 (the paper reached 0.5 against 0.2 of
  standard production), ``n = floor(0.45 b h / S)`` with ``S = pi d^2 / 4``, limited to what the
  layered layout fits.
- **tension range**: 30-60 % of the yield load of annealed copper (sigma_y = 70 MPa) on the wire's
  cross section, the usual magnet-wire winding guidance (lower: loose turns; higher: necking).
  The range always belongs to the wire the coil is wound with: 16.5-33 N for the 1.0 mm wire the slot
  prefers, 4.1-8.2 N for 0.5 mm.
- **the wire on the spool**: a cell has one spool (deploy/cell.toml ``[wire]``, 0.5 mm in the simulated
  cell, breaking at 30 N). ``coil_spec(name, wire_diameter=...)`` derives the coil for *that* wire: the
  same section (b, h), the turns for the same 0.45 fill with that wire, and the tension range of that
  wire, so the range never exceeds what the spool's wire holds. Without ``wire_diameter`` the slot's
  preferred IEC wire is used (the coil a production line would order its wire for).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass

from shared.errors import NotFound, ValidationFailed


@dataclass(frozen=True)
class MotorSpec:
    """One column of Table 1 (units as in the paper: mm, W, N m, rpm, kg m^2, kg)."""

    name: str
    ext_diam_mm: float
    inner_diam_mm: float
    act_length_mm: float
    rated_power_w: float
    cont_torque_nm: float
    peak_torque_nm: float
    rated_speed_rpm: float
    noload_speed_rpm: float
    inertia_kgm2: float
    weight_kg: float
    phase_connection: str
    poles: int


TABLE_1: dict[str, MotorSpec] = {
    "M1": MotorSpec("M1", 128, 80, 30, 1600, 13, 30, 1200, 1500, 0.09, 3.7, "Y", 14),
    "M2": MotorSpec("M2", 178, 120, 20, 2400, 24, 53, 1000, 1350, 0.03, 5.65, "Y", 20),
    "M3": MotorSpec("M3", 178, 120, 30, 3100, 30, 69, 1000, 1200, 0.032, 6.65, "Y", 20),
    "M4": MotorSpec("M4", 252, 160, 30, 3000, 36, 82, 800, 900, 0.055, 8.5, "Y", 20),
    "M5": MotorSpec("M5", 252, 160, 50, 4500, 54, 124, 800, 850, 0.06, 10.0, "Y", 20),
}

IEC_WIRE_MM = (0.2, 0.25, 0.315, 0.355, 0.4, 0.45, 0.5, 0.56, 0.63, 0.71, 0.8, 0.9, 1.0)
COPPER_YIELD_PA = 70e6
TARGET_CFF = 0.45


@dataclass(frozen=True)
class CoilSpec:
    """What winding one stator coil needs (SI units: metres, newtons)."""

    motor: str
    slots: int
    height: float  # winding height along the tooth (radial), h
    width: float  # section base available to one coil side, b
    depth: float  # core depth = active length
    tooth_width: float
    turns: int
    wire_diameter: float
    tension_min_n: float
    tension_max_n: float

    def __post_init__(self) -> None:
        for name in ("height", "width", "depth", "tooth_width", "wire_diameter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValidationFailed(f"CoilSpec.{name} must be a positive length in metres, got {v!r}")
        if not isinstance(self.turns, int) or isinstance(self.turns, bool) or self.turns <= 0:
            raise ValidationFailed(f"CoilSpec.turns must be a positive integer, got {self.turns!r}")
        if not isinstance(self.slots, int) or self.slots < 3 or self.slots % 3:
            raise ValidationFailed(f"CoilSpec.slots must be a positive multiple of 3 (three phases), got {self.slots!r}")
        if not (0 <= self.tension_min_n < self.tension_max_n):
            raise ValidationFailed(f"CoilSpec tension range must satisfy 0 <= min < max, got "
                                   f"[{self.tension_min_n}, {self.tension_max_n}] N")

    @property
    def wire_area(self) -> float:
        return math.pi * self.wire_diameter ** 2 / 4

    @property
    def cff(self) -> float:
        """Copper fill factor n S / (b h) of the coil section."""
        return self.turns * self.wire_area / (self.width * self.height)


def motor(name: str) -> MotorSpec:
    """Table 1 entry by name ("M1".."M5"); unknown names raise NotFound with the closest match."""
    key = str(name).strip().upper()
    if key in TABLE_1:
        return TABLE_1[key]
    close = difflib.get_close_matches(key, list(TABLE_1), n=1, cutoff=0.0)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise NotFound(f"unknown motor type {name!r}: expected one of {sorted(TABLE_1)}{hint}", name=str(name))


def slots_for_poles(poles: int) -> int:
    """Slot count of a three-phase concentrated winding for ``poles`` magnet poles."""
    if poles < 2 or poles % 2:
        raise ValidationFailed(f"expected an even pole count >= 2, got {poles}")
    classic = {14: 12, 20: 18, 8: 9, 10: 12, 16: 18, 22: 24, 28: 24}
    if poles in classic:
        return classic[poles]
    return max(3, 3 * round(0.9 * poles / 3))


def coil_spec(name: str, wire_diameter: float | None = None) -> CoilSpec:
    """The coil of motor ``name``'s stator, derived from Table 1 as the module docstring explains.

    ``wire_diameter`` [m]: wind it with this wire (the one on the cell's spool) instead of the slot's
    preferred IEC size; turns and tension range follow that wire. It must fit at least one layer of two
    turns in the coil section, else ValidationFailed."""
    m = motor(name)
    q = slots_for_poles(m.poles)
    d_in = m.inner_diam_mm / 1000.0
    h = 0.6 * (m.ext_diam_mm - m.inner_diam_mm) / 2000.0
    pitch = math.pi * d_in / q
    tooth = 0.5 * pitch
    b = (pitch - tooth) / 2
    if wire_diameter is None:
        wire = max([d for d in IEC_WIRE_MM if d / 1000.0 * 4 <= b] or [IEC_WIRE_MM[0]]) / 1000.0
    else:
        wire = float(wire_diameter)
        if not (math.isfinite(wire) and 0 < wire <= 0.5 * min(b, h)):
            raise ValidationFailed(f"expected a wire diameter in (0, {0.5 * min(b, h) * 1000:.2f}] mm for the "
                                   f"{m.name} coil section {b * 1000:.2f} x {h * 1000:.2f} mm, got {wire_diameter!r} m")
    S = math.pi * wire ** 2 / 4
    fit = math.floor(h / wire) * math.floor(b / wire)
    turns = min(math.floor(TARGET_CFF * b * h / S), fit)
    yield_n = COPPER_YIELD_PA * S
    return CoilSpec(m.name, q, h, b, m.act_length_mm / 1000.0, tooth, turns, wire, 0.3 * yield_n, 0.6 * yield_n)
