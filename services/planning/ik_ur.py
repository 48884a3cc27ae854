"""Analytic inverse kinematics of the UR arms: all eight closed-form solutions.

Method (after Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/UR-10 arms", 2013):
the UR DH chain has a spherical-like wrist offset, so joint 1 follows from the wrist centre
``p05 = p - d6 z6`` (two solutions), joint 5 from the flange position seen in the joint-1 plane
(two), joint 6 from the flange orientation, and joints 2-4 from a planar 3R problem in the joint-1
frame (elbow up/down: two). 2 x 2 x 2 = 8 solutions.

Frames reconciled with the URDF (checked against Pinocchio FK in tests/planning/test_ik.py): the DH
base frame is the URDF ``base`` frame, i.e. ``base_link`` rotated by pi about z
(``base_link_T_dh = Rz(pi)``), and the DH flange frame is exactly the URDF ``tool0`` frame. The URDF
joint zeros coincide with the DH zeros (arm stretched along -x of the DH base).

:meth:`UrAnalyticIK.solve` returns the solution nearest the current configuration after choosing,
joint by joint, the 2*pi wrap that is nearest the current value within the joint limits (the UR10's
limits are +/-2 pi, elbow +/-pi), verifies it with Pinocchio FK, and raises
:class:`shared.errors.Unreachable` with the residual otherwise. :meth:`solve_batch` solves many poses
at once with numpy (used for Cartesian paths and benchmarks).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from services.planning.kinematics import Kinematics
from shared.errors import Unreachable, ValidationFailed

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True)
class UrDH:
    """The six DH lengths of a UR arm (metres). Defaults: UR10 (CB series), matching example-robot-data."""

    d1: float = 0.1273
    a2: float = -0.612
    a3: float = -0.5723
    d4: float = 0.163941
    d5: float = 0.1157
    d6: float = 0.0922


UR10_DH = UrDH()
_EPS_ACOS = 1e-9  # acos arguments this far beyond +/-1 are clipped (boundary poses), further: unreachable
_SING_S5 = 1e-9  # |sin(q5)| below this: wrist singular, q6 taken from the hint


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % TWO_PI - math.pi


class UrAnalyticIK:
    """Closed-form IK of a UR arm for the flange (tool0) pose expressed in base_link."""

    def __init__(self, kin: Kinematics | None = None, dh: UrDH = UR10_DH, tol: float = 1e-5) -> None:
        self.kin = kin if kin is not None else Kinematics()
        self.dh = dh
        self.tol = tol
        self.lower = [float(v) for v in self.kin.lower]
        self.upper = [float(v) for v in self.kin.upper]

    # ------------------------------------------------------------------ raw solutions (scalar, fast)
    def solve_all(self, base_T_flange: np.ndarray, q6_hint: float = 0.0) -> tuple[list[list[float]], str]:
        """All closed-form solutions (angles in (-pi, pi]) for a base_link_T_tool0 pose.

        Returns (solutions, reason): up to eight 6-lists, and when there are none, the reason as text
        (``"reach:<residual m>"``-style strings parsed by :meth:`solve`).
        """
        dh = self.dh
        M = base_T_flange
        # DH base = Rz(pi) * base_link: negate x and y rows.
        r00, r01, r02 = -M[0][0], -M[0][1], -M[0][2]
        r10, r11, r12 = -M[1][0], -M[1][1], -M[1][2]
        r20, r21, r22 = M[2][0], M[2][1], M[2][2]
        px, py, pz = -M[0][3], -M[1][3], M[2][3]
        # wrist centre
        p5x, p5y = px - dh.d6 * r02, py - dh.d6 * r12
        rxy = math.hypot(p5x, p5y)
        if rxy < abs(dh.d4) - 1e-12:
            return [], f"shoulder:{abs(dh.d4) - rxy:.3e}"
        psi = math.atan2(p5y, p5x)
        phi = math.acos(min(1.0, dh.d4 / rxy))
        sols: list[list[float]] = []
        worst = 0.0
        for t1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
            s1, c1 = math.sin(t1), math.cos(t1)
            arg5 = (px * s1 - py * c1 - dh.d4) / dh.d6
            if abs(arg5) > 1.0 + _EPS_ACOS:
                worst = max(worst, (abs(arg5) - 1.0) * dh.d6)
                continue
            a5 = math.acos(max(-1.0, min(1.0, arg5)))
            for t5 in (a5, -a5):
                s5, c5 = math.sin(t5), math.cos(t5)
                if abs(s5) < _SING_S5:
                    t6 = q6_hint
                else:
                    t6 = math.atan2((-r01 * s1 + r11 * c1) / s5, (r00 * s1 - r10 * c1) / s5)
                s6, c6 = math.sin(t6), math.cos(t6)
                # z4 = -s6 x6 - c6 y6 ; x4 = R (c5 c6, -c5 s6, -s5)
                z4x, z4y, z4z = -s6 * r00 - c6 * r01, -s6 * r10 - c6 * r11, -s6 * r20 - c6 * r21
                u, v, w = c5 * c6, -c5 * s6, -s5
                x4x = r00 * u + r01 * v + r02 * w
                x4y = r10 * u + r11 * v + r12 * w
                x4z = r20 * u + r21 * v + r22 * w
                # wrist-1 origin p04 = p05 - d5 z4, expressed in frame 1 (x1=(c1,s1,0), y1=z0)
                qx = p5x - dh.d5 * z4x
                qy = p5y - dh.d5 * z4y
                qz = pz - dh.d6 * r22 - dh.d5 * z4z - dh.d1
                ax = c1 * qx + s1 * qy
                ay = qz
                arg3 = (ax * ax + ay * ay - dh.a2 * dh.a2 - dh.a3 * dh.a3) / (2.0 * dh.a2 * dh.a3)
                if abs(arg3) > 1.0 + _EPS_ACOS:
                    worst = max(worst, math.hypot(ax, ay) - abs(dh.a2 + dh.a3) if arg3 > 0 else
                                abs(abs(dh.a2) - abs(dh.a3)) - math.hypot(ax, ay))
                    continue
                a3 = math.acos(max(-1.0, min(1.0, arg3)))
                t234 = math.atan2(x4z, c1 * x4x + s1 * x4y)
                for t3 in (a3, -a3):
                    t2 = math.atan2(ay, ax) - math.atan2(dh.a3 * math.sin(t3), dh.a2 + dh.a3 * math.cos(t3))
                    t4 = t234 - t2 - t3
                    sols.append([_wrap_pi(t1), _wrap_pi(t2), t3, _wrap_pi(t4), t5, _wrap_pi(t6)])
        return sols, ("" if sols else f"reach:{worst:.3e}")

    # ------------------------------------------------------------------ choose and verify
    def _wrap_near(self, sol: list[float], q_ref: list[float]) -> list[float] | None:
        """Per joint, the 2*pi wrap of ``sol`` nearest ``q_ref`` that lies within the limits."""
        out = []
        lower, upper = self.lower, self.upper
        for j in range(6):
            a, r = sol[j], q_ref[j]
            c = a + TWO_PI * round((r - a) / TWO_PI)
            lo, hi = lower[j] - 1e-9, upper[j] + 1e-9
            if c > hi:
                c -= TWO_PI
            elif c < lo:
                c += TWO_PI
            if c < lo or c > hi:
                return None
            out.append(c)
        return out

    def _verify(self, q: np.ndarray, T: np.ndarray) -> float:
        """Largest of position error (m) and rotation error (rad) of FK(q) against T."""
        F = self.kin.fk(q)
        dp = float(np.linalg.norm(F[:3, 3] - T[:3, 3]))
        dr = float(np.linalg.norm(pin.log3(F[:3, :3].T @ T[:3, :3])))
        return max(dp, dr)

    def solutions(self, base_T_flange: np.ndarray, q_current: np.ndarray | None = None) -> np.ndarray:
        """All solutions, each wrapped nearest ``q_current`` within limits, sorted by distance. (n, 6)."""
        qc = [0.0] * 6 if q_current is None else [float(v) for v in q_current]
        raw, _ = self.solve_all(np.asarray(base_T_flange, dtype=float).tolist(), qc[5])
        wrapped = [w for w in (self._wrap_near(s, qc) for s in raw) if w is not None]
        wrapped.sort(key=lambda w: sum((a - b) ** 2 for a, b in zip(w, qc)))
        return np.array(wrapped, dtype=float).reshape(-1, 6)

    def solve(self, base_T_flange: np.ndarray, q_current: np.ndarray | None = None) -> np.ndarray:
        """The solution nearest ``q_current`` (within limits, verified by FK to ``tol``).

        Raises Unreachable (details: residual in metres) when the pose is outside the workspace or
        every solution violates the joint limits.
        """
        T = np.asarray(base_T_flange, dtype=float)
        if T.shape != (4, 4):
            raise ValidationFailed(f"expected a 4x4 pose, got shape {T.shape}")
        L = T.tolist()
        if not math.isfinite(sum(L[0]) + sum(L[1]) + sum(L[2])):
            raise ValidationFailed("expected a finite 4x4 pose, got NaN or inf entries")
        qc = [0.0] * 6 if q_current is None else q_current.tolist() if isinstance(q_current, np.ndarray) else [float(v) for v in q_current]
        raw, reason = self.solve_all(L, qc[5])
        if not raw:
            kind, _, res = reason.partition(":")
            where = "inside the shoulder cylinder" if kind == "shoulder" else "outside the arm's reach"
            raise Unreachable(f"pose is {where} (residual {res} m)", residual=float(res))
        best, bd = None, math.inf
        # Cheap lower bound first: distance to the nearest 2*pi wrap ignoring limits. If the best
        # candidate's limited wrap attains its bound it is optimal; otherwise scan all solutions.
        bounds = [sum(((a - r + math.pi) % TWO_PI - math.pi) ** 2 for a, r in zip(s, qc)) for s in raw]
        i0 = min(range(len(raw)), key=bounds.__getitem__)
        w0 = self._wrap_near(raw[i0], qc)
        if w0 is not None and sum((a - b) ** 2 for a, b in zip(w0, qc)) <= bounds[i0] + 1e-12:
            best, bd, raw = w0, bounds[i0], []
        for s in raw:
            w = self._wrap_near(s, qc)
            if w is None:
                continue
            d = sum((a - b) ** 2 for a, b in zip(w, qc))
            if d < bd:
                best, bd = w, d
        if best is None:
            raise Unreachable(f"all {len(raw)} IK solutions violate the joint limits", residual=0.0)
        q = np.array(best)
        res = self._verify(q, T)
        if res > self.tol:
            raise Unreachable(f"closed-form solution misses the pose by {res:.2e} (m or rad)", residual=res)
        return q

    def solve_world(self, world_T_tcp: np.ndarray, q_current: np.ndarray | None = None,
                    flange_T_tcp: np.ndarray | None = None) -> np.ndarray:
        """IK for a TCP pose given in the world frame (robot placement and tool offset applied)."""
        T = self.kin.to_base(np.asarray(world_T_tcp, dtype=float))
        if flange_T_tcp is not None:
            T = T @ np.linalg.inv(flange_T_tcp)
        return self.solve(T, q_current)

    # ------------------------------------------------------------------ batch (numpy)
    def solve_batch(self, base_T_flange: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised IK for N poses (N,4,4): returns (q (N,6), ok (N,)) nearest ``q_ref`` (N,6) or (6,).

        ``ok`` is False where no solution exists within limits; q is NaN there. Solutions are verified
        by the caller (e.g. :mod:`services.planning.cartesian` checks FK and continuity).
        """
        T = np.asarray(base_T_flange, dtype=float)
        N = T.shape[0]
        ref = np.broadcast_to(np.asarray(q_ref, dtype=float), (N, 6))
        dh = self.dh
        R = T[:, :3, :3].copy()
        p = T[:, :3, 3].copy()
        R[:, :2, :] *= -1.0
        p[:, :2] *= -1.0
        p5 = p - dh.d6 * R[:, :, 2]
        rxy = np.hypot(p5[:, 0], p5[:, 1])
        ok0 = rxy >= abs(dh.d4)
        psi = np.arctan2(p5[:, 1], p5[:, 0])
        phi = np.arccos(np.clip(dh.d4 / np.maximum(rxy, 1e-12), -1, 1))
        t1 = np.stack([psi + phi, psi + phi, psi + phi, psi + phi, psi - phi, psi - phi, psi - phi, psi - phi], 1) + np.pi / 2
        s1, c1 = np.sin(t1), np.cos(t1)
        px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        arg5 = (px * s1 - py * c1 - dh.d4) / dh.d6
        ok = ok0[:, None] & (np.abs(arg5) <= 1 + _EPS_ACOS)
        sign5 = np.array([1, 1, -1, -1, 1, 1, -1, -1.0])
        t5 = sign5 * np.arccos(np.clip(arg5, -1, 1))
        s5, c5 = np.sin(t5), np.cos(t5)
        r = lambda i, j: R[:, i, j][:, None]
        sing = np.abs(s5) < _SING_S5
        s5s = np.where(sing, 1.0, s5)
        t6 = np.where(sing, ref[:, 5:6], np.arctan2((-r(0, 1) * s1 + r(1, 1) * c1) / s5s, (r(0, 0) * s1 - r(1, 0) * c1) / s5s))
        s6, c6 = np.sin(t6), np.cos(t6)
        z4 = [-s6 * r(i, 0) - c6 * r(i, 1) for i in range(3)]
        u, v, w = c5 * c6, -c5 * s6, -s5
        x4 = [r(i, 0) * u + r(i, 1) * v + r(i, 2) * w for i in range(3)]
        qx = p5[:, 0:1] - dh.d5 * z4[0]
        qy = p5[:, 1:2] - dh.d5 * z4[1]
        qz = pz - dh.d6 * r(2, 2) - dh.d5 * z4[2] - dh.d1
        ax, ay = c1 * qx + s1 * qy, qz
        arg3 = (ax * ax + ay * ay - dh.a2 ** 2 - dh.a3 ** 2) / (2 * dh.a2 * dh.a3)
        ok &= np.abs(arg3) <= 1 + _EPS_ACOS
        sign3 = np.array([1, -1, 1, -1, 1, -1, 1, -1.0])
        t3 = sign3 * np.arccos(np.clip(arg3, -1, 1))
        t234 = np.arctan2(x4[2], c1 * x4[0] + s1 * x4[1])
        t2 = np.arctan2(ay, ax) - np.arctan2(dh.a3 * np.sin(t3), dh.a2 + dh.a3 * np.cos(t3))
        t4 = t234 - t2 - t3
        Q = np.stack([t1, t2, t3, t4, t5, t6], axis=2)  # (N, 8, 6)
        Q = (Q + np.pi) % TWO_PI - np.pi
        # nearest 2*pi wrap per joint within limits
        ks = np.arange(-2, 3) * TWO_PI
        C = Q[..., None] + ks  # (N,8,6,5)
        inlim = (C >= self.kin.lower[None, None, :, None] - 1e-9) & (C <= self.kin.upper[None, None, :, None] + 1e-9)
        dist = np.where(inlim, np.abs(C - ref[:, None, :, None]), np.inf)
        kbest = np.argmin(dist, axis=3)
        Qw = np.take_along_axis(C, kbest[..., None], axis=3)[..., 0]
        dmin = np.take_along_axis(dist, kbest[..., None], axis=3)[..., 0]
        ok &= np.all(np.isfinite(dmin), axis=2)
        cost = np.where(ok, np.sum(dmin ** 2, axis=2), np.inf)
        best = np.argmin(cost, axis=1)
        q = Qw[np.arange(N), best]
        okb = np.isfinite(cost[np.arange(N), best])
        q[~okb] = np.nan
        return q, okb
