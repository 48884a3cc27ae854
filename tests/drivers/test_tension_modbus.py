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
        with pytest.raises(DeviceError, match="outside -1..200"):
            ts.read()
    with pytest.raises(DeviceError, match=r"expected 5 input registers \(function 04\) from 0"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=4&register=0", timeout_s=0.3).connect()
    with pytest.raises(DeviceError, match="slave 9"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=9&register=100", timeout_s=0.3).connect()
    with pytest.raises(ConfigError, match="slave id 1..247"):
        ModbusTension(f"modbus-tension:/{emu.port}?slave=300")
    with pytest.raises(ConfigError, match="resolution_n"):
        ModbusTension(f"modbus-tension:/{emu.port}?resolution_n=-1")


# ------------------------------------------------------------------------------- register maps, zero band


MAPS = [
    {},  # the documented default: FC04, int32 high word first, 0.001 N, status +2, encoder +3
    {"function": "3", "register": "40", "type": "float32", "word_order": "little", "scale": "1", "status": "none",
     "encoder": "none"},
    {"function": "3", "register": "7", "type": "int16", "scale": "0.01", "offset": "-0.5", "status": "1",
     "break_bit": "3", "overload_bit": "none", "encoder": "2", "m_per_count": "0.001"},
    {"type": "uint32", "word_order": "little", "scale": "0.0001", "status": "4", "encoder": "2"},
]


@pytest.mark.parametrize("opts", MAPS, ids=["default", "float32-fc03-little", "int16-offset", "uint32-little"])
def test_register_maps_from_the_address(opts: dict) -> None:
    from drivers.tension.modbus_protocol import load_map

    m = load_map(None, opts)
    feed = {"v": (6.25, False, 1.5)}
    emu = TensionTransmitterEmulator(lambda: feed["v"], slave=2, register_map=m)
    try:
        q = "&".join(f"{k}={v}" for k, v in opts.items())
        with ModbusTension(f"modbus-tension:/{emu.port}?slave=2&{q}") as ts:
            r = ts.read()
            assert abs(r.tension_n - 6.25) < 0.011 and r.state != "broken"
            if m.encoder is not None:
                assert abs(r.wire_out_m - 1.5) < 1e-3
            if m.status is not None and m.break_bit is not None:
                feed["v"] = (6.25, True, 1.5)
                assert ts.read().state == "broken"
        assert set(emu.function_codes) == {m.function}, "the map's function code, and only that one"
    finally:
        emu.close()


def test_register_map_from_a_toml_file_with_address_overrides(tmp_path) -> None:
    from drivers.tension.modbus_protocol import load_map

    f = tmp_path / "amp.toml"
    f.write_text('[tension_map]\nfunction = 3\nregister = 12\ntype = "float32"\nscale = 1.0\nencoder = 4\n')
    m = load_map(str(f), {"word_order": "little"})
    assert (m.function, m.start, m.type, m.word_order, m.encoder) == (3, 12, "float32", "little", 4)
    emu = TensionTransmitterEmulator(lambda: (3.5, False, 0.25), slave=1, register_map=m)
    try:
        with ModbusTension(f"modbus-tension:/{emu.port}?map={f}&word_order=little") as ts:
            assert ts.map == m and abs(ts.read().tension_n - 3.5) < 1e-6
    finally:
        emu.close()
    with pytest.raises(ConfigError, match="overlap"):
        load_map(None, {"status": "1"})  # the int32 tension spans +0 and +1
    with pytest.raises(ConfigError, match="type"):
        ModbusTension("modbus-tension://dev/ttyUSB1?type=int64")
    with pytest.raises(ConfigError, match="no such file"):
        ModbusTension(f"modbus-tension://dev/ttyUSB1?map={tmp_path / 'missing.toml'}")


def test_a_tared_cell_slightly_below_zero_is_reported_not_fatal(emulated) -> None:
    _world, emu, feed = emulated
    with open_device(f"modbus-tension:/{emu.port}?slave=4&register=100") as ts:
        feed["override"] = (-0.005, False, 0.0)
        r = ts.read()
        assert r.tension_n == 0.0 and r.below_zero and r.raw_tension_n == pytest.approx(-0.005)
        assert r.state == "slack"
        feed["override"] = (0.2, False, 0.0)
        r = ts.read()
        assert not r.below_zero and r.raw_tension_n is None and abs(r.tension_n - 0.2) < 1e-9
