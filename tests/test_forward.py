"""Forward Newton solver: equilibrium, large deformation, failure reporting."""

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.forward import ForwardSolveError, Loading, StringLoad, simulate
from conftest import cantilever


def test_large_bend_reaches_equilibrium(soft):
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    f = np.zeros_like(V)
    f[right, 1] = 0.3 * fem.force_scale / right.size
    r = simulate(fem, Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left]))
    assert r.residual <= r.tolerance
    # The documented default: 1e-9 of the force scale (soft material only), not the
    # tolerance the solver reports for itself.
    assert r.tolerance == pytest.approx(1e-9 * fem.force_scale, rel=1e-12)
    assert np.min(fem.jdet(r.x)) > 0
    tip = r.x[right].mean(axis=0)
    assert tip[1] > 20.0  # a large deflection of a 60 mm bar
    # Equilibrium: free-vertex internal forces balance the load.
    g = fem.grad(r.x).reshape(-1, 2) - f
    free = np.setdiff1d(np.arange(len(V)), left)
    assert np.max(np.abs(g[free])) <= r.tolerance


def test_prescribed_rotation_half_turn_follows_path(soft):
    """A clamp rotating the right end by 180 degrees, applied along its rigid path."""
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    c = V[right].mean(axis=0)

    def path(t):
        a = np.pi * t
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        return (V[right] - c) @ R.T + c + np.array([-30 * t, 25 * t])

    r = simulate(fem, Loading(prescribed_vertices=np.r_[left, right],
                              prescribed_positions=lambda t: np.r_[V[left], path(t)]))
    np.testing.assert_allclose(r.x[right], path(1.0), atol=1e-12)
    assert np.min(fem.jdet(r.x)) > 0


def test_string_pulls_toward_anchor(soft):
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    tip = right[-1]
    s = StringLoad(np.array([tip]), np.array([1.0]), np.array([60.0, 80.0]),
                   0.2 * fem.force_scale)
    r = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left],
                              strings=[s]))
    g = fem.grad(r.x).reshape(-1, 2)
    u = (s.anchor - r.x[tip]) / np.linalg.norm(s.anchor - r.x[tip])
    np.testing.assert_allclose(g[tip], s.tension * u, atol=10 * r.tolerance)
    assert r.x[tip, 1] > V[tip, 1] + 5


def test_failure_is_an_error_not_a_state(soft):
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    f = np.zeros_like(V)
    f[right, 1] = 5 * fem.force_scale / right.size
    with pytest.raises(ForwardSolveError) as info:
        simulate(fem, Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left]),
                 max_iter=1, max_load_steps=3)
    assert info.value.iterations >= 1
    assert "residual" in str(info.value)


@pytest.mark.parametrize("held", [False, True])
def test_a_loading_constant_along_the_path_fails_after_one_step(soft, held):
    """Clamps (or held points) where x0 has them and no load: every load step would repeat the
    same Newton solve from the same state, so the first failure is final. The same clamps
    (or held points) moved by 0.5 mm change along the path: those failures are still
    retried with smaller steps (max_load_steps of them)."""
    import scipy.sparse as sp

    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    x0 = V.copy()  # stretched 20 % and bent 3 mm, not at equilibrium
    x0[:, 0] *= 1.2
    x0[:, 1] += 0.1 * (V[:, 0] - 30.0) ** 2 / 30.0
    ends = np.r_[left, right]
    W = sp.csr_matrix((np.ones(ends.size), (np.arange(ends.size), ends)),
                      shape=(ends.size, len(V)))

    def loading(shift):
        if held:
            return Loading(held_points=(W, x0[ends] + shift))
        return Loading(prescribed_vertices=ends, prescribed_positions=x0[ends] + shift)

    with pytest.raises(ForwardSolveError, match="does not change along the load path") as info:
        simulate(fem, loading(0.0), x0=x0, max_iter=1)
    assert info.value.iterations == 1  # one step of one Newton iteration, not 200 steps
    assert np.isfinite(info.value.residual) and info.value.residual > 0
    r = simulate(fem, loading(0.0), x0=x0)  # with Newton's iterations it converges from there
    assert r.residual <= r.tolerance
    with pytest.raises(ForwardSolveError, match="failed at load fraction") as info:
        simulate(fem, loading(np.array([0.5, 0.0])), x0=x0, max_iter=1, max_load_steps=3)
    assert info.value.iterations == 3


def test_bad_loading_inputs(soft):
    fem, left, _ = cantilever(soft)
    with pytest.raises(ValueError, match="forces must have shape"):
        simulate(fem, Loading(forces=np.zeros((3, 2))))
    with pytest.raises(ValueError, match="prescribed"):
        simulate(fem, Loading(prescribed_vertices=np.array([10**6]),
                              prescribed_positions=np.zeros((1, 2))))


@pytest.mark.parametrize("backend", ["cholmod", "superlu"])
def test_factor_positive_definite_shifts_and_starts_from_a_hint(backend):
    """An indefinite matrix is shifted by the smallest tau of {0, t0, 10 t0, ...} that makes it
    positive definite; started from a hint, it takes fewer factorizations and the solve is
    that of A + tau I."""
    import scipy.sparse as sp

    from characterdesign.linalg import factor_positive_definite

    A = sp.diags([4.0, 2.0, -0.5, 1.0]).tocsc()  # mean |diag| 1.875, lowest eigenvalue -0.5
    solve, tau, n = factor_positive_definite(A, backend=backend)
    t0 = 1e-8 * 1.875
    assert tau == pytest.approx(t0 * 10 ** 8) and tau > 0.5 and n == 10
    b = np.ones(4)
    np.testing.assert_allclose((A + tau * sp.identity(4)) @ solve(b), b, rtol=1e-12)
    solve, tau2, n2 = factor_positive_definite(A, start_shift=0.1 * tau, backend=backend)
    assert n2 == 2 and tau2 == pytest.approx(tau)
    _, tau3, n3 = factor_positive_definite(sp.identity(3).tocsc(), start_shift=1e-3,
                                           backend=backend)
    assert n3 == 1 and tau3 == 1e-3  # a positive definite matrix keeps the hint's small shift
    with pytest.raises(ValueError, match="start_shift"):
        factor_positive_definite(A, start_shift=-1.0, backend=backend)
    with pytest.raises(np.linalg.LinAlgError, match="non-finite"):
        factor_positive_definite(sp.diags([1.0, np.nan]).tocsc(), backend=backend)


def test_cholmod_and_superlu_agree_on_a_stiffness(soft):
    """On a mesh's stiffness (positive definite with its boundary held; indefinite once
    shifted down) the two backends take the same shifts and give the same solution; a CHOLMOD
    solve refuses to run once a later matrix of its pattern has replaced its factor."""
    import scipy.sparse as sp

    from characterdesign.linalg import factor_positive_definite
    from characterdesign.shapes import box3d

    fem = FemModel(box3d(6, 2, 2, size=(6.0, 2.0, 2.0)), soft, unit="mm")
    x = fem.mesh.vertices.ravel().astype(float)
    K = fem.stiffness(x).tocsc()
    held = np.isclose(fem.mesh.vertices[:, 0], 0.0)  # the x = 0 face
    free = np.flatnonzero(~np.repeat(held, 3))
    Kff = K[free][:, free].tocsc()
    b = np.random.default_rng(3).standard_normal(free.size)
    lowest = float(np.min(np.linalg.eigvalsh(Kff.toarray())))
    for shift in (0.0, 2.0 * lowest):  # positive definite, then indefinite
        M = (Kff - shift * sp.identity(free.size)).tocsc()
        out = {}
        for backend in ("cholmod", "superlu"):
            solve, tau, n = factor_positive_definite(M, backend=backend)
            out[backend] = (solve(b), tau, n)
        assert out["cholmod"][1:] == out["superlu"][1:]
        assert (out["cholmod"][2] == 1) == (shift == 0.0)
        np.testing.assert_allclose(out["cholmod"][0], out["superlu"][0], rtol=1e-8,
                                   atol=1e-12 * np.abs(out["superlu"][0]).max())
    first, _, _ = factor_positive_definite(Kff, backend="cholmod")
    factor_positive_definite(2.0 * Kff, backend="cholmod")  # same pattern: replaces it
    with pytest.raises(RuntimeError, match="replaced"):
        first(b)


def test_cholmod_keeps_one_factor_per_sparsity_pattern():
    """Two matrices of one size whose patterns are not nested, factorized in turn (each reuses
    its own analysis), a CSC with duplicate and unsorted entries, a solve that stays valid
    after another pattern's factorization and after its cache entry is dropped, and a
    right-hand side of the wrong size."""
    import scipy.sparse as sp

    from characterdesign import linalg

    n = 6
    base = sp.diags(np.full(n, 4.0))

    def sym(i, j, v):
        return (base + sp.csc_matrix(([v, v], ([i, j], [j, i])), shape=(n, n))).tocsc()

    A1, A2 = sym(1, 0, 1.0), sym(2, 0, 1.5)  # off-diagonal (1, 0) against (2, 0)
    b = np.arange(1.0, n + 1)
    linalg.clear_factor_cache()
    for _ in range(2):
        for A in (A1, A2):
            solve, tau, _ = linalg.factor_positive_definite(A, backend="cholmod")
            assert tau == 0.0
            np.testing.assert_allclose(A @ solve(b), b, rtol=1e-12)
            np.testing.assert_allclose(A @ solve(np.c_[b, 2 * b]), np.c_[b, 2 * b], rtol=1e-12)
    # Duplicates (summed) and unsorted row indices within a column.
    data, rows = np.array([1.0, 2.0, 4.0, 3.0, 1.0, 1.0]), np.array([1, 0, 0, 1, 0, 1])
    indptr = np.array([0, 3, 6])
    D = sp.csc_matrix((data, rows, indptr), shape=(2, 2))  # [[6, 1], [1, 4]]
    assert D.nnz == 6 and not D.has_canonical_format
    solve, _, _ = linalg.factor_positive_definite(D, backend="cholmod")
    np.testing.assert_allclose(np.array([[6.0, 1.0], [1.0, 4.0]]) @ solve([1.0, 2.0]),
                               [1.0, 2.0], rtol=1e-12)
    s1, _, _ = linalg.factor_positive_definite(A1, backend="cholmod")
    linalg.factor_positive_definite(A2, backend="cholmod")  # another pattern: s1 stays valid
    np.testing.assert_allclose(A1 @ s1(b), b, rtol=1e-12)
    linalg.clear_factor_cache()  # s1 keeps its own factor
    linalg.factor_positive_definite(2.0 * A1, backend="cholmod")
    np.testing.assert_allclose(A1 @ s1(b), b, rtol=1e-12)
    with pytest.raises(ValueError, match="right-hand side"):
        s1(np.ones(n + 1))


def test_cholmod_factors_are_kept_per_thread():
    """A factorization in another thread, of the same pattern, does not replace this thread's
    factor (each thread has its own cache)."""
    import threading

    import scipy.sparse as sp

    from characterdesign.linalg import factor_positive_definite

    A = (sp.diags(np.full(5, 3.0)) + sp.diags(np.ones(4), 1) + sp.diags(np.ones(4), -1)).tocsc()
    b = np.ones(5)
    solve, _, _ = factor_positive_definite(A, backend="cholmod")
    t = threading.Thread(target=factor_positive_definite, args=(2.0 * A,),
                         kwargs={"backend": "cholmod"})
    t.start()
    t.join()
    np.testing.assert_allclose(A @ solve(b), b, rtol=1e-12)


def test_bad_loadings_are_named(soft):
    """Each of these was accepted before and gave a wrong state or a misleading error."""
    fem, left, right = cantilever(soft)
    V = fem.mesh.vertices
    held = np.r_[left, right]
    moved = np.r_[V[left], V[right] + [1.0, 0.0]]
    cases = [
        (Loading(prescribed_vertices=held, prescribed_positions=moved.T), "shape"),
        (Loading(prescribed_vertices=np.r_[held, left[:1]],
                 prescribed_positions=np.r_[moved, V[left[:1]]]), "repeat"),
        (Loading(prescribed_vertices=np.r_[left, [1.7]], prescribed_positions=np.r_[
            V[left], V[[1]]]), "integer"),
        (Loading(prescribed_positions=moved), "without prescribed_vertices"),
        (Loading(prescribed_vertices=held, prescribed_positions=np.r_[moved[:-1],
                                                                      [[np.nan, 0]]]),
         "non-finite"),
        (Loading(prescribed_vertices=left, prescribed_positions=V[left],
                 strings=[StringLoad(np.array([right[0]]), np.array([2.0]),
                                     np.array([80.0, 3.0]), 1.0)]), "summing to 1"),
        (Loading(prescribed_vertices=left, prescribed_positions=V[left],
                 strings=[StringLoad(np.array([right[0]]), np.array([1.0]),
                                     np.array([np.nan, 3.0]), 1.0)]), "anchor"),
        (Loading(prescribed_vertices=left, prescribed_positions=V[left],
                 strings=[StringLoad(np.array([10 ** 6]), np.array([1.0]),
                                     np.array([80.0, 3.0]), 1.0)]), "indices"),
        (Loading(prescribed_vertices=left, prescribed_positions=V[left],
                 strings=[StringLoad(np.array([right[0]]), np.array([1.0]),
                                     V[right[0]].copy(), 1.0)]), "length 0"),
    ]
    for loading, message in cases:
        with pytest.raises(ValueError, match=message):
            simulate(fem, loading)
    with pytest.raises(ValueError, match="x0 must be"):
        simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left]),
                 x0=V.T.copy())
    with pytest.raises(ValueError, match=r"rho must lie in \[0, 1\]"):
        simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left]),
                 rho=np.full(fem.mesh.n_cells, 1.5))
    with pytest.raises(ValueError, match="one per element"):
        simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=V[left]),
                 rho=np.zeros(3))

