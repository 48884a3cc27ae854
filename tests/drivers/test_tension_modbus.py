"""The Modbus-RTU tension transmitter backend against an RTU slave emulator on a pty, fed by the sim wire."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.registry import open_device
from drivers.sim.world import World
from drivers.tension.modbus_protocol import TensionTransmitterEmulator, decode, encode
from drivers.tension.tension_modbus import ModbusTension
from drivers.tension.tension_sim import SimTension
from drivers.testing import check_backend
from shared.errors import ConfigError, DeviceError


def test_register_encoding_round_trips() -> None:
    for t, broken, over, out in ((0.0, False, False, 0.0), (6.123, False, False, 12.3456), (-2.5, True, True, 0.0),
                                 (150.0, False, True, 400000.0)):
        regs = encode(t, broken, over, out)
        assert all(0 <= r <= 0xFFFF for r in regs) and len(regs) == 5
        t2, b2, o2, out2 = decode(regs)
        assert (round(t2, 3), b2, o2) == (round(t, 3), broken, over) and abs(out2 - out) < 1e-4


@pytest.fixture
def emulated():
    world = World(seed=3)
    sim = SimTension("sim://tension", world=world).connect()
    feed = {"override": None}

    def source() -> tuple[float, bool, float]:
        if feed["override"] is not None:
            return feed["override"]
        r = sim.read()
        return r.tension_n, r.state == "broken", r.wire_out_m

    emu = TensionTransmitterEmulator(source, slave=4, register=100)
    yield world, emu, feed
    emu.close()
    sim.close()
    world.close()


def test_modbus_tension_backend_conforms(emulated) -> None:
    world, emu, _ = emulated
    report = check_backend(f"modbus-tension:/{emu.port}?slave=4&register=100", make=lambda a: ModbusTension(a),
                           advance=world.advance)
    assert report.ok, "\n".join(report.failures)
    assert emu.requests > 3 and emu.bad_frames == 0


def test_reads_the_sim_wire_through_modbus_and_latches_a_break(emulated) -> None:
    world, emu, feed = emulated
    with open_device(f"modbus-tension:/{emu.port}?slave=4&register=100") as ts:
        wire = world.wire
        wire.clamp(np.array([0.4, -0.6, 0.85]), np.array([0.4, -0.6, 0.95]))
        wire.update(np.array([0.4, -0.6, 0.951]), 0.002)  # a 1 mm pull on the clamped wire
        want = wire.tension
        assert want > 0.1
        r = ts.read()
        assert abs(r.tension_n - want) <= 0.001 and r.state in ("slack", "in_range", "over_limit")
        feed["override"] = (0.0, True, 1.0)  # the transmitter raises its wire-break alarm once
        assert ts.read().state == "broken"
        feed["override"] = (3.0, False, 1.0)
        assert ts.read().state == "broken", "a break stays latched until the driver is reconnected"


def test_bad_stream_and_bad_addresses_are_clear_errors(emulated) -> None:
    _world, emu, feed = emulated
    with open_device(f"modbus-tension:/{emu.port}?slave=4&register=100") as ts:
        feed["override"] = (-5.0, False, 0.0)  # an amplifier that was never zeroed
        with pytest.raises(DeviceError, match="outside 0"):
            ts.read()
    with pytest.raises(DeviceError, match="expected 5 input registers from 0"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=4&register=0", timeout_s=0.3).connect()
    with pytest.raises(DeviceError, match="slave 9"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=9&register=100", timeout_s=0.3).connect()
    with pytest.raises(ConfigError, match="slave id 1..247"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=300")
    with pytest.raises(ConfigError, match="resolution_n"):
        ModbusTension(f"modbus-tension:/{emu.port}?resolution_n=-1")
