"""Trajectory goals: the controller runs in the driver process (a real OS process over a real router).

Goal accepted -> feedback -> result; cancel and preempt; a safety stop pauses a goal and it resumes after
the reset; a forged ``stop: false`` cannot lift a latched stop; silence of the safety stream stops the arm;
limits refused naming the joint; servo targets need the arm's lease.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest

from drivers.api import (
    AcquireLeaseRequest,
    FollowTrajectoryReply,
    FollowTrajectoryRequest,
    GetStateRequest,
    GoalRequest,
    LeaseReply,
    MoveJointsReply,
    MoveJointsRequest,
    ReleaseLeaseRequest,
    ResetProtectiveStopRequest,
    TensionLoopSpec,
    TrajectoryResultReply,
    TrajectoryResultRequest,
)
from shared.bus import Bus
from shared.errors import LeaseHeld, LimitViolation, SafetyStop, ValidationFailed
from shared.messages import (
    Ack,
    ArmState,
    SafetyState,
    ServoTarget,
    TrajectoryFeedback,
    TrajectoryResult,
    keys,
)
from shared.testing_bus import drivers_node

DEVICES = {"arm": "sim://ur10", "tension": "sim://tension"}
CELL = "test"


@pytest.fixture(scope="module")
def node(tmp_path_factory) -> Iterator[Bus]:
    with drivers_node(tmp_path_factory.mktemp("goals"), DEVICES, {"safety_timeout_s": 1.0}, cell=CELL) as bus:
        yield bus


def _rpc(method: str) -> str:
    return keys.rpc(CELL, "arm", method)


def _state(bus: Bus) -> ArmState:
    return bus.call(_rpc("state"), GetStateRequest(), ArmState, timeout=5)


def _min_jerk(q0: np.ndarray, dq: list[float], T: float, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, T, n)
    s = t / T
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    return t, q0 + b[:, None] * np.asarray(dq)


def _wait(bus: Bus, gid: str, timeout: float = 30.0) -> TrajectoryResult:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        rep = bus.call(_rpc("trajectory_result"), TrajectoryResultRequest(goal_id=gid, timeout_s=2.0),
                       TrajectoryResultReply, timeout=5)
        if rep.done:
            assert rep.result is not None
            return rep.result
    raise AssertionError(f"goal {gid} did not end within {timeout} s")


def _follow(bus: Bus, t: np.ndarray, q: np.ndarray, **kw) -> str:
    return bus.call(_rpc("follow_trajectory"), FollowTrajectoryRequest(t=t, q=q, holder="test", **kw),
                    FollowTrajectoryReply, timeout=5).goal_id


def _home(bus: Bus, q: list[float]) -> None:
    bus.call(_rpc("move_joints"), MoveJointsRequest(times=[1.5], waypoints=[q], wait=True), MoveJointsReply,
             timeout=20)


def test_goal_accepted_feedback_result(node: Bus) -> None:
    q0 = np.array(_state(node).q)
    t, q = _min_jerk(q0, [0.4, -0.2, 0.3, 0.0, 0.2, 0.5], 2.0)
    feedback: list[TrajectoryFeedback] = []
    results: list[TrajectoryResult] = []
    node.subscribe(keys.arm_feedback(CELL), TrajectoryFeedback, feedback.append)
    node.subscribe(keys.arm_result(CELL), TrajectoryResult, results.append)
    time.sleep(0.3)
    gid = _follow(node, t, q)
    res = _wait(node, gid)
    assert res.outcome == "succeeded", res.reason
    assert res.tau_end == pytest.approx(2.0)
    assert res.final_error_rad < 0.02
    assert 0 < res.tracking_error_max_rad < 0.01  # the MuJoCo arm follows its own controller within mrad
    end = np.array(_state(node).q)
    assert np.abs(end - q[-1]).max() < 0.02
    mine = [f for f in feedback if f.goal_id == gid]
    assert len(mine) >= 10 and any(0.2 < f.progress < 0.8 for f in mine)  # 20 Hz over 2 s
    time.sleep(0.3)
    assert [r.goal_id for r in results if r.goal_id == gid] == [gid]
    _home(node, q0.tolist())


def test_cancel_and_preempt(node: Bus) -> None:
    q0 = np.array(_state(node).q)
    t, q = _min_jerk(q0, [0.6, 0, 0, 0, 0, 0], 3.0)
    gid = _follow(node, t, q)
    time.sleep(0.8)
    assert node.call(_rpc("cancel_trajectory"), GoalRequest(goal_id=gid), Ack, timeout=5).ok
    res = _wait(node, gid)
    assert res.outcome == "canceled" and 0 < res.tau_end < 3.0
    time.sleep(1.0)
    st = _state(node)
    assert st.robot_mode == "idle" and np.abs(st.dq).max() < 0.01
    q1 = np.array(st.q)
    t, q = _min_jerk(q1, [0.3, 0, 0, 0, 0, 0], 3.0)
    first = _follow(node, t, q)
    time.sleep(0.5)
    move = node.call(_rpc("move_joints"), MoveJointsRequest(times=[2.0], waypoints=[q0.tolist()], wait=True),
                     MoveJointsReply, timeout=20)
    assert move.q_final is not None
    res = _wait(node, first)
    assert res.outcome == "preempted" and "joint move" in res.reason


def test_safety_stop_pauses_goal_and_it_resumes_after_reset(node: Bus) -> None:
    q0 = np.array(_state(node).q)
    t, q = _min_jerk(q0, [0.5, -0.2, 0.2, 0, 0, 0], 3.0)
    gid = _follow(node, t, q)
    time.sleep(1.0)
    node.publish(keys.safety(CELL), SafetyState(stop=True, zone_clear=False, reason="person in zone"))
    time.sleep(0.6)
    st = _state(node)
    assert st.safety_mode == "protective_stop" and np.abs(st.dq).max() < 0.01
    rep = node.call(_rpc("trajectory_result"), TrajectoryResultRequest(goal_id=gid, timeout_s=0.0),
                    TrajectoryResultReply, timeout=5)
    assert not rep.done and rep.feedback is not None and rep.feedback.state == "paused"
    assert "person in zone" in rep.feedback.reason
    with pytest.raises(SafetyStop):
        node.call(_rpc("resume_trajectory"), GoalRequest(goal_id=gid), FollowTrajectoryReply, timeout=5)
    with pytest.raises(SafetyStop, match="not clear"):
        node.call(_rpc("reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
    # a later stop=false only says the zone is clear: the latch holds until an explicit reset
    node.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))
    time.sleep(0.3)
    with pytest.raises(SafetyStop, match="latched"):
        _follow(node, *_min_jerk(np.array(_state(node).q), [0.1, 0, 0, 0, 0, 0], 1.0))
    assert _state(node).safety_mode == "protective_stop"
    node.call(_rpc("reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
    node.call(_rpc("resume_trajectory"), GoalRequest(goal_id=gid), FollowTrajectoryReply, timeout=5)
    with _safety_stream(node):  # its silence would stop the arm
        res = _wait(node, gid)
    assert res.outcome == "succeeded", res.reason
    assert res.pauses == 1
    assert np.abs(np.array(_state(node).q) - q[-1]).max() < 0.02


def test_silent_safety_stream_stops_the_arm(node: Bus) -> None:
    node.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))
    time.sleep(0.2)
    q0 = np.array(_state(node).q)
    t, q = _min_jerk(q0, [-0.6, 0, 0, 0, 0, 0], 4.0)
    gid = _follow(node, t, q)
    time.sleep(2.0)  # the stream went quiet (timeout 1 s): the driver stops the arm on its own
    st = _state(node)
    assert st.safety_mode == "protective_stop" and np.abs(st.dq).max() < 0.01
    rep = node.call(_rpc("trajectory_result"), TrajectoryResultRequest(goal_id=gid, timeout_s=0.0),
                    TrajectoryResultReply, timeout=5)
    assert rep.feedback is not None and "silent" in rep.feedback.reason
    node.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))
    time.sleep(0.3)
    node.call(_rpc("reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
    node.call(_rpc("cancel_trajectory"), GoalRequest(goal_id=gid), Ack, timeout=5)
    assert _wait(node, gid).outcome == "canceled"


def test_goals_violating_limits_are_refused_naming_the_joint(node: Bus) -> None:
    _keep_safety_alive(node)
    q0 = np.array(_state(node).q)
    t, q = _min_jerk(q0, [0, 0, 4.0, 0, 0, 0], 10.0)  # elbow beyond pi
    with pytest.raises(LimitViolation, match=r"elbow_joint .* beyond its limit 3\.1416"):
        _follow(node, t, q)
    t, q = _min_jerk(q0, [1.5, 0, 0, 0, 0, 0], 0.5)  # 5.6 rad/s peak on the base
    with pytest.raises(LimitViolation, match=r"shoulder_pan_joint at .* above its limit 2\.160 rad/s"):
        _follow(node, t, q)
    t, q = _min_jerk(q0 + [0.3, 0, 0, 0, 0, 0], [0.1, 0, 0, 0, 0, 0], 1.0)
    with pytest.raises(ValidationFailed, match="from the trajectory's start on shoulder_pan_joint"):
        _follow(node, t, q)
    t, q = _min_jerk(q0, [0.1, 0, 0, 0, 0, 0], 1.0)
    with pytest.raises(ValidationFailed, match="tension device of this driver process"):
        _follow(node, t, q, tension=TensionLoopSpec(lo=1.0, hi=3.0, sensor="nope"))
    with pytest.raises(ValidationFailed, match="increase strictly"):
        _follow(node, t[::-1].copy(), q)


@contextmanager
def _safety_stream(node: Bus) -> Iterator[None]:
    """Vision's part: a SafetyState every 100 ms with the zone clear."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(0.1):
            node.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))

    th = threading.Thread(target=beat, daemon=True)
    th.start()
    try:
        yield
    finally:
        stop.set()
        th.join()


def _keep_safety_alive(node: Bus) -> None:
    node.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))
    time.sleep(0.2)
    if _state(node).safety_mode != "normal":
        node.call(_rpc("reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)


def test_servo_targets_need_the_lease(node: Bus) -> None:
    with _safety_stream(node):
        _keep_safety_alive(node)
        _lease_checks(node)


def _lease_checks(node: Bus) -> None:
    q0 = np.array(_state(node).q)
    key = keys.arm_servo(CELL)
    for i in range(30):  # nobody holds the lease: refused, the arm stays
        node.publish(key, ServoTarget(q=(q0 + [0.002 * i, 0, 0, 0, 0, 0]).tolist()))
        time.sleep(0.008)
    time.sleep(0.2)
    assert np.abs(np.array(_state(node).q) - q0).max() < 1e-3
    lease = node.call(_rpc("acquire_lease"), AcquireLeaseRequest(holder="vision", ttl_s=5.0), LeaseReply, timeout=5)
    with pytest.raises(LeaseHeld, match="leased to 'vision'"):
        node.call(_rpc("acquire_lease"), AcquireLeaseRequest(holder="someone-else"), LeaseReply, timeout=5)
    t, q = _min_jerk(q0, [0.1, 0, 0, 0, 0, 0], 1.0)
    with pytest.raises(LeaseHeld, match="leased to 'vision'"):
        _follow(node, t, q)
    for i in range(30):  # a target with a wrong token is refused too
        node.publish(key, ServoTarget(q=(q0 + [0.002 * i, 0, 0, 0, 0, 0]).tolist(), lease="forged"))
        time.sleep(0.008)
    time.sleep(0.2)
    assert np.abs(np.array(_state(node).q) - q0).max() < 1e-3
    for i in range(60):  # the holder's stream moves the arm
        node.publish(key, ServoTarget(q=(q0 + [0.002 * i, 0, 0, 0, 0, 0]).tolist(), lease=lease.token))
        time.sleep(0.008)
    time.sleep(0.3)
    assert np.array(_state(node).q)[0] - q0[0] > 0.05
    node.call(_rpc("release_lease"), ReleaseLeaseRequest(token=lease.token), Ack, timeout=5)
    _home(node, q0.tolist())
