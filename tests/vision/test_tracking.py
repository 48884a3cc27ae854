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


def test_tip_sync_interpolates_the_right_view_to_the_left_stamp():
    """Free-running cameras: the right tip is taken at the left frame's instant, not from a frame with
    the same counter; gaps and missing tips give unmatched samples, never a mixed pair."""
    from services.vision.tracking import TipSync

    ms = 1_000_000
    s = TipSync(max_gap_ns=200 * ms)
    assert s.add(0, 100 * ms, np.array([10.0, 0.0])) == []  # no right frame at/after 100 ms yet
    assert s.add(1, 60 * ms, np.array([0.0, 0.0])) == []
    out = s.add(1, 160 * ms, np.array([100.0, 20.0]))
    assert len(out) == 1 and out[0][0] == 100 * ms
    np.testing.assert_allclose(out[0][2], [40.0, 8.0])  # 40 % of the way from 60 to 160 ms
    out = s.add(0, 160 * ms + 1000, np.array([1.0, 1.0]))  # within exact_ns: the right frame itself
    np.testing.assert_allclose(out[0][2], [100.0, 20.0])
    s.add(1, 500 * ms, np.array([0.0, 0.0]))
    out = s.add(0, 300 * ms, np.array([1.0, 1.0]))  # right frames 160 and 500 ms: gap too long
    assert out == [(300 * ms, out[0][1], None)]
    s.add(1, 560 * ms, None)
    out = s.add(0, 530 * ms, np.array([1.0, 1.0]))  # tool missing in one of the right frames around it
    assert out[0][2] is None
    with pytest.raises(ValidationFailed):
        s.add(2, 0, None)
