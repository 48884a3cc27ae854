"""UR's most used client library, ur_rtde 1.6 (pip ``ur-rtde``), against ``flexcell emulate ur``.

ur_rtde's ``RTDEReceiveInterface`` has no port argument (it always dials 30004), so each test runs the
emulator on the controller's own ports on a free loopback address 127.x.y.z of its own instead of a free
port on 127.0.0.1. The emulator runs in another process, as a controller would: ur_rtde's constructors
hold the GIL while they block, so a server in the test's own process could not answer them.
"""

from __future__ import annotations

import itertools
import os
import random
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

rtde_receive = pytest.importorskip("rtde_receive")
dashboard_client = pytest.importorskip("dashboard_client")

ROOT = Path(__file__).resolve().parents[2]
PORTS = (29999, 30001, 30002, 30003, 30004)


def _free_loopback_host() -> str:
    """A 127.x.y.z address on which none of the controller's ports is taken."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(50):
        host = f"127.{rng.randrange(1, 255)}.{rng.randrange(0, 255)}.{rng.randrange(2, 255)}"
        socks = []
        try:
            for p in PORTS:
                s = socket.socket()
                socks.append(s)
                s.bind((host, p))
            return host
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free loopback address with the UR ports free")


class Emulator:
    def __init__(self, *args: str) -> None:
        self.host = _free_loopback_host()
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "emulate", "ur", "--host", self.host,
                                      *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        assert self.proc.stdout is not None
        self.address = _first_line(self.proc, "rtde://")
        if not self.address.startswith("rtde://"):
            self.close()
            raise AssertionError(f"emulator did not start: {self.address} {self.proc.stdout.read()}")

    def close(self) -> str:
        self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out or ""


@pytest.fixture
def emu() -> Iterator[Emulator]:
    e = Emulator("--unlock-delay-s", "0.3")
    yield e
    e.close()


DEFAULT_GETTERS = ["getTimestamp", "getTargetQ", "getTargetQd", "getTargetQdd", "getTargetCurrent", "getTargetMoment",
                   "getActualQ", "getActualQd", "getActualCurrent", "getJointControlOutput", "getActualTCPPose",
                   "getActualTCPSpeed", "getActualTCPForce", "getTargetTCPPose", "getTargetTCPSpeed",
                   "getActualDigitalInputBits", "getJointTemperatures", "getActualExecutionTime", "getRobotMode",
                   "getJointMode", "getSafetyMode", "getActualToolAccelerometer", "getSpeedScaling",
                   "getTargetSpeedFraction", "getActualMomentum", "getActualMainVoltage", "getActualRobotVoltage",
                   "getActualRobotCurrent", "getActualJointVoltage", "getActualDigitalOutputBits", "getRuntimeState",
                   "getRobotStatus", "getSafetyStatusBits", "getPayload", "getPayloadCog", "getFtRawWrench"]


def test_rtde_receive_default_variables_at_500_hz(emu: Emulator) -> None:
    r = rtde_receive.RTDEReceiveInterface(emu.host)
    try:
        assert r.isConnected()
        deadline = time.monotonic() + 2.0
        while r.getTimestamp() == 0.0 and time.monotonic() < deadline:
            time.sleep(0.01)
        for g in DEFAULT_GETTERS:  # every default variable arrived and decodes
            v = getattr(r, g)()
            assert v is not None, g
        q = r.getActualQ()
        assert len(q) == 6 and abs(q[1] + 1.5708) < 1e-6, q
        assert r.getRobotMode() == 7 and r.getSafetyMode() == 1  # RUNNING, NORMAL
        assert r.getRobotStatus() & 1, "robot_status_bits: power on"
        assert r.getSafetyStatusBits() & 1, "safety_status_bits: normal mode"
        assert len(r.getActualTCPPose()) == 6 and abs(r.getActualTCPPose()[2]) > 0.01
        # ur_rtde gives Python no per-package hook: sample its latest package every 0.5 ms (harder polling
        # starves its receive thread of the state lock). Every package carries its controller cycle's
        # timestamp (one per 2 ms), so the packages ur_rtde decoded between the first and the last sample
        # are counted from the timestamps: two that arrive within one sample interval (the sender catching
        # up after the machine stalled it) are both decoded but only the second is sampled.
        seen: set[float] = set()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3.0:
            seen.add(r.getTimestamp())
            time.sleep(0.0005)
        wall = time.monotonic() - t0
        ts = sorted(seen)
        pairs = list(itertools.pairwise(ts))
        gaps = [round((b - a) / 0.002) for a, b in pairs]
        assert all(abs((b - a) / 0.002 - g) < 1e-3 for (a, b), g in zip(pairs, gaps, strict=True)), "2 ms grid"
        # the emulator sends every cycle's package, catching up after a stall of its process shorter than
        # 0.5 s (longer ones skip cycles, so a gap of more than 250 cycles is not counted as delivered)
        decoded = 1 + sum(g for g in gaps if g <= 250)
        rate, sampled = decoded / wall, len(ts) / wall
        print(f"ur_rtde RTDEReceiveInterface, {len(DEFAULT_GETTERS)} getters' default variables: {decoded} packages in "
              f"{wall:.2f} s = {rate:.1f} Hz ({sampled:.1f} Hz sampled individually; controller clock advanced "
              f"{ts[-1] - ts[0]:.3f} s)")
        assert rate >= 495.0, f"{rate:.1f} packages/s decoded by ur_rtde, expected >= 495"
        assert sampled >= 250.0, f"only {sampled:.1f} distinct packages/s sampled: most must be seen one by one"
        assert abs((ts[-1] - ts[0]) - wall) < 0.06, "the controller clock runs at wall-clock speed"
    finally:
        r.disconnect()


def test_dashboard_client_calls(emu: Emulator, tmp_path: Path) -> None:
    d = dashboard_client.DashboardClient(emu.host)
    d.connect()
    try:
        assert d.isConnected()
        assert d.polyscopeVersion() == "5.11.0.108249"
        assert d.getSerialNumber() == "20185500001"
        assert d.getRobotModel() == "UR10"
        assert d.isInRemoteControl() is True
        assert "RUNNING" in str(d.robotmode())
        assert "NORMAL" in str(d.safetystatus())
        d.powerOff()
        assert "POWER_OFF" in str(d.robotmode())
        d.powerOn()
        _until(lambda: "IDLE" in str(d.robotmode()), 3.0, "IDLE after power on")
        d.brakeRelease()
        _until(lambda: "RUNNING" in str(d.robotmode()), 3.0, "RUNNING after brake release")
        d.unlockProtectiveStop()
        d.closeSafetyPopup()
        assert "STOPPED" in str(d.programState())
        d.stop()
    finally:
        d.disconnect()


def test_dashboard_load_play_stop(tmp_path: Path) -> None:
    (tmp_path / "hold.urp").write_text("def hold():\n  while True:\n    sync()\n  end\nend\n")
    e = Emulator("--program-dir", str(tmp_path))
    d = dashboard_client.DashboardClient(e.host)
    try:
        d.connect()
        d.loadURP("hold.urp")
        d.play()
        _until(lambda: "PLAYING" in str(d.programState()), 2.0, "PLAYING")
        assert "hold.urp" in str(d.programState()) and d.running()
        d.stop()
        _until(lambda: "STOPPED" in str(d.programState()), 2.0, "STOPPED")
        with pytest.raises(RuntimeError):
            d.loadURP("missing.urp")  # ur_rtde throws on the controller's 'File not found'
    finally:
        d.disconnect()
        e.close()


def _until(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _first_line(proc: subprocess.Popen, prefix: str | tuple[str, ...]) -> str:
    """The emulator's first stdout line (its address or path); log lines on stderr (merged here) are skipped."""
    assert proc.stdout is not None
    for _ in range(100):
        line = proc.stdout.readline()
        if not line:
            return ""
        if line.strip().startswith(prefix):
            return line.strip()
    return ""
