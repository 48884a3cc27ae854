"""Run the paper's 5 lab winding paths through the scheduler against the simulated cell rig (all processes
real) and print, per path, the selected vs shown poles, the tracking error and whether the job is correct.

usage (from the repository root): OMP_NUM_THREADS=1 .venv/bin/python -m tests.vision.lab_paths [DIR] [--duration 30] [--paths 1,2,3,4,5] [--safety]

``--safety`` runs vision's safety monitor on the depth camera (the rig has it off): a false stop pauses
the job and is reported with the monitor's reason.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.scheduler import api
from shared.bus import Bus
from shared.messages import ArmState, SafetyState, keys
from shared.settings import load_deployment
from shared.testing_bus import until_answers
from tests.scheduler import cellrig


def call(bus: Bus, method: str, req, timeout: float = 10.0):
    return bus.call(keys.rpc(bus.cell, "scheduler", method), req, api.RPC_METHODS[method][1], timeout=timeout)


def go_home(bus: Bus) -> None:
    """Plan and execute a move to the cell's home configuration with the planning service."""
    from services.planning import api as papi
    from shared.cell import load_cell

    arm: list[ArmState] = []
    sub = bus.subscribe(keys.arm_state(bus.cell), ArmState, arm.append)
    time.sleep(0.5)
    sub.close()
    q_home = [float(v) for v in load_cell().home_q]
    if not arm or max(abs(x - y) for x, y in zip(arm[-1].q, q_home)) < 0.02:
        return
    rpc = papi.RPC_METHODS
    tr = bus.call(keys.rpc(bus.cell, "planning", "plan"), papi.PlanRequest(q_start=list(arm[-1].q), q_goal=q_home),
                  rpc["plan"][1], timeout=60).trajectory
    bus.call(keys.rpc(bus.cell, "planning", "execute"), papi.ExecuteRequest(plan_id=tr.plan_id), rpc["execute"][1],
             timeout=120)
    time.sleep(1.0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", nargs="?", default="/tmp/lab_paths")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--paths", default="1,2,3,4,5")
    ap.add_argument("--safety", action="store_true")
    ap.add_argument("--home-between", action="store_true",
                    help="move the arm home between jobs (out of the cameras' view of the grid)")
    a = ap.parse_args()
    if a.safety:
        for p in cellrig.PROCESSES:
            if p["kind"] == "vision":
                p.update({"depth": "depth", "safety_hz": 10.0})
    paths = [int(p) for p in a.paths.split(",")]
    out = []
    with cellrig.cell(Path(a.dir)) as dep_path:
        dep = load_deployment(dep_path)
        with Bus.open(dep.zenoh, cell=dep.cell.name, process="lab-paths", alive=False) as bus:
            until_answers(lambda: call(bus, "list", api.ListRequest(limit=1), timeout=2), 120)
            time.sleep(5)
            for p in paths:
                if a.home_between:
                    go_home(bus)
                jid = call(bus, "submit", api.SubmitRequest(kind="winding_lab",
                                                            params={"path": p, "duration_s": a.duration})).job_ids[0]
                t_end = time.monotonic() + 600
                while time.monotonic() < t_end:
                    job = call(bus, "show", api.JobRequest(job_id=jid)).job
                    if job.state in ("done", "failed", "paused", "cancelled"):
                        break
                    time.sleep(1)
                steps = {s.name: s.result for s in job.steps}
                row = {"path": p, "state": job.state, "error": job.error, "message": job.message,
                       "track": steps.get("track"), "poles": steps.get("select_poles"), "verify": steps.get("verify")}
                arm: list[ArmState] = []
                sub = bus.subscribe(keys.arm_state(bus.cell), ArmState, arm.append)
                time.sleep(0.5)
                sub.close()
                if arm:
                    row["arm"] = {"tcp_xyz": [round(v, 3) for v in arm[-1].tcp_pose[:3]],
                                  "safety_mode": arm[-1].safety_mode, "tool": arm[-1].tool}
                if job.state == "paused":
                    safety = []
                    sub = bus.subscribe(keys.safety(bus.cell), SafetyState, safety.append)
                    time.sleep(0.5)
                    sub.close()
                    row["safety"] = safety[-1].reason if safety else None
                print(json.dumps(row, default=str), flush=True)
                out.append(row)
                if job.state == "paused":
                    call(bus, "cancel", api.JobRequest(job_id=jid))
    n = sum(bool(r["verify"] and r["verify"].get("correct")) for r in out)
    print(f"CORRECT {n} of {len(out)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
