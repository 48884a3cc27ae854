"""Closed-loop wire-tension control while winding (Sec. 4.1.3): the tension reading adjusts the motion.

The wire runs from a braked spool to the nozzle, so its tension grows with the speed at which the nozzle
pulls wire off the spool (brake + viscous drag) and with the geometry of the path. The winding is a timed
joint trajectory q(tau) from planning; we play it back on the arm's servo stream with a *path speed*
``scale = d tau / dt`` that a PI controller sets from the tension error, around a set point (default:
the middle of the prescribed range): too much tension slows the nozzle, too little speeds it up (within [min_scale,
max_scale]). Above ``hi`` the speed is cut at once (no integral wind-up), since that is where the wire
can break. The integral only runs inside the range (while slack it would wind up and overshoot on the
way back). Playback is resumable: the loop reports tau so a paused winding continues where it stopped.

A reading older than a few sensor periods does not count (the read callable returns None): then the
speed is held at ``blind_scale`` until fresh readings arrive, since on a loaded machine a stalled stream
let the nozzle run on a stale tension and overshoot the range.

The loop is written against three callables (send a joint target, read the latest fresh tension, check for a
pause/safety stop) so it runs against the bus in the scheduler and against a plain model in the tests.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shared.errors import ValidationFailed


@dataclass
class TensionPI:
    """Path-speed PI controller on the wire tension."""

    lo: float
    hi: float
    kp: float = 0.5  # speed-scale change per unit of normalised error
    ki: float = 1.0  # per unit of normalised error and second
    min_scale: float = 0.05
    max_scale: float = 1.5
    blind_scale: float = 0.3  # at most this speed while the tension is not known (no fresh reading)
    target_frac: float = 0.5  # set point as a fraction of the range (0.4 was tried on the cell rig: 79 %
    # in range against 97 % at the middle, the geometric ripple then dips below ``lo``)
    integral: float = 0.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not 0 <= self.lo < self.hi:
            raise ValidationFailed(f"tension range must satisfy 0 <= lo < hi, got [{self.lo}, {self.hi}] N")
        if not 0 < self.target_frac < 1:
            raise ValidationFailed(f"the set point must lie inside the range: 0 < target_frac < 1, got {self.target_frac}")
        if not 0 < self.min_scale <= 1 <= self.max_scale:
            raise ValidationFailed("speed scale limits must satisfy 0 < min_scale <= 1 <= max_scale")
        if not 0 < self.blind_scale <= 1:
            raise ValidationFailed(f"blind_scale must satisfy 0 < blind_scale <= 1, got {self.blind_scale}")

    @property
    def target(self) -> float:
        return self.lo + self.target_frac * (self.hi - self.lo)

    def update(self, tension: float | None, dt: float) -> float:
        """New speed scale from a tension reading. None (no fresh reading: a stalled sensor stream, a
        delayed process) holds the nozzle back to ``blind_scale``: never wind fast without knowing the tension."""
        if tension is None or not np.isfinite(tension):
            self.scale = max(self.min_scale, min(self.scale, self.blind_scale))
            return self.scale
        # normalise the error by the half-range so the gains do not depend on the wire's size
        half = 0.5 * (self.hi - self.lo)
        err = (self.target - tension) / half
        if tension > self.hi:
            self.integral = min(self.integral, 0.0)
            self.scale = max(self.min_scale, min(self.scale, 1.0) * 0.5)
            return self.scale
        if self.lo <= tension <= self.hi:  # conditional integration: no wind-up while slack
            self.integral = float(np.clip(self.integral + self.ki * err * dt, -1.0, 1.0))
        self.scale = float(np.clip(1.0 + self.kp * err + self.integral, self.min_scale, self.max_scale))
        return self.scale


@dataclass
class PlaybackResult:
    tau_end: float
    duration_s: float
    completed: bool
    scales: list[float] = field(default_factory=list)
    tensions: list[float] = field(default_factory=list)


def interpolate(times: np.ndarray, q: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """Joint position and velocity (per unit of tau) of the piecewise-linear trajectory at ``tau``."""
    i = int(np.clip(np.searchsorted(times, tau) - 1, 0, len(times) - 2))
    span = times[i + 1] - times[i]
    a = 0.0 if span <= 0 else float(np.clip((tau - times[i]) / span, 0.0, 1.0))
    qi = q[i] + a * (q[i + 1] - q[i])
    dq = (q[i + 1] - q[i]) / span if span > 0 else np.zeros_like(qi)
    return qi, dq


def play(times: np.ndarray, q: np.ndarray, controller: TensionPI, send: Callable[[np.ndarray, np.ndarray], None],
         read_tension: Callable[[], float | None], checkpoint: Callable[[float], None] | None = None,
         rate_hz: float = 125.0, tau0: float = 0.0, clock: Callable[[], float] = time.monotonic,
         sleep: Callable[[float], None] = time.sleep, max_duration_s: float | None = None) -> PlaybackResult:
    """Play ``q(times)`` from ``tau0`` at the controller's speed; ``checkpoint(tau)`` may raise to stop."""
    times = np.asarray(times, dtype=float)
    q = np.asarray(q, dtype=float)
    if times.ndim != 1 or q.ndim != 2 or q.shape[0] != times.shape[0] or times.shape[0] < 2:
        raise ValidationFailed(f"expected times (N,) and joint positions (N, dof) with N >= 2, got {times.shape} "
                               f"and {q.shape}")
    if np.any(np.diff(times) < 0):
        raise ValidationFailed("trajectory times must not decrease")
    period = 1.0 / rate_hz
    tau = float(tau0)
    t_start = clock()
    next_tick = t_start
    res = PlaybackResult(tau_end=tau, duration_s=0.0, completed=False)
    while tau < times[-1]:
        f = read_tension()
        scale = controller.update(f, period)
        tau = min(float(times[-1]), tau + period * scale)
        qi, dq = interpolate(times, q, tau)
        send(qi, dq * scale)
        res.scales.append(scale)
        if f is not None:
            res.tensions.append(float(f))
        if checkpoint is not None:
            checkpoint(tau)
        res.tau_end = tau
        next_tick += period
        delay = next_tick - clock()
        if delay > 0:
            sleep(delay)
        else:
            next_tick = clock()
        if max_duration_s is not None and clock() - t_start > max_duration_s:
            break
    res.duration_s = clock() - t_start
    res.completed = tau >= times[-1]
    return res
