"""The CANopen tool-changer backend against its CANopen emulator (a canopen LocalNode on the shipped EDS),
backed by the sim: in-process on python-can's virtual bus, across processes on python-can's slcan
interface over a pty pair (``flexcell emulate toolchanger --pty``)."""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from drivers.registry import open_device
from drivers.sim.world import World
from drivers.testing import check_backend
from drivers.toolchanger.can_emulator import CanToolChangerEmulator
from drivers.toolchanger.protocol import EDS, PRODUCT_CODE, VENDOR_ID
from drivers.toolchanger.toolchanger_can import CanToolChanger
from drivers.toolchanger.toolchanger_sim import SimToolChanger
from shared.errors import ConfigError, DeviceError, ValidationFailed

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def emulated():
    world = World(seed=4)
    sim = SimToolChanger("sim://toolchanger", world=world).connect()
    chan = f"tc-{uuid.uuid4().hex[:8]}"
    emu = CanToolChangerEmulator(sim, chan, 0x21)
    yield world, chan, emu
    emu.close()
    sim.close()
    world.close()


def test_eds_describes_a_cia401_device() -> None:
    import canopen

    od = canopen.import_od(str(EDS), 0x21)
    assert od[0x1000].default & 0xFFFF == 401, "device type: the CiA 401 profile"
    assert (od[0x1018][1].default, od[0x1018][2].default) == (VENDOR_ID, PRODUCT_CODE)
    assert od[0x1800][1].default == 0x180 + 0x21 and od[0x1400][1].default == 0x200 + 0x21
    assert [od[0x1A00][i].default >> 16 for i in range(1, 6)] == [0x6000, 0x6000, 0x6401, 0x6401, 0x6401]
    assert od[0x1600][1].default == 0x62000108


def test_can_backend_conforms(emulated) -> None:
    world, chan, emu = emulated
    report = check_backend(f"can://virtual/{chan}?node=0x21", make=lambda a: CanToolChanger(a), advance=world.advance)
    assert report.ok, "\n".join(report.failures)
    assert emu.commands >= 2 and emu.tpdos_sent > 3


def test_registry_opens_can_backend_and_runs_nmt(emulated) -> None:
    _world, chan, emu = emulated
    assert emu.node.nmt.state == "PRE-OPERATIONAL", "a CiA 301 device boots pre-operational"
    with open_device(f"can://virtual/{chan}?node=0x21&heartbeat_ms=50") as tc:
        assert isinstance(tc, CanToolChanger) and emu.operational
        assert tc.identity["vendor_id"] == VENDOR_ID and tc.identity["product_code"] == PRODUCT_CODE
        assert emu.node.sdo[0x1017].raw == 50, "the master set the producer heartbeat time by SDO"
        st = tc.lock()
        assert st.locked and emu.commands >= 1
        with pytest.raises(ValidationFailed, match="vacuum gripper"):
            tc.vacuum(True)  # no vacuum gripper mounted: refused before anything is sent
    end = time.monotonic() + 2.0  # the NMT command is a broadcast frame: the node acts on it when it arrives
    while emu.node.nmt.state != "PRE-OPERATIONAL" and time.monotonic() < end:
        time.sleep(0.01)
    assert emu.node.nmt.state == "PRE-OPERATIONAL", "close stops the PDOs (NMT pre-operational)"


def test_device_refusal_comes_back_as_emcy(emulated) -> None:
    _world, chan, emu = emulated
    with CanToolChanger(f"can://virtual/{chan}?node=0x21") as tc:
        from drivers.toolchanger.protocol import Out

        with pytest.raises(ValidationFailed, match="refused VACUUM: tool not mounted"):
            tc._send_vacuum(True)  # bypass the base class's check: the device itself refuses
        assert emu.refusals == [(int(Out.VACUUM), 1)]


def test_heartbeat_loss_is_a_device_error(emulated) -> None:
    _world, chan, emu = emulated
    with CanToolChanger(f"can://virtual/{chan}?node=0x21&heartbeat_ms=50&status_timeout_s=0.3") as tc:
        tc.state()
        emu.node.nmt.stop_heartbeat()
        emu._stop.set()  # and its TPDOs: the node is gone
        time.sleep(0.5)
        with pytest.raises(DeviceError, match="no TPDO|heartbeat stopped"):
            tc.state()


def test_wrong_node_times_out(emulated) -> None:
    _world, chan, _emu = emulated
    tc = CanToolChanger(f"can://virtual/{chan}?node=0x22", timeout_s=0.3)
    with pytest.raises(DeviceError, match="no answer from node 0x22 to an SDO read of the identity object 0x1018"):
        tc.connect()


def test_address_checks() -> None:
    with pytest.raises(ConfigError, match="node= option is required"):
        CanToolChanger("can://virtual/x")
    with pytest.raises(ConfigError, match="1..127"):
        CanToolChanger("can://virtual/x?node=300")
    with pytest.raises(ConfigError, match="did you mean 'node'"):
        CanToolChanger("can://virtual/x?nod=3")
    tc = CanToolChanger("can://slcan/dev/ttyACM0?node=0x21")
    assert (tc.interface, tc.channel) == ("slcan", "/dev/ttyACM0")
    tc = CanToolChanger("can://socketcan/can0?node=33")
    assert (tc.interface, tc.channel, tc.options["node"]) == ("socketcan", "can0", 0x21)


# ------------------------------------------------------------------------------------ across processes


class _EmulatorProcess:
    def __init__(self, *args: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "emulate", "toolchanger", "--pty",
                                      *args], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True)
        assert self.proc.stdout is not None
        self.path = _first_line(self.proc, "/dev/")
        if not self.path.startswith("/dev/"):
            self.close()
            raise AssertionError(f"emulator did not start: {self.path!r}")

    def close(self) -> str:
        self.proc.terminate()
        try:
            out, _ = self.proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        return out or ""


@pytest.fixture
def emulator_process():
    e = _EmulatorProcess("--node", "0x21")
    yield e
    e.close()


def test_canopen_master_reads_identity_and_sees_heartbeat_over_slcan(emulator_process) -> None:
    """The canopen package as the master, on python-can's slcan interface, against the emulator process."""
    import canopen

    net = canopen.Network()
    net.connect(interface="slcan", channel=emulator_process.path, bitrate=500000)
    try:
        node = canopen.RemoteNode(0x21, str(EDS))
        net.add_node(node)
        assert node.sdo[0x1018][1].raw == VENDOR_ID and node.sdo[0x1018][2].raw == PRODUCT_CODE
        assert node.sdo[0x1000].raw & 0xFFFF == 401
        assert node.sdo[0x1008].raw == "flexcell tool changer"
        beats: list[tuple[float, int]] = []
        node.nmt.add_heartbeat_callback(lambda state: beats.append((time.monotonic(), state)))
        node.sdo[0x1017].raw = 100
        node.nmt.wait_for_heartbeat(timeout=2.0)
        assert node.nmt.state == "PRE-OPERATIONAL"
        time.sleep(0.55)
        node.nmt.state = "OPERATIONAL"
        got = threading.Event()
        node.tpdo.read(from_od=True)
        node.tpdo[1].add_callback(lambda m: got.set())
        assert got.wait(1.0), "TPDO1 once OPERATIONAL"
        time.sleep(0.3)
        assert node.nmt.state == "OPERATIONAL"
        periods = [b[0] - a[0] for a, b in itertools.pairwise(beats)]
        assert len(beats) >= 6 and all(0.05 < p < 0.2 for p in periods[1:]), periods
        assert beats[-1][1] == 5, "the heartbeat carries NMT state OPERATIONAL"
    finally:
        net.disconnect()


def test_backend_over_slcan_across_processes(emulator_process) -> None:
    with CanToolChanger(f"can://slcan{emulator_process.path}?node=0x21", timeout_s=2.0) as tc:
        st = tc.lock()
        assert st.locked and st.tool_present is False
        st = tc.unlock()
        assert not st.locked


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
