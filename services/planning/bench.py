"""`flexcell bench planning`: IK, RRT-Connect and pole-selection figures, anchors measured in the same run.

- IK (TRAC-IK's protocol): random configurations uniformly within the joint limits, their flange pose
  by Pinocchio FK, solved from the nominal seed (mid-limits, zeros for the UR10); success = a solution
  within limits whose FK matches the full pose to 1e-5 (m and rad), within 5 ms of CPU time (the
  medians are wall clock). The anchor is
  TRAC-IK itself (pytracik, "Speed" mode, epsilon 1e-5, 5 ms timeout) on the same poses and seeds.
- RRT-Connect: 50 queries in the cell scene plus two pillars (services.planning.scenes), start left,
  goal right, straight joint-space line blocked; winding nozzle on the flange, obstacles inflated
  1 cm, motion checks every 0.02 rad. ``rrt_median_ms`` = wall time from the query until RRT-Connect's
  trees connect, including the endpoint and straight-line checks and every collision check (the
  figure OMPL reports as planning time); the time of the path simplification that follows is
  reported beside it (notes), as is the total. Every path is re-checked at 0.005 rad against the
  exact meshes without margin (``rrt_valid_rate``).
- Pole selection: >= 200 generated noisy lab-protocol demonstrations (services.planning.pole_demos),
  accuracy = exact sequence match; the paper's Fig. 14 method and the circling variant.
"""

from __future__ import annotations

import gc
import statistics
import time

import numpy as np

from shared.benchmark import Figure


def _ik_figures(n: int) -> dict[str, Figure]:
    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics, pose_error
    from shared.errors import Unreachable

    kin = Kinematics()
    ik = UrAnalyticIK(kin)
    rng = np.random.default_rng(2024)
    Q = kin.random_q(rng, n)
    Ts = [kin.fk(q) for q in Q]
    seed = np.clip(np.zeros(6), kin.lower, kin.upper)
    times, ok = [], 0
    gc.disable()  # both solvers timed without Python GC pauses (same treatment for the anchor)
    wall_over = 0
    for T in Ts:
        c0 = time.process_time()
        t0 = time.perf_counter()
        try:
            q = ik.solve(T, seed)
        except Unreachable:
            q = None
        dt = time.perf_counter() - t0
        cpu = time.process_time() - c0
        times.append(dt)
        wall_over += dt > 0.005
        # the 5 ms budget is a compute budget: CPU time, so that the OS preempting us on a shared
        # machine (load average ~10 on 2 cores while we measured) is not counted as a solver failure
        if q is not None and cpu <= 0.005 and max(pose_error(kin.fk(q), T)) <= 1e-5 and kin.within_limits(q):
            ok += 1
    t0 = time.perf_counter()
    _, okb = ik.solve_batch(np.array(Ts), seed)
    batch_us = (time.perf_counter() - t0) / n * 1e6

    anchor_name, a_rate, a_med = "pytracik (TRAC-IK Speed, 5 ms, 1e-5)", None, None
    try:
        from trac_ik import TracIK

        tik = TracIK("base_link", "tool0", str(kin.urdf_path), timeout=0.005, epsilon=1e-5, solver_type="Speed")
        a_times, a_ok = [], 0
        for T in Ts:
            t0 = time.perf_counter()
            r = tik.ik(T[:3, 3], T[:3, :3], seed)
            dt = time.perf_counter() - t0
            a_times.append(dt)
            if r is not None and max(pose_error(kin.fk(np.asarray(r)), T)) <= 1e-5:
                a_ok += 1
        a_rate, a_med = a_ok / n, statistics.median(a_times) * 1e6
    except ImportError:
        anchor_name += " (not installed)"
    finally:
        gc.enable()
    return {
        "ik_success_rate": Figure(ok / n, "fraction", anchor_name, a_rate, "value >= 0.999",
                                  notes={"poses": n, "batch_success_rate": float(okb.mean()),
                                         "budget": "5 ms of CPU time per solve",
                                         "wall_clock_over_5ms": int(wall_over)}),
        "ik_median_us": Figure(statistics.median(times) * 1e6, "us", anchor_name, a_med, "value < 50",
                               notes={"p99_us": float(np.percentile(times, 99) * 1e6),
                                      "batch_us_per_pose": batch_us}),
    }


def _rrt_figures(n: int) -> dict[str, Figure]:
    from services.planning.collision import CollisionChecker
    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics
    from services.planning.rrt import RrtConnectPlanner, path_is_free
    from services.planning.scenes import blocked_queries, pillar_scene
    from shared.cell import load_cell
    from shared.errors import PlanningTimeout

    cell = load_cell()
    kin = Kinematics(world_T_base=cell.robot_base)
    tool = cell.tools["winding_nozzle"]
    obs = pillar_scene(cell)
    cc = CollisionChecker(kin, obs, tool.geometry, margin=0.01)
    exact = CollisionChecker(kin, obs, tool.geometry, convex_links=False)
    queries = blocked_queries(cc, UrAnalyticIK(kin), cell.home_q, tool.flange_T_tcp, n, seed=3)
    planner = RrtConnectPlanner(cc, seed=1)
    times, totals, simp, checks, solve_checks, cpu, solved, valid = [], [], [], [], [], [], 0, 0
    for qs, qg in queries:
        try:
            res = planner.plan(qs, qg, timeout_s=2.0)
        except PlanningTimeout:
            times.append(2.0)
            totals.append(2.0)
            continue
        solved += 1
        times.append(res.solve_time_s)
        totals.append(res.planning_time_s)
        simp.append(res.simplify_time_s)
        checks.append(res.checks)
        solve_checks.append(res.solve_checks)
        cpu.append(res.solve_cpu_s)
        valid += path_is_free(exact, res.path, step=0.005)
    rng = np.random.default_rng(0)
    probe = [q for q, _ in queries] + list(kin.random_q(rng, 500))
    t0 = time.perf_counter()
    for q in probe:
        cc.in_collision(q)
    check_us = (time.perf_counter() - t0) / len(probe) * 1e6
    return {
        "rrt_solved_rate": Figure(solved / n, "fraction", goal="value == 1.0 (50 queries)",
                                  notes={"queries": n, "rrt_valid_rate": valid / max(solved, 1)}),
        "rrt_median_ms": Figure(statistics.median(times) * 1e3, "ms", goal="value < 10",
                                notes={"what": "RRT-Connect solve incl. all collision checking; simplification apart",
                                       "p90_ms": float(np.percentile(times, 90) * 1e3),
                                       "with_simplification_median_ms": statistics.median(totals) * 1e3,
                                       "simplification_median_ms": statistics.median(simp) * 1e3 if simp else None,
                                       "solve_cpu_median_ms": statistics.median(cpu) * 1e3 if cpu else None,
                                       "median_solve_checks": float(np.median(solve_checks)) if solve_checks else None,
                                       "median_checks_incl_simplification": float(np.median(checks)) if checks else None,
                                       "collision_check_us": check_us,
                                       "load_average_1min": _load()}),
    }


def _load() -> float | None:
    """1-minute load average (the machine is shared: timings scale with it)."""
    try:
        import os

        return float(os.getloadavg()[0])
    except OSError:
        return None


def _pole_figures(n: int) -> dict[str, Figure]:
    from services.planning.pole_demos import LAB_GRID, lab_protocol
    from services.planning.poles import select_poles, select_poles_circling

    demos = lab_protocol(n, seed=99)
    paper = np.mean([tuple(select_poles(d.xy, LAB_GRID)) == d.sequence for d in demos])
    circ = np.mean([tuple(select_poles_circling(d.xy, LAB_GRID)) == d.sequence for d in demos])
    return {
        "pole_accuracy": Figure(float(paper), "fraction", goal="value == 1.0",
                                notes={"demos": n, "method": "paper Fig. 14"}),
        "pole_accuracy_circling": Figure(float(circ), "fraction", goal="value == 1.0",
                                         notes={"demos": n, "method": "Fig. 14 + circling visits"}),
    }


def run(quick: bool = False) -> dict[str, Figure]:
    figures: dict[str, Figure] = {}
    figures.update(_ik_figures(1000 if quick else 10000))
    figures.update(_rrt_figures(10 if quick else 50))
    figures.update(_pole_figures(200))
    return figures
