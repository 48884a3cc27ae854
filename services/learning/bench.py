"""`flexcell bench learning`: our EM, BIC sweep, IGMM and GMR against scikit-learn and the gmr package.

Data (the issue's): ten synthetic pick-and-insert demonstrations (ten subjects), preprocessed and
resampled to 1000 samples each, as ``[t, 6 joints]`` -> 10 000 x 7; K = 10, full covariances. Baselines
run in the same process on the same data. Timings are medians of repeated runs (``quick`` repeats less).
BLAS threads are pinned by the caller (``shared.benchmark.pin_threads``).

Anchors:
* scikit-learn ``GaussianMixture(K, covariance_type="full", random_state=seed)`` with its defaults
  (k-means init, tol 1e-3, max_iter 100) - the library people would use; its log-likelihood is the mean
  over the same seeds.
* gmr ``GMM.condition([0], x).to_mvn()`` for one query with mean and covariance, ``GMM.predict([0], X)``
  for 1000 queries (gmr's batch call returns means only; ours returns means and covariances).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import numpy as np

from services.learning import igmm, synthetic
from services.learning.gmm import fit_gmm
from services.learning.gmr import GMR
from services.learning.preprocess import PreprocessConfig, prepare
from services.learning.selection import select_n_components
from services.learning.threads import single_blas_thread
from shared.benchmark import Figure

K = 10
T = 1000


def _data() -> tuple[np.ndarray, np.ndarray]:
    demos = synthetic.pick_and_insert(n_subjects=11, seed=7)
    prep = prepare(demos, PreprocessConfig(n_samples=T))
    return prep.data[: 10 * T], prep.data[10 * T:]


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def _median_time(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def run(quick: bool = False) -> dict[str, Figure]:
    """All figures; BLAS is held to one thread for ours and the baselines alike."""
    with single_blas_thread():
        return _run(quick)


def _run(quick: bool) -> dict[str, Figure]:
    import sklearn
    from sklearn.mixture import GaussianMixture as SkGMM

    reps = 1 if quick else 5
    X, new = _data()
    n = X.shape[0]
    figures: dict[str, Figure] = {}

    # ------------------------------------------------------------------ EM fit
    ours_t, ours = _median_time(lambda: fit_gmm(X, K, time_dim=0), reps)
    sk_times, sk_ll = [], []
    for seed in range(reps):
        t0 = time.perf_counter()
        sk = SkGMM(K, covariance_type="full", random_state=seed).fit(X)
        sk_times.append(time.perf_counter() - t0)
        sk_ll.append(float(sk.score(X)) * n)
    sk_name = f"scikit-learn {sklearn.__version__}"
    figures["em_fit_s"] = Figure(ours_t, "s", sk_name, statistics.median(sk_times), "ratio <= 0.5",
                                 notes={"n_iter": ours.n_iter, "init": "time bins", "N": n, "D": X.shape[1], "K": K,
                                        "anchor_call": "GaussianMixture(K, 'full').fit"})
    figures["em_loglik"] = Figure(ours.log_likelihood, "nats", sk_name, statistics.mean(sk_ll),
                                  "value >= anchor_value", notes={"sklearn_min": min(sk_ll), "sklearn_max": max(sk_ll)})

    # ------------------------------------------------------------------ BIC sweep K = 1..15
    ks = range(1, 16)
    sweep_t, sel = _median_time(lambda: select_n_components(X, ks, time_dim=0), 1 if quick else 3)

    def sk_sweep() -> int:
        scores = [SkGMM(k, covariance_type="full", random_state=0).fit(X).bic(X) for k in ks]
        return int(np.argmin(scores)) + 1

    sk_sweep_t, sk_best = _median_time(sk_sweep, 1 if quick else 2)
    figures["bic_sweep_s"] = Figure(sweep_t, "s", sk_name, sk_sweep_t, "ratio <= 0.3",
                                    notes={"best_k": sel.best_k, "sklearn_best_k": sk_best,
                                           "anchor_call": "GaussianMixture(k).fit(X).bic(X) for k in 1..15"})

    # ------------------------------------------------------------------ IGMM update with one new demonstration
    base = ours.model
    upd_t, upd = _median_time(lambda: igmm.generative_update(base, [new], n_samples_old=n, n_trials_old=10,
                                                             time_dim=0), reps)
    figures["igmm_update_s"] = Figure(upd_t, "s", "paper Metric II", 2.2, "value < 0.05",
                                      notes={"n_iter": upd.n_iter, "n1": upd.n1, "n2": upd.n2})

    # ------------------------------------------------------------------ GMR
    from gmr import GMM as GmrGMM

    gmr_pkg = GmrGMM(K, priors=base.weights, means=base.means, covariances=base.covariances)
    reg = GMR(base, [0])
    x1 = np.array([0.37])
    n_single = 2000 if quick else 20000
    for _ in range(200):
        reg.predict_one(x1)
    t0 = time.perf_counter()
    for _ in range(n_single):
        reg.predict_one(x1)
    single_us = (time.perf_counter() - t0) / n_single * 1e6
    reg_total = GMR(base, [0], cov_mode="total")
    t0 = time.perf_counter()
    for _ in range(n_single):
        reg_total.predict_one(x1)
    single_total_us = (time.perf_counter() - t0) / n_single * 1e6
    n_pkg = 200 if quick else 1000
    t0 = time.perf_counter()
    for _ in range(n_pkg):
        cond = gmr_pkg.condition([0], x1)
        cond.to_mvn()
    pkg_single_us = (time.perf_counter() - t0) / n_pkg * 1e6
    gmr_name = f"gmr {_version('gmr')}"
    figures["gmr_single_us"] = Figure(single_us, "us", gmr_name, pkg_single_us, "value < 20",
                                      notes={"cov_mode": "paper", "total_cov_us": single_total_us,
                                             "anchor_call": "GMM.condition([0], x).to_mvn()",
                                             "inputs": 1, "outputs": 6})

    xb = np.linspace(0.0, 1.0, 1000)[:, None]
    batch_t, _ = _median_time(lambda: reg.predict(xb), 20 if quick else 200)
    pkg_batch_t, _ = _median_time(lambda: gmr_pkg.predict([0], xb), 3 if quick else 20)
    figures["gmr_batch1000_ms"] = Figure(batch_t * 1e3, "ms", gmr_name, pkg_batch_t * 1e3, "value < 1",
                                         notes={"ours_returns": "means and covariances",
                                                "anchor_call": "GMM.predict([0], X) (means only)"})
    return figures
