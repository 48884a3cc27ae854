"""`flexcell bench cell`: the paper's metrics measured on the simulated cell, through the scheduler.

Runs against a live deployment (start it first: `flexcell up deploy/sim.toml`; the deployment file is
``$FLEXCELL_DEPLOY`` or deploy/sim.toml). It submits the demonstration sequence (services/scheduler/demo.py;
``quick`` shortens the demonstrations and winds 2 coils instead of a whole stator) and reads the figures
from the jobs' results and the quality service's report:

- ``metric1_s``: mean time from the end of a lab demonstration to its extracted trajectory (vision's
  ``extraction_s``), paper 56.24 s (Table 2);
- ``metric2_s``: model update time of the teach job (IGMM), paper 2.20 s;
- ``metric3_demos``: additional demonstrations the teach job needed, paper 0;
- ``lab_paths_correct``: lab paths whose selected pole sequence matches the operator's exactly, paper 5/5;
- ``coils_correct_rate``, ``cff_mean``, ``stators_per_8h``: the quality report of the stator batch, paper
  50 %, 0.5, 15 (Table 3);
- ``changeover_s``: the changeover job's time, paper about 15 min.
"""

from __future__ import annotations

import os
import time

from shared.benchmark import Figure


def run(quick: bool = False) -> dict[str, Figure]:
    from services.scheduler.demo import run_sequence, sequence, summary
    from services.scheduler.session import CellSession
    from shared.bus import Bus
    from shared.settings import load_deployment

    deploy = os.environ.get("FLEXCELL_DEPLOY", "deploy/sim.toml")
    dep = load_deployment(deploy)
    with Bus.open(dep.zenoh, cell=dep.cell.name, process=f"bench-cell-{int(time.time()) % 100000}",
                  alive=False) as bus:
        session = CellSession(bus)
        session.wait_ready(timeout=10.0)
        out = run_sequence(session, sequence(quick, tag=f"bench-{time.strftime('%H%M%S')}"))
    s = summary(out)
    stator = next((r for r in s["stators"].values() if "report" in r), None)
    rep = stator["report"] if stator else {}
    notes = {"jobs": s["jobs"], "deploy": deploy, "quick": quick}
    nan = float("nan")

    def val(v: object) -> float:
        return float(v) if isinstance(v, (int, float)) else nan

    return {
        "metric1_s": Figure(val(s["metric1_s"]), "s", anchor="paper Table 2 (Metric I)", anchor_value=56.24,
                            goal="<= 56.24 s", notes=notes),
        "metric2_s": Figure(val(s["metric2_s"]), "s", anchor="paper Table 2 (Metric II)", anchor_value=2.20,
                            goal="<= 2.20 s"),
        "metric3_demos": Figure(val(s["metric3_demos"]), "demos", anchor="paper Table 2 (Metric III)",
                                anchor_value=0.0, goal="0"),
        "lab_paths_correct": Figure(float(s["lab_paths_correct"]), f"of {s['lab_paths']}",
                                    anchor="paper Sec. 4.3.1", anchor_value=5.0, goal="5/5"),
        "coils_correct_rate": Figure(val(rep.get("coils_correct_rate")), "share", anchor="paper Table 3 (our system)",
                                     anchor_value=0.50, goal=">= 0.95 (manufacturer 0.90)",
                                     notes={"coils": rep.get("coils"), "failures": rep.get("failure_reasons")}),
        "cff_mean": Figure(val(rep.get("cff_mean")), "", anchor="paper Table 3", anchor_value=0.5,
                           goal=">= 0.45 (standard production 0.2)"),
        "changeover_s": Figure(val(s["changeover_s"]), "s", anchor="paper Sec. 4.3.2 (about 15 min)",
                               anchor_value=900.0, goal="<= 900 s"),
        "stators_per_8h": Figure(val(rep.get("stators_per_8h")), "stators", anchor="paper Table 3 (our system)",
                                 anchor_value=15.0, goal=">= 15 (manufacturer 7)"),
    }
