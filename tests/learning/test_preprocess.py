"""Smoothing, still-period removal, resampling and normalisation."""

import numpy as np
import pytest

from services.learning.preprocess import (
    Normaliser,
    PreprocessConfig,
    loess,
    moving_average,
    prepare,
    remove_still,
    resample,
    still_mask,
)
from services.learning.synthetic import pick_and_insert
from shared.errors import ValidationFailed


def test_moving_average_eq1():
    x = np.arange(10.0)
    y = moving_average(x, 3)  # mean of x[t-2..t]
    np.testing.assert_allclose(y[2:], [(x[i - 2] + x[i - 1] + x[i]) / 3 for i in range(2, 10)])
    np.testing.assert_allclose(y[:2], [0.0, 0.5])
    assert moving_average(np.c_[x, 2 * x], 4).shape == (10, 2)


def test_loess_exact_on_quadratics_and_smooths_noise():
    x = np.linspace(-2, 3, 120)
    q = 1.5 - 0.7 * x + 0.4 * x**2
    np.testing.assert_allclose(loess(q, 15), q, atol=1e-9)  # a 2nd-degree local fit reproduces a parabola
    rng = np.random.default_rng(0)
    clean = np.sin(np.linspace(0, 3 * np.pi, 500))
    noisy = clean + rng.normal(0, 0.1, 500)
    sm = loess(noisy, 31)
    assert np.std(sm - clean) < 0.4 * np.std(noisy - clean)
    np.testing.assert_allclose(loess(q, 15, x=x), q, atol=1e-9)


def test_still_periods_removed():
    rate = 125.0
    moving = np.linspace(0, 1, 250)
    q = np.r_[np.zeros(100), moving, np.ones(150)]
    q = np.c_[q, -q] + np.random.default_rng(0).normal(0, 1e-4, (500, 2))
    mask = still_mask(q, rate)
    assert mask[:90].all() and mask[-140:].all() and not mask[130:320].any()
    out = remove_still(q, rate)
    assert 240 <= len(out) <= 280


def test_short_stops_are_kept():
    t = np.linspace(0, 4, 500)
    q = np.sin(t)[:, None]  # velocity crosses zero only for an instant at pi/2
    assert not still_mask(q, 125.0).any()


def test_resample_and_normaliser():
    x = np.c_[np.linspace(0, 2, 37), np.linspace(-4, 0, 37)]
    r = resample(x, 100)
    assert r.shape == (100, 2)
    np.testing.assert_allclose(r[[0, -1]], x[[0, -1]])
    trials = [x, 2 * x]
    n = Normaliser.fit(trials, [1])
    np.testing.assert_allclose(n.factors, [6.0])  # mean of training maxima 4 and 8
    np.testing.assert_allclose(n.training(2 * x)[:, 1].min(), -1.0)
    np.testing.assert_allclose(n.online(2 * x)[:, 1].min(), -8 / 6)
    np.testing.assert_allclose(n.online(x)[:, 0], x[:, 0])


def test_prepare_pipeline():
    demos = pick_and_insert(n_subjects=3, seed=1)
    prep = prepare(demos, PreprocessConfig(n_samples=150, normalise=["elbow"]))
    assert prep.data.shape == (450, 7) and prep.dims[0] == "t"
    assert np.abs(prep.data[:, 3]).max() == pytest.approx(1.0)
    assert 5.0 < prep.duration_s < 12.0
    np.testing.assert_allclose(prep.trial(1)[:, 0], np.linspace(0, 1, 150))


def test_bad_input():
    with pytest.raises(ValidationFailed, match="window"):
        moving_average(np.ones(5), 0)
    with pytest.raises(ValidationFailed, match="finite"):
        loess(np.array([1.0, np.nan, 2.0, 3.0, 4.0]))
    with pytest.raises(ValidationFailed, match="still from start to end"):
        remove_still(np.zeros((200, 2)), 125.0)
    with pytest.raises(ValidationFailed, match="unknown channels"):
        prepare(pick_and_insert(n_subjects=1), PreprocessConfig(normalise=["nope"]))
