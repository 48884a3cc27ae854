"""The cell description loads, is consistent, and bad files name the bad field."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from shared.cell import DEFAULT_CELL_PATH, load_cell, parse_cell
from shared.errors import ConfigError


@pytest.fixture(scope="module")
def raw() -> dict:
    return tomllib.loads(DEFAULT_CELL_PATH.read_text())


def test_default_cell_loads() -> None:
    cell = load_cell()
    assert cell.robot_base.shape == (4, 4) and cell.peg_grid.rows == cell.peg_grid.cols == 5
    assert set(cell.tools) == {"vacuum_gripper", "screwdriver", "winding_nozzle"}
    assert set(cell.cameras) == {"left", "right", "depth", "hand_left", "hand_right"}
    names = {p.name for p in cell.obstacles}
    assert {"table", "door_fixture", "tool_rack", "stator", "coil_hub", "peg_1", "peg_25"} <= names
    base = np.linalg.norm(cell.cameras["left"].world_T_camera[:3, 3] - cell.cameras["right"].world_T_camera[:3, 3])
    assert abs(base - 0.1) < 1e-9
    assert len(cell.door.screw_holes) == 3 and len(cell.door.screw_poses) == 3
    assert len(cell.winding.stator_slots) == cell.winding.motors[cell.winding.stator_motor].poles


def test_pole_numbering() -> None:
    g = load_cell().peg_grid
    assert np.allclose(g.pole_xy(1), g.origin_xy)
    assert np.allclose(g.pole_xy(2), g.origin_xy + [g.pitch, 0])
    assert np.allclose(g.pole_xy(6), g.origin_xy + [0, g.pitch])
    with pytest.raises(ValueError, match="1..25"):
        g.pole_xy(26)


def test_camera_projection_centre() -> None:
    cam = load_cell().cameras["left"]
    T = cam.world_T_camera
    p = T[:3, 3] + 1.3 * T[:3, 2]  # on the optical axis
    assert np.allclose(cam.project(p), [(cam.width - 1) / 2, (cam.height - 1) / 2])


@pytest.mark.parametrize(("path", "value", "field"), [
    (("peg_grid", "rows"), 0, "peg_grid.rows"),
    (("robot", "base"), {"xyz": [0, 0]}, "robot.base.xyz"),
    (("obstacles", 0, "shape"), "cone", "obstacles[0].shape"),
    (("obstacles", 1, "size"), [0.1, -0.2, 0.1], "obstacles[1].size"),
    (("cameras", "left", "fovy_deg"), 179.0, "cameras.left.fovy_deg"),
    (("door", "nominal_pose"), {"xyz": [3.0, 0.0, 0.8]}, "door.nominal_pose"),
    (("wire", "default_range_n"), [1.0, 999.0], "wire.default_range_n"),
    (("winding", "stator_motor"), "M9", "winding.stator_motor"),
])
def test_bad_field_is_named(raw: dict, path: tuple, value: object, field: str) -> None:
    data = copy.deepcopy(raw)
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    with pytest.raises(ConfigError) as e:
        parse_cell(data, "test.toml")
    assert field in str(e.value), str(e.value)


def test_missing_file() -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        load_cell("/nonexistent/cell.toml")
