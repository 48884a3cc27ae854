"""Collision model of the cell for planning: UR10 links (URDF collision meshes), fixed obstacles of the
cell description, and a held tool or part attached to the flange. Pinocchio places the geometry, coal
tests the pairs.

Self-collision pairs (example-robot-data ships no SRDF for the UR10) are derived programmatically, the
way MoveIt's setup assistant does it, by :func:`derive_self_pairs`:

1. candidate pairs are all pairs of robot (and attached) geometries on different bodies;
2. drop *adjacent* pairs: geometries whose parent joints are equal or consecutive in the kinematic
   chain (their meshes touch at the joint by construction);
3. drop pairs in contact at the home pose (*default* contacts);
4. sample ``n_samples`` uniform random configurations (seeded) and drop pairs in contact in more than
   ``always_fraction`` of them (*always* in contact: geometry overlapping by design).
Pairs that never collided in the samples are KEPT (MoveIt drops them to save time; with meshes this
cheap we prefer safety). The same rule handles the held tool (it is a body on the flange joint).

Link geometry: by default each link mesh is replaced by convex pieces (``convex_links``): the hulls of
slabs of its triangles about ``hull_slice_m`` long (:func:`_hull_pieces`; one hull for short links).
The pieces contain the mesh surface, so a configuration they find free is free for the meshes too
(conservative: the sim's meshes never touch where planning says free), and GJK on hulls is ~100x
faster than BVH mesh-mesh tests (self-collision between link meshes cost ~2.7 ms per configuration).

Robot-vs-obstacle pairs are all link/obstacle pairs except those of geometries fixed to the base
(``base_link`` does not move, so an obstacle it touches is its mounting, e.g. the pedestal).
Obstacles can be inflated by ``margin`` metres so that a discretised motion check keeps clearance.
Checks go through coal's dynamic-AABB-tree broad phase (Pinocchio's BroadPhaseManager), which only
runs the narrow phase on the active pairs whose world AABBs overlap.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import coal
import numpy as np
import pinocchio as pin

from services.planning.kinematics import HOME_Q, Kinematics, load_robot
from shared.errors import ValidationFailed


class PrimitiveLike(Protocol):
    """What planning needs of a cell primitive (``shared.cell.Primitive`` has this shape)."""

    name: str
    shape: str
    size: Sequence[float]
    pose: np.ndarray


@dataclass
class Primitive:
    """A box (size = 3 half extents), cylinder (radius, half length along z) or sphere (radius)."""

    name: str
    shape: str
    size: tuple[float, ...]
    pose: np.ndarray = field(default_factory=lambda: np.eye(4))


def make_shape(prim: PrimitiveLike, margin: float = 0.0) -> coal.CollisionGeometry:
    """coal geometry of a primitive, grown by ``margin`` on every side."""
    size = [float(s) for s in prim.size]
    if prim.shape == "box":
        if len(size) != 3 or min(size) <= 0:
            raise ValidationFailed(f"box {prim.name!r}: expected 3 positive half extents, got {size}")
        return coal.Box(*(2.0 * (s + margin) for s in size))
    if prim.shape == "cylinder":
        if len(size) != 2 or min(size) <= 0:
            raise ValidationFailed(f"cylinder {prim.name!r}: expected (radius, half_length) > 0, got {size}")
        return coal.Cylinder(size[0] + margin, 2.0 * (size[1] + margin))
    if prim.shape == "sphere":
        if len(size) != 1 or size[0] <= 0:
            raise ValidationFailed(f"sphere {prim.name!r}: expected (radius,) > 0, got {size}")
        return coal.Sphere(size[0] + margin)
    raise ValidationFailed(f"primitive {prim.name!r}: shape must be 'box', 'cylinder' or 'sphere', got {prim.shape!r}")


_HULLS: dict[tuple[str, str, float | None], list[coal.CollisionGeometry]] = {}


def _qhull(points: np.ndarray) -> coal.CollisionGeometry:
    # coal's BVHModel.buildConvexRepresentation(True) gave hulls whose GJK distances exceeded the mesh
    # distances (not conservative) in our tests; the static qhull builder is correct.
    pts = coal.StdVec_Vec3s()
    for p in points:
        pts.append(p)
    return coal.Convex.convexHull(pts, False, "Qt")


def _hull_pieces(robot: str, name: str, geo: coal.CollisionGeometry, slice_m: float | None) -> list:
    """Convex pieces covering a link mesh, cached per (robot, geometry name, slice length).

    The mesh's triangles are split by their centroids into slabs of about ``slice_m`` along the mesh's
    longest axis (at most 4), and each slab is replaced by the convex hull of its triangles' vertices.
    Every triangle lies inside its slab's hull, so the union of the pieces contains the mesh surface
    (conservative), while hugging long links far better than one hull: with one hull per link the
    forearm's hull swallowed the wrist in ~10 % of task configurations the meshes do not collide in.
    """
    if not isinstance(geo, coal.BVHModelBase):
        return [geo]
    key = (robot, name, slice_m)
    if key not in _HULLS:
        V = np.asarray(geo.vertices(), dtype=float)
        tris = np.array([[int(geo.tri_indices(i)[j]) for j in range(3)] for i in range(geo.num_tris)])
        ext = V.max(axis=0) - V.min(axis=0)
        axis = int(np.argmax(ext))
        k = 1 if slice_m is None else int(min(4, max(1, np.ceil(ext[axis] / slice_m))))
        cz = V[tris].mean(axis=1)[:, axis]
        edges = np.linspace(V[:, axis].min(), V[:, axis].max(), k + 1)
        which = np.clip(np.searchsorted(edges, cz, side="right") - 1, 0, k - 1)
        pieces = []
        for i in range(k):
            ids = np.unique(tris[which == i])
            if len(ids) >= 4:
                pieces.append(_qhull(V[ids]))
        _HULLS[key] = pieces
    return _HULLS[key]


def _se3(T: np.ndarray) -> pin.SE3:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValidationFailed(f"expected a finite 4x4 pose, got shape {T.shape}")
    return pin.SE3(T[:3, :3], T[:3, 3])


class CollisionChecker:
    """Is a configuration in collision? Robot self-collision, robot vs obstacles, held tool vs both."""

    def __init__(self, kin: Kinematics | None = None, obstacles: Iterable[PrimitiveLike] = (),
                 attached: Iterable[PrimitiveLike] = (), margin: float = 0.0,
                 self_pairs: Sequence[tuple[str, str]] | None = None, convex_links: bool = True,
                 hull_slice_m: float | None = 0.25) -> None:
        self.kin = kin if kin is not None else Kinematics()
        self.margin = float(margin)
        robot = load_robot(self.kin.robot_name)
        if convex_links:
            gm = pin.GeometryModel()
            for g in robot.collision_model.geometryObjects:
                pieces = _hull_pieces(self.kin.robot_name, g.name, g.geometry, hull_slice_m)
                for i, piece in enumerate(pieces):
                    name = g.name if len(pieces) == 1 else f"{g.name}#{i}"
                    gm.addGeometryObject(pin.GeometryObject(name, g.parentJoint, g.parentFrame, g.placement, piece))
        else:
            gm = robot.collision_model.copy()
        self.robot_geoms = [g.name for g in gm.geometryObjects]
        self.fixed_geoms = {g.name for g in gm.geometryObjects if g.parentJoint == 0}
        flange = self.kin.model.frames[self.kin.flange_id]
        self.attached_names: list[str] = []
        for prim in attached:
            place = flange.placement * _se3(prim.pose)
            name = f"attached:{prim.name}"
            gm.addGeometryObject(pin.GeometryObject(name, flange.parentJoint, place, make_shape(prim)))
            self.attached_names.append(name)
        self.obstacle_names: list[str] = []
        for prim in obstacles:
            name = f"obstacle:{prim.name}"
            place = _se3(self.kin.base_T_world @ _se3(prim.pose).homogeneous)
            gm.addGeometryObject(pin.GeometryObject(name, 0, place, make_shape(prim, self.margin)))
            self.obstacle_names.append(name)
        self.geom_model = gm
        moving = [n for n in self.robot_geoms + self.attached_names if n not in self.fixed_geoms]
        if self_pairs is None:
            self_pairs = derive_self_pairs(self.kin, self.robot_geoms + self.attached_names, gm)
        self.self_pairs = [tuple(p) for p in self_pairs]
        self.obstacle_pairs = [(a, o) for a in moving for o in self.obstacle_names]
        for a, b in self.self_pairs + self.obstacle_pairs:
            gm.addCollisionPair(pin.CollisionPair(gm.getGeometryId(a), gm.getGeometryId(b)))
        self.geom_data = pin.GeometryData(gm)
        self.data = self.kin.model.createData()
        # Broad phase (coal dynamic AABB tree over world AABBs) then narrow phase on the active pairs
        # only: ~8x faster than testing the ~400 pairs one by one on the cell scene.
        self._bp_data = self.kin.model.createData()
        self._bp_geom_data = pin.GeometryData(gm)
        # Pinocchio's tree variant (one AABB tree per kinematic subtree) measured ~15 % faster than the
        # flat manager here, with identical answers (tests compare it with the pairwise check).
        self._broadphase = pin.TreeBroadPhaseManager_DynamicAABBTreeCollisionManager(self.kin.model, gm,
                                                                                     self._bp_geom_data)
        self.n_checks = 0

    def in_collision(self, q: np.ndarray) -> bool:
        """True if any active pair is in contact at q (stops at the first contact)."""
        self.n_checks += 1
        return bool(pin.computeCollisions(self.kin.model, self._bp_data, self._broadphase,
                                          np.asarray(q, dtype=float), True))

    def in_collision_pairwise(self, q: np.ndarray) -> bool:
        """The same answer as :meth:`in_collision` without the broad phase (every active pair tested)."""
        return bool(pin.computeCollisions(self.kin.model, self.data, self.geom_model, self.geom_data,
                                          np.asarray(q, dtype=float), True))

    def contacts(self, q: np.ndarray) -> list[tuple[str, str]]:
        """All pairs in contact at q, by geometry name (for error messages)."""
        pin.computeCollisions(self.kin.model, self.data, self.geom_model, self.geom_data,
                              np.asarray(q, dtype=float), False)
        out = []
        for k, cp in enumerate(self.geom_model.collisionPairs):
            if self.geom_data.collisionResults[k].isCollision():
                out.append((self.geom_model.geometryObjects[cp.first].name,
                            self.geom_model.geometryObjects[cp.second].name))
        return out

    def segment_free(self, qa: np.ndarray, qb: np.ndarray, step: float = 0.01) -> bool:
        """Whether the straight joint-space segment qa->qb is collision-free, checked every ``step`` rad
        (max joint displacement between checks)."""
        qa, qb = np.asarray(qa, float), np.asarray(qb, float)
        n = max(1, int(np.ceil(np.max(np.abs(qb - qa)) / step)))
        for k in _bisection_order(n):  # coarse to fine: a blocked segment is usually found early
            if self.in_collision(qa + (k / n) * (qb - qa)):
                return False
        return True


def _bisection_order(n: int) -> list[int]:
    """0..n, ends first, then midpoints of ever finer halvings (each index once)."""
    order, seen = [0, n], {0, n}
    intervals = [(0, n)]
    while intervals:
        nxt = []
        for a, b in intervals:
            if b - a > 1:
                m = (a + b) // 2
                if m not in seen:
                    seen.add(m)
                    order.append(m)
                nxt += [(a, m), (m, b)]
        intervals = nxt
    return order


def derive_self_pairs(kin: Kinematics, names: Sequence[str], gm: pin.GeometryModel,
                      n_samples: int = 1500, always_fraction: float = 0.95, seed: int = 7) -> list[tuple[str, str]]:
    """Self-collision pairs to check, by the adjacent/default/always rule in the module docstring."""
    def signature(name: str) -> tuple:
        g = gm.geometryObjects[gm.getGeometryId(name)]
        g.geometry.computeLocalAABB()
        box = g.geometry.aabb_local
        return (name, g.parentJoint, tuple(np.round(g.placement.homogeneous, 9).ravel()),
                str(g.geometry.getNodeType()), tuple(np.round(np.r_[box.min_, box.max_], 9)))

    key = tuple(signature(n) for n in names)
    ck = (kin.robot_name, key, n_samples, always_fraction, seed)
    if ck not in _PAIR_CACHE:
        _PAIR_CACHE[ck] = _derive(kin, key, n_samples, always_fraction, seed, gm)
    return list(_PAIR_CACHE[ck])


_PAIR_CACHE: dict[tuple, tuple[tuple[str, str], ...]] = {}


def _derive(kin: Kinematics, key: tuple, n_samples: int, always_fraction: float, seed: int,
            gm: pin.GeometryModel) -> tuple[tuple[str, str], ...]:
    names = [k[0] for k in key]
    joint = {k[0]: k[1] for k in key}
    candidates = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ja, jb = joint[a], joint[b]
            if abs(ja - jb) <= 1:  # same body or adjacent bodies (serial chain: joint ids are consecutive)
                continue
            candidates.append((a, b))
    if not candidates:
        return ()
    probe = pin.GeometryModel()
    for n in names:
        probe.addGeometryObject(gm.geometryObjects[gm.getGeometryId(n)].copy())
    for a, b in candidates:
        probe.addCollisionPair(pin.CollisionPair(probe.getGeometryId(a), probe.getGeometryId(b)))
    pdata = pin.GeometryData(probe)
    data = kin.model.createData()

    def hits(q: np.ndarray) -> np.ndarray:
        pin.computeCollisions(kin.model, data, probe, pdata, q, False)
        return np.array([r.isCollision() for r in pdata.collisionResults])

    at_home = hits(HOME_Q)
    rng = np.random.default_rng(seed)
    counts = np.zeros(len(candidates))
    for q in kin.random_q(rng, n_samples):
        counts += hits(q)
    keep = (~at_home) & (counts / n_samples <= always_fraction)
    return tuple(c for c, k in zip(candidates, keep) if k)
