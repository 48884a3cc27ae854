"""The lab cell across three hosts (network namespaces, see conftest.py): isolation, a lab winding, a door
assembly, and the drivers host cut off for 3 s in the middle of a winding (slow: minutes)."""

from __future__ import annotations

import json
import re
import threading
import time
from typing import Any

import pytest

from tests.multihost.netns import ADDRESSES, PORT, ROUTER_HOST, NetnsCell, lab_hosts

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

ROUTER_IP = ADDRESSES[ROUTER_HOST]
PROBE = ("import errno, socket, sys\n"
         "s = socket.socket(); s.settimeout(3)\n"
         "try:\n    s.connect((sys.argv[1], int(sys.argv[2]))); print('connected')\n"
         "except OSError as e:\n    print(errno.errorcode.get(e.errno, str(e)))\n")


def connect(cell: NetnsCell, host: str, addr: str, port: int) -> str:
    """'connected', or the errno name a TCP connect from ``host`` to addr:port ends with."""
    import sys

    return cell.exec(host, sys.executable, "-c", PROBE, addr, str(port), timeout=30).stdout.strip()


def test_each_host_reaches_only_the_router(netns_cell: NetnsCell) -> None:
    cell = netns_cell
    for host in ("robot-pc", "vision-pc"):
        assert cell.routes(host) == [f"{ROUTER_IP} dev eth0 proto kernel scope link src {ADDRESSES[host]}"], \
            cell.routes(host)
        assert connect(cell, host, ROUTER_IP, PORT) == "connected"
        others = [a for h, a in ADDRESSES.items() if h not in (host, ROUTER_HOST)]
        for addr in others:
            assert connect(cell, host, addr, PORT) == "ENETUNREACH", (host, addr)
        # every TCP connection of every process on this host goes to the router and nowhere else
        ss = cell.exec(host, "ss", "-Htn", "state", "established").stdout.split("\n")
        peers = {line.split()[-1] for line in ss if line.strip()}
        assert peers == {f"{ROUTER_IP}:{PORT}"}, (host, peers)
    # every process is up on the host deploy/lab.toml gives it (liveliness seen from the router's host)
    r = cell.flexcell(ROUTER_HOST, "status", "--deploy", str(cell.deploy), "--json", "--wait", "2")
    assert r.returncode == 0, r.stderr
    alive = {x["process"]: x["host"] for x in json.loads(r.stdout) if x["alive"]}
    assert {k: v for k, v in alive.items() if k in lab_hosts()} == lab_hosts(), alive


def lab_winding_via_cli(cell: NetnsCell, path: int, on_event: Any = None) -> dict[str, Any]:
    """`flexcell job submit winding_lab` on the router's host, as an operator types it; then follow the job."""
    r = cell.flexcell(ROUTER_HOST, "job", "submit", "winding_lab", "-p", f"path={path}", "-p", "duration_s=20",
                      "--deploy", str(cell.deploy))
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"queued winding_lab: job (\d+)", r.stdout)
    assert m, r.stdout
    return cell.job(on_event, job_id=int(m.group(1)), timeout=600)


def assert_lab_winding_done(job: dict[str, Any], cell: NetnsCell) -> None:
    assert job["state"] == "done", f"{job['state']}: {job['error']}\n{cell.all_logs()}"
    steps = {s["name"]: s for s in job["steps"]}
    assert steps["track"]["result"]["n_tracked"] > 10
    assert steps["wind"]["result"]["completed"] is True
    assert isinstance(job["result"]["correct"], bool)


def test_lab_winding_across_hosts(netns_cell: NetnsCell) -> None:
    t0 = time.monotonic()
    job = lab_winding_via_cli(netns_cell, 1)
    assert_lab_winding_done(job, netns_cell)
    print(f"lab winding across hosts: {time.monotonic() - t0:.1f} s (cell ready after {netns_cell.ready_s} s)")


def test_door_assembly_across_hosts(netns_cell: NetnsCell) -> None:
    t0 = time.monotonic()
    job = netns_cell.job(submit="door_assembly", params={"item_id": "door-netns"}, timeout=1500)
    assert job["state"] == "done", f"{job['error']}\n{netns_cell.all_logs()}"
    assert job["result"]["passed"], job["result"]
    print(f"door assembly across hosts: {time.monotonic() - t0:.1f} s, result {job['result']}")


def test_drivers_host_cut_off_for_3_s_mid_winding(netns_cell: NetnsCell) -> None:
    """The drivers host's interface down for 3 s once the winding step runs, then up: the job still ends done."""
    cell = netns_cell
    cut: dict[str, float] = {}
    events: list[tuple[float, dict[str, Any]]] = []

    def cut_link() -> None:
        time.sleep(0.5)
        cell.set_link("robot-pc", False)
        cut["down"] = time.monotonic()
        time.sleep(3.0)
        cell.set_link("robot-pc", True)
        cut["up"] = time.monotonic()

    cutter = threading.Thread(target=cut_link, daemon=True)

    def on_event(ev: dict[str, Any]) -> None:
        events.append((time.monotonic(), ev))
        if ev.get("step") == "wind" and ev.get("state") == "running" and not cutter.is_alive() and not cut:
            cutter.start()

    try:
        job = lab_winding_via_cli(cell, 2, on_event)
    finally:
        if cutter.is_alive():
            cutter.join(10)
        cell.set_link("robot-pc", True)  # never leave the host cut off for the tests after this one
    t_down = cut.get("down", 0.0)
    story = [(round(t - t_down, 2), ev) for t, ev in events]
    assert "up" in cut, f"the link was never cut (the job never reached its winding step): {story}"
    assert cut["up"] - cut["down"] >= 3.0
    assert cell.routes("robot-pc") == [f"{ROUTER_IP} dev eth0 proto kernel scope link src {ADDRESSES['robot-pc']}"]
    print("events, s after the cut:", json.dumps(story, default=str))
    assert_lab_winding_done(job, cell)
