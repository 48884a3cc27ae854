"""The stator's cell time outside its coils' inspected cycles: placing counts, the changeover pro rata."""

from __future__ import annotations

import pytest

from services.scheduler.demo import stator_overhead_s


def test_placing_counts_and_a_partial_batch_carries_its_share_of_the_changeover() -> None:
    coils = [{"place_s": 23.5}, {"place_s": 23.0}, {"state": "failed"}]
    o = stator_overhead_s(coils, changeover_s=27.0, coils_per_stator=18)
    assert o["place_s_total"] == pytest.approx(46.5) and o["coils_placed"] == 2
    assert o["overhead_s"] == pytest.approx(46.5 + 27.0 * 3 / 18)
    whole = stator_overhead_s([{"place_s": 20.0}] * 18, changeover_s=27.0, coils_per_stator=18)
    assert whole["overhead_s"] == pytest.approx(18 * 20.0 + 27.0), "a whole stator carries one changeover"
