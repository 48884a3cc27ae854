import os
import signal
import subprocess
import sys
import time

from shared.bus import Bus
from shared.messages import Ack, Ping, ProcessStatus, keys
from shared.processes import EXIT_CONFIG
from shared.settings import ZenohConfig
from shared.testing_bus import REPO, free_port, stop_process, wait_until, write_deployment


def test_up_starts_restarts_and_stops_everything(tmp_path):
    port = free_port()
    dep = write_deployment(tmp_path / "small.toml", port, [
        {"name": "router", "kind": "router"},
        {"name": "hb1", "kind": "heartbeat", "period_s": 0.2},
        {"name": "hb2", "kind": "heartbeat", "period_s": 0.2, "restart": "always"},
    ], cell="up")
    up = subprocess.Popen([sys.executable, "-m", "shared.cli.main", "up", str(dep), "--grace", "3"], cwd=REPO,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        cfg = ZenohConfig(connect=[f"tcp/127.0.0.1:{port}"])
        with Bus.open(cfg, cell="up", process="test", timeout=20) as bus:
            status: dict[str, ProcessStatus] = {}
            bus.subscribe(keys.process_status_all("up"), ProcessStatus, lambda m: status.__setitem__(m.process, m))
            assert bus.wait_for(["router", "hb1", "hb2"], timeout=30) == []
            assert bus.call(keys.rpc("up", "hb1", "ping"), Ping(payload=b"abc"), Ack, timeout=5).detail == "pong 3"
            assert wait_until(lambda: "hb2" in status and status["hb2"].pid, 10)
            victim = status["hb2"].pid
            os.kill(victim, signal.SIGKILL)
            assert wait_until(lambda: status["hb2"].restarts == 1 and status["hb2"].state == "running"
                              and status["hb2"].pid not in (None, victim), 15)
            assert wait_until(lambda: "hb2" in bus.alive(timeout=0.3), 10)
            pids = [s.pid for s in status.values() if s.pid]
        up.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        up.wait(15)
        assert time.monotonic() - t0 < 10
        assert up.returncode == 0
        out = up.stdout.read().decode()  # type: ignore[union-attr]
        assert "[hb1]" in out and "restarted (restart #1)" in out and "all processes stopped" in out
        for pid in pids:
            assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
    finally:
        stop_process(up)


def test_up_refuses_unknown_host_and_bad_kind(tmp_path):
    dep = write_deployment(tmp_path / "d.toml", free_port(), [{"name": "x", "kind": "routr"}])
    r = subprocess.run([sys.executable, "-m", "shared.cli.main", "up", str(dep), "--host", "other"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG and "unknown process kind 'routr'" in r.stderr  # the file, before the host
    dep = write_deployment(tmp_path / "d.toml", free_port(), [{"name": "x", "kind": "heartbeat"}])
    r = subprocess.run([sys.executable, "-m", "shared.cli.main", "up", str(dep), "--host", "other"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG and "no process is assigned to host 'other'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "shared.runner", "--deploy", str(dep), "--process", "y"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_CONFIG and "no process named 'y'" in r.stderr
