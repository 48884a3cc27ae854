"""Eq. 10 and 11, and leave-one-subject-out on the synthetic pick-and-insert set."""

import numpy as np
import pytest

from services.learning.metrics import correlation, leave_one_subject_out, nmse, nmse_paper
from services.learning.pipeline import TrainConfig
from services.learning.preprocess import PreprocessConfig
from services.learning.synthetic import pick_and_insert
from shared.errors import ValidationFailed


def test_correlation_and_nmse():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(200, 3))
    yh = y + rng.normal(0, 0.3, y.shape)
    np.testing.assert_allclose(correlation(y, yh), [np.corrcoef(y[:, j], yh[:, j])[0, 1] for j in range(3)])
    np.testing.assert_allclose(nmse(y, y), 1.0)
    np.testing.assert_allclose(nmse(y, np.broadcast_to(y.mean(axis=0), y.shape)), 0.0, atol=1e-12)
    assert (nmse(y, yh) < 1).all()
    assert np.isnan(correlation(np.ones(10), np.arange(10.0)))[0]


def test_nmse_as_printed():
    y = np.array([[1.0], [2.0], [3.0]])
    yh = np.array([[1.5], [2.0], [2.0]])
    # mu_t(y) = 2: t0: 1 - (0.5 / -0.5)^2 = 0; t1: 0/0 -> NaN; t2: 1 - (-1 / 0)^2 -> NaN
    out = nmse_paper(y, yh)
    assert out[0] == pytest.approx(0.0) and np.isnan(out[1]) and np.isnan(out[2])


def test_bad_metric_input():
    with pytest.raises(ValidationFailed, match="same shape"):
        correlation(np.ones((5, 2)), np.ones((5, 3)))
    with pytest.raises(ValidationFailed, match="finite"):
        nmse(np.array([1.0, np.nan]), np.array([1.0, 2.0]))


def test_loso_on_synthetic_pick_and_insert():
    demos = pick_and_insert(n_subjects=10, seed=0)
    res = leave_one_subject_out(demos, TrainConfig(preprocess=PreprocessConfig(n_samples=200), k_max=12))
    assert len(res.subjects) == 10
    assert res.mean_correlation >= 0.95
    assert res.min_correlation >= 0.9
    assert res.mean_nmse > 0.85
    d = res.to_dict()
    assert d["outputs"][0] == "shoulder_pan"


def test_loso_needs_two_subjects():
    with pytest.raises(ValidationFailed, match="at least 2 subjects"):
        leave_one_subject_out(pick_and_insert(n_subjects=1))
