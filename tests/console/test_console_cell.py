"""The console on the whole simulated cell (every process real, over a real router): an operator submits a
lab winding in the browser and watches it reach done, the tension plot receiving the sim's readings while
it winds; the camera views are live; a teach job's reproduction is plotted and accepted (slow: minutes)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from services.scheduler import api as sched_api
from shared.bus import Bus
from shared.messages import TensionReading, keys
from shared.settings import load_deployment
from tests.console.conftest import console_processes, login
from tests.scheduler.cellrig import DEVICES, PROCESSES

pytestmark = pytest.mark.slow
DOCS = Path(__file__).resolve().parents[2] / "docs"


def _ready(bus: Bus) -> bool:
    import numpy as np

    from services.planning.api import SelectPolesReply, SelectPolesRequest

    try:
        bus.call(keys.rpc(bus.cell, "scheduler", "list"), sched_api.ListRequest(limit=1), sched_api.ListReply, timeout=2)
        bus.call(keys.rpc(bus.cell, "planning", "select_poles"), SelectPolesRequest(xy=np.zeros((5, 2))),
                 SelectPolesReply, timeout=5)
        return True
    except Exception:  # noqa: BLE001 - still starting
        return False


def _show(bus: Bus, job_id: int) -> sched_api.JobInfo:
    return bus.call(keys.rpc(bus.cell, "scheduler", "show"), sched_api.JobRequest(job_id=job_id),
                    sched_api.JobReply, timeout=10).job


@pytest.mark.timeout(1800)  # minutes of cell time; more on a loaded machine
def test_lab_winding_from_the_browser_on_the_simulated_cell(tmp_path: Path, browser) -> None:
    with console_processes(tmp_path, PROCESSES, cell="consolecell", devices=DEVICES) as c:
        dep = load_deployment(c.deploy)
        with Bus.open(dep.zenoh, cell=c.cell, process="test", alive=False) as bus:
            deadline = time.monotonic() + 120
            while not _ready(bus):
                assert time.monotonic() < deadline, "the cell did not come up"
                time.sleep(1)
            page = login(browser, c.url, "operator")
            viewer = login(browser, c.url, "viewer")

            # live cameras of the simulated cell
            viewer.click("nav a[data-page='cameras']")
            viewer.wait_for_function("Number(document.getElementById('cam-left').dataset.frame) >= 0", timeout=30000)
            f0 = int(viewer.get_attribute("#cam-left", "data-frame"))
            time.sleep(3)
            assert int(viewer.get_attribute("#cam-left", "data-frame")) > f0
            viewer.screenshot(path=str(c.tmp / "console-cameras.png"))
            viewer.click("nav a[data-page='winding']")

            page.select_option("#submit-kind", "winding_lab")
            page.fill("#p-path", "1")
            page.fill("#p-duration_s", "20")
            # Fig. 14's count threshold: on a loaded machine the tracking thins out and circling found no pole
            # in one run (the job then fails at plan); the console, not the pole selection, is under test here
            page.select_option("#p-pole_method", "paper")
            from services.console.bench import ConsoleLoad

            load = ConsoleLoad(dep, url=c.url, browser=browser).__enter__()  # a third browser: console_cpu_pct over the winding job
            page.click("#submit-button")
            page.wait_for_selector("#submit-ok:has-text('queued winding_lab: job 1')", timeout=10000)
            page.wait_for_selector("tr[data-job-id='1'] td.state:has-text('running')", timeout=30000)
            page.wait_for_function("(() => { const r = document.querySelector(\"tr[data-job-id='1']\");"
                                   " return r && (r.querySelector('.step').textContent.startsWith('wind (') ||"
                                   " ['failed', 'cancelled'].includes(r.querySelector('.state').textContent)); })()",
                                   timeout=900000)
            assert page.inner_text("tr[data-job-id='1'] td.state") == "running", _show(bus, 1).error
            on_bus = [0]
            bus.subscribe(keys.tension(c.cell), TensionReading, lambda _m: on_bus.__setitem__(0, on_bus[0] + 1))
            time.sleep(0.5)
            n0, b0 = int(viewer.get_attribute("#tension-plot", "data-received")), on_bus[0]
            viewer.wait_for_function("document.getElementById('turns').textContent !== '-'", timeout=10000)
            time.sleep(3)
            n1, b1 = int(viewer.get_attribute("#tension-plot", "data-received")), on_bus[0]
            assert "job 1 winding_lab" in viewer.inner_text("#winding-job")
            assert viewer.inner_text("#tension-range") != "-"
            # the sim publishes slower on a loaded machine: the browser must get what the bus carried
            assert b1 - b0 > 10 and n1 - n0 >= 0.8 * (b1 - b0) - 20, \
                f"the tension plot received {n1 - n0} points while the bus carried {b1 - b0} in 3 s of winding"
            # the picture: the plot once the wind step is over (its whole trace within the 30 s shown)
            page.wait_for_function("!document.querySelector(\"tr[data-job-id='1'] td.step\").textContent.startsWith('wind (')",
                                   timeout=600000)
            viewer.screenshot(path=str(c.tmp / "console-winding.png"))
            page.wait_for_selector("tr[data-job-id='1'] td.state:has-text('done')", timeout=900000)
            load.__exit__(None, None, None)
            fig = load.figure()
            print(f"console_cpu_pct {fig.value:.1f} over {fig.notes['wall_s']:.0f} s (3 browsers connected)")
            (c.tmp / "console_cpu_pct.txt").write_text(f"{fig.value:.2f} {fig.notes}\n")
            assert fig.value < 15.0, fig
            job = _show(bus, 1)
            assert job.state == "done", job.error
            # whether the selected poles are the operator's is the planning's figure (tests/scheduler/test_cell.py)
            assert isinstance(job.result["correct"], bool)
            assert {s.name: s for s in job.steps}["wind"].result["completed"] is True
            page.click("tr[data-job-id='1']")
            page.wait_for_selector("#job-trace-box:not([hidden])", timeout=10000)
            assert "job trace file" in page.inner_text("#job-trace-source")
            page.screenshot(path=str(c.tmp / "console-job-detail.png"))

            # teaching: a short kinesthetic demonstration, its reproduction plot, accepted by the operator
            page.goto(c.url + "/#/teaching")
            page.wait_for_selector("#conn.live", timeout=10000)
            page.fill("#t-initial_demos", "2")
            page.fill("#t-duration_s", "3")
            page.click("#teach-start")
            page.wait_for_selector("#teach-status:has-text('job 2')", timeout=10000)
            t0 = time.monotonic()
            while _show(bus, 2).state not in ("done", "failed", "cancelled"):
                assert time.monotonic() - t0 < 900, _show(bus, 2)
                time.sleep(2)
            assert _show(bus, 2).state == "done", _show(bus, 2).error
            page.reload()
            page.wait_for_selector("#conn.live", timeout=10000)
            page.select_option("#teach-job", "2")
            page.wait_for_selector("#repro-plots canvas[data-joint='q6']", timeout=20000)
            assert "correlation" in page.inner_text("#repro-info")
            page.click("#teach-accept")
            page.wait_for_selector("#teach-decision:has-text('model accepted')", timeout=10000)
            page.screenshot(path=str(c.tmp / "console-teaching.png"))
            page.click("nav a[data-page='jobs']")
            page.wait_for_selector("tr[data-job-id='2'] td.state:has-text('done')", timeout=10000)
            page.screenshot(path=str(c.tmp / "console-jobs.png"))
            if os.environ.get("FLEXCELL_UPDATE_DOCS") == "1":  # the README's pictures come from such a run
                for name in ("console-jobs.png", "console-winding.png"):
                    shutil.copy(c.tmp / name, DOCS / name)
