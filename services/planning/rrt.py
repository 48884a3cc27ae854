"""Joint-space RRT-Connect through OMPL's Python bindings, with our collision checker as the validity
checker, OMPL's path simplifier, and a motion-validity resolution given in radians.

OMPL's motion validator checks straight joint-space segments at ``resolution`` (a fraction of the
space's maximum extent in OMPL's API; we convert from radians of joint-space distance so that the
setting does not depend on the joint ranges). With the obstacles inflated by the checker's margin a
0.02 rad step keeps the swept arm clear; tests re-check plans at 0.005 rad without margin.

OMPL's nanobind bindings print "nanobind: leaked ..." lines at interpreter exit; importing this module
installs :func:`silence_nanobind_leak_report` so that users never see them.
"""

from __future__ import annotations

import atexit
import itertools
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from services.planning.collision import CollisionChecker
from shared.errors import InCollision, LimitViolation, PlanningTimeout, ValidationFailed

_SILENCED = False


def silence_nanobind_leak_report() -> None:
    """Route the process's stderr to /dev/null at the very end of interpreter shutdown.

    nanobind reports leaked instances of OMPL types from its own finaliser, after Python's atexit
    handlers. We register a handler that flushes stderr and then points file descriptor 2 at /dev/null,
    so the report is dropped while every error printed earlier is kept.
    """
    global _SILENCED
    if _SILENCED:
        return
    _SILENCED = True

    def _mute() -> None:
        try:
            sys.stderr.flush()
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
        except OSError:
            pass

    atexit.register(_mute)


silence_nanobind_leak_report()

from ompl import base as ob  # noqa: E402 - after the leak report is silenced
from ompl import geometric as og  # noqa: E402
from ompl import util as ou  # noqa: E402

ou.setLogLevel(ou.LogLevel.LOG_WARN)
_SEEDED = False


def set_seed(seed: int) -> None:
    """Seed OMPL's global RNG once per process (OMPL refuses reseeding after sampling started)."""
    global _SEEDED
    if not _SEEDED:
        ou.RNG.setSeed(int(seed))
        _SEEDED = True


@dataclass
class PlanResult:
    """A collision-free joint path (waypoints, first = start, last = goal) and how it was found."""

    path: np.ndarray
    planning_time_s: float  # everything: endpoint checks, straight-line test, RRT-Connect, simplification
    raw_waypoints: int
    checks: int
    solve_time_s: float = 0.0  # straight-line test + RRT-Connect until the trees connect (all collision checks)
    simplify_time_s: float = 0.0
    solve_checks: int = 0  # collision checks until the trees connected
    solve_cpu_s: float = 0.0  # process CPU time of the solve (robust to other processes' load)


class RrtConnectPlanner:
    """RRT-Connect in the arm's joint space.

    Each query samples within the joint limits intersected with a window of ``window_rad`` around the
    start and goal (default pi: no joint needs more than a half turn beyond its start/goal interval;
    the UR10's +/-2 pi ranges would otherwise double the space the trees must fill). ``range_rad`` is
    the longest edge RRT-Connect adds (1 rad; OMPL's default of 20 % of the extent wastes checks on
    long edges that fail).
    """

    def __init__(self, checker: CollisionChecker, resolution_rad: float = 0.02, range_rad: float | None = 1.0,
                 window_rad: float | None = np.pi, simplify_s: float = 0.05, simplify_rounds: int = 3,
                 seed: int | None = None) -> None:
        if seed is not None:
            set_seed(seed)
        if resolution_rad <= 0:
            raise ValidationFailed(f"expected a positive motion-check resolution, got {resolution_rad}")
        self.checker = checker
        self.nq = checker.kin.nq
        self.resolution_rad = resolution_rad
        self.range_rad = range_rad
        self.window_rad = window_rad
        self.simplify_s = simplify_s
        self.simplify_rounds = simplify_rounds
        nq = self.nq
        check = checker.in_collision

        if nq == 6:
            def valid(state) -> bool:  # OMPL calls this for every sampled and interpolated state
                return not check(np.array((state[0], state[1], state[2], state[3], state[4], state[5])))
        else:
            def valid(state) -> bool:
                return not check(np.fromiter((state[i] for i in range(nq)), float, nq))

        self._valid = valid

    def _setup(self, qs: np.ndarray, qg: np.ndarray):
        kin = self.checker.kin
        lo, hi = kin.lower.copy(), kin.upper.copy()
        if self.window_rad is not None:
            lo = np.maximum(lo, np.minimum(qs, qg) - self.window_rad)
            hi = np.minimum(hi, np.maximum(qs, qg) + self.window_rad)
        space = ob.RealVectorStateSpace(self.nq)
        b = ob.RealVectorBounds(self.nq)
        for i in range(self.nq):
            b.setLow(i, float(lo[i]))
            b.setHigh(i, float(hi[i]))
        space.setBounds(b)
        setup = og.SimpleSetup(space)
        setup.setStateValidityChecker(self._valid)
        si = setup.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.resolution_rad / space.getMaximumExtent())
        planner = og.RRTConnect(si)
        if self.range_rad is not None:
            planner.setRange(self.range_rad)
        setup.setPlanner(planner)
        return space, setup

    def _check_endpoint(self, q: np.ndarray, what: str) -> np.ndarray:
        kin = self.checker.kin
        q = kin.check_q(q)
        if not kin.within_limits(q):
            raise LimitViolation(f"{what} configuration {np.round(q, 4).tolist()} is outside the joint limits")
        if self.checker.in_collision(q):
            contacts = self.checker.contacts(q)
            raise InCollision(f"{what} configuration is in collision: {contacts}", contacts=contacts)
        return q

    def plan(self, q_start: np.ndarray, q_goal: np.ndarray, timeout_s: float = 1.0, simplify: bool = True) -> PlanResult:
        """Collision-free joint path from q_start to q_goal, or PlanningTimeout / InCollision."""
        if not timeout_s > 0:
            raise ValidationFailed(f"expected a positive planning timeout, got {timeout_s}")
        qs = self._check_endpoint(q_start, "start")
        qg = self._check_endpoint(q_goal, "goal")
        n0 = self.checker.n_checks
        t0 = time.perf_counter()
        c0 = time.process_time()
        if self.checker.segment_free(qs, qg, step=self.resolution_rad):
            # the straight segment is free: OMPL would return it too, after building its trees
            dt = time.perf_counter() - t0
            n = self.checker.n_checks - n0
            return PlanResult(np.array([qs, qg]), dt, 2, n, dt, 0.0, n, time.process_time() - c0)
        space, setup = self._setup(qs, qg)
        start, goal = space.allocState(), space.allocState()
        for i in range(self.nq):
            start[i], goal[i] = float(qs[i]), float(qg[i])
        setup.setStartAndGoalStates(start, goal)
        status = setup.solve(timeout_s)
        if not setup.haveExactSolutionPath():
            raise PlanningTimeout(f"RRT-Connect found no path within {timeout_s} s ({status})", timeout_s=timeout_s)
        t_solved = time.perf_counter()
        cpu_solved = time.process_time() - c0
        n_solved = self.checker.n_checks - n0
        p = setup.getSolutionPath()
        raw = p.getStateCount()
        if simplify:
            self._simplify(setup, p)
        path = np.array([[p.getState(k)[i] for i in range(self.nq)] for k in range(p.getStateCount())])
        path[0], path[-1] = qs, qg
        t_end = time.perf_counter()
        return PlanResult(path, t_end - t0, raw, self.checker.n_checks - n0, t_solved - t0, t_end - t_solved, n_solved,
                          cpu_solved)


    def _simplify(self, setup, path) -> None:
        """Shorten the path with OMPL's PathSimplifier within ``simplify_s`` seconds.

        (SimpleSetup.simplifySolution(t) keeps shortcutting for the whole of t; we stop when a round of
        vertex reduction and partial shortcutting no longer shortens the path, or at the deadline.)
        """
        ps = setup.getPathSimplifier()
        t_end = time.perf_counter() + self.simplify_s
        ps.reduceVertices(path)
        length = path.length()
        for _ in range(self.simplify_rounds):
            if time.perf_counter() > t_end:
                break
            ps.partialShortcutPath(path)
            ps.reduceVertices(path)
            new = path.length()
            if new > length * 0.99:
                break
            length = new
        ps.collapseCloseVertices(path)


def path_is_free(checker: CollisionChecker, path: np.ndarray, step: float = 0.005) -> bool:
    """Re-check a waypoint path segment by segment at ``step`` rad (max joint displacement)."""
    return all(checker.segment_free(a, b, step) for a, b in itertools.pairwise(path))
