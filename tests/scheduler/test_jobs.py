"""Job kinds: parameter validation before anything moves, the registry, service resolution."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from services.scheduler import queue as q
from services.scheduler.clients import resolve
from services.scheduler.context import ServiceMissing
from services.scheduler.jobs import JOB_KINDS, job_class
from services.scheduler.queue import JobQueue
from services.scheduler.runner import Scheduler
from shared.errors import ValidationFailed

COIL = dict(height_mm=14, width_mm=5, depth_mm=30, turns=40, wire_diameter_mm=0.8, tension_min_n=2, tension_max_n=6)


@pytest.fixture
def sched(tmp_path: Path) -> Scheduler:
    return Scheduler(JobQueue(tmp_path / "jobs.db"), poll_s=0.02)


@pytest.mark.parametrize("kind, params, match", [
    ("winding_industrial", {"motor": "M9"}, r"unknown motor type 'M9'; expected one of \['M1', 'M2'"),
    ("winding_industrial", {"coil": {**COIL, "turns": -5}, "frame": "M3"}, r"coil.turns: Input should be greater than 0"),
    ("winding_industrial", {"coil": {**COIL, "tension_min_n": 6, "tension_max_n": 2}, "frame": "M3"},
     r"tension range inverted"),
    ("winding_industrial", {}, r"expected a motor type"),
    ("winding_industrial", {"coil": COIL}, r"need the hub frame"),
    ("winding_industrial", {"motor": "M3", "nozzle_speed_mps": 0}, r"nozzle_speed_mps: Input should be greater"),
    ("winding_industrial", {"motor": "M3", "speed": 3}, r"speed: Extra inputs are not permitted"),
    ("stator", {"motor": "m3"}, r"unknown motor type 'm3'.*did you mean 'M3'"),
    ("stator", {"motor": "M3", "coils": 0}, r"coils: Input should be greater than or equal to 1"),
    ("changeover", {"from_motor": "M3", "to_motor": "M3"}, r"nothing to change over"),
    ("changeover", {"from_motor": "M3"}, r"to_motor: Field required"),
    ("winding_lab", {"path": 6}, r"path: Input should be less than or equal to 5"),
    ("winding_lab", {"poles": [1, 30]}, r"poles are numbered 1..25"),
    ("winding_lab", {"poles": [1, 2, 1]}, r"repeats a pole"),
    ("winding_lab", {"path": 1, "tension_min_n": 13}, r"tension range inverted"),
    ("winding_lab", {}, r"expected path"),
    ("door_assembly", {"screws": -1}, r"screws: Input should be greater than or equal to 0"),
    ("door_assembly", {"torque_nm": 0}, r"torque_nm: Input should be greater than 0"),
    ("teach", {"task": "../etc"}, r"task: String should match pattern"),
])
def test_bad_params_refused_before_anything_moves(sched: Scheduler, kind: str, params: dict, match: str) -> None:
    with pytest.raises(ValidationFailed, match=match) as info:
        sched.submit(kind, params)
    assert f"bad parameters for a {kind} job" in str(info.value)
    assert sched.queue.list() == [], "nothing is queued"


def test_unknown_kind_suggests(sched: Scheduler) -> None:
    with pytest.raises(ValidationFailed, match=r"unknown job kind 'door_asembly'.*did you mean 'door_assembly'"):
        sched.submit("door_asembly", {})


def test_good_params_give_ordered_steps(sched: Scheduler) -> None:
    ids = sched.submit("winding_industrial", {"coil": COIL, "frame": "M3", "slot": 3})
    job = sched.queue.get(ids[0])
    assert [s.name for s in job.steps] == ["pick_frame", "place_on_stage", "clamp_wire", "wind", "cut", "inspect",
                                           "place_in_stator"]
    assert job.params["coil"]["turns"] == 40 and job.params["slot"] == 3
    lab = sched.queue.get(sched.submit("winding_lab", {"path": 3})[0])
    assert lab.params["path"] == 3 and lab.n_steps == 7
    for kind in JOB_KINDS:
        assert job_class(kind).description, f"{kind} has no description"


def test_stator_batch_is_a_job_per_coil(sched: Scheduler) -> None:
    ids = sched.submit("stator", {"motor": "M1", "stator_id": "s7"})
    assert len(ids) == 12, "M1 (14 poles, Table 1) has 12 slots: one coil per tooth (shared.motors)"
    jobs = [sched.queue.get(i) for i in ids]
    assert {j.kind for j in jobs} == {"winding_industrial"} and {j.batch for j in jobs} == {"s7"}
    assert [j.params["slot"] for j in jobs] == list(range(12))
    assert len(sched.submit("stator", {"motor": "M3", "coils": 2, "first_slot": 5})) == 2


def test_motor_coils_come_from_the_motor_table() -> None:
    from services.scheduler.jobs.common import coil_for_motor
    from shared.cell import load_cell
    from shared.motors import coil_spec

    cell = load_cell()
    wire = cell.wire.diameter_mm / 1000.0
    c = coil_for_motor("M3")
    spec = coil_spec("M3", wire_diameter=wire, layout=cell.winding.motors["M3"].layout)
    assert c.layout == cell.winding.motors["M3"].layout == "orthocyclic", "the motor table's layout"
    assert c.turns == spec.turns and c.height_mm == pytest.approx(spec.height * 1000)
    assert c.wire_diameter_mm == pytest.approx(wire * 1000) and c.tension_max_n == pytest.approx(spec.tension_max_n)
    with pytest.raises(ValueError, match="does not fit"):
        from services.scheduler.jobs.common import CoilParams

        CoilParams(**{**COIL, "width_mm": 3.0, "wire_diameter_mm": 4.0})


def test_missing_service_method_is_named() -> None:
    with pytest.raises(ServiceMissing, match=r"service nosuch has no API yet \(services.nosuch.api does not exist\)"):
        resolve("nosuch", "go")
    with pytest.raises(ServiceMissing, match=r"service quality has no method frobnicate yet.*FrobnicateRequest"):
        resolve("quality", "frobnicate")
    req, rep = resolve("quality", "inspect_coil")
    assert req.__name__ == "InspectCoilRequest" and rep.__name__ == "InspectCoilReply"


def test_job_without_services_fails_clearly_at_its_first_step(sched: Scheduler) -> None:
    job_id = sched.submit("teach", {})[0]
    sched.start()
    try:
        deadline = time.monotonic() + 10
        while sched.queue.get(job_id).state not in q.FINAL_STATES and time.monotonic() < deadline:
            time.sleep(0.02)
        job = sched.queue.get(job_id)
        assert job.state == q.FAILED
        assert job.error.startswith("step 1/7 freedrive_on: ")
        assert ("has no" in job.error) or ("no bus connection" in job.error), job.error
        assert job.steps[0].state == q.STEP_FAILED and job.steps[1].state == q.STEP_PENDING
    finally:
        sched.stop()


def test_winding_lab_selects_poles_by_both_methods_through_the_rpc_fields(tmp_path) -> None:
    """The select_poles step sends a request field named ``method`` (it once clashed with call()'s own)."""
    import logging

    import numpy as np

    from services.planning.api import SelectPolesRequest
    from services.planning.poles import Grid, select_poles_circling
    from services.planning.service import PlanningService
    from services.scheduler.jobs.winding_lab import PAPER_PATHS, WindingLabJob, WindingLabParams
    from shared.cell import load_cell

    svc = PlanningService(load_cell())
    g = Grid.from_peg_grid(load_cell().peg_grid)
    xy = []  # two turns round each pole of path 1, straight moves between them
    for k in PAPER_PATHS[1]:
        c = g.pole_xy(k)
        xy += [c + 0.35 * g.pitch * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 4 * np.pi, 80)]
    rows = np.c_[np.arange(len(xy)) * 0.04, np.array(xy)]
    np.savez(tmp_path / "track.npz", rows=rows)
    sent: list[dict] = []

    class Ctx:
        job_id, step_name, log = 1, "select_poles", logging.getLogger("test")
        results = {"track": {"file": str(tmp_path / "track.npz")}}

        def call(self, service, method, /, timeout=30.0, **fields):
            assert (service, method) == ("planning", "select_poles")
            sent.append(fields)
            return svc.select_poles(SelectPolesRequest(**fields))

    job = WindingLabJob.__new__(WindingLabJob)
    job.params = WindingLabParams(path=1)
    out = job.select_poles(Ctx())
    assert {f["method"] for f in sent} == {"paper", "circling"}
    assert out["method"] == "circling" and out["poles"] == PAPER_PATHS[1] == select_poles_circling(rows[:, 1:], g)
    assert out["poles_paper"] == PAPER_PATHS[1]
