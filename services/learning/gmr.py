"""Gaussian Mixture Regression (Sec. 2.4, Eq. 7-9; Eq. 13-14 for time input; Eq. 19-20 for winding).

Split each component into inputs p and outputs a (Eq. 9). For an input x:

* ``beta_k(x) = pi_k N(x; mu_p,k, Sigma_p,k) / sum_j pi_j N(x; mu_p,j, Sigma_p,j)`` (the paper's printed
  denominator drops ``pi_j``; with it the weights sum to one, which Eq. 7 needs);
* ``a_k(x) = mu_a,k + Sigma_ap,k Sigma_p,k^-1 (x - mu_p,k)``, and the conditional covariance
  ``S_k = Sigma_a,k - Sigma_ap,k Sigma_p,k^-1 Sigma_pa,k`` (the paper prints ``+``; the Schur
  complement has ``-``);
* mean (Eq. 7/13/19): ``sum_k beta_k a_k``.

Covariance, three documented choices (``cov_mode``):

``"paper"`` (default)
    Eq. 8/14: ``sum_k beta_k^2 S_k`` - the covariance of a beta-weighted *average of independent*
    component estimates; narrower than the mixture's spread, it is what Calinon's GMR returns.
``"linear"``
    Eq. 20 as printed for the winding model: ``sum_k beta_k S_k``.
``"total"``
    law of total covariance, the exact covariance of the conditional mixture:
    ``sum_k beta_k (S_k + a_k a_k^T) - mean mean^T``.

Everything that does not depend on x (input precision factors, log-normalisers, regression matrices,
conditional covariances) is computed once per model, so a single query is a handful of small numpy
operations; :meth:`GMR.predict` handles a batch with a few GEMMs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np

from services.learning.gmm import LOG_2PI, GaussianMixture, precision_cholesky
from shared.errors import ValidationFailed

CovMode = Literal["paper", "linear", "total"]


class GMR:
    """Regression of ``out_dims`` on ``in_dims`` through a fitted :class:`GaussianMixture`."""

    def __init__(self, model: GaussianMixture, in_dims: Sequence[int], out_dims: Sequence[int] | None = None,
                 cov_mode: CovMode = "paper") -> None:
        d = model.n_dims
        ii = [int(i) for i in in_dims]
        oo = [i for i in range(d) if i not in ii] if out_dims is None else [int(o) for o in out_dims]
        if not ii or not oo:
            raise ValidationFailed("expected at least one input and one output dimension")
        if set(ii) & set(oo):
            raise ValidationFailed(f"input dims {ii} and output dims {oo} overlap")
        if any(not 0 <= i < d for i in ii + oo):
            raise ValidationFailed(f"expected dimensions in [0, {d - 1}], got inputs {ii}, outputs {oo}")
        if len(set(ii)) != len(ii) or len(set(oo)) != len(oo):
            raise ValidationFailed("expected each dimension at most once")
        if cov_mode not in ("paper", "linear", "total"):
            raise ValidationFailed(f"expected cov_mode 'paper', 'linear' or 'total', got {cov_mode!r}")
        self.model, self.in_dims, self.out_dims, self.cov_mode = model, ii, oo, cov_mode
        k, di, do = model.n_components, len(ii), len(oo)
        self.n_in, self.n_out, self.k = di, do, k
        mu_i = model.means[:, ii]
        mu_o = model.means[:, oo]
        s_ii = model.covariances[np.ix_(range(k), ii, ii)]
        s_oi = model.covariances[np.ix_(range(k), oo, ii)]
        s_oo = model.covariances[np.ix_(range(k), oo, oo)]
        p = precision_cholesky(s_ii)  # (K, di, di), inv(S_ii) = P P^T
        inv_ii = p @ np.swapaxes(p, 1, 2)
        a = s_oi @ inv_ii  # (K, do, di) regression matrices
        with np.errstate(divide="ignore"):
            log_w = np.log(model.weights)
        self._log_c = log_w + np.log(np.diagonal(p, axis1=1, axis2=2)).sum(axis=1) - 0.5 * di * LOG_2PI
        # y = x @ P_all - shift gives the whitened input residual of all components at once
        self._p_all = np.ascontiguousarray(np.swapaxes(p, 0, 1).reshape(di, k * di))
        self._p_shift = np.einsum("kd,kde->ke", mu_i, p).reshape(k * di)
        # component means a_k(x) = x @ A_all + b for all k at once
        self._a_all = np.ascontiguousarray(np.transpose(a, (2, 0, 1)).reshape(di, k * do))
        self._b = (mu_o - np.einsum("koi,ki->ko", a, mu_i)).reshape(k * do)
        cond = s_oo - a @ np.swapaxes(s_oi, 1, 2)
        cond = 0.5 * (cond + np.swapaxes(cond, 1, 2))
        self._cond = cond
        self._cond_flat = np.ascontiguousarray(cond.reshape(k, do * do))
        self._eye_in = di

    # -------------------------------------------------------------------------------- queries

    def _check(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim == 1:
            x = x[None, :] if x.shape[0] == self.n_in else x[:, None] if self.n_in == 1 else x
        if x.ndim != 2 or x.shape[1] != self.n_in:
            raise ValidationFailed(f"expected inputs of shape (M, {self.n_in}), got {np.shape(x)}")
        if not np.isfinite(x).all():
            raise ValidationFailed("expected finite inputs, found NaN/inf")
        return x

    def weights(self, x: np.ndarray) -> np.ndarray:
        """(M, K) beta_k(x)."""
        x = self._check(x)
        y = x @ self._p_all - self._p_shift
        y *= y
        logw = self._log_c - 0.5 * y.reshape(len(x), self.k, self.n_in).sum(axis=2)
        logw -= logw.max(axis=1, keepdims=True)
        w = np.exp(logw)
        w /= w.sum(axis=1, keepdims=True)
        return w

    def predict(self, x: np.ndarray, return_cov: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Batched conditional mean (M, n_out) and covariance (M, n_out, n_out)."""
        x = self._check(x)
        m = x.shape[0]
        w = self.weights(x)
        comp = (x @ self._a_all + self._b).reshape(m, self.k, self.n_out)
        mean = np.matmul(w[:, None, :], comp)[:, 0, :]
        if not return_cov:
            return mean, None
        if self.cov_mode == "paper":
            cov = (w * w) @ self._cond_flat
        elif self.cov_mode == "linear":
            cov = w @ self._cond_flat
        else:
            cov = w @ self._cond_flat
            wc = comp * w[:, :, None]
            cov = cov.reshape(m, self.n_out, self.n_out) + np.swapaxes(wc, 1, 2) @ comp
            cov -= mean[:, :, None] * mean[:, None, :]
        return mean, cov.reshape(m, self.n_out, self.n_out)

    def predict_one(self, x: np.ndarray | float | Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Mean (n_out,) and covariance (n_out, n_out) for one input; the fast path for online use."""
        x = np.asarray(x, dtype=np.float64).reshape(-1)
        if x.shape[0] != self.n_in:
            raise ValidationFailed(f"expected {self.n_in} input values, got {x.shape[0]}")
        y = x @ self._p_all - self._p_shift
        y *= y
        if self.n_in > 1:
            y = y.reshape(self.k, self.n_in).sum(axis=1)
        logw = self._log_c - 0.5 * y
        w = np.exp(logw - logw.max())
        if not math.isfinite(w[0]):
            raise ValidationFailed("expected finite inputs, found NaN/inf")
        w /= w.sum()
        comp = (x @ self._a_all + self._b).reshape(self.k, self.n_out)
        mean = w @ comp
        if self.cov_mode == "paper":
            cov = (w * w) @ self._cond_flat
        elif self.cov_mode == "linear":
            cov = w @ self._cond_flat
        else:
            wc = comp * w[:, None]
            cov = (w @ self._cond_flat).reshape(self.n_out, self.n_out) + wc.T @ comp - np.outer(mean, mean)
        return mean, cov.reshape(self.n_out, self.n_out)
