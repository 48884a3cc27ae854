"""Winding geometry (paper Sec. 4.2.2 and 4.3): entry/exit points, winding paths around chosen poles,
and coil winding paths from coil parameters.

Entry and exit points. The paper learns them with a GMM over Eq. 18 features
``zeta = (alpha_w, alpha_h, beta_w, beta_h, gamma_x, gamma_y, lambda_x, lambda_y)`` and predicts
``(gamma, lambda)`` (exit, entry) from ``(alpha, beta)`` by GMR (Eq. 19-20). Here ``alpha`` is the
previous tool position relative to the object centre and ``beta`` the object's width and height;
outputs are relative to the object centre. Anything with the :class:`EntryExitProvider` signature can
be plugged in (the learning service's GMR called over the bus, or a local model); the default,
:class:`GeometricEntryExit`, puts the entry on the side facing the previous position ("if the previous
pole is above on the left, the tool comes from the left") and the exit where whole turns end.

Pole winding (lab scenario): from a start position the tool goes to each chosen pole's entry point,
winds ``turns`` times around it (counter-clockwise by default) and leaves from its exit point towards
the next pole, then to the end position. The tool works below the peg tops, so a transit whose straight
line would pass a peg closer than ``clearance`` is routed through the lanes between the pegs instead
(:func:`transit`): to the centre of the four-peg cell it is in, along the lanes (half a pitch from
every peg) to the cell of the target, and in.

Coil winding (industrial scenario): a rectangular core of ``tooth_width`` x ``depth`` is wound over a
winding height ``height`` with a slot-section base ``width`` available for the build-up. Turns are laid
side by side along the height, layers stack outwards, direction alternating per layer. The layer layout
(``layout``, per motor in deploy/cell.toml) is ``"orthogonal"`` (turns per layer floor(height / d), each
layer one wire diameter further from the core) or ``"orthocyclic"`` (each turn in the groove of the layer
below: layers d sqrt(3)/2 apart, odd layers offset by d/2 along the height and holding floor(h / d - 1/2)
turns): the rules are shared.motors.turn_positions. The copper fill factor of the section is
``CFF = n S / (b h)`` with S = pi d^2 / 4 (paper Sec. 4.3.2); ``cff_max`` is the fullest coil the layout
fits in the section b x h.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from services.planning.poles import Grid
from shared.errors import ValidationFailed

EntryExitProvider = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
"""(alpha: previous position rel. to the object (2,), beta: object width/height (2,)) -> (entry, exit) rel. xy."""


@dataclass(frozen=True)
class GeometricEntryExit:
    """Entry on the circle of radius ``radius`` facing the previous position; exit at the same point.

    (:func:`pole_winding_path` moves the exit of this default to the side facing the next pole.)"""

    radius: float

    def __call__(self, alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        alpha = np.asarray(alpha, float)
        n = float(np.linalg.norm(alpha))
        u = alpha / n if n > 1e-9 else np.array([-1.0, 0.0])
        r = max(self.radius, 0.5 * float(np.max(beta)) + 1e-3)
        p = r * u
        return p, p.copy()


class GmrEntryExit:
    """Adapter for a regression model predicting Eq. 19's ``(gamma_x, gamma_y, lambda_x, lambda_y)``.

    ``predict`` maps the 4 inputs ``(alpha_w, alpha_h, beta_w, beta_h)`` to the 4 outputs (exit first,
    as in Eq. 18); e.g. ``lambda f: gmr.predict([0, 1, 2, 3], f[None])[0]`` with the ``gmr`` package, or
    a bus call to the learning service. Predicted points closer to the object than ``min_radius`` are
    pushed out to it (the wire must not cross the pole).
    """

    def __init__(self, predict: Callable[[np.ndarray], np.ndarray], min_radius: float = 0.0) -> None:
        self.predict = predict
        self.min_radius = min_radius

    def __call__(self, alpha: np.ndarray, beta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out = np.asarray(self.predict(np.r_[np.asarray(alpha, float), np.asarray(beta, float)]), float).ravel()
        if out.shape != (4,) or not np.all(np.isfinite(out)):
            raise ValidationFailed(f"entry/exit model must return 4 finite numbers (gx, gy, lx, ly), got {out}")
        exit_, entry = out[:2], out[2:]
        fix = [p if np.linalg.norm(p) >= self.min_radius or np.linalg.norm(p) < 1e-12
               else p / np.linalg.norm(p) * self.min_radius for p in (entry, exit_)]
        return fix[0], fix[1]


def _line(a: np.ndarray, b: np.ndarray, step: float) -> np.ndarray:
    n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
    s = np.linspace(0.0, 1.0, n + 1)[1:, None]
    return a + s * (b - a)


def _arc(center: np.ndarray, r0: float, a0: float, r1: float, a1: float, sweep: float, step: float) -> np.ndarray:
    """Arc around ``center`` sweeping ``sweep`` rad from angle a0 (radius r0 blending linearly to r1)."""
    r_mean = 0.5 * (r0 + r1)
    n = max(8, math.ceil(abs(sweep) * r_mean / step))
    s = np.linspace(0.0, 1.0, n + 1)[1:]
    ang = a0 + s * sweep
    rad = r0 + s * (r1 - r0)
    return center + np.c_[rad * np.cos(ang), rad * np.sin(ang)]


def _segment_distance(a: np.ndarray, b: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Distance of each point of ``pts`` (n, 2) to the segment a-b."""
    d = b - a
    L2 = float(d @ d)
    s = np.zeros(len(pts)) if L2 < 1e-18 else np.clip((pts - a) @ d / L2, 0.0, 1.0)
    return np.linalg.norm(a + s[:, None] * d - pts, axis=1)


def _cell_centre(grid: Grid, p: np.ndarray) -> np.ndarray:
    """Integer lane indices (i, j) of the four-peg cell containing ``p`` (cell centre = origin + (i+.5, j+.5) pitch)."""
    return np.floor((p - np.asarray(grid.origin_xy, float)) / grid.pitch).astype(int)


def transit(grid: Grid, a: Sequence[float], b: Sequence[float], clearance: float, step: float) -> np.ndarray:
    """Samples (excluding ``a``) of a path from a to b that keeps ``clearance`` from every peg's axis.

    Straight when the straight line is clear; else a -> centre of a's four-peg cell -> along x, then along
    y on the lanes between the peg rows/columns (half a pitch from every peg) -> centre of b's cell -> b.
    Going in and out of a cell from a point near one of its corner pegs moves away from that peg.
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    pegs = np.array([grid.pole_xy(k) for k in range(1, grid.n_poles + 1)])
    if clearance <= 0 or np.min(_segment_distance(a, b, pegs)) >= clearance:
        return _line(a, b, step)
    o, h = np.asarray(grid.origin_xy, float), grid.pitch
    ia, ib = _cell_centre(grid, a), _cell_centre(grid, b)
    ca, cb = o + (ia + 0.5) * h, o + (ib + 0.5) * h
    corner = np.array([cb[0], ca[1]])
    way = [a]
    for w in (ca, corner, cb, b):
        if np.linalg.norm(w - way[-1]) > 1e-9:
            way.append(w)
    if len(way) == 1:
        return _line(a, b, step)
    return np.vstack([_line(p, q, step) for p, q in zip(way[:-1], way[1:])])


def corner_indices(xy: np.ndarray, max_turn_deg: float = 30.0) -> list[int]:
    """Indices of the samples of a polyline where its heading turns by more than ``max_turn_deg``
    (e.g. from a transit onto a winding circle, or at a lane crossing): the arm comes to rest there, as a
    smooth timing through a sharp corner would exceed the joints' acceleration limits."""
    xy = np.asarray(xy, float)
    d = np.diff(xy, axis=0)
    n = np.linalg.norm(d, axis=1)
    ok = n > 1e-12
    idx = np.flatnonzero(ok)
    u = d[idx] / n[idx, None]
    cos = np.einsum("ij,ij->i", u[:-1], u[1:])
    turn = np.arccos(np.clip(cos, -1.0, 1.0))
    return [int(idx[i + 1]) for i in np.flatnonzero(turn > math.radians(max_turn_deg))]


@dataclass
class PoleWindingPath:
    """xy path of the tool and, per chosen pole, the sample range where it winds."""

    xy: np.ndarray
    segments: list[tuple[int, int, int]]  # (pole, first index, last index) of each winding


def pole_winding_path(grid: Grid, sequence: Sequence[int], start_xy: Sequence[float], end_xy: Sequence[float],
                      radius: float | None = None, turns: float = 2.0, ccw: bool = True, step: float = 0.002,
                      provider: EntryExitProvider | None = None, object_size: float | None = None,
                      clearance: float | None = None) -> PoleWindingPath:
    """Tool path winding ``turns`` times around each pole of ``sequence`` in order (two turns by default).

    With the default (geometric) provider the exit is on the side facing the next pole (or the end
    position), so the transit leaves tangentially between the poles instead of crossing the pole just
    wound; the sweep is ``turns`` full turns plus the arc from entry to exit in the winding sense.
    Transits keep ``clearance`` (default a quarter pitch; 0 = straight lines) from every other peg by
    going through the lanes between them (:func:`transit`).
    """
    if not sequence:
        raise ValidationFailed("expected at least one pole to wind around")
    if len(set(sequence)) != len(sequence):
        raise ValidationFailed(f"each pole can be visited once, got {list(sequence)}")
    if turns <= 0:
        raise ValidationFailed(f"expected a positive number of turns, got {turns}")
    radius = 0.33 * grid.pitch if radius is None else radius
    clearance = 0.25 * grid.pitch if clearance is None else clearance
    if not 0 <= clearance < 0.5 * grid.pitch:
        raise ValidationFailed(f"transit clearance must be in [0, pitch/2 = {grid.pitch / 2}), got {clearance}")
    if not 0 < radius < 0.5 * grid.pitch:
        raise ValidationFailed(f"winding radius must be in (0, pitch/2 = {grid.pitch / 2}), got {radius}")
    geometric = provider is None
    provider = provider or GeometricEntryExit(radius)
    beta = np.full(2, 2 * radius if object_size is None else object_size)
    pos = np.asarray(start_xy, float)
    pts = [pos[None]]
    segments = []
    sign = 1.0 if ccw else -1.0
    n = 1
    targets = [grid.pole_xy(p) for p in sequence[1:]] + [np.asarray(end_xy, float)]
    for p, nxt in zip(sequence, targets):
        c = grid.pole_xy(p)
        entry, exit_ = provider(pos - c, beta)
        if geometric:
            exit_ = provider(nxt - c, beta)[0]
        a0, r0 = math.atan2(entry[1], entry[0]), float(np.linalg.norm(entry))
        a1, r1 = math.atan2(exit_[1], exit_[0]), float(np.linalg.norm(exit_))
        extra = ((a1 - a0) * sign) % (2 * math.pi)
        sweep = sign * (2 * math.pi * turns + extra)
        approach = transit(grid, pos, c + entry, clearance, step)
        arc = _arc(c, r0, a0, r1, a1, sweep, step)
        pts += [approach, arc]
        first = n + len(approach)
        n += len(approach) + len(arc)
        segments.append((int(p), first, n - 1))
        pos = c + exit_
    pts.append(transit(grid, pos, np.asarray(end_xy, float), clearance, step))
    return PoleWindingPath(np.vstack(pts), segments)


# ------------------------------------------------------------------------------------------- coils


@dataclass(frozen=True)
class CoilGeometry:
    """Inputs of a coil winding: core tooth_width x depth, winding height, section base width, turns, wire."""

    height: float
    width: float
    depth: float
    turns: int
    wire_diameter: float
    tooth_width: float
    layout: str = "orthogonal"  # "orthogonal" | "orthocyclic" (shared.motors.turn_positions)

    def __post_init__(self) -> None:
        from shared.motors import LAYOUTS

        if self.layout not in LAYOUTS:
            raise ValidationFailed(f"coil layout must be one of {list(LAYOUTS)}, got {self.layout!r}")
        for name in ("height", "width", "depth", "wire_diameter", "tooth_width"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValidationFailed(f"coil {name} must be a positive length in metres, got {v!r}")
        if not isinstance(self.turns, int) or self.turns < 1:
            raise ValidationFailed(f"coil turns must be a positive integer, got {self.turns!r}")
        if self.wire_diameter > min(self.height, self.width):
            raise ValidationFailed(f"wire diameter {self.wire_diameter} m does not fit a {self.height} x "
                                   f"{self.width} m section")


@dataclass
class CoilPlan:
    """Turn layout and tool path of one coil."""

    turns_per_layer: int
    layers: int
    turn_layer: np.ndarray  # (n,) layer index of each turn
    turn_height: np.ndarray  # (n,) position along the winding height of each turn's centre [m]
    turn_offset: np.ndarray  # (n,) distance of each turn's centre from the core surface [m]
    cff: float  # copper fill factor of this coil, n S / (b h)
    cff_max: float  # fill factor of the fullest layout this section allows with this wire
    wire_length: float  # metres of wire for all turns
    path: np.ndarray  # (m, 3) tool path in the coil frame (x across the tooth, y along depth, z height)


def coil_plan(geo: CoilGeometry, samples_per_turn: int = 64, clearance: float = 0.0) -> CoilPlan:
    """Turn and layer positions, CFF and the helical tool path for a coil (raises if the turns do not fit)."""
    from shared.motors import layer_turns, layers_in_build, turn_positions

    d = geo.wire_diameter
    tpl = math.floor(geo.height / d + 1e-9)
    max_layers = layers_in_build(geo.width, d, geo.layout)
    fit = layer_turns(max_layers, geo.height, d, geo.layout)
    layer, height, offset = turn_positions(geo.turns, d, geo.height, geo.layout)
    layers = int(layer.max()) + 1
    if geo.turns > fit:
        raise ValidationFailed(f"{geo.turns} turns of {d * 1e3:.2f} mm wire need {layers} {geo.layout} layers but the "
                               f"{geo.width * 1e3:.2f} mm section holds {max_layers} (at most {fit} turns)")
    S = math.pi * d * d / 4
    cff = geo.turns * S / (geo.width * geo.height)
    cff_max = fit * S / (geo.width * geo.height)
    # loop length around the rectangle (rounded corners of radius = offset)
    loop = 2 * (geo.tooth_width + geo.depth) + 2 * math.pi * offset
    path = []
    hw, hd = geo.tooth_width / 2, geo.depth / 2
    u = np.linspace(0.0, 1.0, samples_per_turn, endpoint=False)
    for k in range(geo.turns):
        o = offset[k] + clearance
        z0 = height[k]
        z1 = height[k + 1] if k + 1 < geo.turns else z0
        path.append(np.c_[_rounded_rect(hw, hd, o, u), z0 + u * (z1 - z0)])
    return CoilPlan(tpl, layers, layer, height, offset, float(cff), float(cff_max), float(loop.sum()),
                    np.vstack(path))


def _rounded_rect(hw: float, hd: float, r: float, u: np.ndarray) -> np.ndarray:
    """Points at fractions ``u`` of the perimeter of a hw x hd half-size rectangle grown by r (rounded)."""
    sides = [2 * hd, 0.5 * math.pi * r, 2 * hw, 0.5 * math.pi * r, 2 * hd, 0.5 * math.pi * r, 2 * hw, 0.5 * math.pi * r]
    total = sum(sides)
    out = np.empty((len(u), 2))
    cum = np.cumsum([0.0] + sides)
    for n, s in enumerate(u * total):
        k = min(int(np.searchsorted(cum, s, side="right") - 1), 7)
        f = (s - cum[k]) / sides[k] if sides[k] > 0 else 0.0
        if k == 0:
            out[n] = (hw + r, -hd + f * 2 * hd)
        elif k == 2:
            out[n] = (hw - f * 2 * hw, hd + r)
        elif k == 4:
            out[n] = (-hw - r, hd - f * 2 * hd)
        elif k == 6:
            out[n] = (-hw + f * 2 * hw, -hd - r)
        else:
            cx, cy, a0 = {1: (hw, hd, 0.0), 3: (-hw, hd, 0.5 * math.pi), 5: (-hw, -hd, math.pi),
                          7: (hw, -hd, 1.5 * math.pi)}[k]
            a = a0 + f * 0.5 * math.pi
            out[n] = (cx + r * math.cos(a), cy + r * math.sin(a))
    return out


def limit_timed(pts: np.ndarray, q: np.ndarray, max_velocity: np.ndarray, max_acceleration: np.ndarray,
                margin: float = 0.8, v_max: float | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """Times of a sampled tool path (``pts`` (n, 3) with its joint solutions ``q`` (n, 6)) run as fast as the
    joints' velocity and acceleration limits allow, each scaled by ``margin`` (headroom for a tension loop
    that speeds the path up, and for tracking).

    Along the path s, q' = dq/ds and q'' = d2q/ds2 (finite differences between samples). At path speed v
    and path acceleration a the joints move at q' v and accelerate at q'' v^2 + q' a. Half of each joint's
    acceleration budget goes to the path's curvature (``v <= sqrt(0.5 A / |q''|)``, the corners of a coil
    path), half to speeding up and slowing down (``|a| <= 0.5 A / |q'|``); with ``v <= V / |q'|`` these give
    each sample's speed limit, and a forward and a backward pass (``v_next^2 <= v^2 + 2 a ds``) make it
    reachable from rest at both ends. Returns (t, figures: mean/min/max path speed [m/s], duration [s])."""
    pts = np.asarray(pts, dtype=float)
    q = np.asarray(q, dtype=float)
    if pts.ndim != 2 or q.ndim != 2 or len(pts) != len(q) or len(pts) < 3:
        raise ValidationFailed(f"expected matching (n, 3) points and (n, joints) solutions with n >= 3, got "
                               f"{pts.shape} and {q.shape}")
    V = margin * np.asarray(max_velocity, dtype=float)
    A = margin * np.asarray(max_acceleration, dtype=float)
    ds = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    ds = np.maximum(ds, 1e-9)
    qp = np.diff(q, axis=0) / ds[:, None]  # per segment
    qpp = np.zeros_like(q)
    qpp[1:-1] = np.diff(qp, axis=0) / (0.5 * (ds[1:] + ds[:-1]))[:, None]  # per sample
    qp_s = np.vstack([qp[:1], 0.5 * (qp[1:] + qp[:-1]), qp[-1:]])  # per sample
    with np.errstate(divide="ignore"):
        v_vel = np.min(V / np.maximum(np.abs(qp_s), 1e-12), axis=1)
        v_curv = np.min(np.sqrt(0.5 * A / np.maximum(np.abs(qpp), 1e-12)), axis=1)
        a_tan = np.min(0.5 * A / np.maximum(np.abs(qp), 1e-12), axis=1)  # per segment
    v = np.minimum(v_vel, v_curv)
    if v_max is not None:
        v = np.minimum(v, v_max)
    v[0] = v[-1] = 0.0
    for i in range(len(ds)):  # forward: reachable from rest
        v[i + 1] = min(v[i + 1], math.sqrt(v[i] ** 2 + 2 * a_tan[i] * ds[i]))
    for i in range(len(ds) - 1, -1, -1):  # backward: can stop at the end
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a_tan[i] * ds[i]))
    vm = np.maximum(0.5 * (v[1:] + v[:-1]), 1e-6)
    t = np.r_[0.0, np.cumsum(ds / vm)]
    return t, {"mean_speed_mps": float(ds.sum() / t[-1]), "min_speed_mps": float(v[1:-1].min()),
               "max_speed_mps": float(v.max()), "duration_s": float(t[-1])}
