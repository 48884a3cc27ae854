"""Collision model: derived self pairs, obstacles from the cell, held tool, hulls conservative."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.collision import CollisionChecker, Primitive
from services.planning.kinematics import HOME_Q
from shared.errors import ValidationFailed


def _pose(x, y, z):
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_self_pairs_derivation(checker):
    def link(n):
        return n.split("#")[0]

    bodies = {(link(a), link(b)) for a, b in checker.self_pairs}
    names = {n for p in checker.self_pairs for n in p}
    # adjacent bodies are excluded, far-apart bodies are checked
    assert ("shoulder_link_0", "upper_arm_link_0") not in bodies
    assert ("upper_arm_link_0", "forearm_link_0") not in bodies
    assert ("base_link_0", "forearm_link_0") in bodies
    assert ("upper_arm_link_0", "wrist_3_link_0") in bodies
    # long links are covered by several convex pieces
    assert {"forearm_link_0#0", "forearm_link_0#2", "upper_arm_link_0#1"} <= set(checker.robot_geoms)
    # the held tool takes part in self-collision with the arm
    assert any("attached:" in n for n in names)
    assert ("forearm_link_0", "attached:tip") in bodies or ("forearm_link_0", "attached:body") in bodies


def test_home_is_free_and_folded_arm_collides(checker, cell):
    assert not checker.in_collision(cell.home_q)
    folded = np.array([0.0, -1.57, 3.1, -1.57, -1.57, 0.0])  # elbow folded onto the upper arm
    assert checker.in_collision(folded)


def test_cell_obstacles_are_checked(kin, cell, nozzle):
    cc = CollisionChecker(kin, cell.obstacles, nozzle.geometry)
    # arm pointing straight down through the table
    q_down = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    q_down[1] = 1.2
    contacts = cc.contacts(q_down)
    assert any("obstacle:table" in c for pair in contacts for c in pair)


def test_held_tool_geometry(kin):
    """A long bar on the flange hits a box that the bare arm clears."""
    box = Primitive("box", "box", (0.05, 0.05, 0.05), np.eye(4))
    q = HOME_Q.copy()
    base_only = CollisionChecker(kin, [box], [])
    T = kin.fk_world(q)
    box.pose = _pose(*(T[:3, :3] @ np.array([0, 0, 0.45]) + T[:3, 3]))
    bare = CollisionChecker(kin, [box], [])
    bar = Primitive("bar", "cylinder", (0.02, 0.25), _pose(0, 0, 0.25))
    held = CollisionChecker(kin, [box], [bar])
    assert not bare.in_collision(q)
    assert held.in_collision(q)
    assert ("attached:bar", "obstacle:box") in held.contacts(q)
    del base_only


def test_hulls_are_conservative(kin, rng):
    """Whenever the link meshes collide, their convex hulls do too."""
    hull = CollisionChecker(kin, [], [], convex_links=True)
    mesh = CollisionChecker(kin, [], [], convex_links=False)
    Q = kin.random_q(rng, 300)
    m = np.array([mesh.in_collision(q) for q in Q])
    h = np.array([hull.in_collision(q) for q in Q])
    assert m.any()
    assert not np.any(m & ~h)


def test_margin_inflates(kin):
    q = HOME_Q
    T = kin.fk_world(q)
    p = T[:3, 3] + T[:3, :3] @ np.array([0, 0, 0.055])  # 5.5 cm in front of the flange
    s = [Primitive("ball", "sphere", (0.04,), _pose(*p))]
    assert not CollisionChecker(kin, s, []).in_collision(q)
    assert CollisionChecker(kin, s, [], margin=0.03).in_collision(q)


@pytest.mark.parametrize("prim", [
    Primitive("b", "box", (0.1, 0.1), np.eye(4)),
    Primitive("c", "cylinder", (-0.1, 0.2), np.eye(4)),
    Primitive("s", "cone", (0.1,), np.eye(4)),
    Primitive("p", "sphere", (0.1,), np.eye(3)),
])
def test_bad_primitives(kin, prim):
    with pytest.raises(ValidationFailed):
        CollisionChecker(kin, [prim], [])


def test_broad_phase_agrees_with_pairwise(checker, kin, rng):
    Q = kin.random_q(rng, 400)
    a = np.array([checker.in_collision(q) for q in Q])
    b = np.array([checker.in_collision_pairwise(q) for q in Q])
    assert 0.05 < a.mean() < 0.95
    assert np.array_equal(a, b)
