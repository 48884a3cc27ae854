"""The wire model on its own: brake, viscous pay-out, slack, wrapping round poles, states, breaking."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from drivers.sim.wire import Post, Wire
from shared.cell import load_cell

DT = 0.002


def lab_wire():
    """The cell's wire made 0.5 mm (breaking at 30 N): the figures below were measured on that wire, and
    the model must keep them whatever wire the shipped cell loads."""
    w = load_cell().wire
    upd = {"diameter_mm": 0.5, "breaking_load_n": 30.0}
    return dataclasses.replace(w, **upd) if dataclasses.is_dataclass(w) else w.model_copy(update=upd)


@pytest.fixture
def wire() -> Wire:
    return Wire(lab_wire())


def _pull(w: Wire, start: np.ndarray, v: np.ndarray, seconds: float) -> np.ndarray:
    p = start.copy()
    for _ in range(int(seconds / DT)):
        p = p + v * DT
        w.update(p, DT)
    return p


def test_unclamped_wire_has_no_tension(wire: Wire) -> None:
    _pull(wire, np.zeros(3), np.array([0.2, 0, 0]), 0.5)
    assert wire.tension == 0.0 and wire.state == "slack"


def test_steady_pull_settles_at_brake_plus_viscous(wire: Wire) -> None:
    s = wire.spec
    wire.clamp(np.zeros(3), np.zeros(3))
    for v in (0.05, 0.15):
        wire.rethread()
        wire.clamp(np.zeros(3), np.zeros(3))
        _pull(wire, np.zeros(3), np.array([v, 0, 0]), 10.0 * s.viscous_n_s_per_m / s.compliance_n_per_m)  # 10 c/k
        assert wire.tension == pytest.approx(s.brake_tension_n + s.viscous_n_s_per_m * v, rel=0.02)


def test_moving_back_goes_slack(wire: Wire) -> None:
    wire.clamp(np.zeros(3), np.zeros(3))
    p = _pull(wire, np.zeros(3), np.array([0.1, 0, 0]), 0.5)
    stretch = wire.tension / wire.spec.compliance_n_per_m  # what the dancer holds
    _pull(wire, p, np.array([-0.1, 0, 0]), 0.05 + stretch / 0.1)  # moving back by more than that
    assert wire.tension == 0.0 and wire.state == "slack"


def test_past_the_dancers_travel_the_wire_itself_stretches(wire: Wire) -> None:
    """A jammed spool: the dancer takes up its travel softly, then the stiff wire breaks within mm."""
    s = wire.spec
    wire.clamp(np.zeros(3), np.zeros(3))
    wire.brake_locked = True
    p = _pull(wire, np.zeros(3), np.array([0.05, 0, 0]), 0.9 * s.dancer_travel_m / 0.05)
    assert wire.tension == pytest.approx(s.compliance_n_per_m * 0.9 * s.dancer_travel_m, rel=0.01)
    extra = (s.breaking_load_n - s.compliance_n_per_m * s.dancer_travel_m) / s.wire_stiffness_n_per_m
    _pull(wire, p, np.array([0.05, 0, 0]), (0.1 * s.dancer_travel_m + extra + 0.001) / 0.05)
    assert wire.broken and wire.max_tension > s.breaking_load_n


def test_states_follow_the_range(wire: Wire) -> None:
    wire.set_range(1.0, 4.0)
    wire.clamp(np.zeros(3), np.zeros(3))
    _pull(wire, np.zeros(3), np.array([0.02, 0, 0]), 1.0)  # ~2 + 60*0.02 = 3.2 N
    assert wire.state == "in_range"
    _pull(wire, np.array([0.02, 0, 0]), np.array([0.2, 0, 0]), 0.5)  # ~14 N
    assert wire.state == "over_limit"
    with pytest.raises(ValueError, match="breaking load"):
        wire.set_range(1.0, 100.0)


def test_breaks_above_breaking_load_and_latches(wire: Wire) -> None:
    wire.clamp(np.zeros(3), np.zeros(3))
    _pull(wire, np.zeros(3), np.array([1.0, 0, 0]), 0.3)  # 2 + 60 N > 30 N
    assert wire.state == "broken" and wire.broken and wire.tension == 0.0
    _pull(wire, np.array([0.3, 0, 0]), np.array([-0.1, 0, 0]), 0.1)
    assert wire.state == "broken"
    wire.rethread()
    assert wire.state == "slack" and not wire.broken


def test_winding_round_a_pole_pays_out_wire_and_counts_turns() -> None:
    spec = lab_wire()
    post = Post("pole", np.array([0.1, 0.0]), 0.006, top_z=0.05, bottom_z=0.0)
    w = Wire(spec, [post])
    w.clamp(np.array([0.0, 0.0, 0.02]), np.array([0.0, 0.0, 0.02]))
    r, omega = 0.02, 2 * math.pi * 0.5  # circle the pole at 2 cm, 0.5 rev/s
    p = np.array([0.0, 0.0, 0.02])
    for _ in range(int(0.5 / DT)):  # go to the far side of the pole, past it
        p = p + np.array([(0.1 + r) / 0.5, 0.0, 0.0]) * DT
        w.update(p, DT)
    assert w.status().wraps and w.status().wraps[0][0] == "pole"
    a0 = 0.0
    for i in range(int(4.0 / DT)):  # two turns
        a = a0 + omega * (i + 1) * DT
        p = np.array([0.1 + r * math.cos(a), r * math.sin(a), 0.02])
        w.update(p, DT)
    turns = w.status().wraps[0][1]
    assert 1.9 < abs(turns) < 2.1, turns
    expected = spec.brake_tension_n + spec.viscous_n_s_per_m * post.radius * omega
    assert w.tension == pytest.approx(expected, rel=0.15)  # winding keeps the wire taut
    assert w.state in ("in_range", "slack")


def _rounded_rect_boundary(post: Post, rho: float, n: int = 20000) -> np.ndarray:
    """Dense world points on a shaped post's boundary (brute-force reference)."""
    a, b = post.half_xy
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    corners = np.c_[np.where(np.cos(ang) >= 0, a, -a), np.where(np.sin(ang) >= 0, b, -b)]
    local = corners + rho * np.c_[np.cos(ang), np.sin(ang)]
    c, s = math.cos(post.yaw), math.sin(post.yaw)
    return local @ np.array([[c, s], [-s, c]]) + post.xy


@pytest.mark.parametrize("sense", [1.0, -1.0])
def test_free_span_of_a_rounded_rectangle_matches_the_brute_force_tangent(sense: float) -> None:
    post = Post("core", np.array([0.3, -0.1]), 0.002, 0.05, 0.0, half_xy=(0.012, 0.005), yaw=0.4)
    edge = _rounded_rect_boundary(post, post.radius)
    rng = np.random.default_rng(3)
    for _ in range(25):
        ang, dist = rng.uniform(0, 2 * np.pi), rng.uniform(0.016, 0.05)
        p = post.xy + dist * np.array([math.cos(ang), math.sin(ang)])
        length, u = post.free_span(p, sense)
        # the trailing tangent: the boundary point seen from p furthest round in the winding sense
        rel = edge - p
        toward = post.xy - p
        phi = np.arctan2(rel[:, 1], rel[:, 0]) - math.atan2(toward[1], toward[0])
        phi = (phi + np.pi) % (2 * np.pi) - np.pi
        t = edge[np.argmax(sense * phi)]
        assert length == pytest.approx(float(np.linalg.norm(p - t)), abs=2e-5)
        assert np.allclose(u, (p - t) / np.linalg.norm(p - t), atol=2e-3)


def test_winding_round_a_coil_core_pays_out_its_perimeter_per_turn_and_grows_by_layers() -> None:
    """The nozzle circles a 24 x 10 mm core at the wire's offset: each turn pays out the rounded
    perimeter (not a circle's) of wire path, the tension stays flat, and a second layer adds 2 pi d per turn."""
    spec = lab_wire()
    d = spec.diameter_mm / 1000.0
    a, b = 0.012, 0.005
    post = Post("core", np.zeros(2), 0.5 * d, 0.05, -0.05, half_xy=(a, b), layer_turns=3, layer_step=d)
    w = Wire(spec, [post])

    def loop(offset: float, step: float = 2e-4) -> np.ndarray:
        """The rounded rectangle at ``offset`` round the core, resampled every ``step`` metres."""
        ang = np.linspace(0, 2 * np.pi, 400, endpoint=False)
        corners = np.c_[np.where(np.cos(ang) >= 0, a, -a) + offset * np.cos(ang),
                        np.where(np.sin(ang) >= 0, b, -b) + offset * np.sin(ang)]
        closed = np.vstack([corners, corners[:1]])
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
        u = np.arange(0.0, s[-1], step)
        return np.c_[np.interp(u, s, closed[:, 0]), np.interp(u, s, closed[:, 1]), np.zeros(len(u))]

    first = loop(0.5 * d)
    w.clamp(first[0] + [0.0, -0.004, 0.0], first[0])
    v = 0.06
    out, tensions = [], []
    for layer, turns in ((0, 4), (1, 3)):
        pts = loop((layer + 0.5) * d)
        step = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1)
        for _ in range(turns):
            for p, s in zip(pts, step, strict=True):
                w.update(p, s / v)
                tensions.append(w.tension)
            out.append(w.status().path_length_m)
    per_turn = np.diff(out)
    perimeter = 4 * (a + b)
    assert per_turn[1] == pytest.approx(perimeter + 2 * np.pi * 0.5 * d, rel=0.01)
    assert per_turn[-1] == pytest.approx(perimeter + 2 * np.pi * 1.5 * d, rel=0.01)
    steady = np.array(tensions[len(tensions) // 3:])
    assert steady.std() < 0.05 and steady.min() > spec.brake_tension_n
    assert abs(w.status().wraps[0][1]) > 6.0


# ------------------------------------------------------------------------------ the servo dancer tensioner


def _dancer_wire(range_n: tuple[float, float] = (4.12, 8.25)) -> Wire:
    cell = load_cell()
    w = Wire(lab_wire(), tensioner=cell.winding.servo_dancer)
    w.range_n = range_n
    return w


def test_the_servo_dancer_holds_its_set_tension_at_any_pull_speed() -> None:
    """Steady pull: the braked spool's tension grows with the speed (T = T_b + c v), the dancer's does not."""
    cell = load_cell()
    ds = cell.winding.servo_dancer
    got = {}
    for v in (0.05, 0.3, 1.0):
        w = _dancer_wire()
        w.clamp(np.zeros(3), np.zeros(3))
        _pull(w, np.zeros(3), np.array([v, 0, 0]), 2.0)
        got[v] = w.tension
        # at a steady speed the dancer rests at mid-travel: its pivot friction only acts while it moves
        assert w.tension == pytest.approx(w.set_tension_n, abs=ds.friction_n), (v, w.tension)
    assert w.set_tension_n == pytest.approx(4.12 + ds.set_frac * (8.25 - 4.12))
    assert max(got.values()) - min(got.values()) < 0.05
    spool = Wire(lab_wire())
    spool.clamp(np.zeros(3), np.zeros(3))
    _pull(spool, np.zeros(3), np.array([0.3, 0, 0]), 4.0)
    assert spool.tension > 8.25, "the braked spool at 0.3 m/s is far above the 0.5 mm wire's range"


def test_the_servo_dancer_takes_wire_back_and_goes_slack_past_its_travel() -> None:
    ds = load_cell().winding.servo_dancer
    w = _dancer_wire()
    w.clamp(np.zeros(3), np.zeros(3))
    p = _pull(w, np.zeros(3), np.array([0.2, 0, 0]), 1.0)
    p = _pull(w, p, np.array([-0.02, 0, 0]), 1.0)  # a slow move back: the spool takes the wire back
    assert w.tension == pytest.approx(w.set_tension_n, abs=ds.friction_n)
    w.brake_locked = True  # the spool servo stops: moving back by more than the dancer's half travel goes slack
    _pull(w, p, np.array([-0.1, 0, 0]), (0.5 * ds.dancer_travel_m + 0.01) / 0.1)
    assert w.tension == 0.0 and w.state == "slack"


def test_a_jammed_servo_spool_stretches_and_breaks_the_wire() -> None:
    ds = load_cell().winding.servo_dancer
    w = _dancer_wire()
    w.clamp(np.zeros(3), np.zeros(3))
    w.brake_locked = True
    _pull(w, np.zeros(3), np.array([0.05, 0, 0]), (0.5 * ds.dancer_travel_m + 0.01) / 0.05)
    assert w.broken and w.state == "broken"


def _coil_run(tensioner: str, v: float, turns: int) -> dict[str, float]:
    """The nozzle along the M3 coil's planned path (orthocyclic, 0.5 mm wire) at a constant ``v``, round the
    frame's core: tension statistics after the first tenth (the start-up)."""
    from services.planning.winding import CoilGeometry, coil_plan
    from shared.motors import coil_spec, layer_capacities, layer_pitch

    cell = load_cell()
    d = lab_wire().diameter_mm / 1000.0
    lay = cell.winding.motors["M3"].layout
    s = coil_spec("M3", wire_diameter=d, layout=lay)
    half = cell.winding.motors["M3"].coil_size
    plan = coil_plan(CoilGeometry(s.height, s.width, 2 * half[1], s.turns, d, 2 * half[0], lay), samples_per_turn=48)
    path = plan.path[: 48 * turns]
    S = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    post = Post("core", np.zeros(2), 0.5 * d, 0.05, -0.01, half_xy=(float(half[0]), float(half[1])),
                layer_turns=0.5 * sum(layer_capacities(s.height, d, lay)), layer_step=layer_pitch(d, lay))
    w = Wire(lab_wire(), [post], tensioner=cell.winding.servo_dancer if tensioner == "servo_dancer" else None)
    w.range_n = (s.tension_min_n, s.tension_max_n)
    w.clamp(path[0] + [0.004, 0.0, 0.0], path[0])
    f = []
    for k in range(int(S[-1] / v / DT)):
        sk = v * k * DT
        w.update(np.array([np.interp(sk, S, path[:, i]) for i in range(3)]), DT)
        if k % 5 == 0:  # the sensor's 100 Hz
            f.append(w.tension)
    late = np.array(f[len(f) // 10:])
    lo, hi = s.tension_min_n, s.tension_max_n
    return {"mean": float(late.mean()), "std": float(late.std()), "min": float(late.min()), "max": float(late.max()),
            "in_range": float(np.mean((late >= lo) & (late <= hi))), "broken": float(w.broken),
            "turns": abs(dict(w.status().wraps).get("core", 0.0))}


def test_on_the_coil_path_the_dancer_keeps_the_range_where_the_braked_spool_does_not() -> None:
    fast_dancer = _coil_run("servo_dancer", 0.3, 6)
    fast_spool = _coil_run("braked_spool", 0.3, 6)
    assert fast_dancer["in_range"] == 1.0 and fast_dancer["std"] < 0.1, fast_dancer
    assert fast_spool["in_range"] < 0.2 and fast_spool["mean"] > 8.25, fast_spool  # in range only on its way up
    assert fast_dancer["turns"] > 5.0, "the wire wraps the core"


@pytest.mark.slow
def test_tension_statistics_over_speeds_on_the_m3_coil() -> None:
    """The measurement of drivers/README.md: 20 turns at each speed, both tensioners."""
    for v in (0.06, 0.1, 0.2, 0.3, 0.6, 1.0):
        d = _coil_run("servo_dancer", v, 20)
        assert d["in_range"] == 1.0 and abs(d["mean"] - 6.19) < 0.05 and d["std"] < 0.1, (v, d)
    assert _coil_run("braked_spool", 0.1, 20)["in_range"] == 1.0
    assert _coil_run("braked_spool", 0.2, 20)["in_range"] == 0.0
