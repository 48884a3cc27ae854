"""The door inspection from measured poses: quality computes each pin's offset from its slot with the
cell's door model (what vision measures on a real cell), and judges."""

from __future__ import annotations

import numpy as np
import pytest

from services.quality import api
from services.quality.assembly import pin_offsets
from services.quality.service import QualityService
from shared.cell import load_cell, make_pose


def _poses(dx_mm: float = 0.0, dz_mm: float = 0.0, yaw_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    d = load_cell().door
    D = make_pose([0.71, 0.38, 0.82], [0.4, -0.3, 3.0])  # a displaced, slightly tilted door
    seat = D @ d.door_T_module_mount
    M = seat @ make_pose([dx_mm / 1e3, 0.0, dz_mm / 1e3], [0.0, 0.0, yaw_deg])
    return D, M


def test_a_seated_module_has_no_pin_offsets_and_a_shifted_one_the_shift() -> None:
    door = load_cell().door
    offs, h = pin_offsets(door, *_poses())
    assert len(offs) == len(door.module_pins) and max(offs) < 1e-9 and abs(h) < 1e-9
    offs, h = pin_offsets(door, *_poses(dx_mm=0.7))
    assert np.allclose(offs, 0.7, atol=1e-9) and abs(h) < 1e-9
    offs, h = pin_offsets(door, *_poses(dz_mm=2.0))  # resting on its pins, 2 mm above its mount
    assert np.allclose(offs, 2.0, atol=1e-9) and abs(h - 2.0) < 1e-9
    offs, _ = pin_offsets(door, *_poses(yaw_deg=1.0))  # turned about its centre: the pins 60 mm out move most
    assert np.allclose(offs, 60.0 * np.radians(1.0), rtol=1e-3)


def test_the_service_judges_measured_poses(tmp_path) -> None:
    svc = QualityService(tmp_path / "q.db")
    screws = [{"torque_nm": 2.0, "turns": 4.0}] * 3
    try:
        D, M = _poses(dx_mm=0.3)
        ok = svc.inspect_assembly(api.InspectAssemblyRequest(item_id="d1", world_T_door=D, world_T_module=M,
                                                             screws=screws, spec={"n_pins": 2}))
        assert ok.passed and abs(ok.metrics["pin_offset_max_mm"] - 0.3) < 1e-9 and "module_height_mm" in ok.metrics
        D, M = _poses(dz_mm=3.0)
        bad = svc.inspect_assembly(api.InspectAssemblyRequest(item_id="d2", world_T_door=D, world_T_module=M,
                                                              screws=screws, spec={"n_pins": 2}))
        assert not bad.passed and any("pin 1 not seated: 3.00 mm" in r for r in bad.reasons)
    finally:
        svc.close()
    with pytest.raises(ValueError, match="either pin_offsets_mm or both"):
        api.InspectAssemblyRequest(item_id="d3", world_T_door=D, screws=screws)
    with pytest.raises(ValueError, match="either pin_offsets_mm or both"):
        api.InspectAssemblyRequest(item_id="d3", pin_offsets_mm=[0.1], world_T_door=D, world_T_module=M, screws=screws)
