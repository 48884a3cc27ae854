"""The simulated operator: kinesthetic demonstrations from the arm's own joints, winding demonstrations."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.sim.operator import Operator
from shared.errors import ValidationFailed


@pytest.fixture
def op(rig):
    return Operator(rig.world, rig.arm)


def test_kinesthetic_demo_is_recorded_from_the_arm(rig, op) -> None:
    out = op.demonstrate(subject="alice", duration_s=6.0, seed=1, step=True)
    assert out["q"].shape == (out["samples"], 6) and out["samples"] >= 0.95 * 6.0 * 125
    assert np.all(np.diff(out["t"]) > 0)
    # the arm really went through the pick and the place (within the hand's compliance)
    fk = np.array([rig.kin.fk(q)[:3, 3] for q in out["q"]])
    for key in ("pick_pose", "place_pose"):
        d = np.linalg.norm(fk - out[key][:3, 3], axis=1).min()
        assert d < 0.01, (key, d)
    # back to servo mode afterwards
    assert rig.arm.read_state().robot_mode != "freedrive"


def test_subjects_differ_more_than_trials(rig, op) -> None:
    a1 = op.pick_insert_path(6.0, "alice", 1)[0]
    a2 = op.pick_insert_path(6.0, "alice", 2)[0]
    b1 = op.pick_insert_path(6.0, "bob", 1)[0]
    ts = np.linspace(0, 6.0, 200)

    def path(p) -> np.ndarray:
        return np.array([p.at(t)[0] for t in ts])

    trial = np.abs(path(a1) - path(a2)).max()
    subject = np.abs(path(a1) - path(b1)).max()
    assert 0 < trial < subject


def test_winding_demo_circles_each_pole_twice(rig, op) -> None:
    poles = [1, 7, 13, 19]
    out = op.demonstrate_winding(poles, duration_s=12.0, seed=0, step=True)
    g = rig.world.cell.peg_grid
    xyz = out["xyz"]
    assert out["samples"] >= 0.95 * 12.0 * 100 and xyz.shape == (out["samples"], 3)
    low = xyz[:, 2] < g.plane_z  # below the peg tops: winding
    for k in poles:
        c = g.pole_xy(k)
        near = low & (np.linalg.norm(xyz[:, :2] - c, axis=1) < 0.6 * g.pitch)
        ang = np.unwrap(np.arctan2(xyz[near, 1] - c[1], xyz[near, 0] - c[0]))
        turns = abs(ang[-1] - ang[0]) / (2 * np.pi)
        assert 1.8 < turns < 2.2, (k, turns)
    others = set(range(1, g.n_poles + 1)) - set(poles)
    for k in others:  # never below the peg tops next to a pole that was not chosen
        assert not np.any(low & (np.linalg.norm(xyz[:, :2] - g.pole_xy(k), axis=1) < 0.5 * g.pitch)), k
    assert out["entry_points"].shape == (4, 2) and out["exit_points"].shape == (4, 2)


def test_winding_demo_seen_by_the_cameras(rig, op) -> None:
    w = rig.world
    before = w.render("left").astype(int)
    hook_frames = []
    plan = op.winding_path([13], 4.0)
    w.data.mocap_pos[op._demo_mocap] = plan["points"][len(plan["points"]) // 2]
    w.step(1)
    hook_frames.append(w.render("left").astype(int))
    changed = (np.abs(hook_frames[0] - before).sum(axis=2) > 60).sum()
    assert changed > 100


def test_bad_poles_refused(op) -> None:
    with pytest.raises(ValidationFailed, match="1..25"):
        op.demonstrate_winding([0, 3], step=True)
    with pytest.raises(ValidationFailed, match="once"):
        op.demonstrate_winding([3, 3], step=True)
    with pytest.raises(ValidationFailed, match="pick_insert"):
        op.demonstrate(task="juggle", step=True)


@pytest.mark.slow
def test_the_stator_swap_takes_the_modelled_motions(rig, op) -> None:
    """The operator walks the route in the world and spends each handling motion's modelled time; the sim time
    of the swap is the model's total, and the stator changes on the stand."""
    from drivers.sim.runner import WorldRunner
    from shared.operator_model import handling_model, swap_plan

    w = rig.world
    plan = swap_plan(w.cell, w.person.position, handling_model(w.cell))
    runner = WorldRunner(w, rtf=2.0).start()  # 2x real time: the operator polls the clock every 10-20 ms
    try:
        prev, took = op.swap_stator("M1", plan.breakdown["handling_s"])
    finally:
        runner.stop()
    assert prev == "M3" and w.stator_motor == "M1"
    assert took == pytest.approx(plan.total_s, abs=0.1 * len(plan.motions))
    assert [name for name, _ in op.last_swap] == [m.name for m in plan.motions]
    for (name, got), m in zip(op.last_swap, plan.motions):
        assert got == pytest.approx(m.duration_s, abs=0.15), name
    assert np.linalg.norm(w.person.position - w.cell.person.start_xy) < 1e-6, "back where they started"
    with pytest.raises(ValidationFailed, match="expected a motor"):
        op.swap_stator("M9", 1.0)
