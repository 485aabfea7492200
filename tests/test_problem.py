"""The design problem (eq. 4): derivatives, planted recovery by both solvers, agreement."""

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.problem import Block, ProblemError, Term, build_problem
from characterdesign.solvers.alm import solve_alm
from characterdesign.solvers.ipopt import solve_ipopt, solve_ipopt_gn_exact
from characterdesign.shapes import box3d, grid2d


class FreeMaterial(Term):
    """Test term: per-element material weights as variables (as stage 3 will add)."""

    def blocks(self, ctx):
        m = ctx.mesh.n_cells
        return [Block("rho", m, init=np.full(m, 0.5), lb=np.zeros(m), ub=np.ones(m))]


def _planted_2d(soft, stiff, n_poses=3):
    mesh = grid2d(20, 3, 40.0, 6.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    top = np.flatnonzero(np.isclose(V[:, 1], 6.0))
    pins = top[[top.size // 2, -1]]
    rng = np.random.default_rng(7)
    Q = 0.15 * fem.force_scale * rng.standard_normal((n_poses, 2, 2))
    X = []
    for i in range(n_poses):
        f = np.zeros_like(V)
        f[pins] = Q[i]
        X.append(simulate(fem, Loading(forces=f, prescribed_vertices=left,
                                       prescribed_positions=V[left])).x)
    return fem, np.array(X), pins, left, Q


def _derivative_problem(soft, stiff, with_rho):
    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    terms = [TargetDistance(X[:, B] + 0.3, B), PinActuators(pins), ClampActuators([left])]
    if with_rho:
        terms.append(FreeMaterial())
    return build_problem(fem, terms, n_poses=2, x_init=X)


def _full(H):
    H = sp.csc_matrix(H)
    return H + H.T - sp.diags(H.diagonal())


@pytest.mark.parametrize("with_rho", [False, True])
def test_taylor_jacobian_and_hessian(soft, stiff, with_rho, rng):
    P = _derivative_problem(soft, stiff, with_rho)
    z = P.z0 + 1e-3 * rng.standard_normal(P.n_variables)
    dz = rng.standard_normal(P.n_variables) * 1e-3
    lam = rng.standard_normal(P.n_constraints)
    g0, J = P.functions["jac_g"](z)
    g0, J = np.asarray(g0).ravel(), J.sparse()
    f0, gf = P.functions["grad_f"](z)
    sigma = 0.7  # IPOPT's objective factor: a Hessian that dropped it would pass at 1
    H = _full(P.functions["hess_lag"](z, sigma, lam).sparse())
    assert abs(P.functions["hess_lag"](z, 0.0, 0 * lam).sparse()).max() == 0

    def grad_L(zz):
        _, gf_ = P.functions["grad_f"](zz)
        _, J_ = P.functions["jac_g"](zz)
        return sigma * np.asarray(gf_).ravel() + J_.sparse().T @ lam

    gL = grad_L(z)
    for scale in (1.0, 1e-3):  # small steps too: there a wrong O(h) term shows (conftest)
        r_g, r_f, r_h = [], [], []
        for h in scale * 2.0 ** -np.arange(4):
            r_g.append(np.max(np.abs(P.constraints(z + h * dz) - g0 - h * (J @ dz))))
            r_f.append(abs(P.objective(z + h * dz) - float(f0)
                           - h * float(np.asarray(gf).ravel() @ dz)))
            r_h.append(np.max(np.abs(grad_L(z + h * dz) - gL - h * (H @ dz))))
        for r in (r_g, r_f, r_h):
            rates = np.log2(np.array(r[:-1]) / np.array(r[1:]))
            assert np.all(rates > 1.8), (scale, rates)


def test_gauss_newton_hessian_is_objective_curvature_only(soft, stiff, rng):
    P = _derivative_problem(soft, stiff, False)
    lam = rng.standard_normal(P.n_constraints)
    z = P.z0
    H0 = P.functions["hess_lag_gn"](z, 1.0, lam).sparse()
    H1 = P.functions["hess_lag_gn"](z, 1.0, 0 * lam).sparse()
    assert abs(H0 - H1).max() == 0
    Hex = P.functions["hess_lag"](z, 1.0, 0 * lam).sparse()
    assert abs(Hex - H1).max() < 1e-12 * abs(H1).max()
    # linear in the objective factor
    H2 = P.functions["hess_lag_gn"](z, 0.7, lam).sparse()
    assert abs(H2 - 0.7 * H1).max() < 1e-12 * abs(H1).max()


@pytest.mark.parametrize("solver", ["ipopt", "ipopt-gn", "ipopt-gn-exact", "alm"])
def test_planted_pins_2d_recovered(soft, stiff, solver):
    """Each solver recovers planted pin forces from zero forces; all but ``ipopt`` start at
    the rest shape. The exact Hessian from the rest shape is not robust on this problem: on
    an AMD EPYC host it diverged (residual 2e4 after 500 iterations, the Hessian shift at
    1e17), while session 12's CI host converged, from the same code and packages; from
    half-way between rest and the planted poses it did not converge in 500 iterations on
    the EPYC host either. So ``ipopt`` starts 80 % of the way to the planted poses (its
    forces from zero), and the cold start with exact curvature is ``ipopt-gn-exact``'s job,
    as in the pipeline."""
    fem, X, pins, left, Q = _planted_2d(soft, stiff)
    B = fem.mesh.boundary_vertices
    V = fem.mesh.vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins),
                            ClampActuators([left])], n_poses=3,
                      x_init=V + 0.8 * (X - V) if solver == "ipopt" else None)
    if solver == "alm":
        r = solve_alm(P)
    elif solver == "ipopt-gn-exact":
        r = solve_ipopt_gn_exact(P)
    else:
        r = solve_ipopt(P, hessian="exact" if solver == "ipopt" else "gauss-newton")
    assert r.success, r.status
    size = fem.mesh.bbox_size
    err = np.linalg.norm(r.x[:, B] - X[:, B], axis=2).max()
    assert err < 1e-6 * size
    np.testing.assert_allclose(r.values["pin_forces"].reshape(Q.shape), Q,
                               atol=1e-5 * fem.force_scale)


def test_planted_pins_3d_recovered(soft, stiff):
    mesh = box3d(6, 2, 2, (12.0, 2.0, 2.0))
    fem = FemModel(mesh, soft, stiff, unit="mm")
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    tip = np.flatnonzero(np.isclose(V[:, 0], 12.0) & np.isclose(V[:, 2], 2.0))
    pins = tip[[0, -1]]
    f = np.zeros_like(V)
    f[pins] = [[0, 0.1 * fem.force_scale, 0.05 * fem.force_scale],
               [0.02 * fem.force_scale, -0.05 * fem.force_scale, 0.1 * fem.force_scale]]
    X = simulate(fem, Loading(forces=f, prescribed_vertices=left,
                              prescribed_positions=V[left])).x[None]
    B = mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins),
                            ClampActuators([left])], n_poses=1)
    for r in (solve_ipopt(P, hessian="gauss-newton"), solve_alm(P)):
        assert r.success, r.status
        assert np.linalg.norm(r.x[0, B] - X[0, B], axis=1).max() < 1e-6 * mesh.bbox_size


def test_planted_clamps_recovered(soft, stiff):
    """Both ends clamped and moved rigidly (the Questionmark setting): targets from a forward
    simulation with known clamp motions; the optimizer finds the motions."""
    mesh = grid2d(24, 3, 48.0, 6.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(V[:, 0] <= 2.0 + 1e-9)
    right = np.flatnonzero(V[:, 0] >= 46.0 - 1e-9)
    c = V[right].mean(axis=0)
    a = 1.2
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = (V[right] - c) @ R.T + c + np.array([-14.0, 16.0])
    X = simulate(fem, Loading(prescribed_vertices=np.r_[left, right],
                              prescribed_positions=np.r_[V[left], moved])).x[None]
    B = mesh.boundary_vertices
    free_b = np.setdiff1d(B, np.r_[left, right])
    P = build_problem(fem, [TargetDistance(X[:, free_b], free_b), ClampActuators([left, right])],
                      n_poses=1)
    for r in (solve_ipopt(P, hessian="gauss-newton"), solve_alm(P)):
        assert r.success, r.status
        assert np.linalg.norm(r.x[0] - X[0], axis=1).max() < 1e-6 * mesh.bbox_size
        motion = r.values["clamp_motion"].reshape(2, 3)
        assert motion[1, 0] == pytest.approx(a, abs=1e-6)


def test_solvers_agree_on_unreachable_targets(soft, stiff):
    """Targets made with 2 pins, designed with 1: a non-trivial optimum (E_d > 0)."""
    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    a = solve_ipopt(P, hessian="gauss-newton")
    b = solve_alm(P, tol=1e-7, constr_tol=1e-9)
    assert a.success and b.success, (a.status, b.status)
    assert a.distance > 1e-3
    assert b.objective == pytest.approx(a.objective, rel=1e-6)


def test_problem_errors(fem2d):
    mesh = fem2d.mesh
    B = mesh.boundary_vertices
    T = np.broadcast_to(mesh.vertices[B], (2, B.size, 2))
    with pytest.raises(ProblemError, match="outside"):
        build_problem(fem2d, [TargetDistance(T, B), PinActuators([10**6])], n_poses=2)
    with pytest.raises(ProblemError, match="targets have shape"):
        build_problem(fem2d, [TargetDistance(T, B), PinActuators([0])], n_poses=3)
    bad = T.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ProblemError, match="non-finite"):
        TargetDistance(bad, B)
    with pytest.raises(ProblemError, match="overlap"):
        build_problem(fem2d, [TargetDistance(T, B), ClampActuators([[0, 1], [1, 2]])],
                      n_poses=2)


def test_warm_start_from_a_solution_converges_at_once(soft, stiff):
    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    a = solve_ipopt(P, hessian="gauss-newton")
    b = solve_ipopt(P, hessian="gauss-newton", warm_start=a)
    c = solve_alm(P, warm_start=a, tol=1e-7)
    assert a.success and b.success and c.success
    assert b.iterations <= 5 < a.iterations
    assert b.objective == pytest.approx(a.objective, rel=1e-8)
    assert c.objective == pytest.approx(a.objective, rel=1e-6)


def test_solve_checks_its_arguments_and_records_each_iterate_once(soft, stiff):
    """``solve`` refuses a start or warm start of another size and a tolerance <= 0 before the
    solver starts, takes None as every solver's default, and ALM's history has one record
    per iterate (an outer update used to record its start point again)."""
    from characterdesign.solvers import solve

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    with pytest.raises(ValueError, match="z0 has 5 values; this problem has"):
        solve(P, "alm", z0=np.zeros(5))
    with pytest.raises(ValueError, match="tol must be a positive number"):
        solve(P, "ipopt", tol=0.0)
    with pytest.raises(ValueError, match="unknown solver"):
        solve(P, "IPOPT")
    for bad in (-1, 2.7, "5", True):
        with pytest.raises(ValueError, match="max_iter must be an integer >= 0"):
            solve(P, "alm", max_iter=bad)
    with pytest.raises(ValueError, match="constr_tol must be a positive number"):
        solve(P, "ipopt", constr_tol=-1e-6)
    r = solve(P, "alm", tol=None, max_iter=None)
    assert r.success, r.status
    its = [h["iteration"] for h in r.history]
    assert its == list(range(r.iterations + 1)), its
    import json

    for res in (r, solve(P, "ipopt")):  # the documented history keys; JSON-ready
        assert all({"iteration", "time", "objective", "residual", "stationarity"} <= set(h)
                   for h in res.history)
        d = json.loads(json.dumps(res.to_dict(history=True), allow_nan=False))
        assert d["iterations"] == res.iterations and len(d["history"]) == len(res.history)
    Q = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins),
                            ClampActuators([left])], n_poses=2)
    with pytest.raises(ValueError, match="warm_start is a solution of a problem with"):
        solve(Q, "ipopt", warm_start=r)
    with pytest.raises(ValueError, match="give z0 or warm_start, not both"):
        solve(P, "ipopt", warm_start=r, z0=P.z0)
    nan_start = P.z0.copy()
    nan_start[3] = np.nan
    for name in ("ipopt", "alm", "lbfgsb"):  # IPOPT used to end Invalid_Number_Detected
        with pytest.raises(ValueError, match=r"z0 has 1 non-finite values \(first at indices "
                                             r"\[3\]\)"):
            solve(P, name, z0=nan_start)
    failed = dataclasses.replace(r, objective=float("nan"), max_residual=float("inf"),
                                 history=[{**r.history[-1], "objective": float("nan")}])
    d = json.loads(json.dumps(failed.to_dict(history=True), allow_nan=False))
    assert d["objective"] is None and d["max_residual"] is None
    assert d["history"][0]["objective"] is None
    # Every solver takes constr_tol; IPOPT's can only tighten its overall tol (which bounds
    # the constraint violation too): at tol 1e-3 it ends at residual ~6e-8 without, below
    # 1e-12 with constr_tol 1e-12.
    plain, tight = (solve(P, "ipopt-gn", tol=1e-3, constr_tol=c) for c in (None, 1e-12))
    assert tight.max_residual < 1e-12 < plain.max_residual


def test_ipopt_gn_exact_max_iter_bounds_its_solves_together(soft, stiff):
    """max_iter limits the Gauss-Newton and the exact-Hessian solve together, as it limits
    every other solver (each solve used to get max_iter: 4 allowed, 10 done)."""
    from characterdesign.solvers import solve

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    kw = {"switch_min_iterations": 2, "switch_residual": 10.0}  # switches at iteration 2
    free = solve(P, "ipopt-gn-exact", **kw)
    assert free.success and free.iterations > 4, (free.iterations, free.status)
    r = solve(P, "ipopt-gn-exact", max_iter=4, **kw)
    assert r.iterations == 4 and not r.success, (r.iterations, r.status)
    # The exact solve got the 2 iterations left and failed: the result is the switch point.
    assert "the result is the switch point" in r.status and r.max_residual < 10.0
    assert [h["iteration"] for h in r.history] == list(range(5))


def test_unconverged_solve_is_marked(soft, stiff):
    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    r = solve_ipopt(P, hessian="gauss-newton", max_iter=2)
    assert not r.success and "Maximum" in r.status
    r = solve_alm(P, max_iter=3)
    assert not r.success and "maximum" in r.status


def test_stop_diverged_stops_a_solve_that_stays_off_equilibrium(soft, stiff):
    """``stop_diverged=(k, r)`` stops IPOPT once the max scaled residual has been above r for
    k iterations in a row (not a success, status DIVERGED_STATUS); a bound the solve never
    exceeds leaves it as it was."""
    from characterdesign.solvers.ipopt import DIVERGED_STATUS

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2, x_init=X)
    free = solve_ipopt(P, hessian="gauss-newton")
    assert free.success and free.iterations > 4
    high = max(h["residual"] for h in free.history)
    same = solve_ipopt(P, hessian="gauss-newton", stop_diverged=(1, 2 * high))
    assert same.success and same.iterations == free.iterations
    assert same.objective == free.objective
    # From the targets the residual starts high and falls: 3 iterations above 1e-12 stop it.
    cut = solve_ipopt(P, hessian="gauss-newton", stop_diverged=(3, 1e-12))
    assert not cut.success and cut.status == DIVERGED_STATUS
    assert cut.iterations == 2  # iterates 0, 1, 2 were above
    for bad in [(0, 1.0), (2, 0.0), (2, float("nan")), (True, 1.0)]:
        with pytest.raises(ValueError, match="stop_diverged"):
            solve_ipopt(P, stop_diverged=bad)
    # ipopt-gn-exact hands it to its solves: here its Gauss-Newton solve is stopped
    gx = solve_ipopt_gn_exact(P, stop_diverged=(3, 1e-12))
    assert not gx.success and gx.status == DIVERGED_STATUS and gx.iterations == 2


def test_stop_diverged_counts_nan_residuals_as_above():
    """The iteration callback's count: iterates above the bound (or NaN) in a row; one at or
    below it starts the count again."""
    import casadi as ca

    from characterdesign.solvers.ipopt import _IterationClock

    import time

    clock = _IterationClock(2, 3, time.perf_counter(), stop_diverged=(3, 1.0))
    names = ca.nlpsol_out()

    def it(g):
        arg = [ca.DM(0, 1)] * len(names)
        arg[names.index("f")] = ca.DM(0.0)
        arg[names.index("g")] = ca.DM(g)
        return clock.eval(arg)[0]

    assert [it([2, 0, 0]), it([np.nan, 0, 0]), it([0.5, 0, 0])] == [0, 0, 0]  # reset
    assert [it([0, -3, 0]), it([0, 0, np.nan]), it([1.5, 0, 0])] == [0, 0, 1]
    assert clock.diverged_at == 5


def test_long_ipopt_solve_logs_its_progress(soft, stiff, monkeypatch, caplog):
    """A solve longer than PROGRESS_SECONDS logs iteration, objective and residual (here every
    iteration: the interval is set to 0), and the last logged objective is IPOPT's history."""
    import logging

    from characterdesign.solvers import ipopt as ipopt_mod

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    monkeypatch.setattr(ipopt_mod, "PROGRESS_SECONDS", 0.0)
    with caplog.at_level(logging.INFO, logger="characterdesign.solvers.ipopt"):
        r = solve_ipopt(P, hessian="gauss-newton")
    lines = [rec.getMessage() for rec in caplog.records if "ipopt iteration" in rec.getMessage()]
    assert len(lines) == len(r.history) and r.success
    assert f"objective {r.history[-1]['objective']:.6g}" in lines[-1]


def test_gauss_newton_then_exact_hessian(soft, stiff, monkeypatch, caplog):
    """ipopt-gn-exact: Gauss-Newton until near equilibrium, then the exact Hessian; same
    optimum as Gauss-Newton alone. If the exact solve fails, Gauss-Newton resumes from the
    switch point; if Gauss-Newton converges before the switch, that is the result."""
    import logging

    from characterdesign.solvers import ipopt as ipopt_mod
    from characterdesign.solvers import solve

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left])], n_poses=2)
    gn = solve_ipopt(P, hessian="gauss-newton")
    assert gn.success and gn.iterations > 3
    # Switched at the first iterate from 2 on with max residual below 0.1 (switching at
    # iteration 2, residual 2.2, led to another local optimum once the targets moved by a
    # rounding error, with another sparse factorization in the forward solver).
    first = next(h["iteration"] for h in gn.history
                 if h["iteration"] >= 2 and h["residual"] < 0.1)
    with caplog.at_level(logging.INFO, logger="characterdesign.solvers.ipopt"):
        r = solve(P, "ipopt-gn-exact", switch_min_iterations=2, switch_residual=0.1)
    assert f"switching to the exact Hessian after {first} Gauss-Newton" in caplog.text
    assert first < gn.iterations
    assert r.success and r.solver == "ipopt-gn-exact"
    assert r.objective == pytest.approx(gn.objective, rel=1e-6)
    its = [h["iteration"] for h in r.history]  # one record per iterate: the exact part's
    assert its == list(range(r.iterations + 1))  # start is the Gauss-Newton part's end
    assert r.history[-1]["time"] <= r.seconds + 1e-9
    # Never near enough to switch: Gauss-Newton's own result.
    r0 = solve(P, "ipopt-gn-exact", switch_residual=0.0)
    assert r0.success and r0.iterations == gn.iterations
    assert r0.objective == pytest.approx(gn.objective, rel=1e-10)
    # The exact solve fails (one iteration allowed): Gauss-Newton resumes and converges.
    real = ipopt_mod.solve_ipopt

    def exact_fails(problem, *, hessian="exact", **kw):
        if hessian == "exact":
            kw["max_iter"] = 1
        return real(problem, hessian=hessian, **kw)

    monkeypatch.setattr(ipopt_mod, "solve_ipopt", exact_fails)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="characterdesign.solvers.ipopt"):
        r1 = solve(P, "ipopt-gn-exact", switch_min_iterations=2, switch_residual=0.1)
    assert "Gauss-Newton resumes" in caplog.text
    assert r1.success and r1.objective == pytest.approx(gn.objective, rel=1e-6)


def test_elastic_assemblers_are_shared_by_problems_with_other_blocks(soft, stiff, rng):
    """The elastic Jacobian and Hessian assemblers depend on the positions' pattern only:
    a problem with more design variables after the positions (here more pins) reuses them,
    and so does one of the same mesh's FEM model with another interpolation (stage 3's); each
    evaluates as when built with an empty cache."""
    import characterdesign.problem as problem_mod

    fem, X, pins, left, _ = _planted_2d(soft, stiff, n_poses=2)
    B = fem.mesh.boundary_vertices

    def build(pin_vertices, model=fem):
        return build_problem(model, [TargetDistance(X[:, B], B), PinActuators(pin_vertices),
                                     ClampActuators([left])], n_poses=2, x_init=X)

    problem_mod._ASSEMBLERS.pop(fem.mesh, None)
    P1 = build(pins)
    made = len(problem_mod._ASSEMBLERS[fem.mesh])
    more = np.append(pins, B[3])
    P2 = build(more)
    assert P2.n_variables > P1.n_variables
    assert len(problem_mod._ASSEMBLERS[fem.mesh]) == made  # both assemblers reused
    other = "geometric" if fem.interpolation == "linear" else "linear"
    K_asm = fem.stiffness_assembler
    fem_o = fem.with_interpolation(other)
    assert fem_o is not fem and fem_o.mesh is fem.mesh and fem_o.interpolation == other
    assert fem_o.stiffness_assembler is K_asm  # the numeric stiffness' pattern, shared
    P1_o = build(pins, fem_o)  # all soft: either interpolation gives the same problem
    assert len(problem_mod._ASSEMBLERS[fem.mesh]) == made  # reused again
    z1 = P1.z0 + 1e-3 * rng.standard_normal(P1.n_variables)
    for key in ("g", "jac_g"):
        A, C = P1.functions[key](z1), P1_o.functions[key](z1)
        A, C = (A[-1], C[-1]) if isinstance(A, tuple) else (A, C)
        np.testing.assert_allclose(np.asarray(A.nonzeros()), np.asarray(C.nonzeros()),
                                   rtol=1e-12, atol=1e-14)
    problem_mod._ASSEMBLERS.pop(fem.mesh, None)
    P2_cold = build(more)
    z = P2.z0 + 1e-3 * rng.standard_normal(P2.n_variables)
    lam = rng.standard_normal(P2.n_constraints)
    for key, args in (("jac_g", [z]), ("hess_lag", [z, 1.0, lam])):
        A = P2.functions[key](*args)
        A = A[-1] if isinstance(A, tuple) else A
        C = P2_cold.functions[key](*args)
        C = C[-1] if isinstance(C, tuple) else C
        assert A.sparsity() == C.sparsity()
        assert np.array_equal(np.asarray(A.nonzeros()), np.asarray(C.nonzeros())), key


def test_gn_exact_shares_one_wall_time_budget(monkeypatch):
    """ipopt-gn-exact's sub-solves share a max_wall_time (each later one gets what is left),
    and an exact-Hessian solve cut by it is the result (no Gauss-Newton solve with a whole
    new budget after it)."""
    import time as time_mod

    import characterdesign.solvers.ipopt as ipopt_mod
    from characterdesign.solvers.result import SolveResult

    calls = []
    statuses = iter(["User_Requested_Stop", "Maximum_WallTime_Exceeded", "Solve_Succeeded"])

    def fake(problem, *, hessian, options=None, **kw):
        calls.append((hessian, dict(options or {})))
        time_mod.sleep(0.05)
        status = next(statuses)
        return SolveResult(solver="ipopt", z=np.zeros(1), values={}, objective=0.0,
                           distance=0.0, max_residual=0.0, success=status == "Solve_Succeeded",
                           status=status, iterations=3, seconds=0.05)

    monkeypatch.setattr(ipopt_mod, "solve_ipopt", fake)
    r = solve_ipopt_gn_exact(object(), options={"max_wall_time": 10.0, "tol": 1e-6})
    assert [c[0] for c in calls] == ["gauss-newton", "exact"]
    assert calls[0][1]["max_wall_time"] == 10.0
    assert 9.0 < calls[1][1]["max_wall_time"] <= 10.0 - 0.05
    assert calls[1][1]["tol"] == 1e-6
    assert r.status == "Maximum_WallTime_Exceeded" and r.iterations == 6
