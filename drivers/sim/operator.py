"""The simulated operator who teaches the cell.

**Kinesthetic demonstrations** (door module pick-and-insert, Sec. 3): the arm is in freedrive and the
operator's hand pulls the flange along a human-like path with the compliance of a human arm (a spring
of 600 N/m and 40 N m/rad with damping, applied as an external wrench on the wrist each physics step).
The path is a chain of minimum-jerk segments through approach, pick, lift, an arced transfer and a slow
insertion, with dwell times. Each *subject* has a personal style drawn from a generator seeded by the
subject's name (arc height, lateral bias, speed profile, tremor); each *trial* adds smaller variation
from ``seed``. What is recorded is the arm's own joint stream (the arm driver's state at its rate), so
the data carry the arm's dynamics, not the operator's intention; the intention is kept beside it as
ground truth.

**Winding demonstrations** (lab scenario, Sec. 4.2.1): a hand-held tool (mocap body ``demo_tool``) is
moved over the peg grid, below the peg tops around each chosen pole (``turns`` times, entering from the
side of the previous pole) and lifted over the grid between poles, from a start point ("pos -1") to an
end point ("pos +inf"). The cameras see the tool; its true tip path, entry and exit points are returned.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from drivers.arm.base import Arm
from drivers.sim.world import World
from shared.errors import ValidationFailed

HAND_K = 600.0  # N/m
HAND_D = 60.0  # N s/m
HAND_KR = 40.0  # N m/rad
HAND_DR = 3.0  # N m s/rad
RECORD_HZ = 125.0


def _min_jerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


@dataclass
class Path:
    """Piecewise minimum-jerk path through key points (positions and yaw) at key times."""

    times: np.ndarray  # (K,)
    points: np.ndarray  # (K, 3)
    yaws: np.ndarray  # (K,)

    def at(self, t: float) -> tuple[np.ndarray, float]:
        ts = self.times
        if t <= ts[0]:
            return self.points[0].copy(), float(self.yaws[0])
        if t >= ts[-1]:
            return self.points[-1].copy(), float(self.yaws[-1])
        i = int(np.searchsorted(ts, t) - 1)
        s = float(_min_jerk(np.array((t - ts[i]) / (ts[i + 1] - ts[i]))))
        p = (1 - s) * self.points[i] + s * self.points[i + 1]
        y = (1 - s) * self.yaws[i] + s * self.yaws[i + 1]
        return p, float(y)


def subject_rng(subject: str) -> np.random.Generator:
    h = int.from_bytes(hashlib.sha256(subject.encode()).digest()[:8], "little")
    return np.random.default_rng(h)


def _yaw_of(T: np.ndarray) -> float:
    return math.atan2(T[1, 0], T[0, 0])


class Operator:
    """A person at the cell: guides the arm in freedrive, moves the winding tool over the grid."""

    def __init__(self, world: World, arm: Arm) -> None:
        self.world = world
        self.arm = arm
        m = world.model
        self._wrist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "wrist_3_link")
        self._demo_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "demo_tool")])
        self._busy = False
        self.last_swap: list[tuple[str, float]] = []  # (motion, sim s) of the last stator swap

    # --------------------------------------------------------------------------------------- helpers
    def _run(self, duration: float, hook: Callable[[], None], step: bool) -> None:
        """Run ``hook`` every physics step for ``duration`` s of sim time."""
        w = self.world
        w.add_pre_step(hook)
        try:
            if step:
                w.advance(duration)
            else:
                end = w.time + duration
                wall_end = time.monotonic() + 10 * duration + 10
                while w.time < end:
                    if time.monotonic() > wall_end:
                        raise ValidationFailed("the simulation is not advancing (is the world runner stopped?)")
                    time.sleep(0.01)
        finally:
            w.remove_hook(hook)

    # --------------------------------------------------------------------------------- kinesthetic
    def pick_insert_path(self, duration: float, subject: str, seed: int | None) -> tuple[Path, dict[str, np.ndarray]]:
        w = self.world
        cell = w.cell
        sr = subject_rng(subject)
        tr = np.random.default_rng(seed)
        style = {"arc": sr.uniform(0.05, 0.16), "lateral": sr.uniform(-0.05, 0.05), "skew": sr.uniform(0.8, 1.25),
                 "hover": sr.uniform(0.08, 0.14), "insert_slow": sr.uniform(1.0, 1.6)}
        tool = w.tools.mounted
        tool_len = cell.tools[tool].flange_T_tcp[2, 3] if tool else 0.0
        M = w.object_pose("module")
        D = w.object_pose("door") @ cell.door.door_T_module_mount
        start = w.flange_pose()
        pick = M[:3, 3] + [0.0, 0.0, tool_len + 0.002]
        place = D[:3, 3] + [0.0, 0.0, tool_len + 0.002]
        hover = style["hover"] + tr.uniform(-0.01, 0.01)
        pre_pick = pick + [0.0, 0.0, hover]
        pre_place = place + [0.0, 0.0, hover]
        mid = 0.5 * (pre_pick + pre_place)
        d = pre_place[:2] - pre_pick[:2]
        normal = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-9)
        via = mid + np.r_[normal * (style["lateral"] + tr.uniform(-0.01, 0.01)), style["arc"] + tr.uniform(-0.01, 0.01)]
        pts = np.array([start[:3, 3], pre_pick, pick, pick, pre_pick, via, pre_place, place, place, pre_place])
        fr = np.array([0.18, 0.09, 0.07, 0.07, 0.1, 0.1, 0.09 * style["insert_slow"], 0.07, 0.08]) * \
            np.array([style["skew"], 1, 1, 1, 1, 1 / style["skew"], 1, 1, 1])
        fr *= np.exp(tr.normal(0.0, 0.08, fr.size))
        times = np.r_[0.0, np.cumsum(fr / fr.sum() * duration)]
        # the hand turns the flange about the vertical by how much module and door are turned from nominal
        y_start = _yaw_of(start)
        nominal_mount = cell.door.door_nominal_pose @ cell.door.door_T_module_mount
        y_p = y_start + _wrap(_yaw_of(M) - _yaw_of(cell.door.module_nominal_pose))
        y_d = y_start + _wrap(_yaw_of(D) - _yaw_of(nominal_mount))
        yaws = np.array([y_start, y_start, y_p, y_p, y_p, 0.5 * (y_p + y_d), y_d, y_d, y_d, y_d], dtype=float)
        info = {}
        for key, p, y in (("pick", pick, y_p), ("place", place, y_d)):
            T = np.eye(4)
            T[:3, :3] = _rz(y - y_start) @ start[:3, :3]
            T[:3, 3] = p
            info[key] = T
        return Path(times, pts, yaws), info

    def demonstrate(self, task: str = "pick_insert", subject: str = "operator", duration_s: float = 8.0,
                    seed: int | None = None, step: bool = False) -> dict[str, Any]:
        """Guide the arm (in freedrive) along a pick-and-insert motion; returns the recording."""
        if task != "pick_insert":
            raise ValidationFailed(f"expected task 'pick_insert' (door module), got {task!r}")
        if self._busy:
            raise ValidationFailed("the operator is already demonstrating")
        self._busy = True
        w, arm = self.world, self.arm
        was_free = arm.read_state().robot_mode == "freedrive"
        try:
            if not was_free:
                arm.freedrive(True)
                if step:
                    w.step(2)
            path, info = self.pick_insert_path(duration_s, subject, seed)
            R0 = w.flange_pose()[:3, :3]
            sr = subject_rng(subject + "/tremor")
            trem_amp, trem_f, trem_ph = sr.uniform(0.0005, 0.002), sr.uniform(7.0, 11.0), sr.uniform(0, 6.28, 3)
            t0 = w.time
            decim = max(1, int(round(1.0 / (RECORD_HZ * w.dt))))
            rec_t: list[float] = []
            rec_q: list[np.ndarray] = []
            rec_x: list[np.ndarray] = []
            dev = [0.0]
            n = [0]
            jacp = np.zeros((3, w.model.nv))
            jacr = np.zeros((3, w.model.nv))
            yaw0 = _yaw_of(w.flange_pose())

            def hook() -> None:
                d = w.data
                t = w.time - t0
                p_des, yaw = path.at(t)
                p_des = p_des + trem_amp * np.sin(2 * np.pi * trem_f * t + trem_ph)
                F = w.tools.flange_pose()
                mujoco.mj_jac(w.model, d, jacp, jacr, F[:3, 3], w.arm.flange_body)
                v = jacp @ d.qvel
                om = jacr @ d.qvel
                force = HAND_K * (p_des - F[:3, 3]) - HAND_D * v
                R_des = _rz(yaw - yaw0) @ R0
                err = _rot_log(R_des @ F[:3, :3].T)
                torque = HAND_KR * err - HAND_DR * om
                com = d.xipos[self._wrist]
                d.xfrc_applied[self._wrist, :3] = force
                d.xfrc_applied[self._wrist, 3:] = torque + np.cross(F[:3, 3] - com, force)
                if n[0] % decim == 0:
                    rec_t.append(t)
                    rec_q.append(w.arm.q())
                    rec_x.append(p_des)
                    dev[0] = max(dev[0], float(np.linalg.norm(p_des - F[:3, 3])))
                n[0] += 1

            try:
                self._run(duration_s, hook, step)
            finally:
                with w.lock:
                    w.data.xfrc_applied[self._wrist] = 0.0
            if not was_free:
                arm.freedrive(False)
                if step:
                    w.step(2)
            t_arr = np.asarray(rec_t)
            return {"task": task, "subject": subject, "duration_s": float(t_arr[-1] if t_arr.size else 0.0),
                    "samples": len(rec_t), "rate_hz": RECORD_HZ, "t": t_arr, "q": np.asarray(rec_q),
                    "tcp_intended": np.asarray(rec_x), "pick_pose": info["pick"], "place_pose": info["place"],
                    "max_deviation_mm": 1000.0 * dev[0]}
        finally:
            self._busy = False

    def demonstrate_rpc(self, r: Any) -> Any:
        from drivers.api import DemonstrateReply

        out = self.demonstrate(r.task, r.subject, r.duration_s, r.seed)
        out["pick_pose"] = out["pick_pose"].reshape(16).tolist()
        out["place_pose"] = out["place_pose"].reshape(16).tolist()
        return DemonstrateReply(**out)

    # ----------------------------------------------------------------------------------------- winding
    def winding_path(self, poles: list[int], duration: float, turns: float = 2.0, seed: int | None = None,
                     subject: str = "operator") -> dict[str, Any]:
        g = self.world.cell.peg_grid
        if not poles or any(not isinstance(k, int) or not 1 <= k <= g.n_poles for k in poles):
            raise ValidationFailed(f"expected pole numbers 1..{g.n_poles}, got {poles}")
        if len(set(poles)) != len(poles):
            raise ValidationFailed(f"each pole can be visited once per demonstration, got {poles}")
        sr, tr = subject_rng(subject + "/winding"), np.random.default_rng(seed)
        r_w = g.pitch * sr.uniform(0.3, 0.4)  # winding radius around the pole
        z_low = g.plane_z - g.peg_height * sr.uniform(0.3, 0.5)
        z_high = g.plane_z + sr.uniform(0.03, 0.05)
        start = np.r_[g.origin_xy + [-0.10, -0.06], z_high]  # pos -1
        end = np.r_[g.origin_xy + [(g.cols - 1) * g.pitch + 0.10, (g.rows - 1) * g.pitch + 0.06], z_high]  # pos +inf
        seq = [start]
        entries, exits = [], []
        prev_xy = start[:2]
        direction = 1.0 if sr.uniform() < 0.7 else -1.0  # most people wind counter-clockwise
        for k in poles:
            c = g.pole_xy(k)
            a_in = math.atan2(prev_xy[1] - c[1], prev_xy[0] - c[0]) + tr.normal(0.0, 0.15)
            entry = c + r_w * np.array([math.cos(a_in), math.sin(a_in)])
            seq += [np.r_[entry, z_high], np.r_[entry, z_low]]
            n_arc = int(36 * turns)
            for i in range(1, n_arc + 1):
                a = a_in + direction * 2 * math.pi * turns * i / n_arc
                rr = r_w * (1 + 0.05 * tr.normal())
                seq.append(np.r_[c + rr * np.array([math.cos(a), math.sin(a)]), z_low])
            ex = seq[-1][:2].copy()
            seq.append(np.r_[ex, z_high])
            entries.append(entry)
            exits.append(ex)
            prev_xy = c
        seq.append(end)
        pts = np.array(seq)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        seg = np.maximum(seg, 1e-4)
        times = np.r_[0.0, np.cumsum(seg / seg.sum() * duration)]
        return {"times": times, "points": pts, "entries": np.array(entries), "exits": np.array(exits)}

    def demonstrate_winding(self, poles: list[int], duration_s: float = 30.0, seed: int | None = None,
                            subject: str = "operator", turns: float = 2.0, step: bool = False) -> dict[str, Any]:
        if self._busy:
            raise ValidationFailed("the operator is already demonstrating")
        self._busy = True
        w = self.world
        try:
            plan = self.winding_path(poles, duration_s, turns, seed, subject)
            times, pts = plan["times"], plan["points"]
            t0 = w.time
            rec_t: list[float] = []
            rec_x: list[np.ndarray] = []
            decim = max(1, int(round(1.0 / (100.0 * w.dt))))
            n = [0]
            mid = self._demo_mocap

            def hook() -> None:
                t = w.time - t0
                p = np.array([np.interp(t, times, pts[:, i]) for i in range(3)])
                w.data.mocap_pos[mid] = p
                if n[0] % decim == 0:
                    rec_t.append(t)
                    rec_x.append(p)
                n[0] += 1

            self._run(duration_s, hook, step)
            with w.lock:
                w.data.mocap_pos[mid] = [-1.5, -1.5, 0.05]  # put the tool down off the table
            return {"poles": list(poles), "duration_s": duration_s, "samples": len(rec_t), "t": np.asarray(rec_t),
                    "xyz": np.asarray(rec_x), "entry_points": plan["entries"], "exit_points": plan["exits"]}
        finally:
            self._busy = False

    # ------------------------------------------------------------------------------ changeover
    def stand_spot(self) -> np.ndarray:
        """Where the operator stands to change the stator: 0.5 m beyond the stand, seen from the robot."""
        from shared.operator_model import stand_spot

        return stand_spot(self.world.cell)

    def _walk(self, xy: np.ndarray, timeout_s: float = 120.0) -> None:
        w = self.world
        w.person.move_to(xy)
        wall_end = time.monotonic() + timeout_s
        while w.person.walking:
            if time.monotonic() > wall_end:
                raise ValidationFailed("the operator did not arrive (is the world runner stopped?)")
            time.sleep(0.02)

    def swap_stator(self, motor: str, handling_s: float = 0.0) -> tuple[str, float]:
        """Change the stator on the stand. ``handling_s = 0``: an instant swap, nobody walks. Otherwise the
        operator does it, motion by motion as shared/operator_model.py times them (walks at the cell's walking
        speed round the cell's side to the stand, unclamps, takes the wound stator to the rack, brings the next
        one, seats and clamps it, walks back): the walks are the person walking in the world, the handling
        motions take their modelled sim time, stretched so that they last ``handling_s`` in total when that
        is longer than the model's (a slower operator, an extra check). The safety monitor sees all of it.
        Returns the previous motor and the sim time it took (``last_swap`` keeps the motions' times)."""
        from shared.operator_model import handling_model, swap_plan

        w = self.world
        if handling_s <= 0:
            return w.swap_stator(motor), 0.0
        if motor not in w.cell.winding.motors:
            raise ValidationFailed(f"expected a motor of {sorted(w.cell.winding.motors)}, got {motor!r}")
        if self._busy:
            raise ValidationFailed("the operator is busy (a demonstration is running)")
        self._busy = True
        t0 = w.time
        try:
            plan = swap_plan(w.cell, w.person.position, handling_model(w.cell))
            model_handling = plan.breakdown["handling_s"]
            stretch = max(1.0, handling_s / model_handling) if model_handling > 0 else 1.0
            prev = w.stator_motor
            done: list[tuple[str, float]] = []
            for m in plan.motions:
                ts = w.time
                if m.kind == "walk" and m.to_xy is not None:
                    self._walk(np.asarray(m.to_xy))
                else:
                    self._run(m.duration_s * stretch, lambda: None, False)
                if m.swap_here:
                    prev = w.swap_stator(motor)
                done.append((m.name, w.time - ts))
            self.last_swap = done
            return prev, w.time - t0
        finally:
            self._busy = False

    def demonstrate_winding_rpc(self, r: Any) -> Any:
        from drivers.api import DemonstrateWindingReply

        out = self.demonstrate_winding(r.poles, r.duration_s, r.seed, r.subject, r.turns)
        return DemonstrateWindingReply(**out)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector of R (axis * angle)."""
    ang = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0)))
    if ang < 1e-9:
        return np.zeros(3)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return v * (ang / (2.0 * math.sin(ang))) if ang < math.pi - 1e-6 else v * 0.5
