"""Reading tracked tool trajectories (CSV with a header and columns t, x, y; extra columns ignored)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from shared.errors import DecodeError

REQUIRED = ("t", "x", "y")


def read_trajectory_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,), xy (n, 2)) from a CSV file; DecodeError naming the file, line and problem otherwise."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise DecodeError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DecodeError(f"{p}: cannot read it as a text CSV file ({exc})") from None
    rows = list(csv.reader(line for line in text.splitlines() if line.strip()))
    if not rows:
        raise DecodeError(f"{p}: empty file; expected a header with columns t,x,y and at least one row")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise DecodeError(f"{p}: missing column(s) {', '.join(missing)}; expected a header with t,x,y, got {rows[0]}")
    idx = [header.index(c) for c in REQUIRED]
    if len(rows) == 1:
        raise DecodeError(f"{p}: no samples after the header; expected rows of t,x,y")
    data = np.empty((len(rows) - 1, 3))
    for n, row in enumerate(rows[1:], start=2):
        try:
            vals = [float(row[i]) for i in idx]
        except (IndexError, ValueError):
            raise DecodeError(f"{p}, line {n}: expected numbers in columns t,x,y, got {row}") from None
        if not all(math.isfinite(v) for v in vals):
            raise DecodeError(f"{p}, line {n}: t,x,y must be finite numbers, got {row}")
        data[n - 2] = vals
    if np.any(np.diff(data[:, 0]) < 0):
        k = int(np.flatnonzero(np.diff(data[:, 0]) < 0)[0]) + 3
        raise DecodeError(f"{p}, line {k}: time t goes backwards; expected non-decreasing t")
    return data[:, 0], data[:, 1:]


def write_trajectory_csv(path: str | Path, t: np.ndarray, xy: np.ndarray) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(REQUIRED)
        for ti, (x, y) in zip(t, xy):
            w.writerow([f"{ti:.4f}", f"{x:.6f}", f"{y:.6f}"])
