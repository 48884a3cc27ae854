"""shared.motors.coil_spec wound with the cell's wire: turns and tension range follow the wire."""

from __future__ import annotations

import pytest

from shared.cell import load_cell
from shared.errors import ValidationFailed
from shared.motors import coil_spec


def test_the_cell_wire_gets_its_own_range_below_its_breaking_load() -> None:
    wire = load_cell().wire
    preferred = coil_spec("M3")
    spec = coil_spec("M3", wire_diameter=wire.diameter_mm / 1000.0)
    assert spec.wire_diameter == pytest.approx(wire.diameter_mm / 1000.0)
    assert (spec.width, spec.height) == (preferred.width, preferred.height), "same coil section"
    assert spec.tension_max_n < wire.breaking_load_n, "the range stays below what the spool's wire holds"
    assert preferred.tension_max_n >= wire.breaking_load_n, "the 1 mm range would break the 0.5 mm wire"
    # yield scales with the section: half the diameter, a quarter of the load; 4x the turns, same fill
    assert spec.tension_max_n == pytest.approx(preferred.tension_max_n * 0.25)
    assert 0.43 < spec.cff <= 0.45 and 0.43 < preferred.cff <= 0.45
    assert spec.turns > 3.5 * preferred.turns


@pytest.mark.parametrize("d", [0.0, -0.001, 0.004, float("nan")])
def test_a_wire_that_does_not_fit_the_section_is_refused(d: float) -> None:
    with pytest.raises(ValidationFailed, match="wire diameter"):
        coil_spec("M3", wire_diameter=d)
