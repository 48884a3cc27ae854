"""The planning service's logic, independent of the bus: ik, plan, plan_winding, select_poles, execute.

:mod:`services.planning.main` wires it to Zenoh. Collision checkers are built per held tool (the tool's
geometry on the flange) and cached; joint plans use obstacles inflated by ``margin`` (1 cm), the
winding motion between the pegs a tighter ``winding_margin`` (3 mm) because the nozzle works close to
the pegs by design. Plans are kept (most recent ``keep_plans``) so that ``execute`` can refer to them
by id.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.api import (
    FollowTrajectoryReply,
    FollowTrajectoryRequest,
    GoalRequest,
    TrajectoryResultReply,
    TrajectoryResultRequest,
)
from services.planning import api
from services.planning.cartesian import cartesian_line
from services.planning.collision import CollisionChecker, Primitive
from services.planning.ik_ur import UrAnalyticIK
from services.planning.kinematics import Kinematics
from services.planning.poles import Grid, pole_stats, select_poles, select_poles_circling
from services.planning.rrt import PlanResult, RrtConnectPlanner
from services.planning.scenes import merge_pegs
from services.planning.timing import TimedTrajectory, time_parameterize_segments
from services.planning.winding import corner_indices, pole_winding_path
from shared.errors import DeviceError, InCollision, NotFound, SafetyStop, Unreachable, ValidationFailed
from shared.messages import Ack, ArmState, Message, SafetyState

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])

log = logging.getLogger("flexcell.planning")


def _serialized(fn):
    """Run the method under the service's geometry lock (see PlanningService.__init__)."""
    import functools

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        with self._geometry_lock:
            return fn(self, *args, **kwargs)

    return wrapper


def tool_down_pose(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = TOOL_DOWN
    T[:3, 3] = (x, y, z)
    return T


class PlanningService:
    """Holds the cell's kinematics, collision models per tool, the planner and recent plans."""

    def __init__(self, cell, margin: float = 0.01, winding_margin: float = 0.003, keep_plans: int = 32,
                 arm_rpc: Callable[[str, Message, type[Message], float], Any] | None = None,
                 publish_progress: Callable[[api.ExecuteProgress], None] | None = None) -> None:
        self.cell = cell
        self.kin = Kinematics(world_T_base=cell.robot_base)
        self.ik_solver = UrAnalyticIK(self.kin)
        self.margin, self.winding_margin = margin, winding_margin
        self._checkers: dict[tuple[str | None, float], CollisionChecker] = {}
        self._plans: OrderedDict[str, TimedTrajectory] = OrderedDict()
        self.keep_plans = keep_plans
        self.arm_rpc = arm_rpc  # (method, request, reply type, timeout) -> reply, on the arm driver
        self._goal_seq = itertools.count(1)
        self.publish_progress = publish_progress
        self.arm_state: ArmState | None = None
        self.safety_stop = False
        self.stop_event = threading.Event()
        self._lock = threading.Lock()
        # Collision checkers hold Pinocchio/coal scratch data and are not thread-safe; the bus runs
        # handlers on a thread pool, so the methods that check collisions take this lock (they are
        # CPU-bound under the GIL anyway). execute does not, so a plan can be made while one runs.
        self._geometry_lock = threading.RLock()
        self.grid = Grid.from_peg_grid(cell.peg_grid)

    # ------------------------------------------------------------------ helpers
    def on_arm_state(self, msg: ArmState) -> None:
        self.arm_state = msg

    def on_safety(self, msg: SafetyState) -> None:
        """A danger-zone stop halts a running execution and refuses new ones until it clears."""
        self.safety_stop = bool(msg.stop)
        if msg.stop:
            self.stop_event.set()

    def _tool(self, name: str | None) -> str | None:
        if name is None and self.arm_state is not None:
            name = self.arm_state.tool
        if name is not None and name not in self.cell.tools:
            raise NotFound(f"unknown tool {name!r}: expected one of {sorted(self.cell.tools)}", tool=name)
        return name

    def _tcp(self, tool: str | None) -> np.ndarray:
        return np.eye(4) if tool is None else self.cell.tools[tool].flange_T_tcp

    def checker(self, tool: str | None, margin: float | None = None, transfer: bool = False,
                held: list[api.HeldPrimitive] | None = None) -> CollisionChecker:
        """Collision model with ``tool`` (and a ``held`` part) on the flange, obstacles inflated by
        ``margin`` (default: the service's).

        ``transfer=True``: the pegs merged into one enclosing box (conservative, faster), for joint-space
        transfer motions that never pass between the pegs."""
        m = self.margin if margin is None else margin
        parts = [Primitive(f"held_{h.name}", h.shape, tuple(h.size), self._pose(h.pose, f"held {h.name}"))
                 for h in (held or [])]
        part_key = tuple((p.name, p.shape, p.size, tuple(np.round(p.pose, 9).ravel())) for p in parts)
        key = (tool, m, transfer, part_key)
        with self._lock:
            if key not in self._checkers:
                geo = ([] if tool is None else list(self.cell.tools[tool].geometry)) + parts
                obs = merge_pegs(list(self.cell.obstacles), self.cell.peg_grid) if transfer else self.cell.obstacles
                if len(self._checkers) > 32:
                    self._checkers.clear()
                self._checkers[key] = CollisionChecker(self.kin, obs, geo, margin=m)
            return self._checkers[key]

    def _pose(self, pose: np.ndarray, what: str) -> np.ndarray:
        T = np.asarray(pose, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValidationFailed(f"{what}: expected a finite 4x4 pose, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValidationFailed(f"{what}: the rotation part is not a rotation matrix")
        return T

    def _store(self, traj: TimedTrajectory) -> str:
        pid = uuid.uuid4().hex[:12]
        with self._lock:
            self._plans[pid] = traj
            while len(self._plans) > self.keep_plans:
                self._plans.popitem(last=False)
        return pid

    def _traj_msg(self, paths: list[np.ndarray], planning_time: float, steps: list[float] | None = None) -> api.TrajectoryMsg:
        """Time the pieces (rest to rest at each junction), keep the plan, build the reply."""
        traj = time_parameterize_segments(paths, self.kin.vel_limits, self.kin.acc_limits, steps)
        pid = self._store(traj)
        waypoints = np.vstack([paths[0]] + [p[1:] for p in paths[1:]])
        return api.TrajectoryMsg(plan_id=pid, t=traj.t, q=traj.q, qd=traj.qd, waypoints=waypoints,
                                 duration_s=traj.duration, planning_time_s=planning_time)

    def solve_ik(self, world_T_tcp: np.ndarray, q_seed: np.ndarray, tool: str | None,
                 checker: CollisionChecker | None) -> tuple[np.ndarray, int]:
        """Nearest collision-free IK solution (all 8 are tried in order of distance)."""
        tcp = self._tcp(tool)
        base_T_flange = self.kin.to_base(world_T_tcp) @ np.linalg.inv(tcp)
        sols = self.ik_solver.solutions(base_T_flange, q_seed)
        if len(sols) == 0:
            self.ik_solver.solve(base_T_flange, q_seed)  # raises Unreachable with the residual
            raise Unreachable("no IK solution within the joint limits", residual=0.0)
        if checker is None:
            return sols[0], len(sols)
        for s in sols:
            if not checker.in_collision(s):
                return s, len(sols)
        raise InCollision(f"all {len(sols)} IK solutions are in collision, e.g. {checker.contacts(sols[0])}",
                          contacts=checker.contacts(sols[0]))

    # ------------------------------------------------------------------ RPCs
    @_serialized
    def ik(self, req: api.IkRequest) -> api.IkReply:
        tool = self._tool(req.tool)
        seed = self.kin.check_q(req.q_seed) if req.q_seed is not None else self.cell.home_q
        q, n = self.solve_ik(self._pose(req.pose, "pose"), seed, tool,
                             self.checker(tool) if req.check_collision else None)
        return api.IkReply(q=q.tolist(), n_solutions=n)

    @_serialized
    def plan(self, req: api.PlanRequest) -> api.PlanReply:
        if (req.q_goal is None) == (req.pose_goal is None):
            raise ValidationFailed("expected exactly one of q_goal or pose_goal")
        tool = self._tool(req.tool)
        cc = self.checker(tool, held=req.held)
        q0 = self.kin.check_q(req.q_start)
        t0 = time.perf_counter()
        planner = RrtConnectPlanner(self.checker(tool, transfer=True, held=req.held))
        tail: np.ndarray | None = None
        if req.q_goal is not None:
            qg = self.kin.check_q(req.q_goal)
        else:
            goal = self._pose(req.pose_goal, "pose_goal")
            if req.approach_m > 0:
                pre = goal.copy()
                pre[:3, 3] -= req.approach_m * goal[:3, 2]  # back off along the tool axis
                qg, _ = self.solve_ik(pre, q0, tool, cc)
                tail = cartesian_line(self.ik_solver, self.checker(tool, self.winding_margin, held=req.held), qg,
                                      goal, self._tcp(tool))
            else:
                qg, _ = self.solve_ik(goal, q0, tool, cc)
        res: PlanResult = planner.plan(q0, qg, timeout_s=req.timeout_s)
        paths = [res.path] if tail is None else [res.path, tail]
        return api.PlanReply(trajectory=self._traj_msg(paths, time.perf_counter() - t0, [0.05, 0.01][:len(paths)]))

    @_serialized
    def plan_winding(self, req: api.PlanWindingRequest) -> api.PlanWindingReply:
        tool = self._tool(req.tool)
        if tool is None:
            raise ValidationFailed("winding needs a tool (e.g. 'winding_nozzle')")
        bad = [p for p in req.poles if not 1 <= p <= self.grid.n_poles]
        if bad:
            raise ValidationFailed(f"poles {bad} are not on the {self.grid.rows}x{self.grid.cols} grid "
                                   f"(expected 1..{self.grid.n_poles})")
        t0 = time.perf_counter()
        q0 = self.kin.check_q(req.q_start)
        tcp = self._tcp(tool)
        pg = self.cell.peg_grid
        z_wind = pg.plane_z + req.height_m
        z_safe = pg.plane_z + 0.06
        half = 0.5 * np.array([self.grid.pitch, self.grid.pitch])  # between four pegs, clear of all
        start_xy = self.grid.pole_xy(req.poles[0]) - half
        end_xy = self.grid.pole_xy(req.poles[-1]) + half
        wp = pole_winding_path(self.grid, req.poles, start_xy, end_xy, radius=req.radius_m, turns=req.turns)
        cc, cw = self.checker(tool), self.checker(tool, self.winding_margin)
        q_above, _ = self.solve_ik(tool_down_pose(*wp.xy[0], z_safe), q0, tool, cc)
        to_start = RrtConnectPlanner(self.checker(tool, transfer=True)).plan(q0, q_above, timeout_s=req.timeout_s).path
        down = cartesian_line(self.ik_solver, cw, q_above, tool_down_pose(*wp.xy[0], z_wind), tcp)
        qs = [down[-1]]
        for x, y in wp.xy[1:]:
            q = self.ik_solver.solve_world(tool_down_pose(x, y, z_wind), qs[-1], tcp)
            if np.max(np.abs(q - qs[-1])) > 0.1:
                raise Unreachable(f"winding path needs a joint jump of {np.max(np.abs(q - qs[-1])):.3f} rad near "
                                  f"({x:.3f}, {y:.3f})", residual=float(np.max(np.abs(q - qs[-1]))))
            qs.append(q)
        wind = np.array(qs)
        for a, b in itertools.pairwise(wind):
            if not cw.segment_free(a, b, 0.01):
                raise InCollision(f"winding path collides: {cw.contacts(b)}", contacts=cw.contacts(b))
        up = cartesian_line(self.ik_solver, cw, wind[-1], tool_down_pose(*wp.xy[-1], z_safe), tcp)
        # rest at the path's sharp corners (onto/off a winding circle, lane crossings between the pegs)
        cuts = [0, *corner_indices(wp.xy), len(wind) - 1]
        pieces = [wind[i:j + 1] for i, j in itertools.pairwise(sorted(set(cuts))) if j > i]
        traj = self._traj_msg([to_start, down, *pieces, up], time.perf_counter() - t0,
                              [0.05, 0.01, *[0.004] * len(pieces), 0.01])
        start = self.first_at(traj.q, [*wp.xy[0], z_wind], tcp)
        return api.PlanWindingReply(trajectory=traj, xy=wp.xy, start_index=start)

    def first_at(self, q: np.ndarray, xyz: Any, tcp: np.ndarray, tol_m: float = 0.003) -> int:
        """Index of the first joint sample whose TCP is within ``tol_m`` of ``xyz``."""
        target = np.asarray(xyz, dtype=float)
        for i, qi in enumerate(np.asarray(q, dtype=float)):
            if np.linalg.norm(self.kin.fk_world(qi, tcp)[:3, 3] - target) < tol_m:
                return i
        raise Unreachable(f"the winding trajectory never reaches its start point {target.round(4).tolist()} "
                          f"(within {tol_m * 1000:.0f} mm)", residual=tol_m)

    def select_poles(self, req: api.SelectPolesRequest) -> api.SelectPolesReply:
        g = self.grid
        grid = Grid(req.rows or g.rows, req.cols or g.cols, req.pitch or g.pitch,
                    tuple(req.origin_xy) if req.origin_xy is not None else g.origin_xy)
        xy = np.asarray(req.xy, dtype=float)
        fn = select_poles if req.method == "paper" else select_poles_circling
        poles = fn(xy, grid)
        st = pole_stats(xy, grid)
        return api.SelectPolesReply(poles=poles, threshold=st.threshold, counts=st.count_visits[1:].tolist())

    def coil_layout(self, req: api.CoilLayoutRequest) -> api.CoilLayoutReply:
        from services.planning.winding import CoilGeometry, coil_plan
        from shared.motors import coil_spec

        motor = self.cell.winding.motor(req.motor) if req.motor is not None else None  # NotFound names the closest
        layout = req.layout or (motor.layout if motor is not None else "orthogonal")
        spec = coil_spec(motor, layout=layout) if motor is not None else None
        vals: dict = {}
        for f in ("height", "width", "depth", "tooth_width", "turns", "wire_diameter"):
            v = getattr(req, f)
            if v is None and spec is not None:
                v = getattr(spec, f)
            if v is None:
                raise ValidationFailed(f"coil_layout needs {f!r} (or a motor M1..M5 to derive it from)")
            vals[f] = v
        plan = coil_plan(CoilGeometry(**vals, layout=layout), samples_per_turn=req.samples_per_turn)
        return api.CoilLayoutReply(
            turns=vals["turns"], turns_per_layer=plan.turns_per_layer, layers=plan.layers, cff=plan.cff, layout=layout,
            cff_max=plan.cff_max, wire_length_m=plan.wire_length, turn_height=plan.turn_height,
            turn_offset=plan.turn_offset, path=plan.path,
            tension_range_n=[spec.tension_min_n, spec.tension_max_n] if spec is not None else None)

    def execute(self, req: api.ExecuteRequest) -> api.ExecuteReply:
        """Forward a plan to the arm driver as one trajectory goal and wait for its result.

        The trajectory controller runs in the driver process, stepped by the device (the MuJoCo physics
        step, the UR's 500 Hz cycle); nothing here streams. A goal the driver pauses (a safety stop) is
        canceled, and the reply says the execution did not complete: the caller plans again from where
        the arm stopped once the stop is reset."""
        with self._lock:
            traj = self._plans.get(req.plan_id)
        if traj is None:
            raise NotFound(f"no plan {req.plan_id!r} (plans are kept for the last {self.keep_plans} requests)")
        if self.arm_rpc is None:
            raise DeviceError("no arm to send the trajectory to (the service runs without a bus)")
        if self.safety_stop:
            raise SafetyStop("the danger zone is not clear; execution refused")
        t0 = time.perf_counter()
        self.stop_event.clear()
        goal = self.arm_rpc("follow_trajectory", FollowTrajectoryRequest(
            t=traj.t - traj.t[0], q=traj.q, qd=traj.qd, speed_scale=req.speed_scale, holder="planning",
            goal_id=f"{req.plan_id}-{next(self._goal_seq)}"), FollowTrajectoryReply, 10.0)
        last_report = -1.0
        # a driver whose controller is not stepped (a wedged process) must not hold the caller forever
        deadline = time.perf_counter() + 2.0 * goal.duration_s + 30.0
        canceled = False
        while True:
            rep = self.arm_rpc("trajectory_result", TrajectoryResultRequest(goal_id=goal.goal_id, timeout_s=1.0),
                               TrajectoryResultReply, 10.0)
            if rep.done:
                break
            if time.perf_counter() > deadline and not canceled:
                log.warning("execute %s: goal %s has not ended %.0f s after its end; canceling it", req.plan_id,
                            goal.goal_id, goal.duration_s + 30.0)
                self.arm_rpc("cancel_trajectory", GoalRequest(goal_id=goal.goal_id), Ack, 10.0)
                canceled = True
                deadline = time.perf_counter() + 10.0
            elif canceled and time.perf_counter() > deadline:
                raise DeviceError(f"execute {req.plan_id}: the arm driver did not end goal {goal.goal_id}")
            fb = rep.feedback
            if fb is not None and fb.goal_id == goal.goal_id:
                if fb.progress - last_report >= 0.1:
                    last_report = fb.progress
                    self._progress(req.plan_id, fb.progress, fb.tau, "running")
                if fb.state == "paused" or self.stop_event.is_set():
                    self.arm_rpc("cancel_trajectory", GoalRequest(goal_id=goal.goal_id), Ack, 10.0)
        res = rep.result
        assert res is not None
        done = res.outcome == "succeeded"
        self._progress(req.plan_id, res.tau_end / res.duration if res.duration else 1.0, res.tau_end,
                       "done" if done else "stopped")
        if not done:
            log.info("execute %s: goal %s %s: %s", req.plan_id, res.goal_id, res.outcome, res.reason)
        return api.ExecuteReply(plan_id=req.plan_id, completed=done, duration_s=time.perf_counter() - t0,
                                samples_sent=0, final_error_rad=res.final_error_rad, goal_id=res.goal_id,
                                outcome=res.outcome, reason=res.reason,
                                tracking_error_median_rad=res.tracking_error_median_rad,
                                tracking_error_max_rad=res.tracking_error_max_rad)

    def _progress(self, pid: str, frac: float, t: float, state: str) -> None:
        if self.publish_progress is not None:
            self.publish_progress(api.ExecuteProgress(plan_id=pid, fraction=min(1.0, frac), t=t, state=state))
