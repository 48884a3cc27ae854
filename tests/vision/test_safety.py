import numpy as np
import pytest

from services.vision import se3
from services.vision.safety import SafetyMonitor, Zone, sphere_filter
from shared.errors import ValidationFailed

ZONE = Zone(np.zeros(2), 0.9)
PERSON_R = 0.2


def walk(scene, monitor, xs, y=0.3):
    out = []
    for x in xs:
        scene.set_object_pose("person", se3.make_T(np.eye(3), [x, y, 0.0]))
        out.append((x, monitor.update(scene.render("depth", depth=True))))
    return out


def test_person_walking_into_the_zone_stops_and_resume_needs_a_clear_zone(fresh):
    cam = fresh.camera("depth")
    mon = SafetyMonitor(cam, fresh.render("depth", depth=True), ZONE, clear_frames=3)
    xs = np.arange(2.0, 0.39, -0.05)
    decisions = walk(fresh, mon, xs)
    inside = [np.hypot(x, 0.3) - PERSON_R <= ZONE.radius for x, _ in decisions]
    first_in = inside.index(True)
    first_stop = next(i for i, (_, d) in enumerate(decisions) if d.stop)
    assert first_stop <= first_in + 1  # at the latest one frame (5 cm of walking) after entering
    assert not any(d.stop for _, d in decisions[:first_in - 1])  # no false stop while outside
    assert all(d.stop for _, d in decisions[first_stop:])
    assert max(d.compute_s for _, d in decisions) < 0.05
    assert not mon.resume()  # person still inside
    fresh.hide("person")
    empty = [mon.update(fresh.render("depth", depth=True)) for _ in range(3)]
    assert empty[-1].stop and empty[-1].zone_clear and "resume" in empty[-1].reason  # latched until resume
    assert mon.resume()
    assert not mon.update(fresh.render("depth", depth=True)).stop


def test_robot_self_filter_ignores_the_arm(fresh):
    cam = fresh.camera("depth")
    mon = SafetyMonitor(cam, fresh.render("depth", depth=True), ZONE)
    fresh.set_object_pose("person", se3.make_T(np.eye(3), [0.3, 0.3, 0.0]))  # stands in for a moving arm
    depth = fresh.render("depth", depth=True)
    mon.exclude = sphere_filter(np.array([[0.3, 0.3, z] for z in np.arange(0.0, 1.8, 0.2)]), 0.3)
    assert not mon.update(depth).stop
    mon.exclude = None
    assert mon.update(depth).stop


def test_bad_depth_frames_are_rejected(fresh):
    cam = fresh.camera("depth")
    with pytest.raises(ValidationFailed, match="background"):
        SafetyMonitor(cam, np.zeros((10, 10), np.float32), ZONE)
    mon = SafetyMonitor(cam, fresh.render("depth", depth=True), ZONE)
    with pytest.raises(ValidationFailed, match="depth image"):
        mon.update(np.zeros((3, 3), np.float32))


def test_parts_moved_since_the_reference_are_not_a_person(fresh):
    """Parts the robot moved in the zone differ from the empty-cell depth (a raw background test stops
    the cell, "nearest 0.3 m" with nobody there); only a person-high blob stops it, at once."""
    cam = fresh.camera("depth")
    background = fresh.render("depth", depth=True)
    fresh.set_object_pose("door", se3.make_T(np.eye(3), [0.25, 0.35, 0.12]))
    fresh.set_object_pose("module", se3.make_T(np.eye(3), [-0.3, -0.2, 0.12]))
    try:
        depth = fresh.render("depth", depth=True)
        raw = SafetyMonitor(cam, background, ZONE, min_height_m=0.0)
        assert raw.update(depth).stop
        mon = SafetyMonitor(cam, background, ZONE)
        d = mon.update(depth)
        assert not d.stop and d.n_points == 0, d
        assert len(mon.points(depth)) > 100  # the parts are foreground, just not person-like
        fresh.set_object_pose("person", se3.make_T(np.eye(3), [0.8, 0.3, 0.0]))  # at the zone's edge
        assert mon.update(fresh.render("depth", depth=True)).stop
    finally:
        fresh.hide("person")
        fresh.reset()


def test_mounted_tool_and_held_part_are_part_of_the_self_filter():
    """arm_filter covers the mounted tool's geometry (from shared.cell) and a held part at its TCP."""
    from services.planning.kinematics import Kinematics
    from services.vision.safety import arm_filter
    from shared.cell import load_cell

    cell = load_cell()
    kin = Kinematics(world_T_base=cell.robot_base)
    q = cell.home_q
    F = kin.fk_world(q)
    tool = max(cell.tools.values(), key=lambda t: float(t.flange_T_tcp[2, 3]))
    tcp = F @ tool.flange_T_tcp
    part = tcp[:3, 3] + tcp[:3, 2] * 0.06  # a part hanging 6 cm below the TCP
    tip = tcp[:3, 3] - tcp[:3, 2] * 0.005  # just inside the tool's end
    bare = arm_filter(kin, q, radius_m=0.05, tool_length_m=0.0)
    with_tool = arm_filter(kin, q, radius_m=0.05, tool_length_m=0.0, tool=tool, margin_m=0.02, held_radius_m=0.1)
    pts = np.array([tip, part])
    assert not bare(pts).any()
    assert with_tool(pts).all()
    with pytest.raises(ValidationFailed):
        from services.vision.safety import _primitive_spheres
        from shared.cell import Primitive
        _primitive_spheres(Primitive("x", "cone", np.ones(2), np.eye(4)), 0.05)


def test_a_depth_frame_is_masked_with_the_arm_where_it_was_at_capture(tmp_path):
    """Decided on after the arm moved on, a frame shows the arm where it was: the self-filter must cover
    that pose (with the latest joints only, the arm's own image stopped the demo as a person)."""
    import logging

    from services.vision.main import VisionService
    from shared.cell import load_cell
    from shared.messages import ArmState

    cell = load_cell()
    svc = VisionService(None, tmp_path, {}, None, logging.getLogger("t")).safety
    q_then = cell.home_q.copy()
    q_now = q_then + [1.2, 0.0, 0.0, 0.0, 0.0, 0.0]  # the shoulder swung the arm far round since
    t0 = 1_000_000_000
    for k in range(50):  # 0.1 s at the old pose, then at the new one
        q = q_then if k < 25 else q_now
        svc.on_arm(ArmState(stamp_ns=t0 + k * 4_000_000, joint_names=[], q=q.tolist(), dq=[0.0] * 6,
                            tau=[0.0] * 6, tcp_pose=[0.0] * 7))
    svc.preload()
    flange_then = svc._kin.fk_world(q_then)[:3, 3]
    flange_now = svc._kin.fk_world(q_now)[:3, 3]
    assert np.linalg.norm(flange_then - flange_now) > 0.5
    pts = np.array([flange_then, flange_now])
    assert svc._exclude()(pts).tolist() == [False, True], "the latest joints alone miss the old pose"
    assert svc._exclude(t0 + 10 * 4_000_000)(pts).all(), "a frame captured at the old pose masks it"
    assert svc._exclude(t0 + 40 * 4_000_000)(pts).tolist() == [False, True]


def test_a_silent_depth_stream_stops_but_a_late_tick_waits_one_tick_for_the_frames(tmp_path):
    """No depth frame for stale_stop_s stops the cell. A tick that itself came late (this process was not
    run: the frames it missed are still queued) defers once; the following tick stops if still silent."""
    import logging
    from types import SimpleNamespace

    from services.vision.main import VisionService
    from shared.messages import SafetyState

    svc = VisionService(None, tmp_path, {"safety_hz": 10.0, "stale_stop_s": 1.0}, None, logging.getLogger("t")).safety
    published = []
    svc.publish_safety = published.append
    svc.monitor = SimpleNamespace(stopped=False)
    svc.last_state = SafetyState(stop=False, zone_clear=True, reason="")
    svc.last_depth_t = 100.0
    for t in np.arange(100.1, 101.0, 0.1):  # on-time ticks while frames are recent
        svc.safety_tick(now=float(t))
    assert published and not any(s.stop for s in published)
    published.clear()

    svc.safety_tick(now=102.0)  # 1 s without a tick: the process stalled, not (only) the stream
    assert not published, "a late tick must not judge the stream"
    svc.on_depth(SimpleNamespace(encoding="depth32f", data=np.zeros((2, 2), np.float32)))  # the queued frame
    svc.safety_tick(now=svc.last_depth_t + 0.1)
    assert published and not published[-1].stop

    published.clear()
    svc.safety_tick(now=svc.last_depth_t + 1.5)  # late again and silent: deferred once...
    svc.safety_tick(now=svc.last_depth_t + 3.5)  # ...then, late or not, it stops
    assert [s.stop for s in published] == [True] and "no depth frame" in published[0].reason
    published.clear()
    svc.safety_tick(now=svc.last_depth_t + 3.6)  # on time and silent: stops at once
    assert published[-1].stop
