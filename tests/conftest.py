"""Shared fixtures: small structured meshes and FEM models."""

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.materials import Material, get_material
from characterdesign.mesh import Mesh


def grid2d(nx: int, ny: int, length: float = 10.0, height: float = 2.0) -> Mesh:
    xs, ys = np.linspace(0, length, nx + 1), np.linspace(0, height, ny + 1)
    V = np.array([[x, y] for y in ys for x in xs])
    T = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            b, c = a + 1, a + nx + 1
            T += [[a, b, c + 1], [a, c + 1, c]]
    return Mesh(V, np.array(T))


def box3d(nx: int, ny: int, nz: int, size=(4.0, 1.0, 1.0)) -> Mesh:
    xs = [np.linspace(0, s, n + 1) for s, n in zip(size, (nx, ny, nz))]
    V = np.array([[x, y, z] for z in xs[2] for y in xs[1] for x in xs[0]])

    def vid(i, j, k):
        return (k * (ny + 1) + j) * (nx + 1) + i

    T = []
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                c = [vid(i + a, j + b, k + e) for e in (0, 1) for b in (0, 1) for a in (0, 1)]
                # Six tets around the diagonal c0-c7 (Kuhn subdivision).
                for p in ([1, 3], [3, 2], [2, 6], [6, 4], [4, 5], [5, 1]):
                    t = [c[0], c[p[0]], c[p[1]], c[7]]
                    x = V[t]
                    if np.linalg.det((x[1:] - x[0])) < 0:
                        t[1], t[2] = t[2], t[1]
                    T.append(t)
    return Mesh(V, np.array(T))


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
