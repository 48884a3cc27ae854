"""The launcher under systemd (issue 14 item 4): the shipped unit runs as its own user, hardened, with the
launcher as the one supervisor of the processes (Type=notify, no restart of a configuration error), and the
launcher's switches behave as the unit and README say."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.bus import Bus
from shared.messages import ProcessStatus, keys
from shared.processes import EXIT_CONFIG
from shared.settings import ZenohConfig
from shared.testing_bus import REPO, free_port, stop_process, wait_until, write_deployment

UNIT = REPO / "deploy" / "systemd" / "flexcell@.service"
DROPIN = REPO / "deploy" / "systemd" / "flexcell@robot-pc.service.d" / "devices.conf"


def _parse(path: Path) -> dict[str, dict[str, list[str]]]:
    """A unit file as {section: {key: [values]}} (keys may repeat in systemd units)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out.setdefault(section, {})
            continue
        k, _, v = line.partition("=")
        out[section].setdefault(k.strip(), []).append(v.strip())
    return out


def test_unit_runs_as_its_own_user_hardened_and_supervises_once():
    svc = _parse(UNIT)["Service"]
    one = {k: v[-1] for k, v in svc.items()}
    assert one["User"] == "flexcell" and one["Group"] == "flexcell"
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert "flexcell up /etc/flexcell/lab.toml --host %i" in one["ExecStart"] and "--no-restart" not in one["ExecStart"]
    # systemd restarts the launcher only, and not for a configuration error (the launcher restarts processes)
    assert one["Restart"] == "on-failure" and one["RestartPreventExitStatus"] == str(EXIT_CONFIG)
    assert one["KillMode"] == "mixed"  # SIGTERM to the launcher alone: it stops its processes, router last
    for key, value in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
                       "PrivateDevices": "yes", "LockPersonality": "yes", "CapabilityBoundingSet": "",
                       "SystemCallFilter": "@system-service", "MemoryDenyWriteExecute": "yes",
                       "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6", "StateDirectory": "flexcell"}.items():
        assert one.get(key) == value, (key, one.get(key))
    # the data directory lab.toml names is the unit's state directory, the one writable place
    lab = (REPO / "deploy" / "lab.toml").read_text()
    assert 'data_dir = "/var/lib/flexcell/lab"' in lab
    dev = {k: v for k, v in _parse(DROPIN)["Service"].items()}
    assert dev["PrivateDevices"] == ["no"] and dev["DevicePolicy"] == ["closed"]
    assert {"char-ttyUSB rw", "char-video4linux rw"} <= set(dev["DeviceAllow"])
    assert "AF_CAN" in dev["RestrictAddressFamilies"][-1]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed")
def test_systemd_analyze_verifies_the_unit_and_rates_it_ok(tmp_path):
    exe = Path(sys.executable).parent / "flexcell"  # verify needs an ExecStart that exists on this machine
    text = UNIT.read_text().replace("/opt/flexcell/.venv/bin/flexcell", str(exe if exe.exists() else sys.executable))
    unit = tmp_path / "flexcell@cell-pc.service"
    unit.write_text(text)
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["systemd-analyze", "security", "--offline=true", str(unit)], capture_output=True, text=True,
                       timeout=60)
    last = [ln for ln in r.stdout.splitlines() if "Overall exposure level" in ln]
    assert last, r.stdout + r.stderr
    level = float(last[0].split(":")[1].split()[0])
    assert level < 2.5, last[0]  # systemd's scale: < 2 "OK", 10 "UNSAFE"; the old unit rated 9.6


def test_no_restart_stops_everything_when_a_process_ends_and_notifies_systemd(tmp_path):
    """`flexcell up --no-restart`: READY=1 on $NOTIFY_SOCKET once the processes run; a process killed is not
    restarted, the launcher stops the others and exits with 128 + the signal, after STOPPING=1."""
    port = free_port()
    path = write_deployment(tmp_path / "d.toml", port, [
        {"name": "router", "kind": "router"},
        {"name": "hb", "kind": "heartbeat", "period_s": 0.2, "restart": "always"},
    ], cell="sdnotify")
    sock_path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(sock_path)
    sock.settimeout(60)
    up = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "up", str(path), "--no-restart", "--grace", "3"],
                          cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                          env={**os.environ, "NOTIFY_SOCKET": sock_path})
    try:
        ready = sock.recv(4096).decode()
        assert ready.startswith("READY=1") and "supervising 2 processes" in ready, ready
        status: dict[str, ProcessStatus] = {}
        with Bus.open(ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"]), cell="sdnotify", process="t", timeout=20) as bus:
            bus.subscribe(keys.process_status_all("sdnotify"), ProcessStatus, lambda m: status.__setitem__(m.process, m))
            t_up = time.time_ns()
            assert wait_until(lambda: "hb" in status and status["hb"].pid, 30)
            # the spawn's wall clock, so a scheduler brought up again can tell the process is new
            assert status["hb"].started_ns is not None and status["hb"].started_ns <= t_up
            os.kill(status["hb"].pid, signal.SIGKILL)
            assert sock.recv(4096).decode() == "STOPPING=1"
        up.wait(30)
        out = up.stdout.read().decode()  # type: ignore[union-attr]
        assert up.returncode == 128 + signal.SIGKILL, out
        assert "hb exited with -9; --no-restart: stopping every process" in out and "restarted" not in out, out
    finally:
        sock.close()
        stop_process(up)


def test_without_systemd_notify_is_a_no_op(monkeypatch):
    from shared.launcher import sd_notify

    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert sd_notify("READY=1") is False


def test_python_stack_runs_with_write_xor_execute_memory(tmp_path):
    """MemoryDenyWriteExecute=yes in the unit: the processes' native libraries (numpy, OpenCV, MuJoCo,
    pinocchio, zenoh) must not need writable+executable memory. The kernel's PR_SET_MDWE (Linux >= 6.3)
    applies the same rule to this child; a mapping that needs it fails the child."""
    code = (
        "import ctypes, os, sys\n"
        "libc = ctypes.CDLL(None, use_errno=True)\n"
        "if libc.prctl(65, 1, 0, 0, 0) != 0: sys.exit(77)\n"  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
        "import numpy, cv2, mujoco, pinocchio, zenoh, scipy.linalg\n"
        "from drivers.sim.world import World\n"
        "w = World(); w.step(10)\n"
        "s = zenoh.open(zenoh.Config.from_json5('{mode: \"peer\", listen: {endpoints: [\"tcp/127.0.0.1:0\"]}, "
        "scouting: {multicast: {enabled: false}}}')); s.close()\n"
        "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "MUJOCO_GL": "egl"})
    if r.returncode == 77:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux < 6.3)")
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
