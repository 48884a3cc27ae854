"""Analytic UR IK against Pinocchio FK; unreachable poses refused; numeric fallback."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.planning.ik_numeric import DlsIK
from services.planning.kinematics import pose_error
from shared.errors import Unreachable, ValidationFailed


def test_dh_frames_match_urdf(kin, ik, rng):
    """Our DH chain (base Rz(pi), flange = tool0) reproduces Pinocchio's tool0 pose."""
    for q in kin.random_q(rng, 50):
        sols = ik.solutions(kin.fk(q), q)
        assert len(sols) >= 1
        assert np.allclose(sols[0], q, atol=1e-7)  # q itself is one of the solutions, and the nearest


def test_all_solutions_reach_the_pose(kin, ik, rng):
    counts = []
    for q in kin.random_q(rng, 300):
        T = kin.fk(q)
        sols = ik.solutions(T, q)
        counts.append(len(sols))
        for s in sols:
            dp, dr = pose_error(kin.fk(s), T)
            assert dp < 1e-9 and dr < 1e-9
            assert kin.within_limits(s)
        # distinct solutions
        assert len({tuple(np.round(s, 6)) for s in sols}) == len(sols)
    assert max(counts) == 8 and min(counts) >= 2


def test_nearest_solution_and_wraps(kin, ik):
    q = np.array([0.3, -1.2, 1.4, -0.9, 1.1, 0.4])
    T = kin.fk(q)
    assert np.allclose(ik.solve(T, q), q, atol=1e-8)
    # a seed near q + 2 pi on joints 1 and 6 gets the wrapped solution (limits are +/- 2 pi)
    seed = q + np.array([-2 * math.pi, 0, 0, 0, 0, -2 * math.pi]) + 0.05
    s = ik.solve(T, seed)
    assert np.allclose(s, q + np.array([-2 * math.pi, 0, 0, 0, 0, -2 * math.pi]), atol=1e-8)
    # a seed on the elbow-down side picks the other elbow branch
    other = ik.solutions(T, q)[1:]
    s2 = ik.solve(T, other[0])
    assert np.allclose(s2, other[0], atol=1e-8)


def test_batch_matches_single(kin, ik, rng):
    Q = kin.random_q(rng, 200)
    Ts = np.array([kin.fk(q) for q in Q])
    qb, ok = ik.solve_batch(Ts, Q)
    assert ok.all()
    for q, qs, T in zip(Q, qb, Ts):
        assert max(pose_error(kin.fk(qs), T)) < 1e-9
        assert np.allclose(qs, ik.solve(T, q), atol=1e-7)


@pytest.mark.parametrize("xyz", [(2.0, 0.0, 0.5), (0.0, 0.0, 1.8), (0.0, 0.05, 0.3)])
def test_unreachable_is_refused_with_residual(kin, ik, xyz):
    T = np.eye(4)
    T[:3, 3] = xyz
    with pytest.raises(Unreachable) as err:
        ik.solve(T)
    assert err.value.details["residual"] > 0
    assert "residual" in str(err.value)
    q, ok = ik.solve_batch(T[None], np.zeros(6))
    assert not ok[0] and np.isnan(q).all()


def test_bad_pose_input(ik):
    with pytest.raises(ValidationFailed):
        ik.solve(np.eye(3))
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValidationFailed):
        ik.solve(T)


def test_joint_limits_respected(kin, rng):
    """With tightened limits, solutions outside them are refused rather than returned."""
    from services.planning.ik_ur import UrAnalyticIK
    from services.planning.kinematics import Kinematics

    tight = Kinematics()
    tight.lower = np.full(6, -0.5)
    tight.upper = np.full(6, 0.5)
    ik_t = UrAnalyticIK(tight)
    q = np.array([0.2, -0.3, 0.4, 0.1, 0.2, 0.3])
    assert np.allclose(ik_t.solve(tight.fk(q), q), q, atol=1e-8)
    far = np.array([2.5, -2.0, 2.0, 1.0, 2.0, 2.5])
    with pytest.raises(Unreachable, match="joint limits"):
        ik_t.solve(tight.fk(far), far)


def test_world_frame_and_tcp(kin, ik, nozzle):
    q = np.array([0.1, -1.3, 1.5, -1.8, -1.57, 0.2])
    world_T_tcp = kin.fk_world(q, nozzle.flange_T_tcp)
    s = ik.solve_world(world_T_tcp, q, nozzle.flange_T_tcp)
    assert np.allclose(s, q, atol=1e-8)


def test_numeric_ik_reaches_and_refuses(kin, rng):
    dls = DlsIK(kin, seed=3)
    for q in kin.random_q(rng, 10):
        T = kin.fk(q)
        s = dls.solve(T, q + rng.normal(0, 0.3, 6))
        assert max(pose_error(kin.fk(s), T)) < 1e-5
    T = np.eye(4)
    T[:3, 3] = (3.0, 0, 0)
    with pytest.raises(Unreachable) as err:
        DlsIK(kin, restarts=3).solve(T)
    assert err.value.details["residual"] > 1.0
