"""Arm motions a job step composes from the services: plan with planning, execute, tools and suction.

Every helper calls ``ctx.checkpoint()`` first (a pause, cancel or safety stop takes effect between
motions) and turns an execution that stopped early into a pause when a safety stop is active, or a
DeviceError naming the motion otherwise. A planned motion the arm did not finish outside a safety stop
(its driver refused targets that came late on a loaded machine, the watchdog stopped it) is planned again
from where the arm stopped, up to ``REPLANS`` times, before the step fails.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from services.scheduler.context import JobContext
from shared.errors import DeviceError, InCollision, SafetyStop
from shared.messages import ArmState, keys

TOOL_DOWN = np.diag([1.0, -1.0, -1.0])  # tool z pointing down, x along world x
REPLANS = 2


class MotionIncomplete(DeviceError):
    """The arm did not reach the end of a motion and no safety stop explains it."""


def arm_state(ctx: JobContext, timeout: float = 3.0) -> ArmState:
    """The latest ArmState from the arm driver's stream."""
    return ctx.clients.latest(keys.arm_state(ctx.clients.cell), ArmState, timeout=timeout)


def arm_q(ctx: JobContext) -> list[float]:
    return [float(v) for v in arm_state(ctx).q[:6]]


def pose(R: np.ndarray, p: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(p, dtype=float)
    return T


def down_at(xyz: Any, yaw_rad: float = 0.0) -> np.ndarray:
    """A TCP pose at ``xyz`` with the tool axis pointing down, rotated by ``yaw`` about world z."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return pose(Rz @ TOOL_DOWN, xyz)


def yaw_of(T: np.ndarray) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def require_normal(ctx: JobContext, what: str) -> ArmState:
    """The arm's state, or SafetyStop (the runner pauses the job) if it is in a protective/safety stop."""
    st = arm_state(ctx)
    if st.safety_mode != "normal":
        raise SafetyStop(f"{what}: the arm is in {st.safety_mode.replace('_', ' ')}")
    return st


def execute(ctx: JobContext, plan_id: str, what: str, speed: float = 1.0,
            q_end: Any = None, tol_rad: float = 0.02) -> dict[str, Any]:
    """Execute a plan; check that the arm got to its end (a stopped arm ignores the servo stream)."""
    require_normal(ctx, what)
    rep = ctx.call("planning", "execute", timeout=600, plan_id=plan_id, speed_scale=speed)
    if not rep.completed:
        ctx.check_safety()
        if q_end is None:
            raise DeviceError(f"{what}: execution stopped after {rep.samples_sent} samples ({rep.duration_s:.1f} s)")
        # planning gives up when the arm has not settled within its own short window: give it longer
    if q_end is not None:
        deadline = time.monotonic() + (2.0 if rep.completed else 4.0)
        while True:
            st = arm_state(ctx)
            err = max(abs(a - b) for a, b in zip(st.q[:6], q_end))
            if err <= tol_rad:
                break
            if st.safety_mode != "normal":
                raise SafetyStop(f"{what}: the arm stopped ({st.safety_mode.replace('_', ' ')})")
            if time.monotonic() > deadline:
                raise MotionIncomplete(f"{what}: the arm is {err:.3f} rad from the end of the motion after it was sent "
                                  f"({rep.samples_sent} samples, planning: completed={rep.completed})")
            time.sleep(0.05)
    return {"duration_s": rep.duration_s}


def move_to(ctx: JobContext, T: np.ndarray, what: str, *, tool: str | None = None, approach_m: float = 0.0,
            speed: float = 1.0, timeout_s: float = 3.0, held: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Plan (RRT-Connect, then a straight approach of ``approach_m`` along the tool axis) and execute.
    ``held``: parts in the gripper as planning.HeldPrimitive fields (collision geometry in the flange frame)."""
    ctx.checkpoint()
    fields: dict[str, Any] = {"q_start": arm_q(ctx), "pose_goal": np.asarray(T, dtype=float),
                              "approach_m": approach_m, "timeout_s": timeout_s}
    if tool is not None:
        fields["tool"] = tool
    if held:
        fields["held"] = held
    return _plan_and_execute(ctx, fields, what, speed)


def _wait_still(ctx: JobContext, timeout_s: float = 2.0, tol_rad_s: float = 0.01) -> None:
    deadline = time.monotonic() + timeout_s
    while max(abs(v) for v in arm_state(ctx).dq[:6]) > tol_rad_s and time.monotonic() < deadline:
        time.sleep(0.02)


def _plan_and_execute(ctx: JobContext, fields: dict[str, Any], what: str, speed: float) -> dict[str, Any]:
    for attempt in range(REPLANS + 1):
        if attempt:
            _wait_still(ctx)
            fields["q_start"] = arm_q(ctx)
        tr = _plan(ctx, fields, what)
        try:
            out = execute(ctx, tr.plan_id, what, speed, q_end=np.asarray(tr.q)[-1])
        except MotionIncomplete as exc:
            if attempt == REPLANS:
                raise
            ctx.log.warning("%s; planning again from where the arm stopped (%d of %d)", exc, attempt + 1, REPLANS)
            continue
        return {"planned_s": tr.planning_time_s, "motion_s": tr.duration_s, **out,
                **({"replans": attempt} if attempt else {})}
    raise AssertionError("unreachable")


def _plan(ctx: JobContext, fields: dict[str, Any], what: str) -> Any:
    """planning.plan; a start with the mounted tool inside an obstacle (a failed winding left the nozzle
    among the pegs or in the coil's window) is first left straight up, once."""
    try:
        return ctx.call("planning", "plan", timeout=60, **fields).trajectory
    except InCollision as exc:
        contacts = exc.details.get("contacts") or []
        if "start configuration" not in str(exc) or not contacts or \
                not all(any(str(side).startswith("attached:") for side in pair) for pair in contacts):
            raise
        ctx.log.warning("%s: %s; lifting the tool straight up out of it first", what, exc)
        lift_straight_up(ctx, f"{what}: tool out of {sorted({str(b) for _, b in contacts})}")
        fields["q_start"] = arm_q(ctx)
        return ctx.call("planning", "plan", timeout=60, **fields).trajectory


def lift_straight_up(ctx: JobContext, what: str, dz: float = 0.10, speed: float = 0.03) -> dict[str, Any]:
    """Move the flange (so every point of the tool) straight up by ``dz`` on the servo stream, orientation
    kept: the way out of the peg field or a coil's window for a tool that points down into it."""
    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics
    from shared.cell import load_cell

    cell = load_cell()
    kin = Kinematics(world_T_base=cell.robot_base)
    ik = UrAnalyticIK(kin)
    qs = [np.asarray(arm_q(ctx), dtype=float)]
    F0 = kin.fk_world(qs[0])
    n = max(2, int(np.ceil(dz / 0.005)))
    for s in np.linspace(0.0, 1.0, n + 1)[1:]:
        F = F0.copy()
        F[2, 3] += dz * s
        q = ik.solve_world(F, qs[-1], np.eye(4))
        if np.max(np.abs(q - qs[-1])) > 0.2:
            raise DeviceError(f"{what}: lifting straight up needs a joint jump of {np.max(np.abs(q - qs[-1])):.2f} rad")
        qs.append(q)
    return play_open_loop(ctx, np.linspace(0.0, dz / speed, n + 1), np.array(qs), what)


def move_joints(ctx: JobContext, q: Any, what: str, speed: float = 1.0) -> dict[str, Any]:
    ctx.checkpoint()
    return _plan_and_execute(ctx, {"q_start": arm_q(ctx), "q_goal": [float(v) for v in q]}, what, speed)


def home(ctx: JobContext, tol_rad: float = 0.02) -> dict[str, Any]:
    """Move to the cell's home configuration (planned, collision-checked) unless already there."""
    from shared.cell import load_cell

    q_home = [float(v) for v in load_cell().home_q]
    if max(abs(a - b) for a, b in zip(arm_q(ctx), q_home)) <= tol_rad:
        return {"motion_s": 0.0}
    return move_joints(ctx, q_home, "to the home configuration")


def mount(ctx: JobContext, tool: str) -> dict[str, Any]:
    """Fetch ``tool`` from the rack with the tool changer (from the home configuration: the changer's
    rack moves are solved by IK seeded at the current joints, which is reliable from home)."""
    ctx.checkpoint()
    home(ctx)
    st = ctx.call("toolchanger", "mount", timeout=120, tool=tool)
    if st.tool != tool or not st.locked:
        raise DeviceError(f"mounting {tool}: the tool changer reports tool={st.tool!r} locked={st.locked}")
    return {"tool": st.tool}


def vacuum(ctx: JobContext, on: bool, wait_s: float = 0.5) -> Any:
    ctx.checkpoint()
    return ctx.call("toolchanger", "vacuum", timeout=30, on=on, wait_s=wait_s)


def ground_truth(ctx: JobContext) -> Any:
    """The simulated world's ground truth (poses of named objects, sim time) — sim deployments only."""
    return ctx.call("sim", "get_ground_truth", timeout=10)


def sim_time(ctx: JobContext) -> float | None:
    try:
        return float(ground_truth(ctx).sim_time_s)
    except Exception:  # noqa: BLE001 - a real cell has no sim clock
        return None


def mat(v: Any) -> np.ndarray:
    """A 4x4 pose from 16 row-major floats or a nested list/array."""
    return np.asarray(v, dtype=float).reshape(4, 4)


def winding_start(t: Any, q: Any, start_xyz: Any, tool: str = "winding_nozzle", tol_m: float = 0.003) -> int:
    """Index of the first trajectory sample whose tool tip is at ``start_xyz`` (where the winding begins).

    Planning's winding trajectories first travel to the start (RRT, then straight down); the wire must be
    clamped there, at the nozzle, so that no slack is left between the clamp and the nozzle.
    """
    from services.planning.kinematics import Kinematics
    from shared.cell import load_cell

    cell = load_cell()
    kin = Kinematics(world_T_base=cell.robot_base)
    tcp = cell.tools[tool].flange_T_tcp
    target = np.asarray(start_xyz, dtype=float)
    qs = np.asarray(q, dtype=float)
    for i, qi in enumerate(qs):
        if np.linalg.norm(kin.fk_world(qi, tcp)[:3, 3] - target) < tol_m:
            return i
    raise DeviceError(f"the winding trajectory never reaches its start point {target.round(4).tolist()} "
                      f"(within {tol_m * 1000:.0f} mm)")


def play_open_loop(ctx: JobContext, t: Any, q: Any, what: str) -> dict[str, Any]:
    """Play a trajectory on the servo stream at its own timing (no tension feedback)."""
    from services.scheduler.tension_control import TensionPI, play
    from shared.messages import ServoTarget

    key = keys.arm_servo(ctx.clients.cell)
    fixed = TensionPI(0.0, 1.0, kp=0.0, ki=0.0, min_scale=1.0, max_scale=1.0)

    def send(qi: np.ndarray, dq: np.ndarray) -> None:
        ctx.clients.publish(key, ServoTarget(q=[float(v) for v in qi], dq=[float(v) for v in dq]))

    res = play(np.asarray(t, dtype=float), np.asarray(q, dtype=float), fixed, send, lambda: None,
               lambda _tau: ctx.checkpoint())
    if not res.completed:
        raise DeviceError(f"{what}: playback stopped at {res.tau_end:.2f} s")
    return {"duration_s": res.duration_s}


STALE_TENSION_S = 0.05  # five periods of the 100 Hz tension stream: older readings do not steer the winding


def wind(ctx: JobContext, t: Any, q: Any, lo: float, hi: float, what: str, resume_key: str = "tau") -> dict[str, Any]:
    """Play a winding trajectory on the arm's servo stream with closed-loop tension control.

    The tension stream is recorded during the playback (returned as arrays ``trace_t``/``trace_f``, with
    ``trace_t`` in seconds from ``trace_t0``, the first reading's wall-clock stamp); the
    path position ``tau`` is saved in the step's checkpoint every 0.5 s of trajectory time, so a winding
    paused by a safety stop continues where it stopped.
    """
    from services.scheduler.tension_control import TensionPI, play
    from shared.messages import ServoTarget, TensionReading

    cell = ctx.clients.cell
    servo_key = keys.arm_servo(cell)
    tension_key = keys.tension(cell)
    ctx.clients.latest(tension_key, TensionReading, timeout=3.0)
    tau0 = float(ctx.checkpoint_data.get(resume_key, 0.0))
    last_saved = [tau0]

    def send(qi: np.ndarray, dq: np.ndarray) -> None:
        ctx.clients.publish(servo_key, ServoTarget(q=[float(v) for v in qi], dq=[float(v) for v in dq]))

    def read() -> float | None:
        msg, age = ctx.clients.latest_with_age(tension_key, TensionReading, timeout=1.0)
        if str(getattr(msg.state, "value", msg.state)) == "broken":
            raise DeviceError(f"{what}: the wire broke (tension {msg.tension_n:.1f} N)")
        return float(msg.tension_n) if age <= STALE_TENSION_S else None

    def checkpoint(tau: float) -> None:
        if tau - last_saved[0] >= 0.5:
            ctx.save_checkpoint({resume_key: tau})
            last_saved[0] = tau
        ctx.checkpoint()

    with ctx.clients.record(tension_key, TensionReading) as trace:
        res = play(np.asarray(t, dtype=float), np.asarray(q, dtype=float), TensionPI(lo, hi), send, read,
                   checkpoint, tau0=tau0)
    tt = np.array([m.stamp_ns for m in trace], dtype=float) * 1e-9
    ff = np.array([m.tension_n for m in trace], dtype=float)
    t0 = float(tt[0]) if tt.size else 0.0
    tt -= t0
    inside = float(np.mean((ff >= lo) & (ff <= hi))) if ff.size else float("nan")
    return {"completed": res.completed, "duration_s": res.duration_s, "mean_speed_scale": float(np.mean(res.scales)),
            "tension_in_range": inside, "tension_max_n": float(ff.max()) if ff.size else float("nan"),
            "trace_t": tt, "trace_f": ff, "trace_t0": t0}
