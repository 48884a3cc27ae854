"""Incremental GMM: the generative method adapts to a new demonstration without forgetting."""

import numpy as np
import pytest

from services.learning.gmm import fit_gmm
from services.learning.igmm import direct_update, generative_update, synthetic_trials
from shared.errors import ValidationFailed

T = 200
t = np.linspace(0, 1, T)


def _trials(rng, shape_fn, n):
    return [np.c_[t, shape_fn(t) + rng.normal(0, 0.02, T), np.cos(3 * t) + rng.normal(0, 0.02, T)] for _ in range(n)]


def task_a(tt):
    return np.sin(2 * np.pi * tt)


def task_b(tt):  # the same motion with a bump in the second half
    return np.sin(2 * np.pi * tt) + 0.6 * np.exp(-((tt - 0.75) / 0.08) ** 2)


@pytest.fixture(scope="module")
def base():
    rng = np.random.default_rng(0)
    old = _trials(rng, task_a, 10)
    fit = fit_gmm(np.vstack(old), 8, time_dim=0)
    new = _trials(rng, task_b, 1)
    test_old = np.vstack(_trials(rng, task_a, 3))
    test_new = np.vstack(_trials(rng, task_b, 3))
    return fit.model, old, new, test_old, test_new


def test_synthetic_trials_follow_the_regression(base):
    model = base[0]
    s = synthetic_trials(model, t, 200, rng=0)
    assert s.shape == (200, T, 3)
    np.testing.assert_allclose(s[:, :, 0], np.broadcast_to(t, (200, T)))
    assert np.abs(s[:, :, 1].mean(axis=0) - task_a(t)).max() < 0.05


def test_generative_update_adapts_without_forgetting(base):
    model, old, new, test_old, test_new = base
    n_old = sum(len(x) for x in old)
    res = generative_update(model, new, n_samples_old=n_old, n_trials_old=10, n=4)
    # alpha = 200 / 2200, n = 4: round(0.36) = 0, so one new trial is kept (n1 >= 1)
    assert res.alpha == pytest.approx(200 / 2200) and res.n1 == 1 and res.n2 == 3
    before_new, after_new = model.log_likelihood(test_new), res.model.log_likelihood(test_new)
    before_old, after_old = model.log_likelihood(test_old), res.model.log_likelihood(test_old)
    assert after_new > before_new + 0.2 * abs(before_new)  # it learned the new demonstration
    # and did not forget: the old task is still explained far better than by a model of the new demo alone
    only_new = fit_gmm(np.vstack(new), 8, time_dim=0).model
    assert after_old > only_new.log_likelihood(test_old) + 0.5 * abs(before_old)
    assert after_old > before_old - 0.5 * abs(before_old)
    assert res.n_samples == n_old + T and res.n_trials == 11


def test_default_n_gives_alpha_share(base):
    model, _old, new, *_ = base
    res = generative_update(model, new * 5, n_samples_old=2000, n_trials_old=10)
    assert res.n1 == round(15 * 1000 / 3000) and res.n1 + res.n2 == 15


def test_direct_update_moves_towards_new_data(base):
    model, _old, new, test_old, test_new = base
    res = direct_update(model, new, n_samples_old=2000)
    assert res.model.log_likelihood(test_new) > model.log_likelihood(test_new)
    assert res.model.log_likelihood(test_old) > 0.5 * model.log_likelihood(test_old)
    assert res.model.weights.sum() == pytest.approx(1.0)


def test_bad_update_input(base):
    model = base[0]
    with pytest.raises(ValidationFailed, match="at least one new trial"):
        generative_update(model, [], n_samples_old=10, n_trials_old=1)
    with pytest.raises(ValidationFailed, match="3 dimensions"):
        generative_update(model, [np.zeros((10, 2))], n_samples_old=10, n_trials_old=1)
    with pytest.raises(ValidationFailed, match="finite"):
        direct_update(model, [np.full((10, 3), np.nan)], n_samples_old=10)
