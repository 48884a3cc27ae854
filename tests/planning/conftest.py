"""Shared, module-expensive planning objects (built once per test session)."""

from __future__ import annotations

import numpy as np
import pytest

from services.planning.collision import CollisionChecker
from services.planning.ik_ur import UrAnalyticIK
from services.planning.kinematics import Kinematics
from shared.cell import load_cell


@pytest.fixture(scope="session")
def cell():
    return load_cell()


@pytest.fixture(scope="session")
def kin(cell) -> Kinematics:
    return Kinematics(world_T_base=cell.robot_base)


@pytest.fixture(scope="session")
def ik(kin) -> UrAnalyticIK:
    return UrAnalyticIK(kin)


@pytest.fixture(scope="session")
def nozzle(cell):
    return cell.tools["winding_nozzle"]


@pytest.fixture(scope="session")
def checker(cell, kin, nozzle) -> CollisionChecker:
    """Cell obstacles inflated by 1 cm, winding nozzle on the flange (what the planner uses)."""
    return CollisionChecker(kin, cell.obstacles, nozzle.geometry, margin=0.01)


@pytest.fixture(scope="session")
def exact_checker(cell, kin, nozzle) -> CollisionChecker:
    """No margin, link meshes (not hulls): the reference to re-check plans against."""
    return CollisionChecker(kin, cell.obstacles, nozzle.geometry, margin=0.0, convex_links=False)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
