"""EM against scikit-learn and scipy, numerical robustness, and bad input."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal
from sklearn.mixture import GaussianMixture as SkGMM

from services.learning.gmm import GaussianMixture, fit_gmm, init_kmeans_pp, init_time_bins
from services.learning.preprocess import PreprocessConfig, prepare
from services.learning.synthetic import pick_and_insert
from shared.errors import ValidationFailed


@pytest.fixture(scope="module")
def traj() -> np.ndarray:
    return prepare(pick_and_insert(n_subjects=6, seed=3), PreprocessConfig(n_samples=300)).data


def _blobs(rng, k=3, d=2, n=300, sep=6.0):
    means = rng.normal(0, sep, (k, d))
    x = np.vstack([rng.multivariate_normal(m, np.eye(d) * rng.uniform(0.3, 1.0), n) for m in means])
    return x[rng.permutation(len(x))], means


def test_score_matches_scipy():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(3, 4, 4))
    cov = a @ a.transpose(0, 2, 1) + 0.5 * np.eye(4)
    gm = GaussianMixture(np.array([0.2, 0.5, 0.3]), rng.normal(size=(3, 4)), cov)
    x = rng.normal(size=(50, 4)) * 3
    ref = np.log(sum(w * multivariate_normal(m, c).pdf(x) for w, m, c in zip(gm.weights, gm.means, gm.covariances)))
    np.testing.assert_allclose(gm.score_samples(x), ref, rtol=1e-10)
    resp = gm.responsibilities(x)
    np.testing.assert_allclose(resp.sum(axis=1), 1.0)


def test_same_init_same_loglik_as_sklearn(traj):
    init = init_time_bins(traj, 6, 0, 1e-6)
    ours = fit_gmm(traj, 6, warm_start=init, tol=1e-300, max_iter=25)
    sk = SkGMM(6, covariance_type="full", weights_init=init.weights, means_init=init.means,
               precisions_init=np.linalg.inv(init.covariances), tol=0.0, max_iter=25, reg_covar=1e-6)
    with pytest.warns(Warning):  # sklearn warns that it did not converge with tol=0
        sk.fit(traj)
    assert ours.n_iter == 25
    sk_ll = sk.score(traj) * len(traj)
    assert ours.log_likelihood == pytest.approx(sk_ll, rel=1e-8, abs=1e-6)
    order = np.argsort(sk.means_[:, 0])
    np.testing.assert_allclose(ours.model.means[np.argsort(ours.model.means[:, 0])], sk.means_[order], atol=1e-6)


def test_em_loglik_increases_and_paper_stopping_rule(traj):
    res = fit_gmm(traj, 8, time_dim=0, tol=1e-5)
    h = np.array(res.history)
    assert np.all(np.diff(h) > -1e-6 * abs(h[-1]))  # EM never decreases the likelihood
    assert res.converged and abs(h[-1] / h[-2] - 1) < 1e-5
    capped = fit_gmm(traj, 8, time_dim=0, tol=1e-12, max_iter=3)
    assert capped.n_iter == 3 and not capped.converged


def test_time_init_beats_or_matches_sklearn_kmeans(traj):
    ours = fit_gmm(traj, 8, time_dim=0)
    sk = SkGMM(8, covariance_type="full", random_state=0).fit(traj)
    assert ours.log_likelihood >= sk.score(traj) * len(traj) - 1e-3 * abs(ours.log_likelihood)


def test_kmeanspp_recovers_blob_means():
    rng = np.random.default_rng(0)
    x, means = _blobs(rng)
    res = fit_gmm(x, 3, init="kmeans++", rng=0)
    found = res.model.means
    for m in means:
        assert np.min(np.linalg.norm(found - m, axis=1)) < 0.3
    init = init_kmeans_pp(x, 3, np.random.default_rng(0), 1e-6)
    assert init.n_components == 3


def test_degenerate_data_no_nan():
    rng = np.random.default_rng(0)
    x = np.repeat(rng.normal(size=(5, 3)), 40, axis=0)  # 5 distinct points, each 40 times
    x[:, 2] = 1.0  # and a constant channel
    res = fit_gmm(x, 4, init="kmeans++")
    assert np.isfinite(res.log_likelihood)
    assert np.isfinite(res.model.covariances).all()
    np.linalg.cholesky(res.model.covariances)
    res2 = fit_gmm(x, 8, init="kmeans++")  # more components than distinct points
    assert np.isfinite(res2.log_likelihood) and np.isfinite(res2.model.means).all()


def test_sample_is_shuffled_and_matches_moments():
    gm = GaussianMixture(np.array([0.5, 0.5]), np.array([[-5.0], [5.0]]), np.array([[[1.0]], [[1.0]]]))
    s = gm.sample(4000, rng=0)
    assert abs(s.mean()) < 0.3
    assert (s[:2000] > 0).mean() == pytest.approx(0.5, abs=0.05)  # not grouped by component


@pytest.mark.parametrize("bad, msg", [
    (np.array([[1.0, np.nan]] * 20), "finite"),
    (np.ones((5, 2)), "too few samples"),
    (np.ones(10), "2-D"),
    ("abc", "numeric"),
])
def test_bad_input(bad, msg):
    with pytest.raises(ValidationFailed, match=msg):
        fit_gmm(bad, 3)


def test_bad_parameters_and_dimensions():
    with pytest.raises(ValidationFailed, match="weights"):
        GaussianMixture(np.array([0.5, 0.6]), np.zeros((2, 2)), np.stack([np.eye(2)] * 2))
    with pytest.raises(ValidationFailed, match="positive definite"):
        _ = GaussianMixture(np.array([1.0]), np.zeros((1, 2)), -np.eye(2)[None]).precision_cholesky
    gm = GaussianMixture(np.array([1.0]), np.zeros((1, 2)), np.eye(2)[None])
    with pytest.raises(ValidationFailed, match="2 dimensions"):
        gm.score_samples(np.zeros((3, 3)))
    with pytest.raises(ValidationFailed, match="warm start"):
        fit_gmm(np.random.default_rng(0).normal(size=(50, 3)), 1, warm_start=gm)
    with pytest.raises(ValidationFailed, match="time_dim"):
        fit_gmm(np.zeros((50, 2)) + np.arange(50)[:, None], 2, time_dim=5)


def test_both_em_kernels_agree(traj):
    a = fit_gmm(traj, 5, time_dim=0, tol=1e-300, max_iter=15, kernel="features")
    b = fit_gmm(traj, 5, time_dim=0, tol=1e-300, max_iter=15, kernel="cholesky")
    assert a.log_likelihood == pytest.approx(b.log_likelihood, rel=1e-9)
    np.testing.assert_allclose(a.model.means, b.model.means, atol=1e-8)
    np.testing.assert_allclose(a.model.covariances, b.model.covariances, atol=1e-10)
    with pytest.raises(ValidationFailed, match="kernel"):
        fit_gmm(traj, 2, kernel="gpu")  # type: ignore[arg-type]


def test_identical_trials_with_a_frozen_joint():
    t = np.linspace(0, 1, 200)
    x = np.vstack([np.c_[t, np.sin(3 * t), np.zeros_like(t)]] * 5)  # five copies, third joint never moves
    res = fit_gmm(x, 6, time_dim=0)
    assert np.isfinite(res.log_likelihood) and np.isfinite(res.model.covariances).all()
    assert res.model.covariances[:, 2, 2].min() >= 1e-6 * 0.99  # the regulariser keeps it positive
