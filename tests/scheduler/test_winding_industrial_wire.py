"""winding_industrial: a motor's coil is wound with the cell's wire; the frame is held by one cup."""

from __future__ import annotations

import numpy as np
import pytest

from services.scheduler.grasp import Footprint, Gripper, choose_grasp, tcp_at
from services.scheduler.jobs.winding_industrial import WindingIndustrialJob, WindingIndustrialParams
from shared.cell import load_cell
from shared.errors import Unreachable


def test_a_motor_coil_is_wound_with_the_spools_wire_and_its_range() -> None:
    wire = load_cell().wire
    c = WindingIndustrialParams(motor="M3").coil_params()
    assert c.wire_diameter_mm == wire.diameter_mm
    assert 0 < c.tension_min_n < c.tension_max_n < wire.breaking_load_n
    from shared.motors import coil_spec

    assert c.turns == coil_spec("M3", wire_diameter=wire.diameter_mm / 1e3, layout=c.layout).turns


def test_explicit_coil_params_are_kept() -> None:
    coil = {"height_mm": 16, "width_mm": 4, "depth_mm": 30, "turns": 16, "wire_diameter_mm": 1.0,
            "tension_min_n": 1.5, "tension_max_n": 12}
    c = WindingIndustrialParams(frame="M3", coil=coil).coil_params()
    assert (c.turns, c.wire_diameter_mm, c.tension_max_n) == (16, 1.0, 12)


def _job(motor: str) -> WindingIndustrialJob:
    job = WindingIndustrialJob.__new__(WindingIndustrialJob)
    job.params = WindingIndustrialParams(motor=motor)
    return job


def _gap_to(cups: list[np.ndarray], nbs: list[Footprint], r: float) -> float:
    """Brute force: sample each neighbour's footprint densely and measure to the cup circles."""
    gaps = []
    for nb in nbs:
        c = nb.corners()
        s = np.linspace(0.0, 1.0, 25)
        pts = np.array([c[0] + a * (c[1] - c[0]) + b * (c[3] - c[0]) for a in s for b in s])
        gaps += [float(np.min(np.linalg.norm(pts - p[:2], axis=1))) - r for p in cups]
    return min(gaps)


@pytest.mark.parametrize("motor", ["M1", "M2", "M3", "M4", "M5"])
def test_the_grasp_holds_the_frame_by_one_cup_and_clears_the_neighbours(motor: str) -> None:
    job = _job(motor)
    g = Gripper.from_tool(load_cell().tools["vacuum_gripper"])
    for what, (top_from, nb_from, top_to, nb_to) in {
            "hub to stage": (job._hub_top(), job._hub_neighbours(), job._stage_top(), []),
            "stage to stator": (job._stage_top(), [], job._stator_slot_tops()[3],
                                [Footprint.of(T, job._frame_half()[:2], float(T[2, 3]))
                                 for j, T in enumerate(job._stator_slot_tops()) if j != 3])}.items():
        grasp = choose_grasp(g, [(top_from, nb_from), (top_to, nb_to)])
        for top, nbs in ((top_from, nb_from), (top_to, nb_to)):
            tcp = tcp_at(top, grasp, g)
            assert np.allclose(tcp[:3, 2], [0, 0, -1]), "the gripper looks straight down"
            cups = [(tcp @ [x, y, 0.0, 1.0])[:3] for x, y in g.cups]
            held = cups[grasp.cup]
            assert np.linalg.norm(held - top[:3, 3]) < 1e-9, f"{what}: one cup on the top face's centre"
            free = [c for k, c in enumerate(cups) if k != grasp.cup]
            reach = [nb for nb in nbs if nb.top_z > top[2, 3] - 0.005]
            if reach:
                gap = _gap_to(free, reach, g.cup_radius)
                assert gap >= 0.005 - 5e-4, f"{what}: a free cup is {gap * 1e3:.1f} mm from a neighbour"
                assert abs(gap - grasp.clearance_m) < 1.5e-3 or gap > grasp.clearance_m


def test_no_grasp_when_the_neighbours_are_too_close() -> None:
    g = Gripper.from_tool(load_cell().tools["vacuum_gripper"])
    top = np.eye(4)
    ring = [Footprint((0.03 * np.cos(a), 0.03 * np.sin(a)), 0.0, (0.02, 0.02), 0.0)
            for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)]
    with pytest.raises(Unreachable, match="clears .* mm; expected the parts spaced wider"):
        choose_grasp(g, [(top, ring)])
