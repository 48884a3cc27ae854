"""The synthetic data look like the paper's recordings."""

import numpy as np

from services.learning.preprocess import still_mask
from services.learning.synthetic import UR10_LIMITS, pick_and_insert, winding_entry_exit


def test_pick_and_insert_shape_limits_and_variation():
    d = pick_and_insert()
    assert len(d) == 10 and len(d.unique_subjects()) == 10 and d.rate_hz == 125.0
    lengths = [len(t) for t in d.trials]
    assert min(lengths) != max(lengths)  # timing varies
    for t in d.trials:
        assert t.shape[1] == 6
        assert (t >= UR10_LIMITS[:, 0]).all() and (t <= UR10_LIMITS[:, 1]).all()
        m = still_mask(t, 125.0)
        assert m[:40].all() and m[-40:].all()  # rests at the start and end
        assert (np.ptp(t, axis=0) > 0.2).all()  # every joint moves
    ends = np.array([t[-1] for t in d.trials])
    assert 0.005 < ends.std(axis=0).mean() < 0.1  # subjects differ, but do the same task


def test_winding_sample_count_and_geometry():
    s, tasks, poles = 4, 3, 6
    d = winding_entry_exit(n_subjects=s, n_tasks=tasks, n_poles=poles)
    assert sum(len(t) for t in d.trials) == s * tasks * (poles + 1)
    x = np.vstack(d.trials)
    assert x.shape[1] == 8
    # entries into real poles (not the 80 mm goal) lie near the pole circle of radius 60 mm
    entries = x[x[:, 2] < 50, 6:8]
    r = np.linalg.norm(entries, axis=1)
    assert (np.abs(r - 60) < 30).all()
