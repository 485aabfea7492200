"""Shared fixtures: small structured meshes and FEM models."""

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.materials import Material, get_material
from characterdesign.shapes import box3d, grid2d  # noqa: F401  (re-exported for tests)


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def soft():
    return get_material("silicone")


@pytest.fixture
def stiff():
    return Material("stiffish", mu=4.0 * get_material("silicone").mu,
                    kappa=4.0 * get_material("silicone").kappa)


@pytest.fixture
def fem2d(soft, stiff):
    return FemModel(grid2d(12, 3), soft, stiff, unit="mm", thickness=5.0)


@pytest.fixture
def fem3d(soft, stiff):
    return FemModel(box3d(4, 1, 1), soft, stiff, unit="mm")
