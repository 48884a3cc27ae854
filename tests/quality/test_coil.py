"""Coil and assembly inspection on synthetic traces; report figures; the service over a real router."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from services.quality.assembly import AssemblySpec, ScrewResult, inspect_assembly
from services.quality.coil import (
    CoilSpec,
    copper_fill_factor,
    count_turns,
    inspect_coil,
    round_uniformity,
    synthetic_coil,
    tension_stats,
)
from services.quality.report import batch_report
from services.quality.store import VerdictStore
from shared.errors import ValidationFailed


def spec(**kw) -> CoilSpec:
    base = dict(turns=40, wire_diameter_mm=1.0, slot_base_mm=8.0, slot_height_mm=10.0,
                tension_min_n=2.0, tension_max_n=6.0)
    return CoilSpec(**{**base, **kw})


def test_cff_matches_formula() -> None:
    # n S / (b h): 40 turns of 1 mm wire in an 8 x 10 mm slot
    assert copper_fill_factor(40, 1.0, 8.0, 10.0) == pytest.approx(40 * math.pi / 4 / 80)
    assert spec().nominal_cff == pytest.approx(0.3927, abs=1e-4)
    with pytest.raises(ValidationFailed):
        copper_fill_factor(10, 0.0, 8, 10)


def test_count_turns_on_circle_and_rectangle() -> None:
    a = np.linspace(0, 2 * math.pi * 7.25, 2000)
    circle = np.column_stack([0.02 * np.cos(a) + 0.3, 0.02 * np.sin(a) - 0.1, np.zeros_like(a)])
    exact, z = count_turns(circle)
    assert exact == pytest.approx(7.25, abs=0.01) and len(z) == 7
    path, _, _ = synthetic_coil(spec(turns=33))
    assert count_turns(path)[0] == pytest.approx(33, abs=0.01)
    exact_rev, _ = count_turns(path[::-1])
    assert exact_rev == pytest.approx(33, abs=0.01), "winding direction does not matter"


def test_good_coil_passes_with_metrics() -> None:
    s = spec()
    v = inspect_coil(s, *synthetic_coil(s))
    assert v.passed, v.reasons
    assert v.metrics["turns"] == 40
    assert v.metrics["tension_in_range"] > 0.99 and v.metrics["tension_peaks"] == 0
    assert v.metrics["round_uniformity"] > 0.9
    assert v.metrics["cff"] == pytest.approx(s.nominal_cff)


def test_missing_turns_fail_with_reason() -> None:
    s = spec()
    path, t, f = synthetic_coil(spec(turns=37))
    v = inspect_coil(s, path, t, f)
    assert not v.passed
    assert any("turns: counted 37" in r and "expected 40" in r for r in v.reasons)


def test_tension_peaks_and_share() -> None:
    t = np.linspace(0, 10, 1001)
    f = np.full_like(t, 4.0)
    f[100:110] = 7.5  # one peak
    f[500:505] = 6.5  # second peak
    f[800:900] = 1.0  # slack period, 10 % of the time
    st = tension_stats(t, f, 2.0, 6.0)
    assert st["tension_peaks"] == 2 and st["tension_slack"] == 1
    assert st["tension_in_range"] == pytest.approx(1 - 0.115, abs=0.01)
    assert st["tension_max_n"] == 7.5
    s = spec()
    path, tt, _ = synthetic_coil(s)
    tension = np.full_like(tt, 4.0)
    tension[len(tension) // 2] = 9.0
    v = inspect_coil(s, path, tt, tension)
    assert not v.passed and any("tension peaks above 6 N: 1" in r for r in v.reasons)


def test_piled_turns_are_not_uniform() -> None:
    s = spec()
    path, t, f = synthetic_coil(s, layered=False)
    v = inspect_coil(s, path, t, f)
    assert v.metrics["round_uniformity"] < 0.2
    assert any("round distribution uniformity" in r for r in v.reasons)
    u, outside = round_uniformity(np.array([0.0005, 0.0015, 0.0025, 0.0035]), 1.0, 4.0)
    assert u == pytest.approx(1.0) and outside == 0
    _, outside = round_uniformity(np.array([0.0005, 0.02]), 1.0, 4.0)
    assert outside == 1


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="tension range inverted"):
        spec(tension_min_n=6.0, tension_max_n=2.0)
    with pytest.raises(ValueError):
        spec(turns=-3)
    s = spec()
    path, t, f = synthetic_coil(s)
    with pytest.raises(ValidationFailed, match=r"\(N, 3\)"):
        inspect_coil(s, path[:, :2], t, f)
    bad = path.copy()
    bad[5, 0] = np.nan
    with pytest.raises(ValidationFailed, match="NaN"):
        inspect_coil(s, bad, t, f)
    with pytest.raises(ValidationFailed, match="equal length"):
        inspect_coil(s, path, t[:-1], f)
    with pytest.raises(ValidationFailed, match="must not decrease"):
        inspect_coil(s, path, t[::-1], f)


def test_assembly_verdicts() -> None:
    sp = AssemblySpec(n_pins=4, torque_nm=2.0, torque_tolerance_nm=0.3, min_turns=3)
    good = [ScrewResult(torque_nm=2.05, turns=4.2)] * 3
    v = inspect_assembly(sp, [0.2, 0.3, 0.1, 0.4], good)
    assert v.passed and v.metrics["pins_seated"] == 4 and v.metrics["screws_ok"] == 3
    v = inspect_assembly(sp, [0.2, 2.5, 0.1, 0.4], good[:2] + [ScrewResult(torque_nm=0.4, turns=1.0,
                                                                           stopped_on_torque=False)])
    assert not v.passed
    assert any(r.startswith("pin 2 not seated: 2.50 mm") for r in v.reasons)
    assert any(r.startswith("screw 3: torque 0.40") and "did not stop on torque" in r for r in v.reasons)
    assert not inspect_assembly(sp, [0.1] * 3, good).passed
    with pytest.raises(ValidationFailed):
        inspect_assembly(sp, [-1.0, 0, 0, 0], good)
    with pytest.raises(ValueError, match="tolerance"):
        AssemblySpec(torque_nm=1.0, torque_tolerance_nm=2.0)


def test_batch_report_figures(tmp_path) -> None:
    store = VerdictStore(tmp_path / "q.db")
    s = spec()
    rng = np.random.default_rng(1)
    for i in range(20):
        turns = 40 if i % 5 else 38  # 4 of 20 coils miss turns
        v = inspect_coil(s, *synthetic_coil(spec(turns=turns), rng=rng))
        store.add(f"c{i}", "coil", v.passed, v.reasons, v.metrics, batch="b1", extra={"cycle_s": 90.0})
    store.add("other", "coil", True, [], {"turns": 40, "cff": 0.4}, batch="b2", extra={"cycle_s": 1.0})
    rep = batch_report(store.list(batch="b1"), coils_per_stator=20, overhead_s=200.0, batch="b1")
    assert rep.coils == 20 and rep.coils_correct == 16 and rep.coils_correct_rate == pytest.approx(0.8)
    assert rep.repeatability == pytest.approx(0.8)
    assert rep.cff_mean == pytest.approx((16 * s.nominal_cff + 4 * copper_fill_factor(38, 1, 8, 10)) / 20)
    assert rep.stators_per_8h == pytest.approx(28800 / (20 * 90 + 200))
    assert rep.failure_reasons == {"turns": 4}
    rows = rep.table3()
    assert rows[0][0].startswith("Number of stators") and rows[0][1] == "7" and rows[0][2] == "15"
    with pytest.raises(ValidationFailed):
        batch_report([], coils_per_stator=0)
    store.close()


def test_quality_service_over_router(quality_bus) -> None:
    from services.quality import api
    from shared.messages import QualityVerdict, keys
    from shared.testing_bus import rpc_caller, wait_until

    call = rpc_caller("quality", api.RPC_METHODS, timeout=5.0)
    got: list[QualityVerdict] = []
    bus = quality_bus
    bus.subscribe(keys.quality(bus.cell), QualityVerdict, got.append)
    time.sleep(0.2)
    s = spec()
    path, t, f = synthetic_coil(s)
    rep = call(bus, "inspect_coil", api.InspectCoilRequest(item_id="coil-1", batch="b", spec=s, path=path, t=t,
                                                           tension=f, extra={"cycle_s": 60.0}))
    assert rep.passed and rep.metrics["turns"] == 40
    with pytest.raises(ValidationFailed):
        call(bus, "inspect_coil", api.InspectCoilRequest(item_id="coil-2", spec=s, path=path[:, :2], t=t, tension=f))
    r = call(bus, "report", api.ReportRequest(batch="b", coils_per_stator=20))
    assert r.report["coils"] == 1 and r.report["stators_per_8h"] == pytest.approx(28800 / 1200)
    assert wait_until(lambda: bool(got), 3.0) and got[0].item_id == "coil-1" and got[0].passed


@pytest.mark.parametrize("motor", ["M1", "M3", "M5"])
def test_planned_coil_of_every_motor_passes_inspection(motor: str) -> None:
    """The planning service's coil path for a Table 1 motor, with an in-range tension trace, passes."""
    from services.planning.winding import CoilGeometry, coil_plan
    from shared.motors import coil_spec

    c = coil_spec(motor)
    plan = coil_plan(CoilGeometry(c.height, c.width, c.depth, c.turns, c.wire_diameter, c.tooth_width))
    q = CoilSpec(turns=c.turns, wire_diameter_mm=c.wire_diameter * 1e3, slot_base_mm=c.width * 1e3,
                 slot_height_mm=c.height * 1e3, tension_min_n=c.tension_min_n, tension_max_n=c.tension_max_n)
    t = np.linspace(0, 60, 600)
    f = np.full_like(t, 0.5 * (c.tension_min_n + c.tension_max_n))
    v = inspect_coil(q, plan.path, t, f)
    assert v.passed, v.reasons
    assert v.metrics["turns"] == c.turns
    assert v.metrics["cff"] == pytest.approx(plan.cff, rel=1e-6), "quality and planning agree on CFF = nS/(bh)"
    assert v.metrics["round_uniformity"] > 0.9
