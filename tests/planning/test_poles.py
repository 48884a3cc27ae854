"""Fig. 14 pole selection on the paper's lab protocol, and its robust variant; bad input."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.pole_demos import LAB_GRID, LAB_PATHS, generate_demo, lab_protocol
from services.planning.poles import Grid, cluster, pole_stats, select_poles, select_poles_circling, still_mask
from services.planning.winding import pole_winding_path
from shared.errors import ValidationFailed


def test_numbering_row_by_row_from_origin():
    g = Grid(5, 5, 0.06, (0.5, -0.52))
    assert np.allclose(g.pole_xy(1), (0.5, -0.52))
    assert np.allclose(g.pole_xy(2), (0.56, -0.52))
    assert np.allclose(g.pole_xy(6), (0.5, -0.46))
    xy = np.array([g.pole_xy(k) for k in (1, 7, 25)]) + 0.01
    assert cluster(xy, g).tolist() == [1, 7, 25]
    assert cluster(np.array([[0.3, 0.0]]), g).tolist() == [0]  # far outside: no pole


def test_noise_free_path_exact():
    path = pole_winding_path(LAB_GRID, [7, 9, 19, 17], (-0.1, -0.1), (0.4, 0.4), step=0.003,
                             clearance=0.0)  # a hand path in the plane: straight transits
    assert select_poles(path.xy, LAB_GRID) == [7, 9, 19, 17]
    assert select_poles_circling(path.xy, LAB_GRID) == [7, 9, 19, 17]


def test_repeated_passes_fool_the_counts_but_not_the_circling():
    """5 -> 21 passes over 9 a second time (13 -> 5 was the first): enough samples to pass the threshold."""
    path = pole_winding_path(LAB_GRID, [1, 13, 5, 21], (-0.1, -0.1), (0.4, 0.4), step=0.003,
                             clearance=0.0)  # a hand path in the plane: straight transits
    assert 9 in select_poles(path.xy, LAB_GRID)
    assert select_poles_circling(path.xy, LAB_GRID) == [1, 13, 5, 21]


def test_threshold_and_cap():
    """threshold = floor(count / visited poles), capped at 40, selection strictly above it."""
    g = Grid(2, 2, 0.1)
    rng = np.random.default_rng(0)
    # pole 1: 30 moving samples, pole 4: 10 -> average 20 -> only pole 1 selected
    a = g.pole_xy(1) + rng.uniform(-0.04, 0.04, (30, 2))
    b = g.pole_xy(4) + rng.uniform(-0.04, 0.04, (10, 2))
    xy = np.vstack([a, b])
    st = pole_stats(xy, g, still_eps=0.0)
    assert st.visited_poles == 2 and st.threshold == 20
    assert select_poles(xy, g, still_eps=0.0) == [1]
    big = np.vstack([g.pole_xy(1) + rng.uniform(-0.04, 0.04, (300, 2)), g.pole_xy(2) + rng.uniform(-0.04, 0.04, (41, 2))])
    st = pole_stats(big, g, still_eps=0.0)
    assert st.threshold == 40
    assert select_poles(big, g, still_eps=0.0) == [1, 2]


def test_still_points_removed():
    g = Grid(1, 3, 0.1)
    moving = np.c_[np.linspace(-0.05, 0.25, 60), np.zeros(60)]
    pause = np.repeat(g.pole_xy(2)[None], 200, axis=0)  # standing still over pole 2 for a long time
    xy = np.vstack([moving[:30], pause, moving[30:]])
    assert still_mask(xy, 0.01)[40:200].all()
    kept = pole_stats(xy, g, still_eps=0.01).count_visits
    raw = pole_stats(xy, g, still_eps=0.0).count_visits
    assert kept[2] <= 20 + 2 * 3 + 1  # the moving samples (plus the window edges) remain
    assert raw[2] > 200  # without the removal the pause dominates the counts
    assert select_poles(xy, g, still_eps=0.0) == [2]


def test_lab_protocol_sequences():
    """5 paths on a 25-peg grid, two turns per chosen pole, passes over others, noise/still/outliers."""
    demos = lab_protocol(40, seed=7)
    assert {d.sequence for d in demos} == set(LAB_PATHS)
    paper = np.mean([tuple(select_poles(d.xy, LAB_GRID)) == d.sequence for d in demos])
    robust = [tuple(select_poles_circling(d.xy, LAB_GRID)) == d.sequence for d in demos]
    assert all(robust)
    assert paper >= 0.9  # the paper's counts slip on slow passes over poles (see the benchmark)


def test_demo_realism():
    d = generate_demo(LAB_PATHS[2], np.random.default_rng(3))
    assert np.all(np.diff(d.t) > 0)
    step = np.linalg.norm(np.diff(d.xy, axis=0), axis=1)
    assert (step > 0.03).sum() >= 1  # outliers present
    assert np.median(step) < 0.01  # mostly smooth, tracked at 30 Hz
    assert still_mask(d.xy, 0.006).sum() > 30  # still periods present


@pytest.mark.parametrize("bad", [np.zeros((0, 2)), np.zeros((5, 3)), np.array([[0.0, np.nan]]), np.zeros(4)])
def test_bad_trajectories(bad):
    with pytest.raises(ValidationFailed):
        select_poles(bad, LAB_GRID)


@pytest.mark.parametrize("args", [(0, 5, 0.06), (5, 5, -1.0), (5, 5, float("nan"))])
def test_bad_grid(args):
    with pytest.raises(ValidationFailed):
        Grid(*args)


def test_circling_survives_a_tracker_that_lost_frames() -> None:
    """On a loaded machine the tracker saw 7 of 15 frames a second: big angular steps round each pole."""
    grid = LAB_GRID
    rng = np.random.default_rng(11)
    ok = 0
    trials = 0
    for seq in LAB_PATHS:
        for _ in range(4):
            d = generate_demo(seq, rng)
            keep = np.sort(rng.choice(len(d.xy), size=len(d.xy) * 7 // 30, replace=False))  # 7 of 30 Hz
            got = select_poles_circling(d.xy[keep], grid)
            ok += tuple(got) == d.sequence
            trials += 1
    assert ok / trials >= 0.6, f"{ok} of {trials}"  # 14 of 20; the rule without direction: 7 of 20
