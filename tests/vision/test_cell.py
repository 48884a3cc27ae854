"""The vision algorithms on frames rendered by the simulated cell (drivers.sim.world.World)."""

from __future__ import annotations

import numpy as np
import pytest

from services.vision import se3
from services.vision.camera import PinholeCamera, StereoRig
from services.vision.locate import locate_object
from services.vision.safety import SafetyMonitor, Zone, arm_filter
from services.vision.stereo_model import train_object
from services.vision.templates import find_holes_on_object

world_mod = pytest.importorskip("drivers.sim.world")


def camera(world, name: str) -> PinholeCamera:
    """The cell camera with intrinsics from its field of view, principal point at the image centre in
    OpenCV's pixel-centre convention ((W-1)/2, (H-1)/2), which is how MuJoCo renders."""
    sp = world.camera_spec(name)
    f = 0.5 * sp.height / np.tan(np.radians(sp.fovy_deg) / 2)
    K = np.array([[f, 0, (sp.width - 1) / 2], [0, f, (sp.height - 1) / 2], [0, 0, 1.0]])
    return PinholeCamera(name, K, sp.width, sp.height, sp.world_T_camera)


@pytest.fixture(scope="module")
def world():
    w = world_mod.World(seed=0)
    yield w
    w.close()


@pytest.fixture(scope="module")
def door(world):
    """Door model trained from the fixed stereo pair at the nominal door pose."""
    rig = StereoRig(camera(world, "left"), camera(world, "right"))
    nominal = world.cell.door.door_nominal_pose
    world.set_object_pose("door", nominal)
    hx, hy, _ = world.cell.door.door_size
    corners = np.array([[-hx, -hy, 0], [hx, -hy, 0], [hx, hy, 0], [-hx, hy, 0]]) @ nominal[:3, :3].T + nominal[:3, 3]
    uv = rig.left.project(corners)
    x0, y0 = np.clip(np.floor(uv.min(axis=0)) + 6, 0, None).astype(int)
    x1, y1 = np.minimum(np.ceil(uv.max(axis=0)) - 6, [rig.left.width - 1, rig.left.height - 1]).astype(int)
    model = train_object("door", world.render("left"), world.render("right"), rig, (x0, y0, x1 - x0, y1 - y0))
    return rig, model, nominal


def located_door(world, rig, model, nominal):
    loc = locate_object(world.render("left"), rig.left.K, model)
    W = rig.left.world_T_camera
    return (W @ loc.c_T_o) @ se3.inv(W @ model.cd_T_o) @ nominal


def test_door_displaced_by_the_episode_is_located_within_2mm(world, door):
    rig, model, nominal = door
    assert len(model.points_o) > 200
    for _ in range(3):
        truth = world.randomize_episode()["door"]
        te, re = se3.pose_error(located_door(world, rig, model, nominal), truth)
        assert te < 0.002 and re < 0.5, (te, re)
    world.set_object_pose("door", nominal)


def test_door_screw_holes_at_their_true_positions(world, door):
    rig, model, nominal = door
    holes = world.cell.door.screw_holes
    for _ in range(2):
        truth_T = world.randomize_episode()["door"]
        hits = find_holes_on_object(world.render("left"), rig.left, located_door(world, rig, model, nominal), holes,
                                    world.cell.door.screw_hole_radius, threshold=0.35)
        truth = holes @ truth_T[:3, :3].T + truth_T[:3, 3]
        err = np.linalg.norm(np.array([h.xyz for h in hits]) - truth, axis=1)
        assert err.max() < 0.002, err
    world.set_object_pose("door", nominal)


def test_person_walking_into_the_danger_zone_stops(world):
    cam = camera(world, "depth")
    cell = world.cell
    zone = Zone.from_cell(cell.danger_zone)
    start = np.array([zone.center_xy[0] + zone.radius + 1.0, zone.center_xy[1] + 0.3])
    world.person.move_to(start, speed=0)
    world.advance(0.05)
    mon = SafetyMonitor(cam, world.render("depth", depth=True), zone)
    world.person.move_to(zone.center_xy + [0.3, 0.3])
    stop_at = None
    entered_at = None
    for i in range(90):  # 3 s at 30 fps
        world.advance(1 / 30)
        d = mon.update(world.render("depth", depth=True))
        gap = np.linalg.norm(world.person.position - zone.center_xy) - cell.person.radius
        if gap <= zone.radius and entered_at is None:
            entered_at = i
        if d.stop and stop_at is None:
            stop_at = i
            assert entered_at is not None, f"stopped before the person entered (gap {gap:.2f} m)"
    assert entered_at is not None and stop_at is not None
    assert stop_at - entered_at <= 1
    world.person.move_to(start, speed=0)
    world.advance(0.05)


def test_moving_arm_is_not_taken_for_a_person(world):
    from services.planning.kinematics import Kinematics
    cam = camera(world, "depth")
    zone = Zone.from_cell(world.cell.danger_zone)
    q0 = np.array(world.arm_q())
    background = world.render("depth", depth=True)
    q = np.array(q0) + np.array([0.8, 0.4, -0.5, 0.3, 0.0, 0.0])
    world.set_arm_q(q)
    depth = world.render("depth", depth=True)
    world.set_arm_q(q0)
    kin = Kinematics(world_T_base=world.cell.robot_base)
    raw = SafetyMonitor(cam, background, zone, min_height_m=0.0)
    assert raw.update(depth).stop  # raw background subtraction takes the moved arm for an intruder
    filtered = SafetyMonitor(cam, background, zone)
    filtered.exclude = arm_filter(kin, q)
    d = filtered.update(depth)
    assert not d.stop and d.n_points < 10, d


def test_winding_demo_tool_tracked_within_5mm(world):
    """The operator's hand-held winding tool (mocap ``demo_tool``) seen by the fixed stereo pair."""
    from services.vision.tracking import ToolTracker, TrackerConfig

    g = world.cell.peg_grid
    rig = StereoRig(camera(world, "left"), camera(world, "right"))
    world.set_object_pose("demo_tool", se3.make_T(np.eye(3), [-1.5, -1.5, 0.05]))
    tracker = ToolTracker(rig, world.render("left").copy(), world.render("right").copy(), np.array([0, 0, g.plane_z]),
                          config=TrackerConfig(tip_radius_m=0.014, diff_threshold=20))
    # two loops around each chosen pole below the peg tops, moving between poles above them
    path = []
    for k in (7, 13, 9):
        c = g.pole_xy(k)
        path.append(np.r_[c + [0.03, 0.0], g.plane_z + 0.04])
        a = np.linspace(0, 4 * np.pi, 40)
        path.extend(np.column_stack([c[0] + 0.022 * np.cos(a), c[1] + 0.022 * np.sin(a), np.full(40, g.plane_z - 0.012)]))
    errs = []
    for p in np.array(path)[::2]:
        world.set_object_pose("demo_tool", se3.make_T(np.eye(3), p))
        q = tracker.locate(world.render("left"), world.render("right"))
        assert q is not None
        errs.append(np.linalg.norm(tracker.project_to_plane(q) - p[:2]))
    world.set_object_pose("demo_tool", se3.make_T(np.eye(3), [-1.5, -1.5, 0.05]))
    errs = np.array(errs)
    assert np.median(errs) < 0.003 and np.percentile(errs, 90) < 0.005 and errs.max() < 0.015, errs


def test_camera_model_reprojects_the_cell_marker(world):
    """The sim's calibration marker (a sphere) at random points: its image centroid and the projection of
    its centre agree to a fraction of a pixel with the principal point at ((W-1)/2, (H-1)/2)."""
    cam = camera(world, "left")
    background = world.render("left").astype(np.int32)
    rng = np.random.default_rng(0)
    offsets = []
    for _ in range(12):
        p = np.array([rng.uniform(0.4, 1.0), rng.uniform(-0.5, 0.5), rng.uniform(0.9, 1.2)])
        world.set_object_pose("marker", se3.make_T(np.eye(3), p))
        vs, us = np.nonzero(np.abs(world.render("left").astype(np.int32) - background).sum(axis=2) > 30)
        if len(us) >= 20:
            offsets.append(np.array([us.mean(), vs.mean()]) - cam.project(p[None])[0])
    world.set_object_pose("marker", se3.make_T(np.eye(3), [0, 0, -1.0]))
    assert len(offsets) >= 8
    assert np.linalg.norm(np.mean(offsets, axis=0)) < 0.2
