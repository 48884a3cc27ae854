"""winding_industrial: a motor's coil is wound with the cell's wire; the frame is held by one cup."""

from __future__ import annotations

import numpy as np

from services.scheduler.jobs.winding_industrial import FLIP, WindingIndustrialJob, WindingIndustrialParams
from shared.cell import load_cell


def test_a_motor_coil_is_wound_with_the_spools_wire_and_its_range() -> None:
    wire = load_cell().wire
    c = WindingIndustrialParams(motor="M3").coil_params()
    assert c.wire_diameter_mm == wire.diameter_mm
    assert 0 < c.tension_min_n < c.tension_max_n < wire.breaking_load_n
    assert c.turns > 150, "a 0.5 mm wire needs about four times the 52 turns of 1 mm for the same fill"


def test_explicit_coil_params_are_kept() -> None:
    coil = {"height_mm": 16, "width_mm": 4, "depth_mm": 30, "turns": 16, "wire_diameter_mm": 1.0,
            "tension_min_n": 1.5, "tension_max_n": 12}
    c = WindingIndustrialParams(frame="M3", coil=coil).coil_params()
    assert (c.turns, c.wire_diameter_mm, c.tension_max_n) == (16, 1.0, 12)


def test_the_grasp_puts_a_cup_on_the_centre_of_the_frames_top() -> None:
    job = WindingIndustrialJob.__new__(WindingIndustrialJob)
    job.params = WindingIndustrialParams(motor="M3")
    top = job._hub_top()
    tcp = top @ FLIP @ job._cup_offset()
    cups = np.asarray(load_cell().tools["vacuum_gripper"].extra["cups"], dtype=float)
    world_cups = [(tcp @ [x, y, 0.0, 1.0])[:3] for x, y in cups]
    d = [float(np.linalg.norm(p - top[:3, 3])) for p in world_cups]
    assert min(d) < 1e-9, "one cup sits on the top face's centre"
    assert sorted(d)[1] > 0.05, "the other cups are off the frame"
