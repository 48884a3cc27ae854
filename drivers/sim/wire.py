"""Physical model of the copper wire between the braked spool, the winding nozzle and the clamp.

Why a model and not a MuJoCo tendon: the wire has to wrap around whichever poles the nozzle goes round
(a spatial tendon has a fixed wrap list), and its length must grow while winding. The model, in the
plane of the winding (xy), is:

* The free end is clamped at a point (the winding stage clamp or the first pole). From the clamp the wire
  runs over a list of *posts* it wraps around (vertical cylinders: pegs of the grid, a coil frame on the
  stage) to the nozzle tip. Path length ``L = sum(fixed segments) + sum(r_i * |wrapped angle_i|)
  + tangent length from the last post to the nozzle``. A post is picked up when the free segment crosses
  it below its top; it is dropped again when the wrapped angle returns through zero (unwinding).
* The wire is fed from the spool through the nozzle. Between spool and nozzle a dancer stores extension
  ``x = L - l`` where ``l`` is the length paid out: tension ``T = k * max(x, 0)`` over the dancer's
  travel, and beyond it the much stiffer wire itself stretches (``wire_stiffness_n_per_m``).
  The spool brake slips when ``T`` exceeds the brake tension; then it pays out at
  ``dl/dt = (T - T_brake) / c`` (``c``: viscous drag of spool and guides). So pulling the nozzle away at
  speed ``v`` settles at ``T = T_brake + c * v``; moving back makes the wire slack.
* ``T`` above the breaking load breaks the wire (latched until :meth:`Wire.rethread`).

States: ``broken`` (latched), ``over_limit`` (T > range high), ``in_range``, ``slack`` (T < range low).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from shared.cell import WireSpec


@dataclass
class Post:
    """A vertical cylinder the wire can wrap around."""

    name: str
    xy: np.ndarray
    radius: float
    top_z: float
    bottom_z: float


@dataclass
class _Wrap:
    post: Post
    angle: float = 0.0  # signed wrapped angle [rad]
    last_dir: float = 0.0  # angle of the nozzle around the post at the last update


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

    def __init__(self, spec: WireSpec, posts: list[Post] | None = None) -> None:
        self.spec = spec
        self.posts: list[Post] = list(posts or [])
        self.range_n: tuple[float, float] = spec.default_range_n
        self.brake_locked = False
        self.rethread()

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

    def clamp(self, point: np.ndarray, nozzle: np.ndarray) -> None:
        """Clamp the free end at ``point`` with the nozzle at ``nozzle`` (wire just taut, no tension)."""
        if self.broken:
            self.rethread()
        self.clamp_point = np.asarray(point, dtype=float).copy()
        self.wraps = []
        self._fixed_len = 0.0
        self.paid_out = self._path_length(np.asarray(nozzle, dtype=float))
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
        d = float(np.linalg.norm(nozzle[:2] - w.post.xy))
        tangent_xy = math.sqrt(max(d * d - w.post.radius ** 2, 0.0))
        dz = nozzle[2] - self.clamp_point[2]
        tangent = math.hypot(tangent_xy, dz)
        return self._fixed_len + sum(abs(x.angle) * x.post.radius for x in self.wraps) + tangent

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
            if np.linalg.norm(a + t * ab - post.xy) < post.radius:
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
        spec, c = self.spec, self.spec.viscous_n_s_per_m
        x = path - self.paid_out
        T = spec.tension_at(x)
        if T > spec.brake_tension_n and not self.brake_locked:
            # implicit Euler on the pay-out l, in the stiffness regime of the current stretch:
            # l+ = l + dt (T0 + k (L - l+) - Tb) / c
            k, T0 = spec.stiffness_at(x)
            self.paid_out = (self.paid_out + dt * (T0 + k * path - spec.brake_tension_n) / c) / (1.0 + dt * k / c)
            T = spec.tension_at(path - self.paid_out)
        self.tension = T
        self.max_tension = max(self.max_tension, T)
        self._last_path = path
        if T > self.spec.breaking_load_n:
            self.broken = True
            self.tension = 0.0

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
