"""The scheduler as a real process over a real router: RPCs, JobEvents, SIGKILL + restart, safety stop, CLI."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.scheduler import api
from shared.bus import Bus
from shared.errors import NotFound, SafetyStop, ValidationFailed
from shared.messages import JobEvent, SafetyState, keys
from shared.settings import load_deployment
from shared.testing_bus import rpc_caller, start_process, stop_process, wait_until

ROOT = Path(__file__).resolve().parents[2]
CELL = "schedtest"


call = rpc_caller("scheduler", api.RPC_METHODS, timeout=5.0)


@pytest.fixture
def deployment(deployment_with) -> Path:
    # real processes (killed and restarted) on the session's router: the test restarts the scheduler, not it
    return deployment_with([{"name": "scheduler", "kind": "scheduler", "poll_s": 0.05}], cell=CELL, shared_router=True)


def wait_state(bus: Bus, job_id: int, state: str, timeout: float = 20.0) -> api.JobInfo:
    last = {}

    def check() -> bool:
        try:
            last["job"] = call(bus, "show", api.JobRequest(job_id=job_id)).job
        except Exception as exc:  # noqa: BLE001 - the process may be starting
            last["err"] = exc
            return False
        return last["job"].state == state

    assert wait_until(check, timeout, 0.1), f"job {job_id} never became {state}: {last}"
    return last["job"]


def test_scheduler_process_kill_restart_resume_and_safety(deployment: Path) -> None:
    dep = load_deployment(deployment)
    events: list[JobEvent] = []
    proc = start_process(deployment, "scheduler")
    try:
        with Bus.open(dep.zenoh, cell=CELL, process="test", alive=False) as bus:
            bus.subscribe(keys.job_events(CELL), JobEvent, events.append)
            assert wait_until(lambda: _answers(bus), 30, 0.2), "scheduler process did not come up"
            with pytest.raises(ValidationFailed, match="unknown job kind 'wiat'.*did you mean 'wait'"):
                call(bus, "submit", api.SubmitRequest(kind="wiat"))
            with pytest.raises(NotFound):
                call(bus, "show", api.JobRequest(job_id=77))
            ids = call(bus, "submit", api.SubmitRequest(kind="wait", params={"steps": 3, "seconds": 0.5})).job_ids
            ids += call(bus, "submit", api.SubmitRequest(kind="wait", params={"steps": 1, "seconds": 0.0})).job_ids
            assert ids == [1, 2]
            assert wait_until(lambda: call(bus, "show", api.JobRequest(job_id=1)).job.step_index >= 1, 20, 0.05)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
            proc = start_process(deployment, "scheduler")
            job = wait_state(bus, 1, "interrupted")
            assert job.current_step == "wait_2"
            assert call(bus, "show", api.JobRequest(job_id=2)).job.state == "queued"
            listed = call(bus, "list", api.ListRequest()).jobs
            assert [j.id for j in listed] == [2, 1]
            call(bus, "resume", api.JobRequest(job_id=1))
            wait_state(bus, 1, "running")
            time.sleep(0.2)
            bus.publish(keys.safety(CELL), SafetyState(stop=True, zone_clear=False, reason="person in zone"))
            job = wait_state(bus, 1, "paused", timeout=5)
            assert "person in zone" in job.message
            with pytest.raises(SafetyStop, match="not clear"):
                call(bus, "resume", api.JobRequest(job_id=1))
            bus.publish(keys.safety(CELL), SafetyState(stop=False, zone_clear=True))
            assert wait_until(lambda: _resume_ok(bus, 1), 5, 0.1)
            wait_state(bus, 2, "done")
            job = call(bus, "show", api.JobRequest(job_id=1)).job
            assert job.state == "done" and job.result["waited_s"] >= 1.4
            assert [s.attempts for s in job.steps][:2] == [1, 3], "step 2: killed, safety-paused, finished"
            seen = {(e.job_id, e.state) for e in events}
            assert {(1, "interrupted"), (1, "paused"), (1, "done"), (2, "done")} <= seen
            assert any(e.state == "running" and 0 < e.progress < 1 for e in events), "progress is published"
            out = _cli(deployment, "list")
            assert out.returncode == 0 and "wait" in out.stdout and "done" in out.stdout, out.stderr
            out = _cli(deployment, "submit", "wait", "-p", "steps=-1")
            assert out.returncode != 0 and "steps" in out.stderr and "greater than or equal to 1" in out.stderr
            out = _cli(deployment, "submit", "wait", "-p", "steps=1", "-p", "seconds=0.1", "--watch")
            assert out.returncode == 0 and "queued wait: job 3" in out.stdout and "done" in out.stdout, out.stderr
    finally:
        stop_process(proc)


def _answers(bus: Bus) -> bool:
    try:
        call(bus, "list", api.ListRequest(), timeout=1.0)
        return True
    except Exception:  # noqa: BLE001
        return False


def _resume_ok(bus: Bus, job_id: int) -> bool:
    try:
        call(bus, "resume", api.JobRequest(job_id=job_id))
        return True
    except SafetyStop:
        return False


def _cli(deployment: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "200", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "shared.cli.main", "job", *args, "--deploy", str(deployment)],
                          cwd=ROOT, capture_output=True, text=True, timeout=60, env=env, check=False)


def test_a_new_run_clears_the_jobs_an_earlier_run_left_unfinished(deployment: Path) -> None:
    """An interrupted job holds the arm: the demonstration, started again, must not queue behind it for ever."""
    from services.scheduler.session import CellSession

    dep = load_deployment(deployment)
    proc = start_process(deployment, "scheduler")
    try:
        with Bus.open(dep.zenoh, cell=CELL, process="test", alive=False) as bus:
            assert wait_until(lambda: _answers(bus), 30, 0.2), "scheduler process did not come up"
            first = call(bus, "submit", api.SubmitRequest(kind="wait", params={"steps": 3, "seconds": 1.0})).job_ids[0]
            queued = call(bus, "submit", api.SubmitRequest(kind="wait", params={"steps": 1, "seconds": 0.0})).job_ids[0]
            assert wait_until(lambda: call(bus, "show", api.JobRequest(job_id=first)).job.step_index >= 1, 20, 0.05)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
            proc = start_process(deployment, "scheduler")
            wait_state(bus, first, "interrupted")
            session = CellSession(bus)
            session.wait_ready()
            cleared = {j.id: j for j in session.clear_unfinished(timeout=20)}
            assert set(cleared) == {first, queued}
            assert all(j.state == "cancelled" for j in cleared.values()), cleared
            assert "at step 2/3" in cleared[first].message
            assert session.clear_unfinished() == []
            new = call(bus, "submit", api.SubmitRequest(kind="wait", params={"steps": 1, "seconds": 0.0})).job_ids[0]
            wait_state(bus, new, "done")
    finally:
        stop_process(proc)
