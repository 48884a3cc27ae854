"""The soak of `flexcell bench faults`: the cell winds coils with no fault while every process's memory
and open files are sampled (psutil), to show they stay bounded over a shift.

``soak_rss_growth_pct`` is the largest growth of one process's RSS from the start of the soak (after a
warm-up: imports, caches and the first job's buffers are not a leak) to its end, both the median of a few
samples. A process restarted during the soak is reported apart (its RSS starts again).
"""

from __future__ import annotations

import statistics
import time
from typing import TYPE_CHECKING, Any

from shared.benchmark import Figure

if TYPE_CHECKING:
    from services.scheduler.faults.bench import FaultBench

#: samples every this long [s]; the first/last SAMPLES_MEDIAN samples give the start/end figures
SAMPLE_S = 5.0
SAMPLES_MEDIAN = 3
#: how much of the soak is warm-up, before the start figure (at most WARMUP_MAX_S)
WARMUP_SHARE = 0.2
WARMUP_MAX_S = 300.0
#: seconds of winding one small coil takes at the least (how many to queue)
COIL_S = 60.0


def sample(pids: dict[str, int]) -> dict[str, tuple[int, float, int]]:
    """Process name -> (pid, RSS [MB], open files + sockets)."""
    import psutil

    out: dict[str, tuple[int, float, int]] = {}
    for name, pid in pids.items():
        try:
            p = psutil.Process(pid)
            with p.oneshot():
                out[name] = (pid, p.memory_info().rss / 2**20, p.num_fds())
        except psutil.Error:
            continue  # it died between the listing and the sample: the next sample sees its restart
    return out


def soak(bench: FaultBench, seconds: float) -> Figure:
    from services.scheduler.api import JobReply, JobRequest
    from shared.messages import keys

    t0 = time.monotonic()
    ids = bench.submit_coils(int(seconds // COIL_S) + 2, f"soak-{time.strftime('%H%M%S')}")
    warm = min(WARMUP_MAX_S, WARMUP_SHARE * seconds)
    series: dict[str, list[tuple[float, int, float, int]]] = {}
    while time.monotonic() - t0 < seconds:
        now = time.monotonic() - t0
        for name, (pid, rss, fds) in sample(bench.cell.pids()).items():
            series.setdefault(name, []).append((now, pid, rss, fds))
        time.sleep(SAMPLE_S)
    done = [j for j in ids if bench.jobs.state(j) == "done"]
    failed = [j for j in ids if bench.jobs.state(j) == "failed"]
    for j in ids:  # the coils not wound in the time are cancelled: the soak is a time, not a count
        if bench.jobs.state(j) not in ("done", "failed", "cancelled"):
            try:
                bench.bus.call(keys.rpc(bench.dep.cell.name, "scheduler", "cancel"), JobRequest(job_id=j), JobReply,
                               timeout=10.0)
            except Exception:  # noqa: BLE001 - a job ending meanwhile refuses the cancel
                pass
    bench.session.wait_all(ids, timeout=120.0)
    per: dict[str, dict[str, Any]] = {}
    growth: list[float] = []
    for name, rows in series.items():
        after = [r for r in rows if r[0] >= warm]
        pids = {r[1] for r in after}
        if len(after) < 2 * SAMPLES_MEDIAN:
            continue
        if len(pids) > 1:
            per[name] = {"restarted": True}
            continue
        start = statistics.median(r[2] for r in after[:SAMPLES_MEDIAN])
        end = statistics.median(r[2] for r in after[-SAMPLES_MEDIAN:])
        pct = 100.0 * (end - start) / start
        growth.append(pct)
        per[name] = {"rss_start_mb": round(start, 1), "rss_end_mb": round(end, 1), "growth_pct": round(pct, 2),
                     "fds_start": after[0][3], "fds_end": after[-1][3], "fds_max": max(r[3] for r in after)}
    return Figure(max(growth) if growth else float("nan"), "%", goal="< 10",
                  notes={"soak_s": seconds, "warmup_s": warm, "coils_done": len(done), "coils_failed": len(failed),
                         "processes": per})

