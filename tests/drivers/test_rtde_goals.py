"""A trajectory goal on the real-arm path: the controller steps with each 500 Hz RTDE package from the UR
emulator and answers with that cycle's servoj target (as the UR driver streams servoj next to the robot)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.arm.arm_rtde import RtdeArm
from drivers.arm.trajectory import Goal
from drivers.arm.ur_emulator import UrEmulator


@pytest.fixture
def arm() -> Iterator[tuple[RtdeArm, UrEmulator]]:
    with UrEmulator(unlock_delay_s=0.3) as emu:
        a = RtdeArm(emu.address, timeout_s=2.0)
        a.connect()
        try:
            yield a, emu
        finally:
            a.close()


def _min_jerk(q0: np.ndarray, dq: list[float], T: float, n: int = 150) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, T, n)
    s = t / T
    return t, q0 + (10 * s**3 - 15 * s**4 + 6 * s**5)[:, None] * np.asarray(dq)


def test_a_trajectory_goal_runs_on_the_rtde_cycle(arm: tuple[RtdeArm, UrEmulator]) -> None:
    a, emu = arm
    q0 = a.read_state().q
    t, q = _min_jerk(q0, [0.3, -0.2, 0.2, 0.0, 0.1, 0.3], 1.5)
    gid = a.follow_trajectory(Goal(t=t, q=q))
    time.sleep(0.3)
    assert a.read_state().robot_mode == "moving"
    res = a.wait_trajectory(gid, timeout=10.0)
    assert res is not None and res.outcome == "succeeded", res
    assert res.final_error_rad < 0.02 and res.tracking_error_max_rad < 0.05
    assert np.abs(np.asarray(emu.model.q) - q[-1]).max() < 0.02
    deadline = time.monotonic() + 2.0
    while a.read_state().robot_mode != "idle" and time.monotonic() < deadline:
        time.sleep(0.02)
    assert a.read_state().robot_mode == "idle"


def test_a_protective_stop_pauses_the_goal_and_it_resumes(arm: tuple[RtdeArm, UrEmulator]) -> None:
    a, emu = arm
    q0 = a.read_state().q
    t, q = _min_jerk(q0, [0.6, 0, 0, 0, 0, 0], 3.0)
    gid = a.follow_trajectory(Goal(t=t, q=q))
    time.sleep(1.0)
    a.protective_stop("person in zone")
    time.sleep(0.5)
    fb = a.controller.feedback()
    assert fb is not None and fb.state == "paused" and "person in zone" in fb.reason
    stopped = np.asarray(emu.model.q).copy()
    time.sleep(0.3)
    assert np.abs(np.asarray(emu.model.q) - stopped).max() < 1e-3  # it stays stopped
    a.reset_protective_stop()
    a.resume_trajectory(gid)
    res = a.wait_trajectory(gid, timeout=15.0)
    assert res is not None and res.outcome == "succeeded" and res.pauses == 1, res
    assert np.abs(np.asarray(emu.model.q) - q[-1]).max() < 0.02


def test_a_driver_process_for_a_real_arm_does_not_import_mujoco() -> None:
    import subprocess
    import sys

    code = ("import sys; import drivers.node, drivers.arm.arm_rtde, drivers.arm.trajectory; "
            "print('mujoco' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
