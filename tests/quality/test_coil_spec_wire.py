"""shared.motors.coil_spec wound with the cell's wire: turns and tension range follow the wire."""

from __future__ import annotations

import pytest

from shared.cell import load_cell
from shared.errors import ValidationFailed
from shared.motors import coil_spec


def test_the_cell_wire_gets_its_own_range_below_its_breaking_load() -> None:
    wire = load_cell().wire
    spec = coil_spec("M3", wire_diameter=wire.diameter_mm / 1000.0)
    assert spec.wire_diameter == pytest.approx(wire.diameter_mm / 1000.0)
    assert spec.tension_max_n < wire.breaking_load_n, "the range stays below what the spool's wire holds"


def test_a_thinner_wire_gets_the_same_section_a_quarter_of_the_load_and_4x_the_turns() -> None:
    preferred = coil_spec("M3")  # the slot's IEC wire: 1.0 mm
    thin = coil_spec("M3", wire_diameter=0.0005)
    assert preferred.wire_diameter == pytest.approx(0.001)
    assert (thin.width, thin.height) == (preferred.width, preferred.height), "same coil section"
    assert preferred.tension_max_n >= 30.0, "the 1 mm range would break a 0.5 mm wire (30 N)"
    # yield scales with the section: half the diameter, a quarter of the load; 4x the turns, same fill
    assert thin.tension_max_n == pytest.approx(preferred.tension_max_n * 0.25)
    assert 0.43 < thin.cff <= 0.45 and 0.43 < preferred.cff <= 0.45
    assert thin.turns > 3.5 * preferred.turns


@pytest.mark.parametrize("d", [0.0, -0.001, 0.004, float("nan")])
def test_a_wire_that_does_not_fit_the_section_is_refused(d: float) -> None:
    with pytest.raises(ValidationFailed, match="wire diameter"):
        coil_spec("M3", wire_diameter=d)
