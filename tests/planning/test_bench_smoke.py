"""The benchmark runs and names its figures as the issue asks (a smoke run, not a timed test)."""

from __future__ import annotations

import pytest


@pytest.mark.slow
def test_bench_quick_names_and_anchors():
    from services.planning.bench import _pole_figures, _rrt_figures

    figs = {**_rrt_figures(3), **_pole_figures(10)}
    assert {"rrt_solved_rate", "rrt_median_ms", "pole_accuracy", "pole_accuracy_circling"} <= set(figs)
    assert figs["rrt_solved_rate"].value == 1.0
    assert figs["rrt_solved_rate"].notes["rrt_valid_rate"] == 1.0


@pytest.mark.slow
def test_bench_ik_has_the_tracik_anchor():
    from services.planning.bench import _ik_figures

    figs = _ik_figures(200)
    assert figs["ik_success_rate"].anchor.startswith("pytracik") and figs["ik_success_rate"].anchor_value > 0.8
    assert figs["ik_success_rate"].value >= 0.99
    assert figs["ik_median_us"].ratio < 1.0
