"""Cameras: a marker shows up where K and world_T_camera predict; depth is metric; frames are valid."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.camera.camera_sim import SimCamera
from drivers.sim.world import World
from tests.sim.markers import marker_pixel


@pytest.fixture(scope="module")
def world():
    w = World(seed=3)
    yield w
    w.close()


@pytest.mark.parametrize("camera", ["left", "right", "depth"])
def test_marker_at_predicted_pixel(world: World, camera: str) -> None:
    cam = SimCamera(f"sim://camera/{camera}", world=world).connect()
    spec = world.cell.cameras[camera]
    park = np.eye(4)
    park[2, 3] = -1.0
    world.set_object_pose("marker", park)
    background = cam.read().data.copy()
    for p in ([0.70, 0.40, 0.86], [0.55, -0.30, 0.90], [1.00, -0.10, 0.90]):
        T = np.eye(4)
        T[:3, 3] = p
        world.set_object_pose("marker", T)
        fr = cam.read()
        predicted = spec.project(np.array(p))
        seen = marker_pixel(fr.data, background, offset=0.5)  # pixel centres, OpenCV convention
        assert np.linalg.norm(seen - predicted) < 2.0, (camera, p, seen, predicted)
        assert np.allclose(fr.K, spec.K) and np.allclose(fr.world_T_camera, spec.world_T_camera, atol=1e-6)
    cam.close()


def test_depth_is_metric(world: World) -> None:
    cam = SimCamera("sim://camera/depth", world=world).connect()
    T = np.eye(4)
    T[:3, 3] = [0.2, 0.0, -1.0]
    world.set_object_pose("marker", T)
    d = cam.read(depth=True).data
    spec = world.cell.cameras["depth"]
    # the centre pixel looks straight down at the floor (z = 0) or the table top from 3.0 m
    z_cam = spec.world_T_camera[2, 3]
    centre = float(d[spec.height // 2, spec.width // 2])
    table_top = world.cell.obstacle("table").pose[2, 3] + world.cell.obstacle("table").size[2]
    assert abs(centre - (z_cam - table_top)) < 0.01 or abs(centre - z_cam) < 0.01, centre
    cam.close()


def test_door_texture_has_keypoints(world: World) -> None:
    import cv2

    cam = SimCamera("sim://camera/left", world=world).connect()
    img = cam.read().data
    spec = world.cell.cameras["left"]
    door = world.object_pose("door")
    hx, hy, _ = world.cell.door.door_size
    corners = np.array([door[:3, :3] @ [sx * hx, sy * hy, 0] + door[:3, 3] for sx in (-1, 1) for sy in (-1, 1)])
    uv = spec.project(corners).astype(np.int32)
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(uv), 255)
    kps = cv2.ORB_create(nfeatures=2000).detect(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), mask)
    assert len(kps) > 100, len(kps)
    cam.close()


def test_person_walks_into_view(world: World) -> None:
    cam = SimCamera("sim://camera/depth", world=world).connect()
    before = cam.read(depth=True).data.copy()
    world.person.move_to([1.0, 1.0], speed=1.5)
    world.advance(4.0)
    assert np.allclose(world.person.position, [1.0, 1.0])
    assert world.cell.danger_zone.contains(world.person.position)
    after = cam.read(depth=True).data
    changed = np.abs(after - before) > 0.5  # the person is > 0.5 m taller than the floor/table
    assert changed.sum() > 500
    world.person.move_to(world.cell.person.start_xy, speed=0)
    cam.close()


def test_rgbd_pass_agrees_with_separate_renders(world: World) -> None:
    cam = SimCamera("sim://camera/depth", world=world).connect()
    rgb, depth = cam.read_rgbd()
    assert rgb.index == depth.index and rgb.time_s == depth.time_s
    assert np.array_equal(rgb.data, cam.read().data)
    sep = cam.read(depth=True).data
    err = np.abs(depth.data - sep)
    assert np.median(err) < 0.002 and np.percentile(err, 99) < 0.01  # only object edges differ (MSAA)
    cam.close()
