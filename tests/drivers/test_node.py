"""The driver node as a real OS process over a real zenoh router on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.api import (
    AcquireLeaseRequest,
    GetStateRequest,
    LeaseReply,
    MoveJointsReply,
    MoveJointsRequest,
    ProtectiveStopRequest,
    ReleaseLeaseRequest,
    ResetProtectiveStopRequest,
    ScrewdriverRunReply,
    ScrewdriverRunRequest,
    VacuumRequest,
)
from shared.bus import Bus
from shared.errors import LimitViolation, SafetyStop, ValidationFailed
from shared.messages import (
    Ack,
    ArmState,
    CameraFrame,
    SafetyState,
    ServoTarget,
    TensionReading,
    ToolChangerState,
    Wrench,
    keys,
)
from shared.testing_bus import drivers_node, wait_until

DEVICES = {"arm": "sim://ur10", "ft": "sim://ft", "tension": "sim://tension", "toolchanger": "sim://toolchanger",
           "camera_depth": "sim://camera/depth"}


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    with drivers_node(tmp_path_factory.mktemp("node"), DEVICES, {"camera_fps": 5.0, "safety_timeout_s": 0.0}) as bus:
        yield bus


def _count(bus: Bus, key: str, cls: type, seconds: float) -> list:
    got: list = []
    sub = bus.subscribe(key, cls, got.append)
    time.sleep(seconds)
    sub.close()
    return got


def test_streams_at_their_rates(node: Bus) -> None:
    arm = _count(node, keys.arm_state("test"), ArmState, 2.0)
    ft = _count(node, keys.wrench("test"), Wrench, 1.0)
    ten = _count(node, keys.tension("test"), TensionReading, 1.0)
    tc = _count(node, keys.toolchanger("test"), ToolChangerState, 1.0)
    cam = _count(node, keys.camera("test", "depth", "depth"), CameraFrame, 2.0)
    # the publishers' own clock: the stamps' median period is the configured rate on a box whose other
    # tenants starve the node now and then (gaps), their mean period is when the world steps in bursts
    # to keep real time after rendering a frame (short intervals); one of the two must be right (the
    # counts below only guard against a dead stream)
    for msgs, hz in ((arm, 500.0), (ft, 100.0), (ten, 100.0), (tc, 20.0)):
        stamps = np.array([m.stamp_ns for m in msgs], dtype=float) * 1e-9
        median, mean = float(np.median(np.diff(stamps))), float((stamps[-1] - stamps[0]) / (len(stamps) - 1))
        assert min(abs(median - 1.0 / hz), abs(mean - 1.0 / hz)) < 0.3 / hz, (hz, median, mean)
    assert len(arm) > 0.35 * 500 * 2 and len(ft) > 35 and len(ten) > 35 and len(tc) > 7, \
        (len(arm), len(ft), len(ten), len(tc))
    assert len(cam) >= 2 and cam[-1].data.shape == (480, 640) and cam[-1].data.dtype == np.float32
    assert [m.seq for m in arm] == sorted(m.seq for m in arm)
    assert len(arm[-1].q) == 6 and arm[-1].safety_mode == "normal"


def test_out_of_limit_commands_refused(node: Bus) -> None:
    st = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    bad = list(st.q)
    bad[2] = 4.0  # elbow limit is +-pi
    with pytest.raises(LimitViolation, match="elbow_joint"):
        node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[2.0], waypoints=[bad]),
                  MoveJointsReply, timeout=5)
    fast = list(st.q)
    fast[0] += 1.5
    with pytest.raises(LimitViolation, match="rad/s"):
        node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[0.2], waypoints=[fast]),
                  MoveJointsReply, timeout=5)
    with pytest.raises(ValidationFailed, match="vacuum gripper"):
        node.call(keys.rpc("test", "toolchanger", "vacuum"), VacuumRequest(on=True), ToolChangerState, timeout=5)
    with pytest.raises(ValidationFailed, match="screwdriver"):
        node.call(keys.rpc("test", "toolchanger", "screwdriver_run"), ScrewdriverRunRequest(), ScrewdriverRunReply,
                  timeout=5)


def test_move_joints_executes(node: Bus) -> None:
    st = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    goal = np.array(st.q) + [0.1, -0.05, 0.05, 0.0, 0.1, 0.2]
    rep = node.call(keys.rpc("test", "arm", "move_joints"),
                    MoveJointsRequest(times=[1.0], waypoints=[goal.tolist()], wait=True), MoveJointsReply, timeout=20)
    assert np.abs(np.array(rep.q_final) - goal).max() < 2e-3
    node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[1.0], waypoints=[st.q], wait=True),
              MoveJointsReply, timeout=20)


def test_watchdog_stops_arm_when_servo_stream_stops(node: Bus) -> None:
    st = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    q0 = np.array(st.q)
    key = keys.arm_servo("test")
    lease = node.call(keys.rpc("test", "arm", "acquire_lease"), AcquireLeaseRequest(holder="watchdog-test", ttl_s=5.0),
                      LeaseReply, timeout=5)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.6:  # stream at ~125 Hz, joint 0 moving at 0.3 rad/s
        t = time.monotonic() - t0
        node.publish(key, ServoTarget(q=(q0 + [0.3 * t, 0, 0, 0, 0, 0]).tolist(), dq=[0.3, 0, 0, 0, 0, 0],
                                      lease=lease.token))
        time.sleep(0.008)
    moving = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    assert moving.robot_mode == "moving" and abs(moving.dq[0]) > 0.1, moving
    time.sleep(0.8)  # the stream stopped; watchdog (0.1 s) + braking
    st2 = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    assert st2.robot_mode == "idle" and np.abs(st2.dq).max() < 0.01, st2
    assert st2.q[0] - q0[0] < 0.3 * 0.6 + 0.1  # it did not keep going
    node.call(keys.rpc("test", "arm", "release_lease"), ReleaseLeaseRequest(token=lease.token), Ack, timeout=5)
    node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[1.5], waypoints=[q0.tolist()], wait=True),
              MoveJointsReply, timeout=20)


def test_safety_state_stops_the_arm(node: Bus) -> None:
    st = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    q0 = list(st.q)
    goal = (np.array(q0) + [0.4, 0, 0, 0, 0, 0]).tolist()
    node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[3.0], waypoints=[goal]),
              MoveJointsReply, timeout=5)
    time.sleep(0.5)
    node.publish(keys.safety("test"), SafetyState(stop=True, zone_clear=False, reason="person in zone"))
    time.sleep(0.5)
    s = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    assert s.safety_mode == "protective_stop" and np.abs(s.dq).max() < 0.01
    assert abs(s.q[0] - goal[0]) > 0.1  # stopped short of the goal
    with pytest.raises(SafetyStop):
        node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[2.0], waypoints=[q0]),
                  MoveJointsReply, timeout=5)
    with pytest.raises(SafetyStop, match="not clear"):
        node.call(keys.rpc("test", "arm", "reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
    node.publish(keys.safety("test"), SafetyState(stop=False, zone_clear=True))
    time.sleep(0.3)
    node.call(keys.rpc("test", "arm", "reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
    node.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[2.0], waypoints=[q0], wait=True),
              MoveJointsReply, timeout=20)


def test_bad_request_payload_is_refused_not_fatal(node: Bus) -> None:
    with pytest.raises(Exception):  # noqa: B017 - wrong schema on the RPC key: an error reply, node keeps running
        node.call(keys.rpc("test", "arm", "move_joints"), ProtectiveStopRequest(), MoveJointsReply, timeout=5)
    node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)


def test_sim_controls(node: Bus) -> None:
    from drivers.api import (
        GetGroundTruthRequest,
        GroundTruthReply,
        ModulePinOffsetsReply,
        ModulePinOffsetsRequest,
        RandomizeEpisodeReply,
        RandomizeEpisodeRequest,
    )

    a = node.call(keys.rpc("test", "sim", "get_ground_truth"), GetGroundTruthRequest(), GroundTruthReply, timeout=5)
    b = node.call(keys.rpc("test", "sim", "randomize_episode"), RandomizeEpisodeRequest(), RandomizeEpisodeReply,
                  timeout=5)
    assert {"door", "module", "screw_1", "stator", "person", "coil_frame_M1"} <= set(a.poses)
    assert not np.allclose(a.poses["module"], b.poses["module"])
    pins = node.call(keys.rpc("test", "sim", "module_pin_offsets"), ModulePinOffsetsRequest(), ModulePinOffsetsReply,
                     timeout=5)
    assert len(pins.offsets_mm) == 2 and not pins.mounted


def test_mount_and_unmount_over_the_bus(node: Bus) -> None:
    from drivers.api import MountRequest, UnmountRequest

    st = node.call(keys.rpc("test", "toolchanger", "mount"), MountRequest(tool="winding_nozzle", duration_s=1.5),
                   ToolChangerState, timeout=60)
    assert st.locked and st.tool == "winding_nozzle"
    arm = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    assert arm.tool == "winding_nozzle"
    st = node.call(keys.rpc("test", "toolchanger", "unmount"), UnmountRequest(duration_s=1.5), ToolChangerState,
                   timeout=60)
    assert not st.locked and st.tool is None


def test_operator_demonstration_over_the_bus(node: Bus) -> None:
    from drivers.api import (
        DemonstrateReply,
        DemonstrateRequest,
        DemonstrateWindingReply,
        DemonstrateWindingRequest,
        FreedriveRequest,
    )

    node.call(keys.rpc("test", "arm", "freedrive"), FreedriveRequest(enable=True), Ack, timeout=5)
    states: list[ArmState] = []
    sub = node.subscribe(keys.arm_state("test"), ArmState, states.append)
    rep = node.call(keys.rpc("test", "operator", "demonstrate"),
                    DemonstrateRequest(subject="carol", duration_s=3.0, seed=2), DemonstrateReply, timeout=60)
    sub.close()
    node.call(keys.rpc("test", "arm", "freedrive"), FreedriveRequest(enable=False), Ack, timeout=5)
    assert rep.samples >= 0.9 * 3.0 * 125 and rep.q.shape == (rep.samples, 6)
    assert sum(s.robot_mode == "freedrive" for s in states) > 0.5 * len(states)
    moved = np.ptp(np.array([s.q for s in states]), axis=0).max()
    assert moved > 0.1  # the operator's hand moved the arm, and the stream shows it
    wrep = node.call(keys.rpc("test", "operator", "demonstrate_winding"),
                     DemonstrateWindingRequest(poles=[3, 8], duration_s=3.0, seed=1), DemonstrateWindingReply,
                     timeout=60)
    assert wrep.xyz.shape == (wrep.samples, 3) and wrep.entry_points.shape == (2, 2)
    st = node.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
    node.call(keys.rpc("test", "arm", "move_joints"),
              MoveJointsRequest(times=[3.0], waypoints=[[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0]], wait=True),
              MoveJointsReply, timeout=30)
    assert st.robot_mode != "freedrive"


def test_the_arm_stops_when_a_job_process_dies_mid_motion(tmp_path) -> None:
    """A process named in ``stop_on_loss`` losing its liveliness token mid-motion stops the arm (latched:
    the job's resume resets it), and the move it was waiting for fails instead of passing for arrived."""
    from drivers.api import FollowTrajectoryReply, FollowTrajectoryRequest

    with drivers_node(tmp_path, {"arm": "sim://ur10"}, {"safety_timeout_s": 0.0, "stop_on_loss": ["planner"]}) as bus:
        planner = Bus.open(bus_cfg(bus), cell="test", process="planner")
        st = bus.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
        q0 = np.array(st.q)
        t = np.linspace(0.0, 4.0, 41)
        q = q0 + np.outer(t / 4.0, [0.6, -0.3, 0.3, 0.0, 0.3, 0.5])
        planner.call(keys.rpc("test", "arm", "follow_trajectory"), FollowTrajectoryRequest(t=t, q=q, holder="planner"),
                     FollowTrajectoryReply, timeout=5)
        speeds: list[tuple[float, float]] = []
        bus.subscribe(keys.arm_state("test"), ArmState, lambda m: speeds.append((time.monotonic(), max(map(abs, m.dq)))))
        assert wait_until(lambda: bool(speeds) and speeds[-1][1] > 0.05, 5.0, 0.01), "the goal never moved the arm"
        t_lost = time.monotonic()
        planner.close()  # its token goes, as a killed process's does
        assert wait_until(lambda: speeds[-1][0] > t_lost and speeds[-1][1] < 0.01, 3.0, 0.01), "the arm kept moving"
        st = bus.call(keys.rpc("test", "arm", "state"), GetStateRequest(), ArmState, timeout=5)
        assert st.safety_mode == "protective_stop"
        assert np.abs(np.array(st.q) - q[-1]).max() > 0.05, "stopped short of the goal's end"
        with pytest.raises(SafetyStop, match="planner was lost mid-motion"):
            bus.call(keys.rpc("test", "arm", "move_joints"), MoveJointsRequest(times=[1.0], waypoints=[q0.tolist()]),
                     MoveJointsReply, timeout=5)
        bus.call(keys.rpc("test", "arm", "reset_protective_stop"), ResetProtectiveStopRequest(), Ack, timeout=5)
        rep = bus.call(keys.rpc("test", "arm", "move_joints"),
                       MoveJointsRequest(times=[2.0], waypoints=[q0.tolist()], wait=True), MoveJointsReply, timeout=20)
        assert np.abs(np.array(rep.q_final) - q0).max() < 2e-3


def bus_cfg(bus: Bus):
    from shared.settings import ZenohConfig

    return ZenohConfig(mode="client", connect=bus.endpoints, multicast_scouting=False)

