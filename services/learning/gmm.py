"""Gaussian mixture models with full covariances, fitted by Expectation-Maximisation (paper Sec. 2.2).

Eq. 2 (E step), Eq. 3 (M step) and Eq. 6 (the mixture density) are implemented vectorised over samples
and components:

* log-densities from the Cholesky factor of each covariance (``Sigma_k = L_k L_k^T``, precision factor
  ``P_k = L_k^-T``, so ``log N = -D/2 log 2pi + sum log diag P_k - |(x - mu_k)^T P_k|^2 / 2``), all K
  components in one BLAS product ``X @ [P_1 .. P_K]``;
* responsibilities by log-sum-exp, so no under/overflow for far-away samples;
* a covariance regulariser ``reg_covar`` added to every diagonal after each M step, so duplicated or
  degenerate data (a constant channel, fewer distinct points than dimensions) never yields a singular
  covariance or NaN; a component that loses all its samples keeps its previous mean and covariance.

Stopping rule (the paper's, as in Calinon's reference code): stop when the relative change of the total
log-likelihood ``|L(t+1) / L(t) - 1|`` falls below ``tol``, or after ``max_iter`` iterations.

Initialisation: ``"time"`` splits the time axis of time-indexed data into K equal-width bins and takes
mean/covariance of each bin (Calinon's ``init_GMM_timeBased``; k-means would cut elongated trajectory
clusters badly, see scikit-learn issue 34845); ``"kmeans++"`` seeds k-means with k-means++ and runs a few
Lloyd iterations; or warm-start from given parameters (used by BIC sweeps and IGMM).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.errors import ValidationFailed

LOG_2PI = math.log(2.0 * math.pi)
_TINY = 10.0 * np.finfo(np.float64).eps

InitMethod = Literal["auto", "time", "kmeans++"]


def check_data(X: object, what: str = "data", dims: int | None = None) -> np.ndarray:
    """Return ``X`` as a C-contiguous float64 (N, D) array or raise ValidationFailed saying why not."""
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValidationFailed(f"expected {what} as a numeric (N, D) array, got {type(X).__name__}") from exc
    if arr.ndim != 2:
        raise ValidationFailed(f"expected {what} as a 2-D (N, D) array, got shape {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValidationFailed(f"expected non-empty {what}, got shape {arr.shape}")
    if dims is not None and arr.shape[1] != dims:
        raise ValidationFailed(f"expected {what} with {dims} dimensions, got {arr.shape[1]}")
    if not np.isfinite(arr).all():
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValidationFailed(f"expected finite {what}, found {arr[bad[0], bad[1]]} at row {bad[0]}, column {bad[1]}")
    return np.ascontiguousarray(arr)


@dataclass
class GaussianMixture:
    """Parameters of a K-component, D-dimensional Gaussian mixture (Eq. 6) and its density.

    ``weights`` (K,) sum to one, ``means`` (K, D), ``covariances`` (K, D, D) symmetric positive definite.
    Cholesky factors are computed once and cached; do not mutate the arrays in place.
    """

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray
    _prec_chol: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        self.means = np.atleast_2d(np.asarray(self.means, dtype=np.float64))
        self.covariances = np.asarray(self.covariances, dtype=np.float64)
        k, d = self.means.shape
        if self.weights.shape != (k,):
            raise ValidationFailed(f"expected {k} weights for {k} means, got shape {self.weights.shape}")
        if self.covariances.shape != (k, d, d):
            raise ValidationFailed(f"expected covariances of shape {(k, d, d)}, got {self.covariances.shape}")
        for name, arr in (("weights", self.weights), ("means", self.means), ("covariances", self.covariances)):
            if not np.isfinite(arr).all():
                raise ValidationFailed(f"expected finite mixture {name}")
        if np.any(self.weights < 0) or not math.isclose(float(self.weights.sum()), 1.0, rel_tol=1e-6):
            raise ValidationFailed(f"expected non-negative weights summing to 1, got sum {self.weights.sum():.6g}")

    @property
    def n_components(self) -> int:
        return int(self.means.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.means.shape[1])

    @property
    def precision_cholesky(self) -> np.ndarray:
        """(K, D, D) upper factors P_k with ``Sigma_k^-1 = P_k P_k^T``."""
        if self._prec_chol is None:
            self._prec_chol = precision_cholesky(self.covariances)
        return self._prec_chol

    def n_parameters(self) -> int:
        """Free parameters n_p = (K - 1) + K (D + D (D + 1) / 2), as under Eq. 4."""
        k, d = self.n_components, self.n_dims
        return (k - 1) + k * (d + d * (d + 1) // 2)

    def log_prob_components(self, X: np.ndarray) -> np.ndarray:
        """(N, K) ``log pi_k + log N(x_n; mu_k, Sigma_k)``."""
        X = check_data(X, "samples", self.n_dims)
        return _weighted_log_prob(X, self.weights, self.means, self.precision_cholesky)

    def score_samples(self, X: np.ndarray) -> np.ndarray:
        """(N,) log p(x_n) under the mixture."""
        return _logsumexp_rows(self.log_prob_components(X))

    def log_likelihood(self, X: np.ndarray) -> float:
        """Total log-likelihood L = sum_n log p(x_n) (the L of Eq. 4)."""
        return float(self.score_samples(X).sum())

    def responsibilities(self, X: np.ndarray) -> np.ndarray:
        """(N, K) posterior p(k | x_n), Eq. 2."""
        lp = self.log_prob_components(X)
        return np.exp(lp - _logsumexp_rows(lp)[:, None])

    def sample(self, n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """Draw ``n`` samples, shuffled (not grouped by component, unlike scikit-learn's ``sample``)."""
        rng = np.random.default_rng(rng)
        comp = rng.choice(self.n_components, size=n, p=self.weights)
        chol = np.linalg.cholesky(self.covariances)
        z = rng.standard_normal((n, self.n_dims))
        return self.means[comp] + np.einsum("nij,nj->ni", chol[comp], z)

    def marginal(self, dims: list[int] | np.ndarray) -> GaussianMixture:
        idx = np.asarray(dims, dtype=int)
        return GaussianMixture(self.weights.copy(), self.means[:, idx], self.covariances[np.ix_(range(self.n_components), idx, idx)])

    def copy(self) -> GaussianMixture:
        return GaussianMixture(self.weights.copy(), self.means.copy(), self.covariances.copy())


# ----------------------------------------------------------------------------------------- kernels


def precision_cholesky(covariances: np.ndarray) -> np.ndarray:
    """Upper-triangular P_k = L_k^-T for each covariance; raises ValidationFailed if one is not PD."""
    try:
        chol = np.linalg.cholesky(covariances)
    except np.linalg.LinAlgError as exc:
        raise ValidationFailed("expected positive definite covariances; increase reg_covar") from exc
    inv = np.linalg.inv(chol)  # lower triangular inverse
    return np.ascontiguousarray(np.swapaxes(inv, -1, -2))


def _weighted_log_prob(X: np.ndarray, weights: np.ndarray, means: np.ndarray, prec_chol: np.ndarray) -> np.ndarray:
    n, d = X.shape
    k = means.shape[0]
    # one GEMM for all components: X @ [P_1 ... P_K]  -> (N, K*D)
    p_all = np.ascontiguousarray(np.swapaxes(prec_chol, 0, 1)).reshape(d, k * d)
    shift = np.einsum("kd,kde->ke", means, prec_chol).reshape(k * d)
    y = X @ p_all
    y -= shift
    y *= y
    maha = y.reshape(n, k, d).sum(axis=2)
    log_det_half = np.log(np.diagonal(prec_chol, axis1=1, axis2=2)).sum(axis=1)
    with np.errstate(divide="ignore"):
        log_w = np.log(weights)
    const = log_w + log_det_half - 0.5 * d * LOG_2PI
    maha *= -0.5
    maha += const
    return maha


def _logsumexp_rows(a: np.ndarray) -> np.ndarray:
    m = a.max(axis=1)
    m = np.where(np.isfinite(m), m, 0.0)
    return np.log(np.exp(a - m[:, None]).sum(axis=1)) + m


def _m_step(X: np.ndarray, resp: np.ndarray, reg_covar: float, previous: GaussianMixture | None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 3. ``X`` is centred by the caller, so the second-moment form loses no useful precision."""
    n, d = X.shape
    k = resp.shape[1]
    nk = resp.sum(axis=0) + _TINY
    means = (resp.T @ X) / nk[:, None]
    # sum_n r_nk x_n x_n^T for all k in one GEMM: (K*D, N) @ (N, D)
    weighted = (resp[:, :, None] * X[:, None, :]).reshape(n, k * d)
    second = (weighted.T @ X).reshape(k, d, d) / nk[:, None, None]
    cov = second - means[:, :, None] * means[:, None, :]
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    idx = np.arange(d)
    cov[:, idx, idx] += reg_covar
    dead = nk < 1e-8 * n + 2 * _TINY
    if previous is not None and dead.any():
        means[dead] = previous.means[dead]
        cov[dead] = previous.covariances[dead]
    weights = nk / nk.sum()
    return weights, means, cov


def _safe_precision_cholesky(cov: np.ndarray, reg_covar: float) -> tuple[np.ndarray, np.ndarray]:
    """Cholesky with escalating jitter if round-off made a covariance indefinite."""
    jitter = max(reg_covar, 1e-12)
    for _ in range(8):
        try:
            return cov, precision_cholesky(cov)
        except ValidationFailed:
            idx = np.arange(cov.shape[1])
            cov = cov.copy()
            cov[:, idx, idx] += jitter
            jitter *= 10.0
    raise ValidationFailed("covariance stayed singular after regularisation; the data are degenerate")


# ------------------------------------------------------------------------------------------ init


def init_time_bins(X: np.ndarray, k: int, time_dim: int, reg_covar: float) -> GaussianMixture:
    """K equal-width time bins (quantile bins if a bin would hold fewer than 2 samples)."""
    t = X[:, time_dim]
    edges = np.linspace(t.min(), t.max(), k + 1)
    labels = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, k - 1)
    counts = np.bincount(labels, minlength=k)
    if counts.min() < 2:
        order = np.argsort(t, kind="stable")
        labels = np.empty(len(t), dtype=int)
        labels[order] = np.minimum(np.arange(len(t)) * k // len(t), k - 1)
    return _from_labels(X, labels, k, reg_covar)


def init_kmeans_pp(X: np.ndarray, k: int, rng: np.random.Generator, reg_covar: float, n_lloyd: int = 10
                   ) -> GaussianMixture:
    """k-means++ seeding (greedy, 2 + log K local trials as in scikit-learn) then Lloyd iterations."""
    n = X.shape[0]
    sq = np.einsum("ij,ij->i", X, X)
    centers = np.empty((k, X.shape[1]))
    centers[0] = X[rng.integers(n)]
    d2 = np.maximum(sq - 2 * X @ centers[0] + centers[0] @ centers[0], 0.0)
    trials = 2 + int(math.log(k)) if k > 1 else 1
    for c in range(1, k):
        total = d2.sum()
        if total <= 0:
            cand = rng.integers(n, size=trials)
        else:
            cand = np.searchsorted(np.cumsum(d2), rng.random(trials) * total)
            cand = np.minimum(cand, n - 1)
        cd = np.maximum(sq[None, :] - 2 * X[cand] @ X.T + sq[cand, None], 0.0)
        cd = np.minimum(cd, d2[None, :])
        best = int(np.argmin(cd.sum(axis=1)))
        centers[c] = X[cand[best]]
        d2 = cd[best]
    labels = np.zeros(n, dtype=int)
    for _ in range(n_lloyd):
        dist = sq[:, None] - 2 * X @ centers.T + np.einsum("ij,ij->i", centers, centers)[None, :]
        new = np.argmin(dist, axis=1)
        if np.array_equal(new, labels) and _ > 0:
            break
        labels = new
        for c in range(k):
            m = labels == c
            if m.any():
                centers[c] = X[m].mean(axis=0)
    return _from_labels(X, labels, k, reg_covar)


def _from_labels(X: np.ndarray, labels: np.ndarray, k: int, reg_covar: float) -> GaussianMixture:
    resp = np.zeros((X.shape[0], k))
    resp[np.arange(X.shape[0]), labels] = 1.0
    mu = X.mean(axis=0)
    w, m, c = _m_step(X - mu, resp, reg_covar, None)
    empty = resp.sum(axis=0) < 1
    if empty.any():  # an empty cluster gets the global statistics
        glob = np.cov(X.T).reshape(X.shape[1], X.shape[1]) + reg_covar * np.eye(X.shape[1])
        m[empty] = 0.0
        c[empty] = glob
        w = np.where(empty, 1.0 / X.shape[0], w)
        w = w / w.sum()
    return GaussianMixture(w, m + mu, c)


# ------------------------------------------------------------------------------------------- fit


@dataclass
class FitResult:
    """Outcome of :func:`fit_gmm`: the model, its log-likelihood on the training data, and the trace."""

    model: GaussianMixture
    log_likelihood: float
    n_iter: int
    converged: bool
    history: list[float]


def fit_gmm(
    X: np.ndarray,
    n_components: int,
    *,
    init: InitMethod = "auto",
    time_dim: int | None = None,
    warm_start: GaussianMixture | None = None,
    tol: float = 1e-6,
    max_iter: int = 500,
    min_iter: int = 2,
    reg_covar: float = 1e-6,
    rng: np.random.Generator | int | None = 0,
    kernel: Literal["auto", "features", "cholesky"] = "auto",
) -> FitResult:
    """Fit a full-covariance GMM to ``X`` (N, D) by EM.

    ``init="auto"`` uses time bins when ``time_dim`` is given and k-means++ otherwise; ``warm_start``
    overrides the initialisation with given parameters (its K must equal ``n_components``). Stops when
    ``|L(t+1)/L(t) - 1| < tol`` (the paper's rule) or after ``max_iter`` EM iterations.

    ``kernel``: ``"features"`` (two GEMMs per iteration on quadratic features, fastest for the small D of
    the paper), ``"cholesky"`` (per-component whitening, memory O(N K D)), ``"auto"`` picks features
    unless its (N, 1 + D + D(D+1)/2) matrix would exceed ~64 MB.
    """
    X = check_data(X, "training data")
    n, d = X.shape
    k = int(n_components)
    if k < 1:
        raise ValidationFailed(f"expected at least 1 component, got {n_components}")
    if n < 2 * k:
        raise ValidationFailed(f"too few samples for K={k}: expected at least {2 * k} samples, got {n}")
    if time_dim is not None and not 0 <= time_dim < d:
        raise ValidationFailed(f"expected time_dim in [0, {d - 1}], got {time_dim}")
    if reg_covar < 0 or tol <= 0 or max_iter < 1:
        raise ValidationFailed("expected reg_covar >= 0, tol > 0 and max_iter >= 1")
    rng = np.random.default_rng(rng)

    if warm_start is not None:
        if warm_start.n_dims != d or warm_start.n_components != k:
            raise ValidationFailed(f"expected a warm start with K={k}, D={d}, got K={warm_start.n_components}, "
                                   f"D={warm_start.n_dims}")
        model = warm_start
    else:
        method = init
        if method == "auto":
            method = "time" if time_dim is not None else "kmeans++"
        if method == "time":
            if time_dim is None:
                raise ValidationFailed("time-bin initialisation needs time_dim")
            model = init_time_bins(X, k, time_dim, reg_covar)
        elif method == "kmeans++":
            model = init_kmeans_pp(X, k, rng, reg_covar)
        else:
            raise ValidationFailed(f"expected init 'auto', 'time' or 'kmeans++', got {init!r}")

    if kernel == "auto":
        kernel = "features" if n * (1 + d + d * (d + 1) // 2) <= 8_000_000 else "cholesky"
    if kernel not in ("features", "cholesky"):
        raise ValidationFailed(f"expected kernel 'auto', 'features' or 'cholesky', got {kernel!r}")
    em: _FeatureEM | _CholeskyEM = _FeatureEM(X, reg_covar) if kernel == "features" else _CholeskyEM(X, reg_covar)
    weights, means, cov = em.to_scaled(model)
    prec = precision_cholesky(cov)
    history: list[float] = []
    converged = False
    it = 0
    while True:
        resp_t, ll = em.e_step(weights, means, prec)
        history.append(ll)
        if len(history) > min_iter and _converged(history[-2], ll, tol):
            converged = True
            break
        if it >= max_iter:
            break
        weights, means, cov = em.m_step(resp_t, means, cov)
        cov, prec = _safe_precision_cholesky(cov, 0.0)
        it += 1
    final = em.to_original(weights, means, cov)
    ll = final.log_likelihood(X)  # exact Cholesky evaluation of the returned parameters
    history[-1] = ll
    return FitResult(final, ll, it, converged, history)


class _FeatureEM:
    """EM kernel on quadratic features: one GEMM for the E step, one for the M step.

    Data are centred and scaled per dimension (``x' = (x - m) / s``); with ``z = [1, x', x'_i x'_j (i<=j)]``
    the weighted log-density of every component is linear in ``z``:
    ``log pi_k N(x'; mu, Sigma) = c_k - mu'Lmu/2 + (L mu)'x' - x'Lx'/2`` with ``L = P P'`` from the
    Cholesky factor, so ``Z @ W`` gives all N x K values; and the sufficient statistics of the M step
    (sum r, sum r x, sum r x x') are ``R' @ Z``. Scaling makes the second-moment form well conditioned;
    the reported log-likelihood is re-evaluated exactly by the Cholesky path.
    """

    def __init__(self, X: np.ndarray, reg_covar: float) -> None:
        n, d = X.shape
        self.n, self.d = n, d
        self.mu = X.mean(axis=0)
        sd = X.std(axis=0)
        self.sd = np.where(sd > 0, sd, 1.0)
        xs = (X - self.mu) / self.sd
        self.iu = np.triu_indices(d)
        f = 1 + d + len(self.iu[0])
        z = np.empty((n, f))
        z[:, 0] = 1.0
        z[:, 1:1 + d] = xs
        z[:, 1 + d:] = xs[:, self.iu[0]] * xs[:, self.iu[1]]
        self.z = z
        self.reg = reg_covar / self.sd**2  # the same absolute regulariser, in scaled units
        self.offdiag = np.where(self.iu[0] == self.iu[1], 1.0, 2.0)
        self.log_jac = -float(np.log(self.sd).sum()) * n  # L_original = L_scaled + log_jac

    def to_scaled(self, model: GaussianMixture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        means = (model.means - self.mu) / self.sd
        cov = model.covariances / np.outer(self.sd, self.sd)[None]
        return model.weights.copy(), means, cov

    def to_original(self, weights: np.ndarray, means: np.ndarray, cov: np.ndarray) -> GaussianMixture:
        cov_o = cov * np.outer(self.sd, self.sd)[None]
        cov_o = 0.5 * (cov_o + np.swapaxes(cov_o, 1, 2))
        return GaussianMixture(weights / weights.sum(), means * self.sd + self.mu, cov_o)

    def e_step(self, weights: np.ndarray, means: np.ndarray, prec: np.ndarray) -> tuple[np.ndarray, float]:
        d = self.d
        lam = prec @ np.swapaxes(prec, 1, 2)  # (K, D, D) precision matrices
        lam_mu = np.einsum("kij,kj->ki", lam, means)
        with np.errstate(divide="ignore"):
            log_w = np.log(weights)
        const = log_w + np.log(np.diagonal(prec, axis1=1, axis2=2)).sum(axis=1) - 0.5 * d * LOG_2PI
        w = np.empty((weights.shape[0], self.z.shape[1]))
        w[:, 0] = const - 0.5 * np.einsum("ki,ki->k", lam_mu, means)
        w[:, 1:1 + d] = lam_mu
        w[:, 1 + d:] = -0.5 * lam[:, self.iu[0], self.iu[1]] * self.offdiag
        lp = w @ self.z.T  # (K, N)
        m = lp.max(axis=0)
        m = np.where(np.isfinite(m), m, 0.0)
        lp -= m
        np.maximum(lp, -700.0, out=lp)  # exp below e^-700 is 0 for our purpose and slow (denormals)
        np.exp(lp, out=lp)
        tot = lp.sum(axis=0)
        lp /= tot
        ll = float(np.log(tot).sum() + m.sum()) + self.log_jac
        return lp, ll

    def m_step(self, resp_t: np.ndarray, prev_means: np.ndarray, prev_cov: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self.d
        stats = resp_t @ self.z  # (K, F)
        nk = stats[:, 0] + _TINY
        means = stats[:, 1:1 + d] / nk[:, None]
        second = np.empty((stats.shape[0], d, d))
        second[:, self.iu[0], self.iu[1]] = stats[:, 1 + d:]
        second[:, self.iu[1], self.iu[0]] = stats[:, 1 + d:]
        cov = second / nk[:, None, None] - means[:, :, None] * means[:, None, :]
        idx = np.arange(d)
        cov[:, idx, idx] += self.reg
        dead = nk < 1e-8 * self.n + 2 * _TINY
        if dead.any():  # a component without samples keeps its place instead of collapsing
            means[dead] = prev_means[dead]
            cov[dead] = prev_cov[dead]
        return nk / nk.sum(), means, cov


class _CholeskyEM:
    """The textbook kernel on centred data: whitening by each component's precision factor (Eq. 2-3)."""

    def __init__(self, X: np.ndarray, reg_covar: float) -> None:
        self.mu = X.mean(axis=0)
        self.x = X - self.mu
        self.reg = reg_covar

    def to_scaled(self, model: GaussianMixture) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return model.weights.copy(), model.means - self.mu, model.covariances.copy()

    def to_original(self, weights: np.ndarray, means: np.ndarray, cov: np.ndarray) -> GaussianMixture:
        return GaussianMixture(weights / weights.sum(), means + self.mu, cov)

    def e_step(self, weights: np.ndarray, means: np.ndarray, prec: np.ndarray) -> tuple[np.ndarray, float]:
        lp = _weighted_log_prob(self.x, weights, means, prec)
        norm = _logsumexp_rows(lp)
        lp -= norm[:, None]
        return np.exp(lp).T, float(norm.sum())

    def m_step(self, resp_t: np.ndarray, prev_means: np.ndarray, prev_cov: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        prev = GaussianMixture.__new__(GaussianMixture)
        prev.means, prev.covariances = prev_means, prev_cov
        return _m_step(self.x, np.ascontiguousarray(resp_t.T), self.reg, prev)


def _converged(previous: float, current: float, tol: float) -> bool:
    if previous == 0.0:
        return abs(current) < tol
    return abs(current / previous - 1.0) < tol
