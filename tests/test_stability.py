"""Stability of equilibria (forward.stability) and held points started at their reactions."""

import numpy as np
import pytest
import scipy.linalg as sl
import scipy.sparse as sp

from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate, stability
from characterdesign.shapes import grid2d


def _clamped_bar(soft, L=80.0, h=2.0):
    """A slender bar (L / h = 40), both ends clamped: Euler's clamped-clamped buckling strain
    is pi^2 / 3 (h / L)^2 = 0.2 %."""
    mesh = grid2d(40, 2, L, h)
    fem = FemModel(mesh, soft, unit="mm", thickness=5.0)
    V = mesh.vertices
    ends = np.flatnonzero(np.isclose(V[:, 0], 0) | np.isclose(V[:, 0], L))
    return fem, ends


def _dense_lowest(fem, loading, x):
    """The lowest eigenvalue of the stiffness on the free dofs, dense (pins prescribed)."""
    d = fem.dim
    free = np.setdiff1d(np.arange(x.size), (loading.prescribed_vertices[:, None] * d
                                            + np.arange(d)).ravel())
    K = fem.stiffness(x, None).toarray()[np.ix_(free, free)]
    return sl.eigvalsh(K, subset_by_index=[0, 0])[0]


@pytest.mark.parametrize("strain", [-0.10, 0.0, 0.10])
def test_straight_bar_is_unstable_only_in_compression(soft, strain):
    """The straight bar squeezed 10 % (50x Euler's strain) has a bending mode of negative
    stiffness; at rest and stretched 10 % it has none. ARPACK's lowest eigenvalue agrees
    with a dense eigendecomposition."""
    fem, ends = _clamped_bar(soft)
    x = fem.mesh.vertices * np.array([1.0 + strain, 1.0])
    loading = Loading(prescribed_vertices=ends, prescribed_positions=x[ends])
    st = stability(fem, loading, x)
    assert st.stable == (strain >= 0)
    assert st.lowest_eigenvalue == pytest.approx(_dense_lowest(fem, loading, x), rel=1e-6)
    assert (st.lowest_eigenvalue < 0) == (strain < 0)
    assert st.scale > 0 and st.seconds >= 0


def test_buckled_equilibrium_is_stable(soft):
    """The squeezed bar started slightly bent finds a buckled equilibrium: a stable one."""
    fem, ends = _clamped_bar(soft)
    V = fem.mesh.vertices
    x_end = V * np.array([0.9, 1.0])
    x0 = V.copy()
    x0[:, 1] += 0.5 * np.sin(np.pi * V[:, 0] / 80.0) ** 2  # the first clamped mode's shape
    r = simulate(fem, Loading(prescribed_vertices=ends, prescribed_positions=x_end[ends]),
                 x0=x0)
    assert np.ptp(r.x[:, 1]) > 5.0  # buckled, not straight
    st = stability(fem, Loading(prescribed_vertices=ends, prescribed_positions=r.x[ends]), r.x)
    assert st.stable and st.lowest_eigenvalue > 0


def _held_tip(soft):
    """A cantilever whose tip (the mean of its right-end vertices) is held 15 mm up."""
    mesh = grid2d(30, 3, 60.0, 6.0)
    fem = FemModel(mesh, soft, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    right = np.flatnonzero(np.isclose(V[:, 0], 60))
    W = sp.csr_matrix((np.full(right.size, 1.0 / right.size),
                       (np.zeros(right.size, int), right)), shape=(1, len(V)))
    P = (W @ V) + np.array([[0.0, 15.0]])
    return fem, left, W, P


def test_held_reactions_start_at_an_equilibrium_stays_there(soft):
    """From an equilibrium with its reactions as the start, the forward solve stays there in
    at most one Newton iteration; with zero multipliers it needs many more."""
    fem, left, W, P = _held_tip(soft)
    V = fem.mesh.vertices
    r = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left],
                              held_points=(W, P)))
    assert r.reactions is not None and np.abs(r.reactions).max() > 0
    again = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left],
                                  held_points=(W, P), held_reactions=r.reactions), x0=r.x)
    cold = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left],
                                 held_points=(W, P)), x0=r.x)
    assert again.iterations <= 1 < cold.iterations
    assert np.abs(again.x - r.x).max() < 1e-8 * fem.mesh.bbox_size
    np.testing.assert_allclose(again.reactions, r.reactions, rtol=1e-6)


def test_bad_held_reactions_are_named(soft):
    fem, left, W, P = _held_tip(soft)
    V = fem.mesh.vertices
    base = dict(prescribed_vertices=left, prescribed_positions=V[left])
    with pytest.raises(ValueError, match=r"held_reactions must have shape \(1, 2\)"):
        simulate(fem, Loading(**base, held_points=(W, P), held_reactions=np.zeros((2, 2))))
    with pytest.raises(ValueError, match="held_reactions contain non-finite"):
        simulate(fem, Loading(**base, held_points=(W, P),
                              held_reactions=np.array([[np.nan, 0.0]])))
    with pytest.raises(ValueError, match="held_reactions given without held_points"):
        simulate(fem, Loading(**base, held_reactions=np.zeros((1, 2))))
    with pytest.raises(ValueError, match="x must be a finite"):
        stability(fem, Loading(**base), V[:-1])
