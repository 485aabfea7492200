"""Stage 1: sparse actuator selection (eq. 7) on a planted case, the k_sparse path, errors."""

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.shapes import grid2d
from characterdesign.stages import (Stage1Config, initial_actuation, plot_sparsity_path,
                                    sparsity_path)


@pytest.fixture(scope="module")
def planted():
    """A 60 x 8 mm bar posed by 3 pins (held at known positions) into 3 poses."""
    from characterdesign.materials import get_material

    mesh = grid2d(30, 4, 60.0, 8.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    true = np.array([int(B[np.argmin(np.linalg.norm(V[B] - p, axis=1))])
                     for p in ([0, 4], [60, 4], [30, 8])])
    X = np.array([simulate(fem, Loading(prescribed_vertices=true,
                                        prescribed_positions=V[true] + np.array(u, float))).x
                  for u in ([[0, 0], [0, 10], [0, 6]], [[0, 0], [-2, -8], [1, -5]],
                            [[0, 0], [0, 5], [0, -3]])])
    return fem, X, true


def test_planted_three_pins_are_found(planted, tmp_path):
    fem, X, true = planted
    mesh = fem.mesh
    B = mesh.boundary_vertices
    r = initial_actuation(fem, X[:, B], B, Stage1Config(count=(2, 4)), x_init=X)
    assert r.in_range and r.vertices.size == 3, r.status
    h = mesh.boundary_edge_length
    for v in r.vertices:
        assert np.min(np.linalg.norm(mesh.vertices[true] - mesh.vertices[v], axis=1)) <= 2 * h
    err = np.linalg.norm(r.result.x[:, B] - X[:, B], axis=2).max()
    assert err < 1e-3 * mesh.bbox_size
    assert r.forces.shape == (3, 3, 2)
    png = tmp_path / "fig3.png"
    plot_sparsity_path(mesh, r, png)
    assert png.stat().st_size > 1000


def test_path_is_monotone_in_k_sparse(planted):
    fem, X, _ = planted
    B = fem.mesh.boundary_vertices
    pts = sparsity_path(fem, X[:, B], B, [1e-4, 1e-3, 1e-2, 1e-1, 1.0],
                        Stage1Config(count=(1, 10)), x_init=X)
    counts = [p.n_active for p in pts]
    objs = [p.objective for p in pts]
    assert all(a >= b for a, b in zip(counts, counts[1:])), counts
    assert all(b >= a * (1 - 1e-9) for a, b in zip(objs, objs[1:])), objs
    assert counts[0] >= 3 and counts[-1] == 0  # dense enough at small k, all off at large k


def test_unreachable_range_and_budget(planted):
    fem, X, _ = planted
    B = fem.mesh.boundary_vertices
    with pytest.raises(ValueError, match="count"):
        Stage1Config(count=(0, 0))
    with pytest.raises(ValueError, match="candidates"):
        initial_actuation(fem, X[:, B], B, Stage1Config(count=(10**4, 10**4)))
    r = initial_actuation(fem, X[:, B], B, Stage1Config(count=(1, 1), max_solves=2), x_init=X)
    assert not r.in_range and "not met" in r.status
    assert r.vertices.size >= 1
