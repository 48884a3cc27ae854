"""The eye-in-hand pair (hand_left / hand_right on the flange): a marker shows up where the cell's K, the
camera's flange mount and the arm's forward kinematics (Pinocchio, not the sim) predict, at two arm poses;
every frame carries the camera pose of the state it was rendered from."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.camera.camera_sim import SimCamera
from drivers.sim.world import World
from services.planning.ik_ur import UrAnalyticIK
from services.planning.kinematics import Kinematics
from shared.cell import load_cell, make_pose
from shared.errors import ConfigError
from tests.sim.markers import marker_pixel


@pytest.fixture(scope="module")
def world():
    w = World(seed=5)
    yield w
    w.close()


def _poses(world: World) -> list[np.ndarray]:
    """Two flange poses: over the door looking down, and tilted 25 deg / turned 40 deg over the table."""
    door = world.cell.door.door_nominal_pose
    down = make_pose(door[:3, 3] + [0.0, 0.11, 0.45], [180.0, 0.0, 0.0])
    tilted = make_pose([0.55, -0.15, 1.20], [0.0, 0.0, 40.0]) @ make_pose(rpy_deg=[180.0 + 25.0, 0.0, 0.0])
    return [down, tilted]


def test_cell_describes_a_flange_pair() -> None:
    cell = load_cell()
    hl, hr = cell.cameras["hand_left"], cell.cameras["hand_right"]
    assert hl.mount == hr.mount == "flange" and cell.cameras["left"].mount == "world"
    baseline = np.linalg.norm(hl.flange_T_camera[:3, 3] - hr.flange_T_camera[:3, 3])
    assert 0.06 <= baseline <= 0.08
    assert np.allclose(hl.flange_T_camera[:3, 2], [0, 0, 1])  # looking along the tool axis
    with pytest.raises(ConfigError, match="flange-mounted"):
        hl.project([0.7, 0.4, 0.8])  # its world pose depends on the arm
    with pytest.raises(ConfigError, match="not on the flange"):
        cell.cameras["left"].posed(np.eye(4))


@pytest.mark.parametrize("camera", ["hand_left", "hand_right"])
def test_marker_at_predicted_pixel_at_two_arm_poses(world: World, camera: str) -> None:
    kin = Kinematics(world_T_base=world.cell.robot_base)
    ik = UrAnalyticIK(kin)
    spec = world.cell.cameras[camera]
    cam = SimCamera(f"sim://camera/{camera}", world=world).connect()
    park = np.eye(4)
    park[2, 3] = -1.0
    poses_seen = []
    for F in _poses(world):
        q = ik.solve_world(F, world.cell.home_q, np.eye(4))
        world.set_arm_q(q)
        world.advance(0.2)
        posed = spec.posed(kin.fk_world(world.arm_q()))  # the prediction: cell mount + Pinocchio FK
        world.set_object_pose("marker", park)
        background = cam.read().data.copy()
        T_c = posed.world_T_camera
        for offset in ([0.0, 0.0, 0.30], [0.06, -0.04, 0.25], [-0.08, 0.05, 0.35]):
            p = T_c[:3, :3] @ offset + T_c[:3, 3]
            world.set_object_pose("marker", make_pose(p))
            fr = cam.read()
            seen = marker_pixel(fr.data, background)  # OpenCV pixel coordinates
            predicted = posed.project(p)
            assert np.linalg.norm(seen - predicted) < 2.0, (camera, offset, seen, predicted)
            assert np.allclose(fr.K, spec.K)
            assert np.allclose(fr.world_T_camera, T_c, atol=1e-6)  # the pose of the rendered state
        poses_seen.append(fr.world_T_camera)
    assert np.linalg.norm(poses_seen[0][:3, 3] - poses_seen[1][:3, 3]) > 0.2  # the camera went with the arm
    world.set_object_pose("marker", park)
    cam.close()


def test_rgbd_frames_carry_the_render_pose(world: World) -> None:
    cam = SimCamera("sim://camera/hand_left", world=world).connect()
    world.set_arm_q(world.cell.home_q)
    rgb, depth = cam.read_rgbd()
    assert np.allclose(rgb.world_T_camera, depth.world_T_camera)
    assert np.allclose(rgb.world_T_camera, world.camera_spec("hand_left").world_T_camera, atol=1e-9)
    assert np.isfinite(depth.data).all() and depth.data.min() > 0
    cam.close()


@pytest.mark.parametrize("tool", ["vacuum_gripper", "screwdriver", "winding_nozzle"])
def test_mounted_tool_does_not_block_the_view(tool: str) -> None:
    w = World(seed=1)
    try:
        kin = Kinematics(world_T_base=w.cell.robot_base)
        ik = UrAnalyticIK(kin)
        q = ik.solve_world(_poses(w)[0], w.cell.home_q, np.eye(4))
        w.set_arm_q(q)
        ref = {c: w.render(c).astype(int) for c in ("hand_left", "hand_right")}
        w.set_arm_q(ik.solve_world(w.cell.tools[tool].rack_pose, q, np.eye(4)))
        assert w.tools.lock() == tool
        w.set_arm_q(q)
        w.set_object_pose(f"tool_{tool}", w.flange_pose())  # the tool comes along with the teleported arm
        w.advance(0.1)
        for c, img in ref.items():
            changed = np.abs(w.render(c).astype(int) - img).sum(axis=2) > 40
            assert changed.sum() < 50, (tool, c, int(changed.sum()))
    finally:
        w.close()
