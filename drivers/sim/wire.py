"""Physical model of the copper wire between the braked spool, the winding nozzle and the clamp.

Why a model and not a MuJoCo tendon: the wire has to wrap around whichever poles the nozzle goes round
(a spatial tendon has a fixed wrap list), and its length must grow while winding. The model, in the
plane of the winding (xy), is:

* The free end is clamped at a point (the winding stage clamp or the first pole). From the clamp the wire
  runs over a list of *posts* it wraps around to the nozzle tip: vertical cylinders (pegs of the grid) or
  rounded rectangles (a coil frame's core, grown by the layers already wound on it). Path length
  ``L = sum(fixed segments) + sum(wound length on each post) + free span from the last post to the
  nozzle``. On a cylinder the wound length is ``r * |wrapped angle|``. On a rounded rectangle it is
  integrated: the length of a wire wrapped round a convex body changes with the nozzle's motion by the
  component of that motion along the free span (``dL = u . dP``), so each step adds ``u . dP`` minus the
  change of the free span. A post is picked up when the free segment crosses it below its top; it is
  dropped again when the wrapped angle returns through zero (unwinding).
* The wire is fed from the spool through the nozzle. Between spool and nozzle a dancer stores extension
  ``x = L - l`` where ``l`` is the length paid out: tension ``T = k * max(x, 0)`` over the dancer's
  travel, and beyond it the much stiffer wire itself stretches (``wire_stiffness_n_per_m``).
  The spool brake slips when ``T`` exceeds the brake tension; then it pays out at
  ``dl/dt = (T - T_brake) / c`` (``c``: viscous drag of spool and guides). So pulling the nozzle away at
  speed ``v`` settles at ``T = T_brake + c * v``; moving back makes the wire slack.
* ``T`` above the breaking load breaks the wire (latched until :meth:`Wire.rethread`).

That is the **braked spool** (``tensioner = "braked_spool"`` in deploy/cell.toml ``[winding]``): its
tension grows with the pay-out speed. The second option, ``tensioner = "servo_dancer"``
(:class:`shared.cell.ServoDancerSpec`), is the tensioner a production winding cell has: a dancer arm
loaded with the set tension (a servo motor or a hysteresis brake holds the arm's torque), whose position a
servo-driven spool keeps at the middle of its travel by paying out (or taking back) wire. The wire's
tension is the dancer's load plus its spring rate times its displacement plus its pivot friction:
``T = T_set + k_d (x - x_mid) + F_c sign(dx/dt)`` with ``x = L - l`` the wire the dancer has taken up
over its travel (below 0 the wire is slack, beyond the travel it stretches as above). The spool speed is a
PI of the dancer's displacement with a closed-loop bandwidth ``bandwidth_hz`` (critically damped:
``v = 2 w e + w^2 int e``, ``w = 2 pi f``), limited to ``max_payout_mps``: in steady state the dancer sits at
the middle at any wire speed, so the tension does not depend on the speed; while the speed changes it
is off by ``k_d`` times the dancer's lag. ``T_set`` follows the prescribed range (``set_frac`` of it: the
cell programs the tensioner with each coil's range, as it does the tension sensor).

States: ``broken`` (latched), ``over_limit`` (T > range high), ``in_range``, ``slack`` (T < range low).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.cell import ServoDancerSpec, WireSpec


@dataclass
class Post:
    """A vertical body the wire can wrap around: a cylinder of ``radius`` or, with ``half_xy`` > 0, a
    ``2 half_xy`` rectangle (turned by ``yaw``) grown by ``radius`` with rounded corners.

    ``layer_turns`` > 0 makes the post grow by ``layer_step`` every ``layer_turns`` wound turns: a coil's
    wire lies on the layers below it.
    """

    name: str
    xy: np.ndarray
    radius: float
    top_z: float
    bottom_z: float
    half_xy: tuple[float, float] = (0.0, 0.0)
    yaw: float = 0.0
    layer_turns: float = 0  # turns per layer (a mean: orthocyclic layers alternate n and n - 1)
    layer_step: float = 0.0

    @property
    def shaped(self) -> bool:
        return self.half_xy[0] > 0.0 or self.half_xy[1] > 0.0

    def rounding(self, turns: float, core_distance: float | None = None) -> float:
        """How far from the bare core the wound wire's centre lies: on top of the layers wound so far, or
        up to one wire diameter higher where the nozzle (``core_distance`` from the bare core) lays it (a
        new layer starts before the wrapped angle has counted the last one full)."""
        if self.layer_turns <= 0:
            return self.radius
        base = self.radius + self.layer_step * math.floor(abs(turns) / self.layer_turns)
        if core_distance is None:
            return base
        return max(base, min(core_distance, base + self.layer_step))

    def local(self, xy: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        d = np.asarray(xy, dtype=float)[:2] - self.xy
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    def world_dir(self, v: np.ndarray) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])

    def _core_distance(self, p: np.ndarray) -> float:
        """Distance of a post-local point from the bare rectangle (negative inside)."""
        q = np.abs(p) - np.asarray(self.half_xy)
        return float(np.linalg.norm(np.maximum(q, 0.0)) + min(max(q[0], q[1]), 0.0))

    def signed_distance(self, xy: np.ndarray) -> float:
        """Distance of a world point outside the post's boundary (negative inside)."""
        return self._core_distance(self.local(xy)) - self.radius

    def free_span(self, xy: np.ndarray, sense: float, turns: float = 0.0) -> tuple[float, np.ndarray]:
        """(length, unit direction) of the free span from where the wire leaves the post to the world point
        ``xy``, for a wire wound ``turns`` times with ``sense`` (+1 counter-clockwise). On or inside the
        boundary the span is empty and the direction is the boundary's tangent in the winding sense."""
        p = self.local(xy)
        a, b = self.half_xy
        q = np.abs(p) - np.array([a, b])
        core = self._core_distance(p)
        rho = self.rounding(turns, core)
        if core - rho <= 1e-9:
            if q[0] > 0 and q[1] > 0:
                n = np.sign(p) * q / max(float(np.linalg.norm(q)), 1e-12)
            elif q[0] > q[1]:
                n = np.array([math.copysign(1.0, p[0]), 0.0])
            else:
                n = np.array([0.0, math.copysign(1.0, p[1])])
            return 0.0, self.world_dir(sense * np.array([-n[1], n[0]]))
        # the convex hull of the four corner discs: the trailing tangent is the extreme of theirs
        ref = math.atan2(-p[1], -p[0])
        best = None
        for cx, cy in ((a, b), (-a, b), (-a, -b), (a, -b)):
            w = np.array([cx, cy]) - p
            d = float(np.linalg.norm(w))
            if d <= rho:
                continue
            phi = (math.atan2(w[1], w[0]) - ref + math.pi) % (2 * math.pi) - math.pi + sense * math.asin(rho / d)
            if best is None or sense * phi > sense * best[0]:
                best = (phi, math.sqrt(d * d - rho * rho))
        assert best is not None
        ang = ref + best[0]
        return best[1], self.world_dir(-np.array([math.cos(ang), math.sin(ang)]))


@dataclass
class _Wrap:
    post: Post
    angle: float = 0.0  # signed wrapped angle [rad]
    last_dir: float = 0.0  # angle of the nozzle around the post at the last update
    wound: float = 0.0  # wire length on a shaped post (integrated; a cylinder's is r |angle|)
    last_xy: np.ndarray | None = None
    last_span: tuple[float, np.ndarray] | None = None

    def wound_length(self) -> float:
        return self.wound if self.post.shaped else abs(self.angle) * self.post.radius

    def span(self, xy: np.ndarray) -> tuple[float, np.ndarray]:
        sense = 1.0 if self.angle >= 0 else -1.0
        return self.post.free_span(xy, sense, self.angle / (2 * math.pi))

    def advance(self, xy: np.ndarray) -> None:
        """Integrate the wound length of a shaped post over the nozzle's move to ``xy``."""
        new = self.span(xy)
        if self.last_xy is not None and self.last_span is not None:
            u = self.last_span[1] + new[1]
            n = float(np.linalg.norm(u))
            if n > 1e-12:
                self.wound = max(0.0, self.wound + float((u / n) @ (xy - self.last_xy)) - (new[0] - self.last_span[0]))
        self.last_xy, self.last_span = np.asarray(xy, dtype=float)[:2].copy(), new


@dataclass
class WireStatus:
    tension_n: float
    state: str
    wire_out_m: float
    path_length_m: float
    clamped: bool
    wraps: list[tuple[str, float]] = field(default_factory=list)  # (post, turns)


class Wire:
    """The wire model; call :meth:`update` every physics step with the nozzle tip position."""

    def __init__(self, spec: WireSpec, posts: list[Post] | None = None, tensioner: ServoDancerSpec | None = None) -> None:
        """``tensioner``: None is the braked spool of ``spec``; a :class:`ServoDancerSpec` the servo dancer."""
        self.spec = spec
        self.posts: list[Post] = list(posts or [])
        self.dancer = tensioner
        self._range_n: tuple[float, float] = spec.default_range_n
        self.brake_locked = False
        self.rethread()

    @property
    def range_n(self) -> tuple[float, float]:
        return self._range_n

    @range_n.setter
    def range_n(self, value: tuple[float, float]) -> None:
        self._range_n = (float(value[0]), float(value[1]))

    @property
    def set_tension_n(self) -> float:
        """The servo dancer's set tension: ``set_frac`` of the prescribed range (NaN for the braked spool)."""
        if self.dancer is None:
            return math.nan
        lo, hi = self._range_n
        return lo + self.dancer.set_frac * (hi - lo)

    # -------------------------------------------------------------------------------------------- control
    def rethread(self) -> None:
        """A fresh, unclamped, unbroken wire."""
        self.clamp_point: np.ndarray | None = None
        self.wraps: list[_Wrap] = []
        self.paid_out = 0.0
        self.tension = 0.0
        self.broken = False
        self._fixed_len = 0.0
        self._last_path = 0.0
        self.max_tension = 0.0
        self._spool_v = 0.0  # servo dancer: spool pay-out speed [m/s] and the PI's integral of the offset
        self._dancer_int = 0.0
        self._dancer_x = 0.0

    def clamp(self, point: np.ndarray, nozzle: np.ndarray) -> None:
        """Clamp the free end at ``point`` with the nozzle at ``nozzle`` (wire just taut, no tension)."""
        if self.broken:
            self.rethread()
        self.clamp_point = np.asarray(point, dtype=float).copy()
        self.wraps = []
        self._fixed_len = 0.0
        self.paid_out = self._path_length(np.asarray(nozzle, dtype=float))
        if self.dancer is not None:  # the dancer takes the wire up to the middle of its travel
            self.paid_out -= 0.5 * self.dancer.dancer_travel_m
            self._dancer_x = 0.5 * self.dancer.dancer_travel_m
            self._spool_v = self._dancer_int = 0.0
        self._last_path = self.paid_out
        self.tension = 0.0

    def release(self) -> None:
        """Cut/unclamp the wire: the tension drops to zero."""
        self.clamp_point = None
        self.wraps = []
        self.tension = 0.0

    def set_range(self, low: float, high: float) -> None:
        if not (0.0 <= low < high):
            raise ValueError(f"expected 0 <= low < high, got ({low}, {high})")
        if high >= self.spec.breaking_load_n:
            raise ValueError(f"expected high < breaking load {self.spec.breaking_load_n} N, got {high}")
        self.range_n = (float(low), float(high))

    # -------------------------------------------------------------------------------------------- physics
    def _anchor(self) -> tuple[np.ndarray, float]:
        """The point the free segment starts at (xy of the clamp or last post) and the post radius."""
        if self.wraps:
            w = self.wraps[-1]
            return w.post.xy, w.post.radius
        assert self.clamp_point is not None
        return self.clamp_point[:2], 0.0

    def _path_length(self, nozzle: np.ndarray) -> float:
        assert self.clamp_point is not None
        if not self.wraps:
            return float(np.linalg.norm(nozzle - self.clamp_point))
        w = self.wraps[-1]
        if w.post.shaped:
            tangent_xy = w.last_span[0] if w.last_span is not None else w.span(nozzle[:2])[0]
        else:
            d = float(np.linalg.norm(nozzle[:2] - w.post.xy))
            tangent_xy = math.sqrt(max(d * d - w.post.radius ** 2, 0.0))
        dz = nozzle[2] - self.clamp_point[2]
        tangent = math.hypot(tangent_xy, dz)
        return self._fixed_len + sum(x.wound_length() for x in self.wraps) + tangent

    def _update_wraps(self, nozzle: np.ndarray) -> None:
        # progress the wrapped angle of the last post; unwrap when it goes back through zero
        if self.wraps:
            w = self.wraps[-1]
            v = nozzle[:2] - w.post.xy
            ang = math.atan2(v[1], v[0])
            delta = (ang - w.last_dir + math.pi) % (2 * math.pi) - math.pi
            w.last_dir = ang
            new = w.angle + delta
            if w.angle != 0.0 and np.sign(new) != np.sign(w.angle) and abs(w.angle) < math.pi:
                self.wraps.pop()
                self._fixed_len = self._recompute_fixed()
                return
            w.angle = new
            if w.post.shaped:
                w.advance(nozzle[:2])
        # pick up a new post crossed by the free segment
        a, _ = self._anchor()
        b = nozzle[:2]
        for post in self.posts:
            if self.wraps and post is self.wraps[-1].post:
                continue
            if nozzle[2] > post.top_z or nozzle[2] < post.bottom_z - 0.05:
                continue
            ab = b - a
            n2 = float(ab @ ab)
            if n2 < 1e-12:
                continue
            t = float(np.clip((post.xy - a) @ ab / n2, 0.0, 1.0))
            if t <= 0.0 or t >= 1.0:
                continue
            closest = a + t * ab
            if (post.signed_distance(closest) < 0.0) if post.shaped else \
                    (np.linalg.norm(closest - post.xy) < post.radius):
                seg = float(np.linalg.norm(post.xy - a))
                self._fixed_len += seg
                v = b - post.xy
                self.wraps.append(_Wrap(post=post, angle=0.0, last_dir=math.atan2(v[1], v[0])))
                break

    def _recompute_fixed(self) -> float:
        assert self.clamp_point is not None
        total, prev = 0.0, self.clamp_point[:2]
        for w in self.wraps:
            total += float(np.linalg.norm(w.post.xy - prev))
            prev = w.post.xy
        return total

    def update(self, nozzle: np.ndarray, dt: float) -> None:
        """Advance the model by ``dt`` seconds with the nozzle tip at ``nozzle`` (world xyz)."""
        if self.clamp_point is None or self.broken:
            self.tension = 0.0
            return
        nozzle = np.asarray(nozzle, dtype=float)
        self._update_wraps(nozzle)
        path = self._path_length(nozzle)
        if self.dancer is not None:
            self._dancer_update(path, dt)
            return
        spec, c = self.spec, self.spec.viscous_n_s_per_m
        x = path - self.paid_out
        T = spec.tension_at(x)
        if T > spec.brake_tension_n and not self.brake_locked:
            # implicit Euler on the pay-out l, in the stiffness regime of the current stretch:
            # l+ = l + dt (T0 + k (L - l+) - Tb) / c
            k, T0 = spec.stiffness_at(x)
            self.paid_out = (self.paid_out + dt * (T0 + k * path - spec.brake_tension_n) / c) / (1.0 + dt * k / c)
            T = spec.tension_at(path - self.paid_out)
        self._settle(T, path)

    def _settle(self, T: float, path: float) -> None:
        """Take this step's tension (either tensioner): keep its maximum, break the wire above the load."""
        self.tension = T
        self.max_tension = max(self.max_tension, T)
        self._last_path = path
        if T > self.spec.breaking_load_n:
            self.broken = True
            self.tension = 0.0

    def _dancer_update(self, path: float, dt: float) -> None:
        """One step of the servo dancer (module docstring): spool PI on the dancer's offset, then tension."""
        ds = self.dancer
        assert ds is not None
        mid = 0.5 * ds.dancer_travel_m
        w = 2 * math.pi * ds.bandwidth_hz
        x = path - self.paid_out
        e = x - mid
        if not self.brake_locked:
            self._dancer_int = float(np.clip(self._dancer_int + e * dt, -ds.max_payout_mps / (w * w),
                                             ds.max_payout_mps / (w * w)))
            self._spool_v = float(np.clip(2 * w * e + w * w * self._dancer_int, -ds.max_payout_mps, ds.max_payout_mps))
        else:
            self._spool_v = 0.0
        self.paid_out += self._spool_v * dt
        x = path - self.paid_out
        xdot = (x - self._dancer_x) / dt if dt > 0 else 0.0
        self._dancer_x = x
        if x < 0.0:  # the dancer is at its stop and the wire is loose
            T = 0.0
        else:
            T = self.set_tension_n + ds.dancer_rate_n_per_m * (min(x, ds.dancer_travel_m) - mid)
            T += ds.friction_n * math.tanh(xdot / 0.005)  # pivot friction against the arm's motion (5 mm/s: smooth)
            if x > ds.dancer_travel_m:  # past its travel the wire itself stretches
                T += self.spec.wire_stiffness_n_per_m * (x - ds.dancer_travel_m)
            T = max(T, 0.0)
        self._settle(T, path)

    # ------------------------------------------------------------------------------------------- readings
    @property
    def state(self) -> str:
        if self.broken:
            return "broken"
        lo, hi = self.range_n
        if self.tension > hi:
            return "over_limit"
        if self.tension >= lo:
            return "in_range"
        return "slack"

    def status(self) -> WireStatus:
        return WireStatus(
            tension_n=self.tension,
            state=self.state,
            wire_out_m=self.paid_out if self.clamp_point is not None else 0.0,
            path_length_m=self._last_path,
            clamped=self.clamp_point is not None,
            wraps=[(w.post.name, w.angle / (2 * math.pi)) for w in self.wraps],
        )
