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
