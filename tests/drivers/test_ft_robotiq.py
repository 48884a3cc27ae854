"""The Robotiq FT 300 Modbus-RTU backend against an RTU slave emulator on a pty, fed by the sim."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.ft.ft_robotiq import RobotiqFT
from drivers.ft.ft_sim import SimFT
from drivers.ft.robotiq_protocol import FT300Emulator, crc16, registers_to_wrench, wrench_to_registers
from drivers.registry import open_device
from drivers.sim.world import World
from drivers.testing import check_backend
from shared.errors import DeviceError


def test_crc_and_scaling() -> None:
    from pymodbus.framer.rtu import FramerRTU  # the established implementation as the reference

    for frame in (bytes.fromhex("010400B40006"), bytes.fromhex("0904000000b40006"), bytes(range(40))):
        assert crc16(frame).to_bytes(2, "little") == FramerRTU.compute_CRC(frame).to_bytes(2, "big")
    w = np.array([12.34, -5.0, 300.0, 0.123, -1.5, 0.0])
    assert np.allclose(registers_to_wrench(wrench_to_registers(w)), w, atol=1e-2)


@pytest.fixture
def emulated():
    world = World(seed=5)
    sim = SimFT("sim://ft", world=world).connect()

    def source() -> np.ndarray:
        r = sim.read()
        return np.r_[r.force, r.torque]

    emu = FT300Emulator(source)
    yield world, emu
    emu.close()
    sim.close()
    world.close()


def test_robotiq_backend_conforms(emulated) -> None:
    world, emu = emulated
    report = check_backend(f"robotiq-ft:/{emu.port}?slave=9", make=lambda a: RobotiqFT(a), advance=world.advance)
    assert report.ok, "\n".join(report.failures)
    assert emu.requests > 10 and emu.bad_frames == 0


def test_reads_the_sim_wrench_through_modbus(emulated) -> None:
    world, emu = emulated
    world.data.xfrc_applied[:] = 0
    with open_device(f"robotiq-ft:/{emu.port}") as ft:
        world.advance(0.1)
        # hang 2 kg on the flange: push the world's tool0 body down through a weld-free external force
        import mujoco

        b = mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_BODY, "tool0")
        world.data.xfrc_applied[b, 2] = -19.62
        world.advance(0.05)
        f = ft.read().force
        assert abs(np.linalg.norm(f) - 19.62) < 0.1, f


def test_wrong_slave_is_a_device_error(emulated) -> None:
    _world, emu = emulated
    with pytest.raises(DeviceError):
        RobotiqFT(f"robotiq-ft:/{emu.port}?slave=3", timeout_s=0.3).connect()
