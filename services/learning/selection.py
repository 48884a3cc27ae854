"""Choosing the number of components K by BIC (Eq. 4) or AIC.

``S_BIC = -2 L + n_p log N`` with the paper's ``n_p = (K - 1) + K (D + D (D + 1) / 2)`` for full
covariances; ``S_AIC = -2 L + 2 n_p``. Both are computed for every K tried.

The sweep is fast because no K starts from scratch badly:

* time-indexed data: every K starts from its own time bins (cheap and already close to the optimum);
* other data: K = k_min starts from k-means++, and each next K is warm-started from the previous
  optimum by splitting its widest component along the principal axis (moment-preserving split);
* every candidate is fitted with a looser ``screen_tol``; only the winner is refined to ``tol``
  (warm-started from its screening fit);
* optional early stop: ``patience`` consecutive K without improving the criterion end the sweep.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.learning.gmm import FitResult, GaussianMixture, check_data, fit_gmm
from shared.errors import ValidationFailed

Criterion = Literal["bic", "aic"]


def n_parameters(k: int, d: int) -> int:
    """Free parameters of a K-component full-covariance GMM in D dimensions (n_p of Eq. 4)."""
    return (k - 1) + k * (d + d * (d + 1) // 2)


def bic(log_likelihood: float, k: int, d: int, n: int) -> float:
    """Eq. 4: ``-2 L + n_p log N``."""
    return -2.0 * log_likelihood + n_parameters(k, d) * math.log(n)


def aic(log_likelihood: float, k: int, d: int) -> float:
    """``-2 L + 2 n_p``."""
    return -2.0 * log_likelihood + 2.0 * n_parameters(k, d)


@dataclass
class SelectionResult:
    """Scores of every K tried and the refined model of the best one."""

    best_k: int
    criterion: Criterion
    best: FitResult
    bic: dict[int, float] = field(default_factory=dict)
    aic: dict[int, float] = field(default_factory=dict)
    log_likelihood: dict[int, float] = field(default_factory=dict)
    n_iter: dict[int, int] = field(default_factory=dict)
    skipped: list[int] = field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def scores(self) -> dict[int, float]:
        return self.bic if self.criterion == "bic" else self.aic


def split_component(model: GaussianMixture) -> GaussianMixture:
    """K+1 components: the component with the largest ``pi_k * lambda_max`` split in two along its main axis."""
    vals, vecs = np.linalg.eigh(model.covariances)
    score = model.weights * vals[:, -1]
    j = int(np.argmax(score))
    lam, v = vals[j, -1], vecs[j, :, -1]
    a = 0.5 * math.sqrt(max(lam, 0.0))
    cov = model.covariances[j] - (a * a) * np.outer(v, v)
    weights = np.concatenate([model.weights, [model.weights[j] / 2]])
    weights[j] /= 2
    means = np.vstack([model.means, model.means[j] + a * v])
    means[j] = model.means[j] - a * v
    covs = np.concatenate([model.covariances, cov[None]], axis=0)
    covs[j] = cov
    return GaussianMixture(weights, means, covs)


def select_n_components(
    X: np.ndarray,
    k_range: Iterable[int] = range(1, 16),
    *,
    criterion: Criterion = "bic",
    time_dim: int | None = None,
    tol: float = 1e-6,
    screen_tol: float = 1e-4,
    max_iter: int = 500,
    reg_covar: float = 1e-6,
    patience: int | None = None,
    rng: np.random.Generator | int | None = 0,
    progress: Callable[[int, float], None] | None = None,
) -> SelectionResult:
    """Fit every K in ``k_range`` (ascending), score by BIC and AIC, return the best by ``criterion``."""
    X = check_data(X, "training data")
    n, d = X.shape
    ks = sorted({int(k) for k in k_range})
    if not ks or ks[0] < 1:
        raise ValidationFailed(f"expected a range of K >= 1, got {ks}")
    if criterion not in ("bic", "aic"):
        raise ValidationFailed(f"expected criterion 'bic' or 'aic', got {criterion!r}")
    # a full covariance needs more than D samples per component; larger K only fit singular components
    # whose likelihood grows without bound, which no penalty of Eq. 4 can outweigh
    k_cap = max(1, n // (d + 1))
    skipped = [k for k in ks if k > k_cap]
    ks = [k for k in ks if k <= k_cap]
    if not ks:
        raise ValidationFailed(f"too few samples ({n}) for any K in the range: K components in {d} dimensions "
                               f"need at least K * {d + 1} samples")
    rng = np.random.default_rng(rng)
    t0 = time.perf_counter()
    out = SelectionResult(best_k=ks[0], criterion=criterion, best=None, skipped=skipped)  # type: ignore[arg-type]
    fits: dict[int, FitResult] = {}
    best_score, since_best, previous = math.inf, 0, None
    for k in ks:
        warm = None
        if time_dim is None and previous is not None and previous.model.n_components == k - 1:
            warm = split_component(previous.model)
        fit = fit_gmm(X, k, time_dim=time_dim, warm_start=warm, tol=screen_tol, max_iter=max_iter,
                      reg_covar=reg_covar, rng=rng)
        fits[k] = fit
        previous = fit
        out.log_likelihood[k] = fit.log_likelihood
        out.n_iter[k] = fit.n_iter
        out.bic[k] = bic(fit.log_likelihood, k, d, n)
        out.aic[k] = aic(fit.log_likelihood, k, d)
        score = out.scores[k]
        if progress is not None:
            progress(k, score)
        if score < best_score:
            best_score, since_best, out.best_k = score, 0, k
        else:
            since_best += 1
            if patience is not None and since_best >= patience:
                break
    screening = fits[out.best_k]
    if screen_tol > tol:
        out.best = fit_gmm(X, out.best_k, warm_start=screening.model, tol=tol, max_iter=max_iter,
                           reg_covar=reg_covar, rng=rng)
        out.best.n_iter += screening.n_iter
    else:
        out.best = screening
    out.elapsed_s = time.perf_counter() - t0
    return out
