"""Closed-loop tension control on a braked-spool wire model: in range where open loop is not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.scheduler.tension_control import TensionPI, play
from shared.errors import ValidationFailed


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.t += dt


class WireModel:
    """Tension = brake + viscous * pay-out speed (+ a per-turn ripple), with a first-order sensor lag."""

    def __init__(self, brake: float, viscous: float, ripple: float = 1.0) -> None:
        self.brake, self.viscous, self.ripple = brake, viscous, ripple
        self.f = brake
        self.last_q: np.ndarray | None = None
        self.phase = 0.0

    def send(self, q: np.ndarray, dq: np.ndarray) -> None:
        speed = float(np.linalg.norm(dq[:2]))  # wire pay-out ~ nozzle speed
        self.phase += speed * 0.008
        target = self.brake + self.viscous * speed + self.ripple * math.sin(self.phase * 2 * math.pi)
        self.f += (target - self.f) * 0.3

    def read(self) -> float:
        return self.f


def trajectory(seconds: float = 20.0, rate: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, seconds, int(seconds * rate))
    q = np.zeros((t.size, 6))
    q[:, 0] = np.cos(2 * math.pi * t / 2.0)  # turns at 0.5 Hz, joint speed ~3.1 rad/s at full speed
    q[:, 1] = np.sin(2 * math.pi * t / 2.0)
    return t, q


def run(closed: bool) -> tuple[float, float]:
    lo, hi = 16.5, 33.0
    clock, wire = FakeClock(), WireModel(brake=8.0, viscous=11.0)
    ctl = TensionPI(lo, hi) if closed else TensionPI(lo, hi, kp=0.0, ki=0.0, min_scale=1.0, max_scale=1.0)
    t, q = trajectory()
    res = play(t, q, ctl, wire.send, wire.read, clock=clock, sleep=clock.sleep, rate_hz=125)
    f = np.array(res.tensions[len(res.tensions) // 10:])  # after the start-up transient
    assert res.completed
    return float(np.mean((f >= lo) & (f <= hi))), res.duration_s


def test_closed_loop_keeps_tension_in_range_where_open_loop_does_not() -> None:
    open_share, open_s = run(closed=False)
    closed_share, closed_s = run(closed=True)
    assert open_share < 0.2, "at full speed the model's tension is above the range"
    assert closed_share > 0.95
    assert closed_s > open_s, "the controller slows the nozzle down to do it"


def test_playback_resumes_from_tau_and_stops_on_checkpoint() -> None:
    clock, wire = FakeClock(), WireModel(8.0, 11.0)
    t, q = trajectory(4.0)
    seen: list[float] = []

    class Stop(Exception):
        pass

    def checkpoint(tau: float) -> None:
        seen.append(tau)
        if tau > 1.0:
            raise Stop

    with pytest.raises(Stop):
        play(t, q, TensionPI(16.5, 33.0), wire.send, wire.read, checkpoint, clock=clock, sleep=clock.sleep)
    res = play(t, q, TensionPI(16.5, 33.0), wire.send, wire.read, tau0=seen[-1], clock=clock, sleep=clock.sleep)
    assert res.completed and res.tau_end == pytest.approx(t[-1])
    with pytest.raises(ValidationFailed):
        TensionPI(5.0, 2.0)
    with pytest.raises(ValidationFailed):
        play(t[::-1], q, TensionPI(1, 2), wire.send, wire.read)


def test_set_point_is_a_fraction_of_the_range_and_must_be_inside_it() -> None:
    assert TensionPI(4.0, 8.0).target == pytest.approx(6.0)
    assert TensionPI(4.0, 8.0, target_frac=0.4).target == pytest.approx(5.6)
    for bad in (0.0, 1.0, -0.2):
        with pytest.raises(ValidationFailed, match="set point"):
            TensionPI(4.0, 8.0, target_frac=bad)


def test_without_fresh_tension_readings_the_nozzle_is_held_back() -> None:
    """A stalled tension stream (read returns None: no fresh reading) must not let the nozzle run on."""
    clock, wire = FakeClock(), WireModel(brake=8.0, viscous=11.0)
    ctl = TensionPI(16.5, 33.0)
    t, q = trajectory(seconds=6.0)
    stalled = (2.0, 3.0)

    def read() -> float | None:
        return None if stalled[0] <= clock.t < stalled[1] else wire.read()

    res = play(t, q, ctl, wire.send, read, clock=clock, sleep=clock.sleep, rate_hz=125)
    ticks = np.arange(len(res.scales)) / 125.0
    during = np.array(res.scales)[(ticks >= stalled[0]) & (ticks < stalled[1])]
    assert during.size > 100 and np.all(during <= ctl.blind_scale + 1e-12)
    after = np.array(res.scales)[ticks >= stalled[1] + 1.0]
    assert np.max(after) > ctl.blind_scale, "fresh readings give the speed back"
    with pytest.raises(ValidationFailed, match="blind_scale"):
        TensionPI(1.0, 2.0, blind_scale=0.0)
