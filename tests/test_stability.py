"""Stability of equilibria (forward.stability) and held points started at their reactions."""

import numpy as np
import pytest
import scipy.linalg as sl
import scipy.sparse as sp

from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate, stability
from characterdesign.shapes import grid2d
from conftest import cantilever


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
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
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


def test_held_points_and_strings_in_the_stiffness(soft):
    """Held points: the penalty's lowest eigenvalue is the constrained one (dense, on the null
    space of the held rows) to 1e-4. A string adds its load stiffness T / L (I - u u^T)
    through its weights (built here from the formula)."""
    from characterdesign.forward import StringLoad

    fem, left, W, P = _held_tip(soft)
    V = fem.mesh.vertices
    n, d = V.shape
    x = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left],
                              held_points=(W, P))).x
    free = np.setdiff1d(np.arange(n * d), (left[:, None] * d + np.arange(d)).ravel())
    K = fem.stiffness(x, None).toarray()[np.ix_(free, free)]
    A = sp.kron(W, sp.identity(d)).toarray()[:, free]
    Z = sl.null_space(A)
    exact = sl.eigvalsh(Z.T @ K @ Z, subset_by_index=[0, 0])[0]
    base = dict(prescribed_vertices=left, prescribed_positions=x[left])
    st = stability(fem, Loading(**base, held_points=(W, W @ x)), x)
    assert st.stable and st.lowest_eigenvalue == pytest.approx(exact, rel=1e-4)
    free_only = stability(fem, Loading(**base), x)  # without the held point: softer
    assert free_only.lowest_eigenvalue < 0.5 * st.lowest_eigenvalue

    tip = np.flatnonzero(np.isclose(V[:, 0], 60))[:2]
    w = np.array([0.3, 0.7])
    anchor = np.array([90.0, 40.0])
    T = 50.0 * fem.force_scale
    p = w @ x[tip]
    L = np.linalg.norm(anchor - p)
    u = (anchor - p) / L
    Ks = fem.stiffness(x, None).toarray()
    dofs = (tip[:, None] * d + np.arange(d)).ravel()
    Ks[np.ix_(dofs, dofs)] += np.kron(np.outer(w, w), T / L * (np.eye(d) - np.outer(u, u)))
    dense = sl.eigvalsh(Ks[np.ix_(free, free)], subset_by_index=[0, 0])[0]
    st = stability(fem, Loading(**base, strings=[StringLoad(tip, w, anchor, T)]), x)
    assert st.lowest_eigenvalue == pytest.approx(dense, rel=1e-6)
    assert st.lowest_eigenvalue > free_only.lowest_eigenvalue * (1 + 1e-3)


def test_a_free_body_is_not_stable(soft):
    """Nothing holds it: its rigid motions have zero stiffness, so it is not stable; with a
    rigid_reference anchor (as force-held bodies are solved) it is."""
    fem, _ = _clamped_bar(soft)
    V = fem.mesh.vertices
    st = stability(fem, Loading(), V)
    assert not st.stable and abs(st.lowest_eigenvalue) <= 1e-9 * st.scale
    assert stability(fem, Loading(rigid_reference=V), V).stable


def test_bad_stability_inputs_are_named(soft):
    fem, ends = _clamped_bar(soft)
    V = fem.mesh.vertices
    with pytest.raises(ValueError, match=r"prescribed vertex indices must lie in \[0, "):
        stability(fem, Loading(prescribed_vertices=np.array([-1]),
                               prescribed_positions=V[:1]), V)
    with pytest.raises(ValueError, match=r"prescribed vertices repeat: \[0\]"):
        stability(fem, Loading(prescribed_vertices=np.array([0, 0]),
                               prescribed_positions=V[:2]), V)
    with pytest.raises(ValueError, match="prescribed vertices must be integer indices"):
        stability(fem, Loading(prescribed_vertices=np.array([0.5]),
                               prescribed_positions=V[:1]), V)
    x = V.copy()
    x[:, 1] *= -1.0  # mirrored: every element inverted
    with pytest.raises(ValueError, match="inverted"):
        stability(fem, Loading(prescribed_vertices=ends, prescribed_positions=x[ends]), x)


def test_lowest_eigenpairs(soft):
    """n_modes = 3: the three lowest eigenvalues of the squeezed bar, ascending, equal to a
    dense eigendecomposition's; the eigenvectors unit, zero at the clamps, K v = lambda v; the
    same start vector every time (the same modes from the same state)."""
    fem, ends = _clamped_bar(soft)
    x = fem.mesh.vertices * np.array([0.9, 1.0])
    loading = Loading(prescribed_vertices=ends, prescribed_positions=x[ends])
    st = stability(fem, loading, x, n_modes=3)
    d = fem.dim
    free = np.setdiff1d(np.arange(x.size), (ends[:, None] * d + np.arange(d)).ravel())
    K = fem.stiffness(x, None).toarray()[np.ix_(free, free)]
    assert np.allclose(st.eigenvalues, sl.eigvalsh(K, subset_by_index=[0, 2]), rtol=1e-6)
    assert st.modes.shape == (*x.shape, 3) and st.lowest_eigenvalue == st.eigenvalues[0]
    V = st.modes.reshape(-1, 3)
    assert np.allclose(np.linalg.norm(V, axis=0), 1.0) and np.all(st.modes[ends] == 0)
    assert np.allclose(K @ V[free], V[free] * st.eigenvalues, atol=1e-6 * np.abs(K).max())
    again = stability(fem, loading, x, n_modes=3)
    assert np.array_equal(again.modes, st.modes)
    with pytest.raises(ValueError, match="n_modes must be"):
        stability(fem, loading, x, n_modes=0)
