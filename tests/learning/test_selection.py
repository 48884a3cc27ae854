"""BIC/AIC: the paper's n_p, and recovery of the true K."""

import math

import numpy as np
import pytest
from sklearn.mixture import GaussianMixture as SkGMM

from services.learning.gmm import GaussianMixture
from services.learning.selection import aic, bic, n_parameters, select_n_components, split_component
from shared.errors import ValidationFailed


def test_n_parameters_matches_paper_and_sklearn():
    for k, d in [(1, 1), (3, 2), (10, 7)]:
        assert n_parameters(k, d) == (k - 1) + k * (d + d * (d + 1) / 2)
        assert n_parameters(k, d) == SkGMM(k, covariance_type="full")._n_parameters.__func__(
            type("M", (), {"n_components": k, "covariance_type": "full", "means_": np.zeros((k, d))})())
    assert bic(-100.0, 2, 3, 50) == pytest.approx(200 + n_parameters(2, 3) * math.log(50))
    assert aic(-100.0, 2, 3) == pytest.approx(200 + 2 * n_parameters(2, 3))


@pytest.mark.parametrize("true_k", [2, 4])
def test_bic_recovers_true_k(true_k):
    rng = np.random.default_rng(true_k)
    means = np.array([[0, 0, 0], [8, 0, 0], [0, 8, 0], [0, 0, 8]], float)[:true_k]
    x = np.vstack([rng.multivariate_normal(m, np.diag(rng.uniform(0.5, 1.5, 3)), 400) for m in means])
    res = select_n_components(x[rng.permutation(len(x))], range(1, 8))
    assert res.best_k == true_k
    assert set(res.bic) == set(range(1, 8)) and set(res.aic) == set(range(1, 8))
    assert res.best.model.n_components == true_k


def test_bic_on_time_indexed_trajectories_picks_several_components():
    t = np.linspace(0, 1, 400)
    rng = np.random.default_rng(0)
    trials = [np.c_[t, np.sin(2 * np.pi * t) + rng.normal(0, 0.02, t.size)] for _ in range(5)]
    res = select_n_components(np.vstack(trials), range(1, 9), time_dim=0)
    assert res.best_k >= 4  # one Gaussian per near-linear piece of a sine period


def test_patience_stops_early():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 2))
    res = select_n_components(x, range(1, 12), patience=2)
    assert res.best_k == 1 and max(res.bic) == 3


def test_split_preserves_moments():
    gm = GaussianMixture(np.array([1.0]), np.zeros((1, 2)), np.array([[[4.0, 1.0], [1.0, 2.0]]]))
    s = split_component(gm)
    mean = s.weights @ s.means
    cov = sum(w * (c + np.outer(m - mean, m - mean)) for w, m, c in zip(s.weights, s.means, s.covariances))
    np.testing.assert_allclose(mean, 0, atol=1e-12)
    np.testing.assert_allclose(cov, gm.covariances[0], atol=1e-12)


def test_k_range_capped_by_samples_per_dimension():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 4))  # at most 40 // 5 = 8 full-rank components
    res = select_n_components(x, range(1, 16))
    assert max(res.bic) == 8 and res.skipped == list(range(9, 16))
    with pytest.raises(ValidationFailed, match="too few samples"):
        select_n_components(x[:4], range(2, 4))
