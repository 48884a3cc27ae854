"""GMR against closed-form conditionals and the three covariance modes."""

import numpy as np
import pytest

from services.learning.gmm import GaussianMixture
from services.learning.gmr import GMR
from shared.errors import ValidationFailed


def _spd(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.3 * np.eye(d)


@pytest.mark.parametrize("ins, outs", [([0], [1, 2, 3]), ([0, 2], [1, 3]), ([3, 1], [0])])
def test_single_gaussian_closed_form(ins, outs):
    rng = np.random.default_rng(len(ins))
    mu, cov = rng.normal(size=4), _spd(rng, 4)
    gmr = GMR(GaussianMixture(np.array([1.0]), mu[None], cov[None]), ins, outs)
    x = rng.normal(size=(7, len(ins)))
    s_ii, s_oi, s_oo = cov[np.ix_(ins, ins)], cov[np.ix_(outs, ins)], cov[np.ix_(outs, outs)]
    want_mean = mu[outs] + (x - mu[ins]) @ np.linalg.solve(s_ii, s_oi.T)
    want_cov = s_oo - s_oi @ np.linalg.solve(s_ii, s_oi.T)
    for mode in ("paper", "linear", "total"):
        mean, c = GMR(gmr.model, ins, outs, cov_mode=mode).predict(x)
        np.testing.assert_allclose(mean, want_mean, atol=1e-10)
        np.testing.assert_allclose(c, np.broadcast_to(want_cov, c.shape), atol=1e-10)
    m1, c1 = gmr.predict_one(x[0])
    np.testing.assert_allclose(m1, want_mean[0], atol=1e-10)
    np.testing.assert_allclose(c1, want_cov, atol=1e-10)


def _mixture(rng, k=3, d=3):
    w = rng.dirichlet(np.ones(k))
    return GaussianMixture(w, rng.normal(0, 2, (k, d)), np.stack([_spd(rng, d) for _ in range(k)]))


def test_mixture_modes_against_explicit_formulas():
    rng = np.random.default_rng(5)
    gm = _mixture(rng)
    x = np.array([0.3])
    beta = np.array([w * np.exp(-0.5 * (x[0] - m[0]) ** 2 / c[0, 0]) / np.sqrt(c[0, 0])
                     for w, m, c in zip(gm.weights, gm.means, gm.covariances)])
    beta /= beta.sum()
    comp_mean = np.array([m[1:] + c[1:, :1] @ np.linalg.solve(c[:1, :1], x - m[:1]) for m, c in zip(gm.means, gm.covariances)])
    comp_cov = np.array([c[1:, 1:] - c[1:, :1] @ np.linalg.solve(c[:1, :1], c[:1, 1:]) for c in gm.covariances])
    mean = beta @ comp_mean
    expected = {
        "paper": np.einsum("k,kij->ij", beta**2, comp_cov),
        "linear": np.einsum("k,kij->ij", beta, comp_cov),
        "total": np.einsum("k,kij->ij", beta, comp_cov + comp_mean[:, :, None] * comp_mean[:, None, :]) - np.outer(mean, mean),
    }
    for mode, want in expected.items():
        g = GMR(gm, [0], cov_mode=mode)
        np.testing.assert_allclose(g.weights(x[None])[0], beta, atol=1e-12)
        m, c = g.predict(x[None])
        np.testing.assert_allclose(m[0], mean, atol=1e-10)
        np.testing.assert_allclose(c[0], want, atol=1e-10)
        m1, c1 = g.predict_one(x)
        np.testing.assert_allclose(m1, mean, atol=1e-10)
        np.testing.assert_allclose(c1, want, atol=1e-10)


def test_total_covariance_matches_sampling():
    rng = np.random.default_rng(2)
    gm = _mixture(rng, k=2, d=2)
    x0 = 0.1
    s = gm.sample(400000, rng=1)
    sel = s[np.abs(s[:, 0] - x0) < 0.02, 1]
    m, c = GMR(gm, [0], cov_mode="total").predict_one([x0])
    assert m[0] == pytest.approx(sel.mean(), abs=0.05)
    assert c[0, 0] == pytest.approx(sel.var(), rel=0.1)


def test_far_input_is_finite():
    rng = np.random.default_rng(0)
    gm = _mixture(rng)
    m, c = GMR(gm, [0]).predict(np.array([[1e4], [-1e4]]))
    assert np.isfinite(m).all() and np.isfinite(c).all()


def test_bad_input():
    gm = _mixture(np.random.default_rng(0))
    with pytest.raises(ValidationFailed, match="overlap"):
        GMR(gm, [0, 1], [1, 2])
    with pytest.raises(ValidationFailed, match="dimensions in"):
        GMR(gm, [0], [5])
    with pytest.raises(ValidationFailed, match="cov_mode"):
        GMR(gm, [0], cov_mode="bogus")  # type: ignore[arg-type]
    g = GMR(gm, [0, 1])
    with pytest.raises(ValidationFailed, match="shape"):
        g.predict(np.zeros((3, 3)))
    with pytest.raises(ValidationFailed, match="2 input values"):
        g.predict_one([1.0])
    with pytest.raises(ValidationFailed, match="finite"):
        g.predict(np.array([[np.nan, 0.0]]))
    with pytest.raises(ValidationFailed, match="finite"):
        g.predict_one([np.nan, 0.0])
