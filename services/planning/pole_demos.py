"""Generator of realistic noisy pole-winding demonstrations (the paper's lab protocol, Sec. 4.1/4.2.1).

Protocol: five reference paths on a 5 x 5 peg grid (:data:`LAB_PATHS`). The operator starts far from
the grid ("pos -1"), goes to each chosen pole, winds the wire twice around it, moves on to the next
(passing over other poles on the way), and ends far from the grid ("pos +inf"). The camera network
tracks the tool at ``rate_hz``. Human and sensor variability modelled per demonstration:

- winding radius per pole 0.25-0.42 pitch, 1.9-2.4 turns, winding sense chosen per demonstration;
- transits bowed sideways by up to 0.15 pitch, speeds 0.08-0.20 m/s (transit) and 0.05-0.12 m/s
  (winding), varying per segment;
- still periods: 1-2 s at the start and end and 1-2 pauses of 0.5-2 s anywhere along the path;
- Gaussian tracking noise (default sigma 1.5 mm) and outliers (default 1 % of samples displaced by
  up to 8 cm, as mis-detections of a camera tracker).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.planning.poles import Grid
from services.planning.winding import _arc, _line

LAB_GRID = Grid(5, 5, 0.06, (0.0, 0.0))
LAB_PATHS: tuple[tuple[int, ...], ...] = (
    (1, 7, 13, 19, 25),  # diagonal: transits touch the corners of four areas
    (3, 8, 18, 23),  # column: 8 -> 18 passes over 13
    (1, 5, 25, 21, 13),  # perimeter then centre: passes over 2-4, 10-20, 22-24, 17
    (6, 9, 19, 16, 12, 14),  # zig-zag: 9 -> 19 over 14, 19 -> 16 over 17-18, 12 -> 14 over 13
    (22, 4, 11, 15, 23),  # long diagonals across the grid
)


@dataclass
class Demo:
    """A generated demonstration: samples (t, x, y) and the poles the operator chose, in order."""

    t: np.ndarray
    xy: np.ndarray
    sequence: tuple[int, ...]


def _bowed_line(a: np.ndarray, b: np.ndarray, bow: float, step: float) -> np.ndarray:
    pts = _line(a, b, step)
    d = b - a
    L = float(np.linalg.norm(d))
    if L < 1e-9:
        return pts
    nrm = np.array([-d[1], d[0]]) / L
    s = np.linspace(0.0, 1.0, len(pts) + 1)[1:]
    return pts + (bow * np.sin(math.pi * s))[:, None] * nrm


def generate_demo(sequence: tuple[int, ...], rng: np.random.Generator, grid: Grid = LAB_GRID, rate_hz: float = 30.0,
                  noise_sigma: float = 0.0015, outlier_rate: float = 0.01, outlier_scale: float = 0.08) -> Demo:
    """One noisy demonstration of winding around ``sequence`` on ``grid``."""
    p = grid.pitch
    lo = np.array(grid.origin_xy) - 2.5 * p
    start = lo + rng.uniform(0, 1.0, 2) * p
    end = np.array(grid.origin_xy) + np.array([(grid.cols + 1.5) * p, (grid.rows + 1.5) * p]) + rng.uniform(0, 1.0, 2) * p
    sign = 1.0 if rng.random() < 0.5 else -1.0
    step = 0.001
    pts, speeds = [start[None]], [np.array([0.1])]
    pos = start
    for k in sequence:
        c = grid.pole_xy(k)
        r = rng.uniform(0.25, 0.42) * p
        u = (pos - c) / max(np.linalg.norm(pos - c), 1e-9)
        a0 = math.atan2(u[1], u[0]) + rng.normal(0, 0.3)
        entry = c + r * np.array([math.cos(a0), math.sin(a0)])
        seg = _bowed_line(pos, entry, rng.uniform(-0.15, 0.15) * p, step)
        pts.append(seg)
        speeds.append(np.full(len(seg), rng.uniform(0.08, 0.20)))
        turns = rng.uniform(1.9, 2.4)
        r1 = r * rng.uniform(0.85, 1.15)
        arc = _arc(c, r, a0, r1, a0 + sign * 2 * math.pi * turns, sign * 2 * math.pi * turns, step)
        pts.append(arc)
        speeds.append(np.full(len(arc), rng.uniform(0.05, 0.12)))
        pos = arc[-1]
    seg = _bowed_line(pos, end, rng.uniform(-0.15, 0.15) * p, step)
    pts.append(seg)
    speeds.append(np.full(len(seg), rng.uniform(0.08, 0.20)))
    P = np.vstack(pts)
    V = np.concatenate(speeds)
    ds = np.r_[0.0, np.linalg.norm(np.diff(P, axis=0), axis=1)]
    tt = np.cumsum(ds / V)
    ts = np.arange(0.0, tt[-1], 1.0 / rate_hz)
    xy = np.c_[np.interp(ts, tt, P[:, 0]), np.interp(ts, tt, P[:, 1])]
    # still periods: start, end, and 1-2 pauses anywhere
    holds = [(0, rng.uniform(1.0, 2.0)), (len(xy) - 1, rng.uniform(1.0, 2.0))]
    holds += [(int(rng.integers(1, len(xy) - 1)), rng.uniform(0.5, 2.0)) for _ in range(int(rng.integers(1, 3)))]
    reps = np.ones(len(xy), dtype=int)
    for i, dur in holds:
        reps[i] += int(dur * rate_hz)
    xy = np.repeat(xy, reps, axis=0)
    xy = xy + rng.normal(0.0, noise_sigma, xy.shape)
    n_out = rng.binomial(len(xy), outlier_rate)
    idx = rng.choice(len(xy), n_out, replace=False)
    xy[idx] += rng.uniform(-outlier_scale, outlier_scale, (n_out, 2))
    t = np.arange(len(xy)) / rate_hz
    return Demo(t, xy, tuple(sequence))


def lab_protocol(n: int, seed: int = 0, grid: Grid = LAB_GRID, **kw) -> list[Demo]:
    """``n`` demonstrations cycling through the five lab paths (n >= 200 for the benchmark)."""
    rng = np.random.default_rng(seed)
    return [generate_demo(LAB_PATHS[i % len(LAB_PATHS)], rng, grid, **kw) for i in range(n)]
