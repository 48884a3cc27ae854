"""Signal preprocessing of Sec. 2.1 and Sec. 3.2.1: smoothing, still-period removal, time alignment and
normalisation, plus the pipeline that turns a :class:`DemonstrationSet` into GMM training data.

* :func:`moving_average` - Eq. 1. As printed, Eq. 1 sums S past samples ``gamma(t-1) .. gamma(t-S)`` but
  divides by ``S + 1``, which biases the output towards zero; we implement the evident intent, the mean
  of the ``S + 1`` samples ``gamma(t) .. gamma(t-S)`` (a causal filter usable online). The first S
  outputs average the samples available so far.
* :func:`loess` - "local regression using weighted linear least squares and a second degree polynomial
  model" (MATLAB ``smooth(..., 'loess')``): for each sample, a quadratic fitted by weighted least squares
  to the ``span`` nearest samples, tricube weights ``(1 - |d/d_max|^3)^3`` with ``d_max`` the distance to
  the farthest sample in the span; the smoothed value is the fit at the sample. Windows shift inward at
  the ends (no padding). Vectorised as one batched 3x3 solve.
* :func:`still_mask` / :func:`remove_still` - periods in which all joints are still (speed of every
  channel below ``speed_tol`` for at least ``min_still_s``) are dropped, keeping one sample per period.
* :func:`resample` - linear interpolation of a trial to a common length T (time alignment).
* :class:`Normaliser` - training uses each trial's own relative maximum ``max |x|`` per channel; online use
  divides by the mean of the training maxima, which is stored with the model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.learning.demos import DemonstrationSet
from shared.errors import ValidationFailed


def _as_2d(x: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
    arr = np.asarray(x, dtype=np.float64)
    flat = arr.ndim == 1
    if flat:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValidationFailed(f"expected {what} as a (T,) or (T, C) array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValidationFailed(f"expected finite {what}, found NaN/inf")
    return arr, flat


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Causal moving average over ``window = S + 1`` samples (Eq. 1, see module notes)."""
    arr, flat = _as_2d(x, "signal")
    if window < 1:
        raise ValidationFailed(f"expected a window of at least 1 sample, got {window}")
    c = np.cumsum(arr, axis=0)
    out = np.empty_like(arr)
    w = min(window, arr.shape[0])
    out[:w] = c[:w] / np.arange(1, w + 1)[:, None]
    if arr.shape[0] > window:
        out[window:] = (c[window:] - c[:-window]) / window
    return out[:, 0] if flat else out


def loess(y: np.ndarray, span: float = 0.05, x: np.ndarray | None = None) -> np.ndarray:
    """Quadratic local regression with tricube weights (MATLAB 'loess').

    ``span`` is a number of samples (int >= 4) or a fraction of the trial length (float in (0, 1]).
    ``x`` are the sample abscissae (default 0..T-1); they must be increasing.
    """
    arr, flat = _as_2d(y, "signal")
    n = arr.shape[0]
    if isinstance(span, float) and not isinstance(span, bool):
        if not 0.0 < span <= 1.0:
            raise ValidationFailed(f"expected a span fraction in (0, 1], got {span}")
        span_n = int(round(span * n))
    else:
        span_n = int(span)
    span_n = max(4, min(span_n, n))
    if n < 4:
        raise ValidationFailed(f"expected at least 4 samples to smooth, got {n}")
    xs = np.arange(n, dtype=np.float64) if x is None else np.asarray(x, dtype=np.float64)
    if xs.shape != (n,) or np.any(np.diff(xs) <= 0):
        raise ValidationFailed("expected increasing abscissae x with one value per sample")
    start = np.clip(np.arange(n) - span_n // 2, 0, n - span_n)
    idx = start[:, None] + np.arange(span_n)[None, :]
    d = xs[idx] - xs[:, None]
    dmax = np.abs(d).max(axis=1, keepdims=True)
    u = d / dmax
    w = np.clip(1.0 - np.abs(u) ** 3, 0.0, None) ** 3
    basis = np.stack([np.ones_like(u), u, u * u], axis=2)  # (n, span, 3)
    bw = basis * w[:, :, None]
    lhs = np.einsum("nsi,nsj->nij", bw, basis)
    rhs = np.einsum("nsi,nsc->nic", bw, arr[idx])
    coef = np.linalg.solve(lhs, rhs)
    out = coef[:, 0, :]
    return out[:, 0] if flat else out


def speeds(q: np.ndarray, rate_hz: float, baseline_s: float = 0.05) -> np.ndarray:
    """(T, C) absolute speed by a central difference over +-``baseline_s`` (robust to encoder noise)."""
    arr, _ = _as_2d(q, "trajectory")
    h = max(1, int(round(baseline_s * rate_hz)))
    n = arr.shape[0]
    lo = np.clip(np.arange(n) - h, 0, n - 1)
    hi = np.clip(np.arange(n) + h, 0, n - 1)
    span = np.maximum(hi - lo, 1)[:, None] / rate_hz
    return np.abs(arr[hi] - arr[lo]) / span


def still_mask(q: np.ndarray, rate_hz: float, speed_tol: float = 0.03, min_still_s: float = 0.2) -> np.ndarray:
    """True for samples inside a still period: every channel slower than ``speed_tol`` for >= ``min_still_s``."""
    if rate_hz is None or rate_hz <= 0:
        raise ValidationFailed("expected a positive sampling rate to detect still periods")
    still = (speeds(q, rate_hz) < speed_tol).all(axis=1)
    mask = np.zeros_like(still)
    min_len = max(1, int(round(min_still_s * rate_hz)))
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    for a, b in zip(edges[0::2], edges[1::2]):
        if b - a >= min_len:
            mask[a:b] = True
    return mask


def remove_still(q: np.ndarray, rate_hz: float, speed_tol: float = 0.03, min_still_s: float = 0.2) -> np.ndarray:
    """Drop still periods (Sec. 3.2.1), keeping one sample of each so the motion stays continuous."""
    arr, flat = _as_2d(q, "trajectory")
    mask = still_mask(arr, rate_hz, speed_tol, min_still_s)
    keep = ~mask
    starts = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8)])) == 1)
    keep[starts] = True
    if keep.sum() < 2:
        raise ValidationFailed("the trial is still from start to end; nothing to learn from it")
    out = arr[keep]
    return out[:, 0] if flat else out


def resample(x: np.ndarray, n_samples: int) -> np.ndarray:
    """Linear interpolation of a (T, C) trial to ``n_samples`` rows spread over the same duration."""
    arr, flat = _as_2d(x, "trial")
    if n_samples < 2 or arr.shape[0] < 2:
        raise ValidationFailed(f"expected at least 2 input and output samples, got {arr.shape[0]} -> {n_samples}")
    src = np.linspace(0.0, 1.0, arr.shape[0])
    dst = np.linspace(0.0, 1.0, n_samples)
    out = np.stack([np.interp(dst, src, arr[:, j]) for j in range(arr.shape[1])], axis=1)
    return out[:, 0] if flat else out


@dataclass
class Normaliser:
    """Per-channel normalisation by relative maxima (Sec. 2.1.1).

    ``channels`` are the column indices normalised (others pass through). ``factors`` is the mean of the
    training trials' maxima, used online where a trial's own maximum is not yet known.
    """

    channels: list[int]
    factors: np.ndarray

    @staticmethod
    def trial_maxima(trial: np.ndarray, channels: list[int]) -> np.ndarray:
        m = np.abs(np.asarray(trial)[:, channels]).max(axis=0)
        return np.where(m > 0, m, 1.0)

    @classmethod
    def fit(cls, trials: list[np.ndarray], channels: list[int]) -> Normaliser:
        if not channels:
            return cls([], np.zeros(0))
        maxima = np.stack([cls.trial_maxima(t, channels) for t in trials])
        return cls(list(channels), maxima.mean(axis=0))

    def training(self, trial: np.ndarray) -> np.ndarray:
        """Divide by the trial's own maxima (training, offline)."""
        out = np.array(trial, dtype=np.float64, copy=True)
        if self.channels:
            out[:, self.channels] /= self.trial_maxima(trial, self.channels)
        return out

    def online(self, x: np.ndarray) -> np.ndarray:
        """Divide by the mean of the training maxima (online)."""
        out = np.array(x, dtype=np.float64, copy=True)
        if self.channels:
            out[..., self.channels] /= self.factors
        return out


@dataclass
class PreprocessConfig:
    """What :func:`prepare` does; stored with the model so predictions use the same settings."""

    smoothing: Literal["none", "moving_average", "loess"] = "loess"
    window: int = 15                     # moving-average window (S + 1) or loess span, samples
    remove_still: bool = True
    speed_tol: float = 0.03              # rad/s (or channel unit per second)
    min_still_s: float = 0.2
    n_samples: int | None = 200          # common length T after resampling (None: no resampling)
    time_channel: str | None = "t"       # name of the time input added in front (None: no time input)
    normalise: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict) -> PreprocessConfig:
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


@dataclass
class Prepared:
    """Training matrix and what produced it: ``data`` (N, D) stacks all trials, ``trial_slices`` locate them."""

    data: np.ndarray
    dims: list[str]
    trial_slices: list[slice]
    subjects: list[str]
    normaliser: Normaliser
    duration_s: float | None

    def trial(self, i: int) -> np.ndarray:
        return self.data[self.trial_slices[i]]


def prepare_trial(trial: np.ndarray, rate_hz: float | None, config: PreprocessConfig) -> tuple[np.ndarray, int]:
    """Smooth, remove still periods and resample one trial (no normalisation, no time column).

    Returns the processed trial and the number of moving samples before resampling.
    """
    x = np.asarray(trial, dtype=np.float64)
    if config.smoothing == "moving_average":
        x = moving_average(x, config.window)
    elif config.smoothing == "loess":
        if x.shape[0] >= 4:
            x = loess(x, int(config.window))
    elif config.smoothing != "none":
        raise ValidationFailed(f"expected smoothing 'none', 'moving_average' or 'loess', got {config.smoothing!r}")
    if config.remove_still:
        if rate_hz is None:
            raise ValidationFailed("still-period removal needs a sampling rate; set remove_still=false")
        x = remove_still(x, rate_hz, config.speed_tol, config.min_still_s)
    moving = x.shape[0]
    if config.n_samples is not None:
        x = resample(x, config.n_samples)
    return x, moving


def prepare(demos: DemonstrationSet, config: PreprocessConfig) -> Prepared:
    """Turn demonstrations into GMM training data (Eq. 5/12): ``[t, channels...]`` rows for every trial."""
    if len(demos) == 0:
        raise ValidationFailed("expected at least one demonstration")
    norm_idx = demos.channel_index(config.normalise)
    trials, durations = [], []
    for i, tr in enumerate(demos.trials):
        rate = demos.rate_of(i)
        x, moving = prepare_trial(tr, rate, config)
        trials.append(x)
        if rate:
            durations.append((moving - 1) / rate)
    normaliser = Normaliser.fit(trials, norm_idx)
    rows, slices, start = [], [], 0
    for x in trials:
        x = normaliser.training(x)
        if config.time_channel is not None:
            t = np.linspace(0.0, 1.0, x.shape[0])[:, None]
            x = np.hstack([t, x])
        rows.append(x)
        slices.append(slice(start, start + x.shape[0]))
        start += x.shape[0]
    dims = ([config.time_channel] if config.time_channel else []) + list(demos.channels)
    if config.time_channel in demos.channels:
        raise ValidationFailed(f"time channel name {config.time_channel!r} clashes with a recorded channel")
    return Prepared(np.vstack(rows), dims, slices, list(demos.subjects), normaliser,
                    float(np.mean(durations)) if durations else None)
