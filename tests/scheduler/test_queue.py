"""The persistent job queue: transitions, one job at a time, and survival of a SIGKILL mid-job."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from services.scheduler import queue as q
from services.scheduler.queue import JobQueue
from services.scheduler.runner import Scheduler
from shared.errors import NotFound, SafetyStop, ValidationFailed
from shared.messages import JobEvent, SafetyState

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def wait_for(pred, timeout: float = 10.0, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def test_submit_list_show_and_order(tmp_path: Path) -> None:
    with JobQueue(tmp_path / "jobs.db") as jq:
        a = jq.submit("wait", {"steps": 2}, ["s1", "s2"])
        b = jq.submit("wait", {"steps": 1}, ["s1"])
        assert [j.id for j in jq.list()] == [b, a]
        job = jq.get(a)
        assert job.state == q.QUEUED and job.n_steps == 2 and [s.name for s in job.steps] == ["s1", "s2"]
        claimed = jq.claim_next()
        assert claimed is not None and claimed.id == a and claimed.state == q.RUNNING
        assert jq.claim_next() is None, "one arm: a second job must not start while one runs"
        jq.step_started(a, 0)
        jq.step_done(a, 0, {"x": 1})
        assert jq.get(a).results == {"s1": {"x": 1}}
        assert jq.get(a).step_index == 1
        with pytest.raises(NotFound, match="no job 99"):
            jq.get(99)
        with pytest.raises(ValidationFailed, match="unknown job state"):
            jq.list(states=["sleeping"])
        with pytest.raises(ValidationFailed, match="unique"):
            jq.submit("wait", {}, ["a", "a"])


def test_operator_transitions_are_checked(tmp_path: Path) -> None:
    with JobQueue(tmp_path / "jobs.db") as jq:
        a = jq.submit("wait", {}, ["s1"])
        assert jq.pause(a).state == q.PAUSED
        assert jq.claim_next() is None, "a paused job does not run"
        assert jq.resume(a).state == q.QUEUED
        assert jq.cancel(a).state == q.CANCELLED
        with pytest.raises(ValidationFailed, match="cannot resume job 1: it is cancelled"):
            jq.resume(a)
        with pytest.raises(ValidationFailed, match="cannot cancel"):
            jq.cancel(a)


def test_started_held_job_blocks_the_arm(tmp_path: Path) -> None:
    with JobQueue(tmp_path / "jobs.db") as jq:
        a = jq.submit("wait", {}, ["s1", "s2"])
        b = jq.submit("wait", {}, ["s1"])
        assert jq.claim_next().id == a
        jq.step_started(a, 0)
    # the process dies here; a new one recovers
    with JobQueue(tmp_path / "jobs.db") as jq:
        assert jq.recover() == [a]
        job = jq.get(a)
        assert job.state == q.INTERRUPTED and job.steps[0].state == q.STEP_INTERRUPTED
        assert jq.claim_next() is None, "nothing else may move the arm before the operator decides"
        assert jq.get(b).state == q.QUEUED
        jq.resume(a)
        again = jq.claim_next()
        assert again.id == a and again.step_index == 0
    with JobQueue(tmp_path / "jobs.db") as jq:
        jq.recover()
        jq.abort(a)
        assert jq.get(a).state == q.CANCELLED and "aborted by operator at step 1/2" in jq.get(a).message
        assert jq.claim_next().id == b


def test_runner_runs_jobs_in_order_and_records_results(tmp_path: Path) -> None:
    events: list[JobEvent] = []
    sched = Scheduler(JobQueue(tmp_path / "jobs.db"), publish=events.append, poll_s=0.02).start()
    try:
        ids = sched.submit("wait", {"steps": 2, "seconds": 0.05}) + sched.submit("wait", {"steps": 1, "seconds": 0.0})
        wait_for(lambda: all(sched.queue.get(i).state == q.DONE for i in ids), what="jobs done")
        first, second = (sched.queue.get(i) for i in ids)
        assert first.finished_ns <= second.started_ns, "jobs must not overlap"
        assert first.result["waited_s"] >= 0.1
        assert [s.state for s in first.steps] == [q.STEP_DONE, q.STEP_DONE]
        states = [(e.job_id, e.state) for e in events]
        assert (ids[0], "queued") in states and (ids[0], "running") in states and (ids[0], "done") in states
        failing = sched.submit("wait", {"steps": 3, "seconds": 0.0, "fail_at": 2})[0]
        wait_for(lambda: sched.queue.get(failing).state == q.FAILED, what="failure")
        job = sched.queue.get(failing)
        assert "step 2/3 wait_2" in job.error and "asked to fail" in job.error
        assert [s.state for s in job.steps] == [q.STEP_DONE, q.STEP_FAILED, q.STEP_PENDING]
    finally:
        sched.stop()


def test_bad_submissions_are_refused_before_queueing(tmp_path: Path) -> None:
    sched = Scheduler(JobQueue(tmp_path / "jobs.db"))
    with pytest.raises(ValidationFailed, match="did you mean 'wait'"):
        sched.submit("wiat", {})
    with pytest.raises(ValidationFailed, match="steps: Input should be greater than or equal to 1"):
        sched.submit("wait", {"steps": 0})
    with pytest.raises(ValidationFailed, match="Extra inputs"):
        sched.submit("wait", {"stesp": 2})
    assert sched.queue.list() == []


def test_safety_stop_pauses_and_resume_needs_clear_zone(tmp_path: Path) -> None:
    sched = Scheduler(JobQueue(tmp_path / "jobs.db"), poll_s=0.02).start()
    try:
        job_id = sched.submit("wait", {"steps": 2, "seconds": 0.6})[0]
        wait_for(lambda: sched.queue.get(job_id).state == q.RUNNING, what="running")
        time.sleep(0.2)
        t0 = time.monotonic()
        sched.on_safety(SafetyState(stop=True, zone_clear=False, reason="person at 0.4 m"))
        assert sched.queue.get(job_id).state == q.PAUSED, "the pause must show at once"
        wait_for(lambda: sched.running_job is None, timeout=2, what="step stopped")
        assert time.monotonic() - t0 < 0.5
        job = sched.queue.get(job_id)
        assert job.state == q.PAUSED and "person at 0.4 m" in job.message and job.step_index == 0
        with pytest.raises(SafetyStop, match="not clear"):
            sched.resume(job_id)
        other = sched.submit("wait", {"steps": 1, "seconds": 0.0})[0]
        time.sleep(0.2)
        assert sched.queue.get(other).state == q.QUEUED, "a paused, started job keeps the arm"
        sched.on_safety(SafetyState(stop=False, zone_clear=True))
        time.sleep(0.2)
        assert sched.queue.get(job_id).state == q.PAUSED, "a clear zone alone does not restart the arm"
        sched.resume(job_id)
        wait_for(lambda: sched.queue.get(job_id).state == q.DONE, what="resumed job done")
        done = sched.queue.get(job_id)
        assert done.steps[0].attempts == 2 and done.steps[0].result["resumed_at_s"] > 0.1
        assert done.result["waited_s"] == pytest.approx(1.2, abs=0.15), "the resumed step waits only the rest"
        wait_for(lambda: sched.queue.get(other).state == q.DONE, what="queued job after")
    finally:
        sched.stop()


def test_operator_pause_and_cancel_of_running_job(tmp_path: Path) -> None:
    sched = Scheduler(JobQueue(tmp_path / "jobs.db"), poll_s=0.02).start()
    try:
        a = sched.submit("wait", {"steps": 3, "seconds": 0.3})[0]
        wait_for(lambda: sched.queue.get(a).state == q.RUNNING, what="running")
        sched.pause(a)
        wait_for(lambda: sched.queue.get(a).state == q.PAUSED and sched.running_job is None, what="paused")
        sched.resume(a)
        wait_for(lambda: sched.queue.get(a).state == q.RUNNING, what="running again")
        sched.cancel(a)
        wait_for(lambda: sched.queue.get(a).state == q.CANCELLED, what="cancelled")
        assert "cancelled by operator" in sched.queue.get(a).message
    finally:
        sched.stop()


def _spawn(db: Path, *submit: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([PY, "-m", "tests.scheduler.run_scheduler", str(db), *submit], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def test_sigkill_mid_job_then_resume_from_the_step(tmp_path: Path) -> None:
    db = tmp_path / "jobs.db"
    proc = _spawn(db, "--submit", "wait", '{"steps": 3, "seconds": 0.4}',
                  "--submit", "wait", '{"steps": 1, "seconds": 0.0}')
    try:
        with JobQueue(db) as watcher:
            wait_for(lambda: len(watcher.list()) == 2 and watcher.get(1).step_index == 1
                     and watcher.get(1).state == q.RUNNING, timeout=20, what="job 1 in its second step")
            time.sleep(0.15)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    with JobQueue(db) as jq:
        assert jq.get(1).state == q.RUNNING, "the dead process could not record anything"
    sched = Scheduler(JobQueue(db), poll_s=0.02)
    assert sched.interrupted_at_start == [1]
    job = sched.queue.get(1)
    assert job.state == q.INTERRUPTED and job.current_step == "wait_2"
    assert [s.state for s in job.steps] == [q.STEP_DONE, q.STEP_INTERRUPTED, q.STEP_PENDING]
    assert sched.queue.get(2).state == q.QUEUED, "no queued job vanishes"
    sched.start()
    try:
        time.sleep(0.2)
        assert sched.queue.get(2).state == q.QUEUED, "job 2 must wait for the operator's decision on job 1"
        sched.resume(1)
        wait_for(lambda: sched.queue.get(2).state == q.DONE, what="both jobs done")
        job = sched.queue.get(1)
        assert job.state == q.DONE
        assert job.steps[0].attempts == 1, "the finished step is not run again"
        assert job.steps[1].attempts == 2 and job.steps[1].result["resumed_at_s"] > 0.0
    finally:
        sched.stop()


def test_sigkill_then_abort(tmp_path: Path) -> None:
    db = tmp_path / "jobs.db"
    proc = _spawn(db, "--submit", "wait", '{"steps": 2, "seconds": 5}')
    try:
        with JobQueue(db) as watcher:
            wait_for(lambda: watcher.list() and watcher.get(1).state == q.RUNNING, timeout=20, what="running")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    proc2 = _spawn(db)
    try:
        assert proc2.stdout.readline().startswith("event 1 interrupted")
        with JobQueue(db) as jq:
            assert jq.get(1).state == q.INTERRUPTED
            jq.abort(1)
            assert jq.get(1).state == q.CANCELLED
    finally:
        proc2.send_signal(signal.SIGKILL)
        proc2.wait(5)


def test_resume_resets_a_latched_safety_stop_through_the_hook(tmp_path: Path) -> None:
    answers = [(False, "zone not clear"), (True, "resumed")]
    sched = Scheduler(JobQueue(tmp_path / "jobs.db"), poll_s=0.02, reset_safety=lambda: answers.pop(0)).start()
    try:
        job_id = sched.submit("wait", {"steps": 1, "seconds": 0.5})[0]
        wait_for(lambda: sched.queue.get(job_id).state == q.RUNNING, what="running")
        sched.on_safety(SafetyState(stop=True, zone_clear=False, reason="person"))
        wait_for(lambda: sched.running_job is None, what="paused")
        with pytest.raises(SafetyStop, match="refused the reset \\(zone not clear\\)"):
            sched.resume(job_id)
        sched.resume(job_id)  # the monitor accepts: the latched stop is reset
        wait_for(lambda: sched.queue.get(job_id).state == q.DONE, what="done")
    finally:
        sched.stop()
