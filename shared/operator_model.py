"""The operator's stator swap as a timed motion model (the changeover of Sec. 4.3.2), shared by the simulated
operator (drivers/sim/operator.py executes it) and the changeover job (services/scheduler/jobs/changeover.py
reports its breakdown).

The operator walks from where they are to the stator stand, round the cell's side and away from the arm
(the route of :func:`route`), takes the wound stator off the stand, carries it to the stator rack beside the
stand, takes the next motor's stator from the rack, carries it back, seats it on the stand and clamps it,
and walks back out. Each motion is timed from a model with the parameters of :class:`HandlingModel`
(deploy/cell.toml ``[person.handling]``, defaults below), in the manner of MTM-1 (Methods-Time Measurement)
element times:

- **walk**: route length / the cell's walking speed (``[person] walk_speed_mps``, 1.2 m/s: a normal gait);
  carrying a stator, ``carry_speed_mps`` (0.9 m/s: a part of 4-10 kg held with both hands);
- **reach**: the hand to the part, ``reach_m / reach_speed_mps`` (0.5 m at 0.8 m/s = 0.63 s; MTM-1 R50B is 0.66 s);
- **grasp** / **release**: ``grasp_s`` (0.6 s, a two-handed grasp of a part with a bore) / ``release_s`` (0.3 s);
- **lift** / **lower**: ``lift_m / lift_speed_mps`` (0.2 m off or onto the stand's pilot at 0.4 m/s);
- **position**: ``position_s`` (2.5 s: the stator's bore onto the stand's locating pilot, MTM-1 P2/P3 with a
  heavy part);
- **unclamp** / **clamp**: ``clamps`` toggle clamps of the stand at ``unclamp_s`` / ``clamp_s`` each
  (1.5 s / 2.0 s: reach to the lever, throw it, check).

The stator is out of reach of the arm's work while the operator is in the danger zone, so the changeover's
critical path is: the arm parks; then the robot changes its tool and loads the new program while the operator
walks up to the zone; then the operator's time inside the zone; the robot resumes once the zone is clear.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from shared.cell import Cell


@dataclass(frozen=True)
class HandlingModel:
    carry_speed_mps: float = 0.9
    reach_m: float = 0.5
    reach_speed_mps: float = 0.8
    grasp_s: float = 0.6
    release_s: float = 0.3
    lift_m: float = 0.2
    lift_speed_mps: float = 0.4
    position_s: float = 2.5
    clamps: int = 3
    unclamp_s: float = 1.5
    clamp_s: float = 2.0
    rack_distance_m: float = 1.0  # the stator rack beside the stand, away from the arm


HANDLING_KEYS = tuple(f.name for f in fields(HandlingModel))


@dataclass(frozen=True)
class Motion:
    name: str
    kind: str  # walk | handle
    duration_s: float
    to_xy: tuple[float, float] | None = None  # where a walk ends
    swap_here: bool = False  # the stator on the stand changes at the end of this motion


@dataclass
class SwapPlan:
    motions: list[Motion]
    walk_in_outside_zone_s: float  # the part of the walk in before the operator enters the danger zone
    walk_out_outside_zone_s: float
    breakdown: dict[str, float] = field(default_factory=dict)

    @property
    def total_s(self) -> float:
        return float(sum(m.duration_s for m in self.motions))

    @property
    def in_zone_s(self) -> float:
        """Operator time inside the danger zone: everything but the walks outside it."""
        return self.total_s - self.walk_in_outside_zone_s - self.walk_out_outside_zone_s


def stand_spot(cell: Cell) -> np.ndarray:
    """Where the operator stands to change the stator: 0.5 m beyond the stand, seen from the robot."""
    c = cell.winding.stator_pose[:2, 3]
    base = cell.robot_base[:2, 3]
    d = (c - base) / max(float(np.linalg.norm(c - base)), 1e-9)
    return c + 0.5 * d


def route(cell: Cell, start_xy: np.ndarray) -> list[np.ndarray]:
    """Waypoints from ``start_xy`` to the stand: round the cell's side, 1 m beyond the stand, away from the arm."""
    home = np.asarray(start_xy, dtype=float)
    spot = stand_spot(cell)
    side = np.array([home[0], spot[1] - 1.0])
    return [side, np.array([spot[0], side[1]]), spot]


def _length_outside(points: list[np.ndarray], centre: np.ndarray, radius: float, step: float = 0.005) -> tuple[float, float]:
    """(length before the polyline first enters the circle, total length)."""
    before, total, inside = 0.0, 0.0, False
    for a, b in itertools.pairwise(points):
        seg = float(np.linalg.norm(b - a))
        n = max(1, math.ceil(seg / step))
        for k in range(n):
            p = a + (b - a) * (k + 0.5) / n
            if not inside and np.linalg.norm(p - centre) <= radius:
                inside = True
            if not inside:
                before += seg / n
        total += seg
    return before, total


def swap_plan(cell: Cell, start_xy: np.ndarray, model: HandlingModel | None = None) -> SwapPlan:
    """The timed motions of one stator swap from ``start_xy`` (the operator's position) and back there."""
    m = model or HandlingModel()
    v = cell.person.walk_speed
    start = np.asarray(start_xy, dtype=float)
    way_in = [start, *route(cell, start)]
    way_out = way_in[::-1]
    zc, zr = cell.danger_zone.center_xy, cell.danger_zone.radius
    in_out, in_len = _length_outside(way_in, zc, zr)  # the walk back is the same route: as long outside
    reach = m.reach_m / m.reach_speed_mps
    lift = m.lift_m / m.lift_speed_mps
    carry = m.rack_distance_m / m.carry_speed_mps
    motions = [Motion(f"walk to waypoint {i + 1}", "walk", float(np.linalg.norm(b - a)) / v, (float(b[0]), float(b[1])))
               for i, (a, b) in enumerate(itertools.pairwise(way_in))]
    motions += [
        Motion("unclamp the wound stator", "handle", m.clamps * m.unclamp_s),
        Motion("reach to the wound stator", "handle", reach),
        Motion("grasp the wound stator", "handle", m.grasp_s),
        Motion("lift it off the pilot", "handle", lift),
        Motion("carry it to the stator rack", "handle", carry),
        Motion("put it down on the rack", "handle", lift + m.release_s),
        Motion("reach to the next stator", "handle", reach),
        Motion("grasp the next stator", "handle", m.grasp_s),
        Motion("lift it off the rack", "handle", lift),
        Motion("carry it to the stand", "handle", carry),
        Motion("position it on the pilot", "handle", lift + m.position_s, swap_here=True),
        Motion("release it", "handle", m.release_s),
        Motion("clamp the new stator", "handle", m.clamps * m.clamp_s),
    ]
    motions += [Motion(f"walk back to waypoint {i + 1}", "walk", float(np.linalg.norm(b - a)) / v,
                       (float(b[0]), float(b[1]))) for i, (a, b) in enumerate(itertools.pairwise(way_out))]
    walk_in = walk_out = in_len / v
    handling = float(sum(x.duration_s for x in motions if x.kind == "handle"))
    breakdown = {"walk_in_s": walk_in, "remove_stator_s": float(sum(x.duration_s for x in motions[len(way_in) - 1:][:6])),
                 "mount_stator_s": float(sum(x.duration_s for x in motions[len(way_in) - 1:][6:13])),
                 "handling_s": handling, "walk_out_s": walk_out}
    return SwapPlan(motions, in_out / v, in_out / v, breakdown)


def handling_model(cell: Cell) -> HandlingModel:
    """The cell's handling model: deploy/cell.toml ``[person.handling]`` over the defaults."""
    return HandlingModel(**cell.person.handling)
