"""The Robotiq FT 300 Modbus-RTU backend against an RTU slave emulator on a pty, fed by the sim."""

from __future__ import annotations

import time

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


@pytest.mark.parametrize("mode", ["stream", "poll"])
def test_robotiq_backend_conforms(emulated, mode: str) -> None:
    world, emu = emulated
    report = check_backend(f"robotiq-ft:/{emu.port}?slave=9&mode={mode}", make=lambda a: RobotiqFT(a),
                           advance=world.advance)
    assert report.ok, "\n".join(report.failures)
    assert (emu.frames_sent if mode == "stream" else emu.requests) > 10 and emu.bad_frames == 0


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
        for _ in range(3):  # the stream's latency is a frame or two (frames carry no time stamp)
            f = ft.read().force
        assert abs(np.linalg.norm(f) - 19.62) < 0.1, f


def test_wrong_slave_is_a_device_error(emulated) -> None:
    _world, emu = emulated
    with pytest.raises(DeviceError):
        RobotiqFT(f"robotiq-ft:/{emu.port}?slave=3", timeout_s=0.3).connect()


# ------------------------------------------------------------------ the FT 300 as its manual describes it


class _Load:
    """A wrench source the test sets."""

    def __init__(self) -> None:
        self.w = np.array([1.5, -2.25, 10.0, 0.1, -0.2, 0.03])

    def __call__(self) -> np.ndarray:
        return self.w.copy()


def test_stream_frames_match_rq_sensor_com() -> None:
    """16 bytes: 0x20 0x4E, six little-endian int16 (1/100 N, 1/1000 N m), CRC-16/MODBUS of the first 14, low first."""
    from drivers.ft.robotiq_protocol import StreamDecoder, encode_frame

    w = np.array([12.34, -5.0, 300.0, 0.123, -1.5, 0.0])
    f = encode_frame(w)
    assert len(f) == 16 and f[:2] == b"\x20\x4e"
    assert int.from_bytes(f[2:4], "little", signed=True) == 1234 and int.from_bytes(f[8:10], "little", signed=True) == 123
    assert int.from_bytes(f[14:16], "little") == crc16(f[:14])
    d = StreamDecoder()
    noise = b"\x00\x20\x01" + f[:7]
    out = d.feed(noise) + d.feed(f[7:] + f + f[:3]) + d.feed(f[3:])
    assert len(out) == 3 and all(np.allclose(o, w, atol=1e-3) for o in out)
    bad = bytearray(f)
    bad[5] ^= 1
    assert d.feed(bytes(bad)) == [] and d.bad_crc == 1


def test_streaming_is_the_default_at_100_hz() -> None:
    load = _Load()
    emu = FT300Emulator(load)
    try:
        with RobotiqFT(f"robotiq-ft:/{emu.port}") as ft:
            assert emu.streaming.is_set() and 16 in emu.function_codes and 3 in emu.function_codes
            assert 4 not in emu.function_codes, "registers 180-185 are read with function 03"
            r = ft.read()
            assert np.allclose(np.r_[r.force, r.torque], load.w, atol=1e-3)
            load.w = np.array([0.0, 0.0, -19.62, 0.0, 0.0, 0.0])
            ft.read()
            bias = ft.zero(samples=5)
            assert np.allclose(bias, load.w, atol=1e-2)
            assert np.allclose(ft.read().force, 0.0, atol=1e-2), "zeroed on the host: the FT 300 has no zero register"
        end = time.monotonic() + 1.0
        while emu.streaming.is_set() and time.monotonic() < end:
            time.sleep(0.01)
        assert not emu.streaming.is_set() and emu.jams == 1, "close jams the stream: Modbus mode for the next client"
        assert emu.bad_frames == 0
    finally:
        emu.close()


def test_stream_rate_from_an_emulator_process() -> None:
    """The sensor's 100 Hz, read by the backend from ``flexcell emulate robotiq-ft`` in its own process (an
    in-process emulator shares the GIL with the reader, so its frames come in bursts on a loaded machine)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "emulate", "robotiq-ft", "--pty", "--load",
                             "1,2,3,0.1,0.2,0.3"], cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/"), path
        with RobotiqFT(f"robotiq-ft:/{path}") as ft:
            ft.read()
            n, f0, t0 = 0, ft.decoder.frames, time.monotonic()
            while time.monotonic() - t0 < 2.0:
                r = ft.read()
                n += 1
            dt = time.monotonic() - t0
            rate, frames = n / dt, (ft.decoder.frames - f0) / dt
            print(f"FT 300 stream: {frames:.1f} frames/s received, {rate:.1f} readings/s")
            assert 90.0 <= frames <= 110.0, f"{frames:.1f} frames/s received, expected the sensor's 100"
            assert rate >= 0.9 * frames, f"{rate:.1f} readings/s of {frames:.1f} frames/s"
            assert np.allclose(r.force, [1, 2, 3], atol=1e-2) and ft.decoder.bad_crc == 0
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_sensor_streaming_from_power_up_is_jammed_at_connect() -> None:
    emu = FT300Emulator(_Load(), stream_at_boot=True)
    try:
        time.sleep(0.1)
        with RobotiqFT(f"robotiq-ft:/{emu.port}?mode=poll") as ft:
            assert ft.jams_sent >= 1 and emu.jams >= 1 and not emu.streaming.is_set()
            assert abs(ft.read().force[2] - 10.0) < 1e-6
    finally:
        emu.close()


def test_pymodbus_fc03_only_slave_read_by_the_backend() -> None:
    """pymodbus's own RTU server as a Robotiq slave that answers function 03 only (no input registers)."""
    import asyncio
    import threading

    from pymodbus import FramerType
    from pymodbus.datastore import ModbusDeviceContext, ModbusSequentialDataBlock, ModbusServerContext
    from pymodbus.server import ModbusSerialServer

    from drivers.modbus_rtu import PtyBridge

    regs = wrench_to_registers(np.array([3.0, -4.0, 25.5, 0.5, -0.25, 1.0]))
    vals = [0] * 600
    vals[180:186] = regs
    hr = ModbusSequentialDataBlock(1, vals)  # pymodbus stores block address 1 as register 0
    ctx = ModbusServerContext(devices={9: ModbusDeviceContext(hr=hr, ir=ModbusSequentialDataBlock(1, [0]))},
                              single=False)
    bridge = PtyBridge()
    loop = asyncio.new_event_loop()
    server_box: dict = {}

    async def serve() -> None:
        server_box["s"] = ModbusSerialServer(ctx, framer=FramerType.RTU, port=bridge.a, baudrate=19200)
        await server_box["s"].serve_forever()

    th = threading.Thread(target=lambda: loop.run_until_complete(serve()), daemon=True)
    th.start()
    try:
        time.sleep(0.3)
        with RobotiqFT(f"robotiq-ft:/{bridge.b}?mode=poll", timeout_s=1.0) as ft:
            r = ft.read()
            assert np.allclose(np.r_[r.force, r.torque], [3.0, -4.0, 25.5, 0.5, -0.25, 1.0], atol=1e-3)
        with pytest.raises(DeviceError, match="function 04"):  # the old FC04 read fails on such a slave
            from drivers.modbus_link import ModbusSerialLink

            link = ModbusSerialLink("probe", bridge.b, 19200, 9, 0.5)
            link.open()
            try:
                link.read_input_registers(180, 6)
            finally:
                link.close()
    finally:
        if "s" in server_box:
            asyncio.run_coroutine_threadsafe(server_box["s"].shutdown(), loop).result(timeout=5)
        th.join(timeout=5)
        bridge.close()


def test_pymodbus_client_against_the_emulator() -> None:
    """pymodbus's client reads 180-185 by FC03 and FC04, starts the stream by FC16; the frames then decode."""
    import serial
    from pymodbus.client import ModbusSerialClient

    from drivers.ft.robotiq_protocol import StreamDecoder

    load = _Load()
    emu = FT300Emulator(load)
    try:
        c = ModbusSerialClient(emu.port, baudrate=19200, timeout=0.5)
        assert c.connect()
        hr = c.read_holding_registers(180, count=6, device_id=9)
        ir = c.read_input_registers(180, count=6, device_id=9)
        assert not hr.isError() and hr.registers == ir.registers == wrench_to_registers(load.w)
        fw = c.read_holding_registers(500, count=3, device_id=9)
        assert (fw.registers[0] >> 8) == ord("F"), "rq_sensor_com identifies the sensor by an 'F' here"
        assert c.read_holding_registers(300, count=2, device_id=9).isError()
        assert not c.write_registers(410, [0x0200], device_id=9).isError()
        c.close()
        with serial.Serial(emu.port, 19200, timeout=0.05) as s:
            d = StreamDecoder()
            frames: list = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5:
                frames += d.feed(s.read(256))
            assert 40 <= len(frames) <= 60 and np.allclose(frames[-1], load.w, atol=1e-3)
            s.write(b"\xff" * 50)
            s.flush()
            time.sleep(0.1)
        assert not emu.streaming.is_set()
    finally:
        emu.close()
