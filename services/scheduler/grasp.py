"""Where to hold a small part with the six-cup vacuum gripper so the other cups stay off its neighbours.

A coil frame's top (13-18 mm wide) is smaller than the cup pattern (120 x 60 mm), so the gripper holds it
with one cup centred on the top face; the other five cups and the plate above them hang over whatever is
around: the frames beside it on the hub, the coils already in the stator. Each cup has a check valve, so a
cup over nothing is harmless, but a cup within the adhesion margin of a neighbour's top picks that up too
(or lands on it and stops the arm). The grasp is one yaw of the gripper about the part's vertical, kept
from the pick to the place (the part must arrive in its destination's orientation), chosen so that the
free cups clear the neighbours at both ends by the widest margin.

Footprints are rectangles in the horizontal plane (centre, yaw, half sizes) with the height of their top.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.errors import Unreachable

CUP_REACH_BELOW_M = 0.005  # a cup's adhesion margin (2 mm) plus slack: neighbours lower than this are out of reach
PLATE_ABOVE_RIM_M = 0.020  # the gripper's plate sits this far above the cup rims


@dataclass(frozen=True)
class Footprint:
    xy: tuple[float, float]
    yaw: float
    half: tuple[float, float]
    top_z: float

    @classmethod
    def of(cls, T: np.ndarray, half_xy: np.ndarray | tuple[float, float], top_z: float) -> Footprint:
        return cls((float(T[0, 3]), float(T[1, 3])), math.atan2(T[1, 0], T[0, 0]),
                   (float(half_xy[0]), float(half_xy[1])), float(top_z))

    def corners(self) -> np.ndarray:
        return _rect(np.asarray(self.xy), self.yaw, np.asarray(self.half))


@dataclass(frozen=True)
class Gripper:
    cups: np.ndarray  # (n, 2) cup centres in the TCP frame
    cup_radius: float
    plate_half: tuple[float, float]  # plate half sizes, centred on the tool axis

    @classmethod
    def from_tool(cls, tool: object) -> Gripper:
        extra = tool.extra  # type: ignore[attr-defined]
        plate = next((p for p in tool.geometry if p.name == "plate"), None)  # type: ignore[attr-defined]
        half = (float(plate.size[0]), float(plate.size[1])) if plate is not None else (0.0, 0.0)
        return cls(np.asarray(extra["cups"], dtype=float), float(extra["cup_radius"]), half)

    def by_distance_from_axis(self) -> list[int]:
        """Cup indices, nearest the tool axis first (the part hangs with least moment from those)."""
        return [int(i) for i in np.argsort(np.linalg.norm(self.cups, axis=1), kind="stable")]


def _rect(c: np.ndarray, yaw: float, half: np.ndarray) -> np.ndarray:
    R = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    return c + (np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half) @ R.T


def _point_rect_distance(p: np.ndarray, rect: Footprint) -> float:
    """Distance from a point to a rectangle (0 inside)."""
    c, yaw = np.asarray(rect.xy), rect.yaw
    d = np.array([[math.cos(yaw), math.sin(yaw)], [-math.sin(yaw), math.cos(yaw)]]) @ (p - c)
    q = np.maximum(np.abs(d) - np.asarray(rect.half), 0.0)
    return float(np.hypot(*q))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    s = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-18), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def _polygon_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Distance between two convex quadrilaterals (0 if they overlap), by separating axes and edge distances."""
    for poly in (P, Q):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            p, q = P @ n, Q @ n
            if p.max() < q.min() or q.max() < p.min():
                break
        else:
            continue
        break
    else:
        return 0.0
    return min(min(_segment_distance(v, B[i], B[(i + 1) % 4]) for v in A for i in range(4)) for A, B in ((P, Q), (Q, P)))


def clearance(gripper: Gripper, cup: int, part_xy: np.ndarray, part_top_z: float, part_yaw: float, grasp_yaw: float,
              neighbours: list[Footprint]) -> float:
    """Smallest gap [m] between the free cups (and the plate, for taller neighbours) and the neighbours, with
    cup ``cup`` on the part's centre and the cup pattern turned by ``grasp_yaw`` from the part's x.
    The TCP looks down (its y is the world's -y turned with the part), as :data:`FLIP` places it."""
    c0 = gripper.cups[cup]
    a = part_yaw + grasp_yaw
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    flip = np.array([1.0, -1.0])  # TCP z down: its y is mirrored in the top frame
    cups = part_xy + ((gripper.cups - c0) * flip) @ R.T
    plate_c = part_xy + ((-c0) * flip) @ R.T
    plate = _rect(plate_c, a, np.asarray(gripper.plate_half))
    best = math.inf
    for nb in neighbours:
        if nb.top_z > part_top_z - CUP_REACH_BELOW_M:
            for k, p in enumerate(cups):
                if k == cup:
                    continue
                best = min(best, _point_rect_distance(p, nb) - gripper.cup_radius)
        if nb.top_z > part_top_z + PLATE_ABOVE_RIM_M - 0.005 and gripper.plate_half[0] > 0:
            best = min(best, _polygon_distance(plate, nb.corners()))
    return best


@dataclass(frozen=True)
class Grasp:
    cup: int  # index of the cup on the part's centre
    yaw: float  # the cup pattern's turn from the part's x [rad]
    clearance_m: float


FLIP = np.diag([1.0, -1.0, -1.0, 1.0])  # a part's top-face frame (z up) -> a TCP touching it (z down)


def tcp_at(world_T_top: np.ndarray, grasp: Grasp, gripper: Gripper) -> np.ndarray:
    """The TCP pose holding the part whose top face is at ``world_T_top`` with ``grasp``."""
    Rz = np.eye(4)
    c, s = math.cos(-grasp.yaw), math.sin(-grasp.yaw)  # FLIP mirrors the turn
    Rz[:2, :2] = [[c, -s], [s, c]]
    off = np.eye(4)
    off[:2, 3] = -gripper.cups[grasp.cup]
    return world_T_top @ FLIP @ Rz @ off


def choose_grasp(gripper: Gripper, ends: list[tuple[np.ndarray, list[Footprint]]], min_clearance_m: float = 0.005,
                 comfortable_m: float = 0.010, step_deg: float = 15.0) -> Grasp:
    """A grasp whose free cups clear the neighbours at every one of ``ends`` (world_T_top of the part, its
    neighbours there): the cup nearest the tool axis, turned least, that clears ``comfortable_m``; if none
    does, the widest clearance if at least ``min_clearance_m``; else Unreachable."""
    every: list[Grasp] = []
    for cup in gripper.by_distance_from_axis():
        for k in range(int(round(360.0 / step_deg))):
            yaw = math.radians(k * step_deg)
            gap = min((clearance(gripper, cup, T[:2, 3], float(T[2, 3]), math.atan2(T[1, 0], T[0, 0]), yaw, nbs)
                       for T, nbs in ends), default=math.inf)
            every.append(Grasp(cup, yaw, gap))
    order = {c: i for i, c in enumerate(gripper.by_distance_from_axis())}
    good = [g for g in every if g.clearance_m >= comfortable_m]
    if good:
        return min(good, key=lambda g: (order[g.cup], abs(math.remainder(g.yaw, 2 * math.pi))))
    best = max(every, key=lambda g: g.clearance_m)
    if best.clearance_m >= min_clearance_m:
        return best
    raise Unreachable(f"no grasp of the vacuum gripper keeps its free cups {min_clearance_m * 1e3:.0f} mm off the "
                      f"neighbouring parts: the best (cup {best.cup + 1}, yaw {math.degrees(best.yaw):.0f} deg) clears "
                      f"{best.clearance_m * 1e3:.1f} mm; expected the parts spaced wider")
