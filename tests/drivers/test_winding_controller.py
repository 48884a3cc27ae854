"""The winding controller (the trajectory controller with its tension loop) on a braked-spool wire model.

The controller is stepped as a driver steps it (a 2 ms device cycle on the device's clock); the "arm"
follows its commands exactly and the wire model's tension follows the commanded pay-out speed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.arm.base import UR10_JOINTS, UR10_LOWER, UR10_UPPER, UR10_VEL
from drivers.arm.trajectory import BRAKE, Goal, TensionLoop, TensionPI, TensionSample, TrajectoryController
from shared.errors import ValidationFailed

DT = 0.002


class WireModel:
    """Tension = brake + viscous * pay-out speed, with a first-order sensor lag; sampled at 100 Hz."""

    def __init__(self, brake: float, viscous: float) -> None:
        self.brake, self.viscous = brake, viscous
        self.f = brake
        self.sampled = (brake, 0.0)
        self.now = 0.0
        self.stalled: tuple[float, float] | None = None

    def move(self, dq: np.ndarray, now: float) -> None:
        speed = float(np.linalg.norm(dq[:2]))  # wire pay-out ~ nozzle speed
        self.f += (self.brake + self.viscous * speed - self.f) * 0.1
        self.now = now
        stalled = self.stalled is not None and self.stalled[0] <= now < self.stalled[1]
        if not stalled and now - self.sampled[1] >= 0.01 - 1e-9:
            self.sampled = (self.f, now)

    def read(self) -> TensionSample:
        f, t = self.sampled
        return TensionSample(tension_n=f, state="in_range", age_s=self.now - t)


def trajectory(seconds: float = 20.0, rate: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, seconds, int(seconds * rate))
    q = np.zeros((t.size, 6))
    q[:, 0] = np.cos(2 * math.pi * t / 4.0)  # a turn every 4 s, 1.57 rad/s at full speed
    q[:, 1] = np.sin(2 * math.pi * t / 4.0) - 1.0
    return t, q


def controller(wire: WireModel) -> TrajectoryController:
    return TrajectoryController(UR10_JOINTS, UR10_LOWER, UR10_UPPER, UR10_VEL, read_tension=wire.read)


def drive(ctl: TrajectoryController, wire: WireModel, q: np.ndarray, now: float = 0.0,
          until: float = 120.0) -> tuple[np.ndarray, float]:
    while now < until:
        cmd = ctl.step(now, DT, q)
        if cmd is None or (isinstance(cmd, str) and cmd == BRAKE):
            break
        q = cmd[0]
        now += DT
        wire.move(cmd[1], now)
    return q, now


def run(closed: bool) -> tuple[float, float]:
    lo, hi = 16.5, 33.0
    wire = WireModel(brake=8.0, viscous=20.0)
    ctl = controller(wire)
    loop = TensionLoop(lo, hi) if closed else TensionLoop(lo, hi, kp=0.0, ki=0.0, min_scale=1.0, max_scale=1.0)
    t, q = trajectory()
    gid = ctl.submit(Goal(t=t, q=q, tension=loop, turn_tau=np.arange(0.0, 20.0, 4.0)), q[0], 0.0)
    drive(ctl, wire, q[0])
    res = ctl.result(gid)
    assert res is not None and res.outcome == "succeeded", res
    f = res.trace_f[len(res.trace_f) // 10:]  # after the start-up transient
    assert len(res.turns) == 5 and all(tn["samples"] > 0 for tn in res.turns)
    return float(np.mean((f >= lo) & (f <= hi))), res.elapsed_s


def test_closed_loop_keeps_tension_in_range_where_open_loop_does_not() -> None:
    open_share, open_s = run(closed=False)
    closed_share, closed_s = run(closed=True)
    assert open_share < 0.2, "at full speed the model's tension is above the range"
    assert closed_share > 0.95
    assert closed_s > open_s, "the controller slows the nozzle down to do it"


def test_a_paused_winding_resumes_where_it_stopped_and_a_new_goal_can_start_at_tau() -> None:
    wire = WireModel(8.0, 20.0)
    ctl = controller(wire)
    t, q = trajectory(8.0)
    gid = ctl.submit(Goal(t=t, q=q, tension=TensionLoop(16.5, 33.0)), q[0], 0.0)
    qa, now = drive(ctl, wire, q[0], until=3.0)
    assert ctl.pause("safety stop")
    fb = ctl.feedback()
    assert fb is not None and fb.state == "paused" and 0 < fb.tau < 8.0
    assert ctl.step(now, DT, qa) is None  # paused: the backend's brakes hold the arm
    ctl.resume(gid, qa, now)
    drive(ctl, wire, qa, now)
    res = ctl.result(gid)
    assert res is not None and res.outcome == "succeeded" and res.pauses == 1
    assert res.tau_end == pytest.approx(t[-1])
    # the trace (tension and the measured joints) covers the whole winding, before and after the pause
    assert res.trace_q.shape == (res.trace_f.size, 6) and res.trace_tau.min() < 0.1 and res.trace_tau.max() > 7.9
    # a driver that lost the goal: a new one starts at the saved tau (after a short approach)
    k = int(np.searchsorted(t, 4.0))
    gid2 = ctl.submit(Goal(t=t, q=q, start_tau=4.0, tension=TensionLoop(16.5, 33.0)), q[k] + 0.01, 0.0)
    drive(ctl, wire, q[k] + 0.01)
    res2 = ctl.result(gid2)
    assert res2 is not None and res2.outcome == "succeeded" and res2.trace_tau.min() >= 4.0 - 1e-9


def test_set_point_is_a_fraction_of_the_range_and_must_be_inside_it() -> None:
    assert TensionPI(4.0, 8.0).target == pytest.approx(6.0)
    assert TensionPI(4.0, 8.0, target_frac=0.4).target == pytest.approx(5.6)
    for bad in (0.0, 1.0, -0.2):
        with pytest.raises(ValidationFailed, match="set point"):
            TensionPI(4.0, 8.0, target_frac=bad)
    with pytest.raises(ValidationFailed, match="lo < hi"):
        TensionPI(5.0, 2.0)
    wire = WireModel(8.0, 20.0)
    t, q = trajectory(4.0)
    with pytest.raises(ValidationFailed, match="set point"):
        controller(wire).submit(Goal(t=t, q=q, tension=TensionLoop(1.0, 2.0, target_frac=1.5)), q[0], 0.0)


def test_without_fresh_tension_readings_the_nozzle_is_held_back() -> None:
    """A stalled tension stream (readings older than stale_s) must not let the nozzle run on."""
    wire = WireModel(brake=8.0, viscous=20.0)
    wire.stalled = (2.0, 3.0)
    ctl = controller(wire)
    loop = TensionLoop(16.5, 33.0)
    t, q = trajectory(seconds=8.0)
    ctl.submit(Goal(t=t, q=q, tension=loop), q[0], 0.0)
    scales: list[tuple[float, float]] = []
    qa, now = q[0], 0.0
    while now < 60.0:
        cmd = ctl.step(now, DT, qa)
        if not isinstance(cmd, tuple):
            break
        fb = ctl.feedback()
        assert fb is not None
        scales.append((now, fb.speed_scale))
        qa = cmd[0]
        now += DT
        wire.move(cmd[1], now)
    s = np.array(scales)
    during = s[(s[:, 0] >= 2.0 + loop.stale_s + 0.011) & (s[:, 0] < 3.0), 1]
    assert during.size > 300 and np.all(during <= loop.blind_scale + 1e-12)
    after = s[s[:, 0] >= 4.0, 1]
    assert np.max(after) > loop.blind_scale, "fresh readings give the speed back"
    with pytest.raises(ValidationFailed, match="blind_scale"):
        TensionPI(1.0, 2.0, blind_scale=0.0)


def test_the_tension_loop_never_drives_a_joint_past_its_velocity_limit() -> None:
    wire = WireModel(brake=0.0, viscous=0.0)  # always slack: the PI asks for its maximum speed
    ctl = controller(wire)
    t = np.linspace(0.0, 4.0, 200)
    q = np.zeros((t.size, 6))
    q[:, 0] = 2.0 * t - 4.0  # 2.0 rad/s: 1.5 x would be 3.0, above the 2.16 rad/s limit
    ctl.submit(Goal(t=t, q=q, tension=TensionLoop(1.0, 2.0)), q[0], 0.0)
    qa, now, speeds = q[0], 0.0, []
    while now < 10.0:
        cmd = ctl.step(now, DT, qa)
        if not isinstance(cmd, tuple):
            break
        speeds.append(abs(cmd[1][0]))
        qa = cmd[0]
        now += DT
        wire.move(cmd[1], now)
    assert max(speeds) <= UR10_VEL[0] + 1e-9 and max(speeds) > 2.1
