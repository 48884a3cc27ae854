"""System effectiveness (Sec. 2.5): correlation (Eq. 10), NMSE (Eq. 11) and leave-one-subject-out.

* :func:`correlation` - Eq. 10, Pearson's ``rho = Cov(a, a_hat) / (sigma_a sigma_a_hat)`` per output.
* :func:`nmse_paper` - Eq. 11 exactly as printed, per time instant:
  ``1 - || (a_hat(t) - a(t)) / (a_hat(t) - mu_t(a)) ||^2`` (element-wise ratio, squared norm over
  outputs). It explodes where the prediction crosses the time mean; instants with a zero denominator are
  returned as NaN. Kept for comparison with the paper's numbers.
* :func:`nmse` - the standard form the paper's description ("from -inf, bad fit, to 1, perfect fit")
  and MATLAB's goodnessOfFit use: ``1 - sum_t (a_hat - a)^2 / sum_t (a - mean(a))^2`` per output.
* :func:`leave_one_subject_out` - train on H - 1 subjects, test on the excluded one, for every subject.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.learning.demos import DemonstrationSet
from services.learning.preprocess import PreprocessConfig, prepare
from shared.errors import ValidationFailed


def _pair(y: np.ndarray, y_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(y, dtype=np.float64)
    b = np.asarray(y_hat, dtype=np.float64)
    if a.ndim == 1:
        a = a[:, None]
    if b.ndim == 1:
        b = b[:, None]
    if a.shape != b.shape:
        raise ValidationFailed(f"expected reference and prediction of the same shape, got {a.shape} and {b.shape}")
    if a.shape[0] < 2:
        raise ValidationFailed("expected at least 2 samples to compare")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValidationFailed("expected finite reference and prediction")
    return a, b


def correlation(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Eq. 10 per output column; a constant column gives NaN (correlation undefined)."""
    a, b = _pair(y, y_hat)
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    num = (da * db).sum(axis=0)
    den = np.sqrt((da * da).sum(axis=0) * (db * db).sum(axis=0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def nmse_paper(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Eq. 11 as printed, one value per time instant (T,)."""
    a, b = _pair(y, y_hat)
    den = b - a.mean(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(den != 0, (b - a) / np.where(den != 0, den, 1.0), np.nan)
    return 1.0 - (ratio * ratio).sum(axis=1)


def nmse(y: np.ndarray, y_hat: np.ndarray) -> np.ndarray:
    """Standard NMSE goodness of fit per output column (1 = perfect, -inf = bad)."""
    a, b = _pair(y, y_hat)
    ref = ((a - a.mean(axis=0)) ** 2).sum(axis=0)
    err = ((b - a) ** 2).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ref > 0, 1.0 - err / np.where(ref > 0, ref, 1.0), np.nan)


@dataclass
class SubjectScore:
    subject: str
    correlation: list[float]
    nmse: list[float]
    nmse_paper_median: float
    n_components: int


@dataclass
class LosoResult:
    """Per-subject scores; ``mean_correlation`` averages over subjects and outputs."""

    outputs: list[str]
    subjects: list[SubjectScore] = field(default_factory=list)

    @property
    def mean_correlation(self) -> float:
        return float(np.nanmean([c for s in self.subjects for c in s.correlation]))

    @property
    def min_correlation(self) -> float:
        return float(np.nanmin([np.nanmean(s.correlation) for s in self.subjects]))

    @property
    def mean_nmse(self) -> float:
        return float(np.nanmean([v for s in self.subjects for v in s.nmse]))

    def to_dict(self) -> dict:
        return {"outputs": self.outputs, "mean_correlation": self.mean_correlation,
                "min_subject_correlation": self.min_correlation, "mean_nmse": self.mean_nmse,
                "subjects": [s.__dict__ for s in self.subjects]}


def leave_one_subject_out(demos: DemonstrationSet, config: object | None = None) -> LosoResult:
    """For each subject h: train on the others (``pipeline.train``), predict h's preprocessed trials from
    their inputs, score with Eq. 10 and Eq. 11."""
    from services.learning.pipeline import TrainConfig, train

    config = config if config is not None else TrainConfig()
    assert isinstance(config, TrainConfig)
    subjects = demos.unique_subjects()
    if len(subjects) < 2:
        raise ValidationFailed(f"leave-one-subject-out needs at least 2 subjects, got {len(subjects)}")
    result: LosoResult | None = None
    for h in subjects:
        model = train(demos.by_subject(h, exclude=True), config)
        raw_cfg = PreprocessConfig.from_dict({**model.preprocess.to_dict(), "normalise": []})
        test = prepare(demos.by_subject(h), raw_cfg)  # recorded units: the model normalises online
        if result is None:
            result = LosoResult(outputs=list(model.outputs))
        iin = [test.dims.index(n) for n in model.inputs]
        iout = [test.dims.index(n) for n in model.outputs]
        data = test.data
        mean, _ = model.predict(data[:, iin])
        ref = data[:, iout]
        result.subjects.append(SubjectScore(
            subject=h, correlation=correlation(ref, mean).tolist(), nmse=nmse(ref, mean).tolist(),
            nmse_paper_median=float(np.nanmedian(nmse_paper(ref, mean))), n_components=model.gmm.n_components))
    assert result is not None
    return result
