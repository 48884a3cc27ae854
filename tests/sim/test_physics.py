"""Physics of the simulated cell: servo tracking, tool changer, suction, FT payload, wire tension."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.sim.motion import go_linear, go_to


def _mount(rig, tool: str) -> None:
    rig.mount(tool)


def test_arm_tracks_servo_stream_within_1mm(rig) -> None:
    w, arm, kin = rig.world, rig.arm, rig.kin
    q0 = w.cell.home_q.copy()
    A = np.array([0.3, -0.15, 0.2, 0.3, 0.3, 0.5])
    W = 2 * np.pi * 0.3
    period = 1.0 / arm.features.rate_hz
    steps = int(round(period / w.dt))
    errs = []
    for i in range(1, int(3.0 / period)):
        t = i * period
        arm.servo(q0 + A * (1 - np.cos(W * t)))  # positions only, as a servoj stream
        for _ in range(steps):
            w.step()
            # compare with the commanded stream at the same instant
            errs.append(np.linalg.norm(kin.fk(q0 + A * (1 - np.cos(W * w.time)))[:3, 3] - w.flange_pose()[:3, 3]))
    assert max(errs[50:]) < 1e-3, f"max TCP error {1000 * max(errs[50:]):.3f} mm"


def test_tool_follows_flange_and_is_released_in_rack(rig) -> None:
    w = rig.world
    _mount(rig, "screwdriver")
    for dz in (0.1, 0.2):
        T = w.flange_pose()
        T[:3, 3] += [0.1, -0.1, dz]
        go_linear(w, rig.arm, T, 1.5, kin=rig.kin)
        F, Tt = w.flange_pose(), w.object_pose("tool_screwdriver")
        assert np.linalg.norm(F[:3, 3] - Tt[:3, 3]) < 1e-3
        assert np.allclose(F[:3, :3], Tt[:3, :3], atol=2e-3)
    R = w.cell.tools["screwdriver"].rack_pose
    above = R.copy()
    above[2, 3] += 0.15
    go_to(w, rig.arm, above, 2.0, kin=rig.kin)
    go_linear(w, rig.arm, R, 1.5, kin=rig.kin)
    st = rig.tc.unlock()
    assert not st.tool_present and rig.world.tools.tool_in_rack("screwdriver")
    go_linear(w, rig.arm, above, 1.5, kin=rig.kin)
    w.advance(0.5)
    assert np.linalg.norm(w.object_pose("tool_screwdriver")[:3, 3] - R[:3, 3]) < 1e-3


def test_unlock_away_from_rack_drops_the_tool(rig) -> None:
    _mount(rig, "winding_nozzle")
    z0 = rig.world.object_pose("tool_winding_nozzle")[2, 3]
    rig.tc.unlock()
    rig.world.advance(1.0)
    assert rig.world.object_pose("tool_winding_nozzle")[2, 3] < z0 - 0.05


def _pick_module(rig):
    w = rig.world
    tcp = w.cell.tools["vacuum_gripper"].flange_T_tcp
    M = w.object_pose("module") @ np.diag([1.0, -1.0, -1.0, 1.0])  # TCP z down onto the module top
    touch = M @ np.linalg.inv(tcp)
    touch[2, 3] -= 0.002
    return _suck_from_above(rig, touch, 0.10, 2.0)


def _suck_from_above(rig, touch, rise: float, to_above_s: float):
    """To ``rise`` above the flange pose ``touch``, straight down onto it, vacuum on; returns the pose above."""
    w = rig.world
    above = touch.copy()
    above[2, 3] += rise
    go_to(w, rig.arm, above, to_above_s, kin=rig.kin)
    go_linear(w, rig.arm, touch, 1.5, kin=rig.kin)
    rig.tc.vacuum(True)
    w.advance(0.5)
    return above


def test_suction_lifts_module_and_drops_it(rig) -> None:
    w = rig.world
    _mount(rig, "vacuum_gripper")
    z_rest = w.object_pose("module")[2, 3]
    above = _pick_module(rig)
    assert rig.tc.state().part_held
    go_linear(w, rig.arm, above, 2.0, kin=rig.kin)
    assert w.object_pose("module")[2, 3] > z_rest + 0.09
    st = rig.tc.vacuum(False)
    assert not st.part_held
    w.advance(1.0)
    assert abs(w.object_pose("module")[2, 3] - z_rest) < 0.005  # fell back onto its tray


def test_ft_reads_held_payload_within_5_percent(rig) -> None:
    w = rig.world
    _mount(rig, "vacuum_gripper")
    rig.world.advance(0.3)
    rig.ft.zero()
    above = _pick_module(rig)
    go_linear(w, rig.arm, above, 2.0, kin=rig.kin)
    w.advance(0.5)
    f = rig.ft.read().force
    weight = w.cell.door.module_mass * 9.81
    assert abs(np.linalg.norm(f) - weight) / weight < 0.05, f
    # the force points along gravity, expressed in the sensor (flange) frame
    g_sensor = w.flange_pose()[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    assert np.dot(f / np.linalg.norm(f), g_sensor) > 0.99


def test_ft_sees_the_tool_weight(rig) -> None:
    rig.world.advance(0.2)
    rig.ft.zero()
    _mount(rig, "screwdriver")
    rig.world.advance(0.5)
    m = rig.world.cell.tools["screwdriver"].mass
    assert abs(np.linalg.norm(rig.ft.read().force) - m * 9.81) / (m * 9.81) < 0.05


@pytest.fixture
def thin_wire(rig):  # noqa: ANN201
    """The wire made 0.5 mm (breaking at 30 N) for the test, then the cell's again: the 1.0 mm wire of the
    shipped cell holds 120 N, beyond what these pulls reach."""
    w = rig.world.wire
    s = w.spec
    upd = {"diameter_mm": 0.5, "breaking_load_n": 30.0}
    w.spec = dataclasses.replace(s, **upd) if dataclasses.is_dataclass(s) else s.model_copy(update=upd)
    yield w.spec
    w.spec = s


def test_tension_rises_when_nozzle_pulls_and_wire_breaks(rig, thin_wire) -> None:
    w = rig.world
    w.wire.dancer = None  # the braked spool's physics (the cell's station has the servo dancer)
    _mount(rig, "winding_nozzle")
    w.wire_clamp()
    assert rig.tension.read().state == "slack"
    T = w.flange_pose()
    T[:3, 3] += [0.0, 0.0, 0.10]  # pull slowly: 10 cm in 2 s
    go_linear(w, rig.arm, T, 2.0, n=20, kin=rig.kin, settle=0.0)
    slow_max = w.wire.max_tension
    brake = w.cell.wire.brake_tension_n
    assert brake < slow_max < thin_wire.breaking_load_n
    w.advance(10.0 * w.cell.wire.viscous_n_s_per_m / w.cell.wire.compliance_n_per_m)  # 10 time constants c/k
    assert rig.tension.read().tension_n <= brake + 0.01  # brake holds the settled wire at <= brake tension
    T[:3, 3] += [0.0, 0.0, -0.05]  # move back: the wire goes slack
    go_linear(w, rig.arm, T, 1.0, kin=rig.kin)
    assert rig.tension.read().state == "slack"
    w.wire.brake_locked = True  # a jammed spool: pulling takes up the dancer's travel, then the wire breaks
    T[:3, 3] += [0.0, 0.0, w.cell.wire.dancer_travel_m + 0.08]
    go_linear(w, rig.arm, T, 2.0, kin=rig.kin)
    r = rig.tension.read()
    assert r.state == "broken" and w.wire.max_tension > thin_wire.breaking_load_n


def test_fast_pull_breaks_the_wire(rig, thin_wire) -> None:
    w = rig.world
    w.wire.dancer = None  # the braked spool's physics (the cell's station has the servo dancer)
    _mount(rig, "winding_nozzle")
    w.wire_clamp()
    T = w.flange_pose()
    T[:3, 3] += [0.0, -0.35, 0.0]
    go_linear(w, rig.arm, T, 0.5, n=10, kin=rig.kin)
    assert rig.tension.read().state == "broken"


def test_seed_makes_episodes_deterministic() -> None:
    from drivers.sim.world import World

    a, b, c = World(seed=7), World(seed=7), World(seed=8)
    pa, pb, pc = a.randomize_episode(), b.randomize_episode(), c.randomize_episode()
    assert np.allclose(pa["door"], pb["door"]) and np.allclose(pa["module"], pb["module"])
    assert not np.allclose(pa["module"], pc["module"])
    a.advance(0.5)
    b.advance(0.5)
    assert np.array_equal(a.data.qpos, b.data.qpos)
    nominal = a.cell.door.module_nominal_pose
    d = pa["module"][:3, 3] - nominal[:3, 3]
    assert 0 < np.linalg.norm(d[:2]) <= a.cell.door.module_randomize["xy_m"] * np.sqrt(2) + 1e-9
    # the module rests where it was put (on its tray), the door stays on its fixture
    assert np.linalg.norm(a.object_pose("module")[:3, 3] - pa["module"][:3, 3]) < 0.003
    for w in (a, b, c):
        w.close()


def test_swap_stator_changes_geometry_and_slots() -> None:
    from drivers.sim.world import World

    w = World()
    assert len(w.stator_slots()) == w.cell.winding.motors["M3"].poles
    assert w.swap_stator("M1") == "M3"
    slots = w.stator_slots()
    assert len(slots) == 14  # M1 has 14 poles (Table 1)
    r = np.linalg.norm(slots[0][:3, 3] - w.object_pose("stator")[:3, 3])
    assert 0.040 < r < 0.064  # between the M1 bore (40 mm) and outer radius (64 mm)
    w.advance(0.05)
    import pytest

    from shared.errors import ValidationFailed

    with pytest.raises(ValidationFailed, match="M1"):
        w.swap_stator("M9")
    w.close()


def test_vacuum_picks_a_coil_frame_with_one_cup(rig) -> None:  # noqa: ANN001
    w = rig.world
    rig.mount("vacuum_gripper")
    rig.world.advance(0.2)
    rig.ft.zero()
    top = w.object_pose("coil_frame_M5") @ np.array([0.0, 0.0, w.cell.winding.motors["M5"].coil_size[2], 1.0])
    cup = w.cell.tools["vacuum_gripper"].extra["cups"][1]  # the middle cup of a row
    tcp_z = w.cell.tools["vacuum_gripper"].flange_T_tcp[2, 3]
    flange_T_cup = np.eye(4)
    flange_T_cup[:3, 3] = [cup[0], cup[1], tcp_z]
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = top[:3] - [0, 0, 0.002]
    touch = T @ np.linalg.inv(flange_T_cup)
    above = _suck_from_above(rig, touch, 0.08, 2.5)
    assert w.tools.held_part == "coil_frame_M5"
    z0 = w.object_pose("coil_frame_M5")[2, 3]
    go_linear(w, rig.arm, above, 1.5, kin=rig.kin)
    assert w.object_pose("coil_frame_M5")[2, 3] > z0 + 0.07
    mass = w.model.body_subtreemass[w.tools.held_body]
    assert abs(np.linalg.norm(rig.ft.read().force) - mass * 9.81) < 0.05 * mass * 9.81 + 0.02
    rig.tc.vacuum(False)
    w.advance(1.0)
    assert w.tools.held_part is None and w.object_pose("coil_frame_M5")[2, 3] < z0 + 0.01
