"""Winding paths around poles and coils; Table 1 motors and derived coil specs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.poles import Grid
from services.planning.winding import (
    CoilGeometry,
    GeometricEntryExit,
    GmrEntryExit,
    coil_plan,
    pole_winding_path,
)
from shared.cell import load_cell
from shared.errors import NotFound, ValidationFailed
from shared.motors import CoilSpec, coil_spec

MOTORS = load_cell().winding


def _swept_turns(xy, c):
    a = np.unwrap(np.arctan2(xy[:, 1] - c[1], xy[:, 0] - c[0]))
    return abs(a[-1] - a[0]) / (2 * math.pi)


def test_two_turns_around_each_pole_entering_from_the_previous_side():
    g = Grid(5, 5, 0.06)
    p = pole_winding_path(g, [7, 9, 19], start_xy=(-0.1, 0.06), end_xy=(0.4, 0.4))
    assert [s[0] for s in p.segments] == [7, 9, 19]
    prev = np.array([-0.1, 0.06])
    nexts = [g.pole_xy(9), g.pole_xy(19), np.array([0.4, 0.4])]
    for (pole, i0, i1), nxt in zip(p.segments, nexts):
        c = g.pole_xy(pole)
        seg = p.xy[i0:i1 + 1]
        assert 2.0 - 0.02 <= _swept_turns(seg, c) < 3.0  # two full turns, then on to the exit side
        ex = seg[-1] - c
        v = (nxt - c) / np.linalg.norm(nxt - c)
        assert ex @ v / np.linalg.norm(ex) > 0.99  # leaves from the side facing the next pole
        r = np.linalg.norm(seg - c, axis=1)
        assert np.all(r > 0.3 * g.pitch) and np.all(r < 0.5 * g.pitch)
        entry = seg[0] - c
        u = (prev - c) / np.linalg.norm(prev - c)
        assert entry @ u / np.linalg.norm(entry) > 0.99  # comes in from the side of the previous position
        prev = p.xy[i1]


def test_gmr_provider_is_used_and_validated():
    g = Grid(3, 3, 0.06)
    calls = []

    def predict(f):
        calls.append(f)
        return np.array([0.0, -0.02, 0.02, 0.0])  # exit below, entry to the right

    p = pole_winding_path(g, [5], (0.3, 0.06), (0.3, -0.2), provider=GmrEntryExit(predict))
    _, i0, i1 = p.segments[0]
    assert np.allclose(p.xy[i0] - g.pole_xy(5), (0.02, 0.0), atol=2e-3)
    assert np.allclose(p.xy[i1] - g.pole_xy(5), (0.0, -0.02), atol=1e-9)
    assert len(calls) == 1 and calls[0].shape == (4,)
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, [5], (0, 0), (1, 1), provider=GmrEntryExit(lambda f: np.zeros(3)))


def test_bad_pole_sequences():
    g = Grid(3, 3, 0.06)
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, [1, 1], (0, 0), (1, 1))
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, [10], (0, 0), (1, 1))
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, [], (0, 0), (1, 1))
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, [2], (0, 0), (1, 1), radius=0.05)
    assert GeometricEntryExit(0.02)(np.zeros(2), np.zeros(2))[0].shape == (2,)


def test_coil_layers_and_cff():
    geo = CoilGeometry(height=0.010, width=0.004, depth=0.03, turns=25, wire_diameter=0.001, tooth_width=0.01)
    plan = coil_plan(geo)
    assert plan.turns_per_layer == 10 and plan.layers == 3
    assert plan.turn_layer.tolist() == [0] * 10 + [1] * 10 + [2] * 5
    # back and forth along the height, each layer one wire further out
    assert plan.turn_height[9] == pytest.approx(0.0095) and plan.turn_height[10] == pytest.approx(0.0095)
    assert plan.turn_height[19] == pytest.approx(0.0005)
    assert plan.turn_offset[10] == pytest.approx(0.0015)
    assert plan.cff == pytest.approx(25 * math.pi * 0.001 ** 2 / 4 / (0.004 * 0.010))
    assert plan.cff_max == pytest.approx(40 * math.pi * 0.001 ** 2 / 4 / (0.004 * 0.010))
    assert plan.path.shape[1] == 3 and len(plan.path) == 25 * 64
    # the first turn loops around the core at half a wire from it
    xy = plan.path[:64, :2]
    assert np.max(np.abs(xy[:, 0])) == pytest.approx(0.005 + 0.0005, abs=1e-6)
    assert np.max(np.abs(xy[:, 1])) == pytest.approx(0.015 + 0.0005, abs=1e-6)
    with pytest.raises(ValidationFailed, match="at most 40 turns"):
        coil_plan(CoilGeometry(0.010, 0.004, 0.03, 41, 0.001, 0.01))
    with pytest.raises(ValidationFailed):
        CoilGeometry(0.010, 0.004, 0.03, -3, 0.001, 0.01)


def test_table1_and_motor_lookup():
    """Table 1 is the cell's motor table (deploy/cell.toml [winding.motors])."""
    assert set(MOTORS.motors) == {"M1", "M2", "M3", "M4", "M5"}
    m3 = MOTORS.motor("m3")
    assert (m3.ext_diam_mm, m3.inner_diam_mm, m3.act_length_mm, m3.datasheet["rated_power_w"], m3.poles) == (
        178, 120, 30, 3100, 20)
    assert MOTORS.motor("M1").datasheet["inertia_kgm2"] == 0.09 and MOTORS.motor("M5").datasheet["weight_kg"] == 10
    with pytest.raises(NotFound, match="did you mean 'M3'"):
        MOTORS.motor("M33")
    with pytest.raises(NotFound, match="did you mean 'M3'"):
        coil_spec("M33")  # a name is looked up in the process's cell


@pytest.mark.parametrize("name", list(MOTORS.motors))
def test_coil_specs_are_windable(name):
    c = coil_spec(MOTORS.motor(name))
    assert c.slots == (12 if MOTORS.motor(name).poles == 14 else 18)
    assert c.depth == pytest.approx(MOTORS.motor(name).act_length_mm / 1000)
    assert 0.3 < c.cff <= 0.5
    plan = coil_plan(CoilGeometry(c.height, c.width, c.depth, c.turns, c.wire_diameter, c.tooth_width))
    assert plan.cff == pytest.approx(c.cff)


def test_coilspec_validation():
    good = coil_spec("M1")
    fields = dict(good.__dict__)
    with pytest.raises(ValidationFailed, match="turns"):
        CoilSpec(**{**fields, "turns": -5})
    with pytest.raises(ValidationFailed, match="tension"):
        CoilSpec(**{**fields, "tension_min_n": 10.0, "tension_max_n": 5.0})
    with pytest.raises(ValidationFailed, match="height"):
        CoilSpec(**{**fields, "height": 0.0})


@pytest.mark.parametrize("seq", [[3, 8, 12, 14, 18, 23], [11, 2, 15, 24, 6], [22, 16, 4, 10, 20, 12], [1, 7, 13, 19, 25]])
def test_transits_pass_between_the_other_pegs(seq):
    """The lab paths: a straight line between consecutive poles would cross pegs 12, 13, 18; the path
    keeps a quarter pitch from every peg's axis (winding turns keep the winding radius from their pole)."""
    g = Grid(5, 5, 0.06, (0.5, -0.52))
    half = np.array([0.03, 0.03])
    p = pole_winding_path(g, seq, g.pole_xy(seq[0]) - half, g.pole_xy(seq[-1]) + half)
    pegs = np.array([g.pole_xy(k) for k in range(1, 26)])
    d = np.linalg.norm(p.xy[:, None, :] - pegs[None], axis=2).min(axis=1)
    assert d.min() >= 0.25 * g.pitch - 1e-9
    assert np.max(np.linalg.norm(np.diff(p.xy, axis=0), axis=1)) <= 0.002 + 1e-9
    assert [s[0] for s in p.segments] == seq
    straight = pole_winding_path(g, seq, g.pole_xy(seq[0]) - half, g.pole_xy(seq[-1]) + half, clearance=0.0)
    ds = np.linalg.norm(straight.xy[:, None, :] - pegs[None], axis=2).min(axis=1)
    if seq != [1, 7, 13, 19, 25]:
        assert ds.min() < 0.01  # without routing the transit runs into a peg
    with pytest.raises(ValidationFailed):
        pole_winding_path(g, seq, (0, 0), (1, 1), clearance=0.04)


# ---------------------------------------------------------------------------------- orthocyclic layers


def _plan(layout: str, height: float = 0.0174, turns: int = 238, width: float = 0.005236, d: float = 0.0005):
    from services.planning.winding import CoilGeometry, coil_plan

    return coil_plan(CoilGeometry(height, width, 0.0174, turns, d, 0.01319, layout), samples_per_turn=16)


def test_orthocyclic_turns_lie_in_the_grooves_of_the_layer_below() -> None:
    d = 0.0005
    plan = _plan("orthocyclic", height=0.0170, turns=34 + 33 + 34)  # no spare: odd layers one turn fewer
    layer, z, r = plan.turn_layer, plan.turn_height, plan.turn_offset
    assert [int((layer == k).sum()) for k in range(3)] == [34, 33, 34]
    assert np.allclose(np.diff(sorted(set(np.round(r, 9)))), d * math.sqrt(3) / 2), "layer pitch d sqrt(3)/2"
    assert np.allclose(sorted(z[layer == 1]), (np.arange(33) + 1.0) * d), "odd layers offset by d/2"
    centres = np.c_[z, r]
    for k in np.flatnonzero(layer >= 1):
        below = centres[layer == layer[k] - 1]
        dist = np.sort(np.linalg.norm(below - centres[k], axis=1))
        at_flange = abs(z[k] - d / 2) < 1e-9 or abs(z[k] + d / 2 - 0.0170) < 1e-9
        if at_flange:  # the end turns of a full layer over a shorter one: on one turn and against the flange
            assert dist[0] == pytest.approx(d, abs=1e-9) and dist[1] > d
        else:
            assert dist[:2] == pytest.approx([d, d], abs=1e-9), "touches two turns of the layer below: in their groove"
    pair = np.linalg.norm(centres[:, None] - centres[None], axis=2) + np.eye(len(z))
    assert pair.min() >= d - 1e-9, "no two turns overlap"
    assert z.max() + d / 2 <= 0.0170 + 1e-9 and z.min() - d / 2 >= -1e-9, "inside the window"


def test_orthocyclic_keeps_the_last_turn_where_half_a_diameter_is_spare() -> None:
    plan = _plan("orthocyclic", height=0.0174, turns=68)
    assert [int((plan.turn_layer == k).sum()) for k in range(2)] == [34, 34]
    assert plan.turn_height.max() + 0.00025 <= 0.0174


def test_orthocyclic_fills_more_of_the_m3_section_than_square_layers() -> None:
    """CFF per motor from the slot section: the orthocyclic coil of the same radial build holds more turns."""
    from services.quality.coil import CoilSpec, inspect_coil
    from shared.motors import coil_spec

    out = {}
    for name in ("M1", "M2", "M3", "M4", "M5"):
        sq, oc = (coil_spec(name, wire_diameter=0.0005, layout=lay) for lay in ("orthogonal", "orthocyclic"))
        po, pc = _plan("orthogonal", sq.height, sq.turns, sq.width), _plan("orthocyclic", oc.height, oc.turns, oc.width)
        assert pc.turn_offset.max() <= math.ceil(po.turn_offset.max() / 0.0005) * 0.0005, "same radial build"
        assert pc.cff == pytest.approx(oc.cff) and oc.cff > sq.cff
        q = CoilSpec(turns=oc.turns, wire_diameter_mm=0.5, slot_base_mm=oc.width * 1e3, slot_height_mm=oc.height * 1e3,
                     tension_min_n=oc.tension_min_n, tension_max_n=oc.tension_max_n)
        t = np.linspace(0, 10, 100)
        v = inspect_coil(q, pc.path, t, np.full_like(t, 6.0))
        assert v.passed, v.reasons
        out[name] = v.metrics["cff"]  # measured from the wound path, as for every coil
    assert out["M3"] >= 0.5 and min(out.values()) >= 0.5, out


def test_a_layout_that_does_not_exist_is_refused() -> None:
    from services.planning.winding import CoilGeometry

    with pytest.raises(ValidationFailed, match="orthocyclic"):
        CoilGeometry(0.017, 0.005, 0.017, 10, 0.0005, 0.013, "hexagonal")
    with pytest.raises(ValidationFailed, match="at most"):
        _plan("orthocyclic", turns=1000)


def test_limit_timed_runs_a_circle_at_the_speed_its_curvature_allows() -> None:
    """Joints proportional to the tool position (q = k x): on a circle of radius R the joint acceleration is
    k v^2 / R, so half the budget A allows v = sqrt(0.5 A R / k); velocity V allows V / k."""
    from services.planning.winding import limit_timed

    R, k = 0.01, 2.0
    a = np.linspace(0, 2 * math.pi * 20, 20 * 400 + 1)
    pts = np.c_[R * np.cos(a), R * np.sin(a), np.zeros_like(a)]
    q = np.c_[k * pts[:, 0], k * pts[:, 1], np.zeros((len(a), 4))]
    V, A = np.full(6, 2.0), np.full(6, 2.5)
    t, fig = limit_timed(pts, q, V, A, margin=1.0)
    # per joint: the x joint alone takes the full k v^2 / R where the circle crosses the x axis (the slowest
    # point), both share it at 45 degrees (2^(1/4) faster)
    v_expected = min(2.0 / k, math.sqrt(0.5 * 2.5 * R / k))
    v = np.linalg.norm(np.diff(pts, axis=0), axis=1) / np.diff(t)
    middle = v[len(v) // 4: 3 * len(v) // 4]
    assert middle.min() == pytest.approx(v_expected, rel=0.02)
    assert middle.max() == pytest.approx(v_expected * 2 ** 0.25, rel=0.02)
    assert fig["mean_speed_mps"] > v_expected
    # the joints, differentiated in time, stay within the limits
    qd = np.diff(q, axis=0) / np.diff(t)[:, None]
    tm = 0.5 * (t[1:] + t[:-1])
    qdd = np.diff(qd, axis=0) / np.diff(tm)[:, None]
    assert np.abs(qd).max() <= 2.0 * 1.01 and np.abs(qdd).max() <= 2.5 * 1.05
    slower, _ = limit_timed(pts, q, V, A, margin=2 / 3)
    assert slower[-1] > t[-1] * 1.15
    with pytest.raises(ValidationFailed, match="matching"):
        limit_timed(pts[:2], q[:2], V, A)
