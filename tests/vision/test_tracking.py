import numpy as np
import pytest

from services.vision.scenarios import demo_frames, make_tracker
from shared.errors import NotFound, ValidationFailed


def test_tool_trajectory_of_a_winding_demo_within_5mm(fresh):
    tracker = make_tracker(fresh)
    frames = list(demo_frames(fresh, poles=[7, 13, 19, 9], duration_s=12.0, fps=10.0, seed=1))
    rows = tracker.track((t, l, r) for t, l, r, _ in frames)
    truth = {round(t, 6): p[:2] for t, _, _, p in frames}
    assert rows.shape[1] == 3 and len(rows) >= 0.95 * len(frames)
    err = np.array([np.linalg.norm(truth[round(t, 6)] - xy) for t, *xy in rows])
    assert np.percentile(err, 95) < 0.005 and err.max() < 0.008, (np.median(err), err.max())
    assert np.all(np.diff(rows[:, 0]) > 0)


def test_no_tool_in_view_is_not_found(fresh):
    tracker = make_tracker(fresh)
    left, right = fresh.render_stereo()
    with pytest.raises(NotFound, match="tool"):
        tracker.track([(0.0, left, right), (0.1, left, right)])


def test_background_of_the_wrong_size_is_rejected(fresh):
    from services.vision.tracking import ToolTracker
    with pytest.raises(ValidationFailed, match="background"):
        ToolTracker(fresh.stereo_rig(), np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10, 3), np.uint8), np.zeros(3))
