"""Incremental GMM (Sec. 2.3), after Calinon & Billard, "Incremental learning of gestures by imitation
in a humanoid robot", HRI 2007.

Generative method (:func:`generative_update`, the paper's choice). Given the current model trained on
``N`` datapoints and new time-indexed trials with ``N~`` datapoints:

1. learning rate ``alpha = N~ / (N~ + N)``;
2. a training set of ``n = n1 + n2`` whole trials on a common time grid of T steps, with
   ``n1 = round(n * alpha)`` trials of new data (the new trials, cycled if ``n1`` exceeds their number)
   and ``n2 = n - n1`` synthetic trials: at each time step ``t_j`` of the grid one sample of the current
   model's regression ``N(mu_hat(t_j), Sigma_hat(t_j))`` (GMR on the time input, Eq. 13-14);
3. EM on this set, warm-started from the current parameters.

``n`` defaults to the number of trials the model has seen plus the new ones (so a one-trial update of a
ten-trial model keeps ten synthetic trials); Calinon & Billard used ``n = 5``, ``T = 100``. Because
``round(n * alpha)`` is 0 when ``alpha < 1 / (2 n)``, which would make the update a no-op, ``n1`` is at
least 1 (recorded in the result).

Direct method (:func:`direct_update`), the other method of the same paper: EM on the new data only, with
the old data summarised by their cumulated posteriors ``E_k = N pi_k`` and the old means/covariances:

    E~_k = sum_j p(k | x~_j),   pi_k' = (E_k + E~_k) / (N + N~),
    mu_k' = (E_k mu_k + sum_j p_kj x~_j) / (E_k + E~_k),
    Sigma_k' = (E_k (Sigma_k + (mu_k - mu_k')(mu_k - mu_k')^T) + sum_j p_kj (x~_j - mu_k')(x~_j - mu_k')^T)
               / (E_k + E~_k),

iterated (E step on the new data with the current estimate) until the new-data log-likelihood settles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from services.learning.gmm import GaussianMixture, check_data, fit_gmm
from services.learning.gmr import GMR, CovMode
from shared.errors import ValidationFailed


@dataclass
class UpdateResult:
    """The updated model and the bookkeeping of the update."""

    model: GaussianMixture
    n_samples: int          # datapoints represented by the updated model (N + N~)
    n_trials: int           # trials represented (old + new)
    alpha: float
    n1: int
    n2: int
    n_iter: int
    elapsed_s: float
    method: str


def _check_trials(trials: list[np.ndarray], d: int) -> list[np.ndarray]:
    if not trials:
        raise ValidationFailed("expected at least one new trial")
    return [check_data(t, f"new trial {i}", d) for i, t in enumerate(trials)]


def synthetic_trials(model: GaussianMixture, time_grid: np.ndarray, n_trials: int, *, time_dim: int = 0,
                     cov_mode: CovMode = "paper", rng: np.random.Generator | int | None = None) -> np.ndarray:
    """(n_trials, T, D) trajectories: at each grid time, one draw of the regression N(mu_hat(t), Sigma_hat(t))."""
    rng = np.random.default_rng(rng)
    t = np.asarray(time_grid, dtype=np.float64).reshape(-1, 1)
    gmr = GMR(model, [time_dim], cov_mode=cov_mode)
    mean, cov = gmr.predict(t)
    jitter = 1e-12 * np.eye(gmr.n_out)
    chol = np.linalg.cholesky(cov + jitter)
    z = rng.standard_normal((n_trials, t.shape[0], gmr.n_out))
    out_vals = mean[None] + np.einsum("tij,ntj->nti", chol, z)
    out = np.empty((n_trials, t.shape[0], model.n_dims))
    out[:, :, time_dim] = t[:, 0]
    out[:, :, gmr.out_dims] = out_vals
    return out


def generative_update(
    model: GaussianMixture,
    new_trials: list[np.ndarray],
    *,
    n_samples_old: int,
    n_trials_old: int,
    time_dim: int = 0,
    n: int | None = None,
    time_grid: np.ndarray | None = None,
    cov_mode: CovMode = "paper",
    tol: float = 1e-6,
    max_iter: int = 100,
    reg_covar: float = 1e-6,
    rng: np.random.Generator | int | None = 0,
) -> UpdateResult:
    """Calinon & Billard's generative update of a time-indexed model with new trials (see module doc)."""
    t0 = time.perf_counter()
    d = model.n_dims
    trials = _check_trials(new_trials, d)
    if n_samples_old < 1 or n_trials_old < 1:
        raise ValidationFailed("expected the model's training size (samples and trials >= 1)")
    rng = np.random.default_rng(rng)
    n_new = sum(t.shape[0] for t in trials)
    alpha = n_new / (n_new + n_samples_old)
    n_total = int(n) if n is not None else n_trials_old + len(trials)
    if n_total < 2:
        raise ValidationFailed(f"expected n >= 2 trials in the update set, got {n_total}")
    n1 = min(max(1, int(round(n_total * alpha))), n_total)
    n2 = n_total - n1
    grid = np.asarray(time_grid, dtype=np.float64) if time_grid is not None else trials[0][:, time_dim]
    parts = [trials[i % len(trials)] for i in range(n1)]
    if n2 > 0:
        synth = synthetic_trials(model, grid, n2, time_dim=time_dim, cov_mode=cov_mode, rng=rng)
        parts.append(synth.reshape(-1, d))
    data = np.vstack(parts)
    fit = fit_gmm(data, model.n_components, warm_start=model, tol=tol, max_iter=max_iter, reg_covar=reg_covar,
                  rng=rng)
    return UpdateResult(fit.model, n_samples_old + n_new, n_trials_old + len(trials), alpha, n1, n2, fit.n_iter,
                        time.perf_counter() - t0, "generative")


def direct_update(
    model: GaussianMixture,
    new_trials: list[np.ndarray],
    *,
    n_samples_old: int,
    n_trials_old: int = 1,
    tol: float = 1e-6,
    max_iter: int = 100,
    reg_covar: float = 1e-6,
) -> UpdateResult:
    """Calinon & Billard's direct update: EM on the new data with the old data's sufficient statistics."""
    t0 = time.perf_counter()
    d = model.n_dims
    trials = _check_trials(new_trials, d)
    if n_samples_old < 1:
        raise ValidationFailed("expected the model's training size (samples >= 1)")
    x = np.vstack(trials)
    n_new = x.shape[0]
    e_old = n_samples_old * model.weights
    mu_old, cov_old = model.means, model.covariances
    cur = model
    prev_ll = None
    it = 0
    idx = np.arange(d)
    for it in range(1, max_iter + 1):  # noqa: B007 - the count of iterations run is returned
        lp = cur.log_prob_components(x)
        norm = np.logaddexp.reduce(lp, axis=1)
        ll = float(norm.sum())
        resp = np.exp(lp - norm[:, None])
        e_new = resp.sum(axis=0)
        e_tot = e_old + e_new
        mu = (e_old[:, None] * mu_old + resp.T @ x) / e_tot[:, None]
        dm = mu_old - mu
        cov = e_old[:, None, None] * (cov_old + dm[:, :, None] * dm[:, None, :])
        for k in range(model.n_components):
            diff = x - mu[k]
            cov[k] += (diff * resp[:, k:k + 1]).T @ diff
        cov /= e_tot[:, None, None]
        cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        cov[:, idx, idx] += reg_covar
        cur = GaussianMixture(e_tot / e_tot.sum(), mu, cov)
        if prev_ll is not None and abs(ll / prev_ll - 1.0) < tol:
            break
        prev_ll = ll
    return UpdateResult(cur, n_samples_old + n_new, n_trials_old + len(trials), n_new / (n_new + n_samples_old),
                        len(trials), 0, it, time.perf_counter() - t0, "direct")
