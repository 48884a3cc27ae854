"""The CAN tool-changer backend against an emulator on a python-can virtual bus, backed by the sim."""

from __future__ import annotations

import uuid

import pytest

from drivers.registry import open_device
from drivers.sim.world import World
from drivers.testing import check_backend
from drivers.toolchanger.can_emulator import CanToolChangerEmulator
from drivers.toolchanger.protocol import Cmd, decode_command, decode_status, encode_command, encode_status
from drivers.toolchanger.toolchanger_can import CanToolChanger
from drivers.toolchanger.toolchanger_sim import SimToolChanger
from shared.errors import ConfigError, DeviceError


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


def test_protocol_round_trip() -> None:
    assert decode_command(encode_command(Cmd.SCREW_RUN, 120, 1500)) == (5, 120, 1500)
    s = decode_status(encode_status(True, True, True, False, True, "screwdriver", 0.5, 1.234, 12.3, 7))
    assert s["locked"] and s["tool_present"] and s["screwdriver_running"] and not s["part_held"]
    assert s["tool"] == "screwdriver" and abs(s["screwdriver_torque_nm"] - 1.234) < 1e-3 and s["counter"] == 7
    with pytest.raises(ValueError, match="8-byte"):
        decode_status(b"\x00\x01")


def test_can_backend_conforms(emulated) -> None:
    world, chan, _emu = emulated
    report = check_backend(f"can://virtual/{chan}?node=0x21", make=lambda a: CanToolChanger(a), advance=world.advance)
    assert report.ok, "\n".join(report.failures)


def test_registry_opens_can_backend(emulated) -> None:
    _world, chan, emu = emulated
    with open_device(f"can://virtual/{chan}?node=0x21") as tc:
        assert isinstance(tc, CanToolChanger)
        st = tc.lock()
        assert st.locked and emu.commands >= 2  # status request + lock went over the bus


def test_wrong_node_times_out(emulated) -> None:
    _world, chan, _emu = emulated
    tc = CanToolChanger(f"can://virtual/{chan}?node=0x22", timeout_s=0.3)
    with pytest.raises(DeviceError, match="no answer"):
        tc.connect()


def test_address_checks() -> None:
    with pytest.raises(ConfigError, match="node= option is required"):
        CanToolChanger("can://virtual/x")
    with pytest.raises(ConfigError, match="1..127"):
        CanToolChanger("can://virtual/x?node=300")
    with pytest.raises(ConfigError, match="did you mean 'node'"):
        CanToolChanger("can://virtual/x?nod=3")
