"""The wire model on its own: brake, viscous pay-out, slack, wrapping round poles, states, breaking."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.sim.wire import Post, Wire
from shared.cell import load_cell

DT = 0.002


@pytest.fixture
def wire() -> Wire:
    return Wire(load_cell().wire)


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
    spec = load_cell().wire
    post = Post("pole", np.array([0.1, 0.0]), 0.006, top_z=0.05, bottom_z=0.0)
    w = Wire(spec, [post])
    w.clamp(np.array([0.0, 0.0, 0.02]), np.array([0.0, 0.0, 0.02]))
    r, omega = 0.02, 2 * math.pi * 0.5  # circle the pole at 2 cm, 0.5 rev/s
    p = np.array([0.0, 0.0, 0.02])
    for i in range(int(0.5 / DT)):  # go to the far side of the pole, past it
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
