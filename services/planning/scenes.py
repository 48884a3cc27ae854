"""Planning scenes built on the cell description, for the benchmark and tests.

:func:`pillar_scene` is the cell's fixed obstacles plus two pillars standing on the table in front of
the robot between the door station (left) and the winding station (right), so that moving the tool
from one side to the other along the straight joint-space line hits a pillar. :func:`blocked_queries`
draws start/goal configurations (tool pointing down above either side, from the analytic IK nearest the
cell's home configuration) whose straight joint-space segment is in collision.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from services.planning.collision import CollisionChecker, Primitive
from services.planning.ik_ur import UrAnalyticIK
from shared.errors import FlexcellError


def _pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def merge_pegs(obstacles: list, peg_grid) -> list:
    """The obstacles with the grid's pegs (``peg_<k>``) replaced by one box enclosing all of them.

    Conservative (the box contains every peg) and 25 objects fewer for the broad phase: used for
    transfer motions, which never pass between the pegs; the winding motion itself is checked against
    the individual pegs."""
    pg = peg_grid
    hx = (pg.cols - 1) * pg.pitch / 2 + pg.peg_radius
    hy = (pg.rows - 1) * pg.pitch / 2 + pg.peg_radius
    centre = (pg.origin_xy[0] + (pg.cols - 1) * pg.pitch / 2, pg.origin_xy[1] + (pg.rows - 1) * pg.pitch / 2,
              pg.plane_z - pg.peg_height / 2)
    rest = [o for o in obstacles if not o.name.startswith("peg_")]
    return rest + [Primitive("peg_field", "box", (hx, hy, pg.peg_height / 2), _pose(*centre))]


def pillar_scene(cell) -> list:
    """The cell's obstacles (pegs merged, :func:`merge_pegs`) plus two 12 x 12 cm pillars, 0.7 m tall,
    on the table at x = 0.62 m."""
    top = float(cell.robot_base[2, 3])
    pillars = [Primitive(f"pillar_{i}", "box", (0.06, 0.06, 0.35), _pose(0.62, y, top + 0.35))
               for i, y in enumerate((0.12, -0.12))]
    return merge_pegs(list(cell.obstacles), cell.peg_grid) + pillars


def random_tool_down_pose(rng: np.random.Generator, y_range: tuple[float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (rng.uniform(0.45, 0.85), rng.uniform(*y_range), rng.uniform(0.92, 1.15))
    T[:3, :3] = Rotation.from_euler("xyz", [180 + rng.uniform(-20, 20), rng.uniform(-20, 20),
                                            rng.uniform(-90, 90)], degrees=True).as_matrix()
    return T


def blocked_queries(checker: CollisionChecker, ik: UrAnalyticIK, home_q: np.ndarray, flange_T_tcp: np.ndarray,
                    n: int, seed: int = 0, step: float = 0.02) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (start, goal) pairs, start left (y > 0.25) and goal right (y < -0.25), straight line blocked."""
    rng = np.random.default_rng(seed)
    out: list[tuple[np.ndarray, np.ndarray]] = []

    def sample(y_range: tuple[float, float]) -> np.ndarray:
        while True:
            try:
                q = ik.solve_world(random_tool_down_pose(rng, y_range), home_q, flange_T_tcp)
            except FlexcellError:
                continue
            if not checker.in_collision(q):
                return q

    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 50 * n:
            raise RuntimeError(f"found only {len(out)} blocked queries in {tries} tries")
        a, b = sample((0.25, 0.55)), sample((-0.55, -0.25))
        if not checker.segment_free(a, b, step):
            out.append((a, b))
    return out
