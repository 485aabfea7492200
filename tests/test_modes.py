"""Stability bounds (characterdesign.modes): the stiffness kernels along fixed vectors, the
lowest-eigenvalue rows of the design problem, and designs whose unconstrained optimum is an
unstable equilibrium."""

import numpy as np
import pytest

from characterdesign.actuators import ClampActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, stability
from characterdesign.materials import Material
from characterdesign.modes import (EigenvalueBound, LowestEigenvalue, extend_warm_start,
                                   start_eigen_slacks)
from characterdesign.problem import ProblemError, build_problem
from characterdesign.regularizers import MaterialWeights
from characterdesign.shapes import box3d, grid2d
from characterdesign.solvers import solve
from tests.conftest import lagrangian_hessian_taylor_rates


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("interpolation", ["linear", "geometric"])
def test_stiffness_along_a_vector_is_v_K_v(soft, stiff, rng, dim, interpolation):
    """The kernels' v^T K v equals the assembled stiffness's, for a gray layout, and their
    gradient in (x, rho) matches central differences of it."""
    mesh = grid2d(6, 2) if dim == 2 else box3d(2, 1, 1)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0 if dim == 2 else None,
                   interpolation=interpolation)
    x = mesh.vertices + 0.02 * rng.standard_normal(mesh.vertices.shape)
    rho = rng.uniform(0.2, 0.8, mesh.n_cells)
    for v in rng.standard_normal((3, fem.n_dof)):
        assert fem.mode_curvature(x, v, rho) == pytest.approx(
            v @ (fem.stiffness(x, rho) @ v), rel=1e-12)
    g = fem.mode_gradient(x, v, rho)
    dx, dr = rng.standard_normal(fem.n_dof), rng.standard_normal(mesh.n_cells)
    h = 1e-6
    fd = (fem.mode_curvature(x.ravel() + h * dx, v, rho + h * dr)
          - fem.mode_curvature(x.ravel() - h * dx, v, rho - h * dr)) / (2 * h)
    assert g @ np.concatenate([dx, dr]) == pytest.approx(fd, rel=1e-5)
    with pytest.raises(ValueError, match="a mode must be"):
        fem.mode_curvature(x, v[:-1], rho)


def _squeezed_bar(soft, strain=-0.01):
    """A slender clamped bar (80 x 2 mm) whose right clamp moves freely; the target is the
    straight bar squeezed by ``strain`` (5x Euler's clamped-clamped strain, 0.2 %): the
    design problem's optimum is that straight state, an unstable equilibrium."""
    mesh = grid2d(40, 2, 80.0, 2.0)
    fem = FemModel(mesh, soft, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    right = np.flatnonzero(np.isclose(V[:, 0], 80.0))
    target = (V * np.array([1.0 + strain, 1.0]))[None]
    terms = [TargetDistance(target, np.arange(len(V))),
             ClampActuators([left], fixed=True, block="base"), ClampActuators([right])]
    return fem, terms, target, np.concatenate([left, right])


def _two_materials(fem, soft):
    return FemModel(fem.mesh, soft, Material("s4", mu=4 * soft.mu, kappa=4 * soft.kappa),
                    unit="mm", thickness=5.0, interpolation="geometric")


def _stability_of(fem, res, clamped, rho=None):
    x = res.x[0]
    return stability(fem, Loading(prescribed_vertices=clamped, prescribed_positions=x[clamped]),
                     x, rho)


def _bounded(fem, terms, target, clamped, margin, extra=()):
    bound = EigenvalueBound({0: LowestEigenvalue(fem, clamped)}, {0: margin},
                            {0: 1e3 * margin})
    return build_problem(fem, [*terms, *extra, bound], n_poses=1, x_init=target)


def test_eigenvalue_row_derivatives(soft, rng):
    """The lowest-eigenvalue row: its value is forward.stability's eigenvalue; its Jacobian
    (v^T dK v) matches central differences with an error of order h^2 (exact: the lowest
    eigenvalue of the gray bar is simple); its Hessian is v^T d^2K v with v held fixed (the
    eigenvector's own derivative dropped), against central differences of v^T dK v. With the
    row's multiplier 0 the Lagrangian Hessian stays exact (Taylor rates 2)."""
    fem, terms, target, clamped = _squeezed_bar(soft)
    fem = _two_materials(fem, soft)
    P = _bounded(fem, terms, target, clamped, 1e-6, extra=[MaterialWeights(0.4)])
    assert P.n_mode_rows == 1 and P.n_constraints == fem.n_dof + 1
    z = start_eigen_slacks(P, P.z0)
    vals = P.unpack(z)
    st = stability(fem, Loading(prescribed_vertices=clamped,
                                prescribed_positions=vals["x"][0][clamped]),
                   vals["x"][0], vals["rho"])
    assert vals["eigen_slack"][0] == pytest.approx(max(st.lowest_eigenvalue, 1e-6), rel=1e-9)
    scale = 1e-3  # the row's scale
    assert P.constraints(z)[-1] * scale + vals["eigen_slack"][0] == pytest.approx(
        st.lowest_eigenvalue, rel=1e-9)
    _, J = P.functions["jac_g"](z)
    J = J.sparse()[-1]
    dz = rng.standard_normal(P.n_variables)
    dz[-1] = 0.0
    dz[P.lbz == P.ubz] = 0.0
    errs = []
    for h in (1e-5, 1e-6):
        fd = (P.constraints(z + h * dz)[-1] - P.constraints(z - h * dz)[-1]) / (2 * h)
        errs.append(abs((J @ dz)[0] - fd) / abs(fd))
    assert errs[1] < 1e-4 and errs[1] < 0.03 * errs[0], errs  # O(h^2)
    # the Hessian: the second derivatives of v^T K v with v held at the point's eigenvector
    # (the part it keeps), against central differences of provider.elastic_gradient
    lam = np.zeros(P.n_constraints)
    lam[-1] = 1.0
    H = P.functions["hess_lag"](z, 0.0, lam).sparse().toarray()  # upper triangle
    H = H + H.T - np.diag(H.diagonal())
    prov = P.terms[-1].providers[0]
    x, rho = vals["x"][0].ravel(), vals["rho"]
    v = prov(x, rho)[1]
    n_dof, off = fem.n_dof, P.blocks["rho"][0]
    idx = np.concatenate([np.arange(n_dof), off + np.arange(fem.mesh.n_cells)])
    dp = rng.standard_normal(idx.size)
    dz = np.zeros(P.n_variables)
    dz[idx] = dp / P.var_scale[idx]
    h = 1e-6
    fd = (prov.elastic_gradient(x + h * dp[:n_dof], rho + h * dp[n_dof:], v)
          - prov.elastic_gradient(x - h * dp[:n_dof], rho - h * dp[n_dof:], v)) / (2 * h)
    expected = P.var_scale[idx] * fd / scale  # the row is scaled by 1 / scale
    got = (H @ dz)[idx]
    assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()
    assert np.abs(H @ dz).max() == pytest.approx(np.abs(got).max())  # no other entries
    rates = lagrangian_hessian_taylor_rates(_without_last_multiplier(P), rng)
    assert np.all(np.abs(rates[-3:] - 2.0) < 0.1), rates


def _without_last_multiplier(P):
    """P whose hess_lag and jac_g ignore the last row's multiplier (a Taylor test draws
    random multipliers for every row): the last row's multiplier is set to 0 inside."""
    import casadi as ca
    import dataclasses

    f = dict(P.functions)
    z, sigma = ca.MX.sym("z", P.n_variables), ca.MX.sym("sigma")
    lam = ca.MX.sym("lam", P.n_constraints)
    mask = np.ones(P.n_constraints)
    mask[-1] = 0.0
    f["hess_lag"] = ca.Function("hess_lag", [z, sigma, lam],
                                [P.functions["hess_lag"](z, sigma, lam * ca.DM(mask))])
    g, J = P.functions["jac_g"](z)
    f["jac_g"] = ca.Function("jac_g", [z], [g * ca.DM(mask), J * ca.DM(mask)])
    return dataclasses.replace(P, functions=f)


def test_eigenvalue_bound_makes_the_optimum_stable(soft):
    """The squeezed bar's optimum is unstable; with its lowest eigenvalue bounded below by
    a margin the optimum is a stable equilibrium, on the bound (lowest eigenvalue = the
    margin), at a larger E_d: with one material the bar is squeezed less; with a gray rho
    free to change the solve finds a stable layout close to the target."""
    fem, terms, target, clamped = _squeezed_bar(soft)
    P = build_problem(fem, terms, n_poses=1, x_init=target)
    res = solve(P, "ipopt")
    assert res.success
    st = _stability_of(fem, res, clamped)
    assert not st.stable and st.lowest_eigenvalue < 0
    assert st.mode.shape == fem.mesh.vertices.shape
    assert np.linalg.norm(st.mode) == pytest.approx(1.0)
    assert np.all(st.mode[clamped] == 0)
    margin = 1e-6 * st.scale
    Pb = _bounded(fem, terms, res.x, clamped, margin)
    start = extend_warm_start(res, Pb)
    assert start.z.size == Pb.n_variables and start.multipliers.size == Pb.n_constraints
    assert start.values["eigen_slack"][0] == pytest.approx(margin)  # clipped to the bound
    rb = solve(Pb, "ipopt", warm_start=start)
    assert rb.success
    sb = _stability_of(fem, rb, clamped)
    assert sb.stable and sb.lowest_eigenvalue == pytest.approx(margin, rel=1e-3)
    assert rb.distance > 10 * res.distance
    fem2 = _two_materials(fem, soft)
    P2 = _bounded(fem2, terms, target, clamped, margin, extra=[MaterialWeights(0.5)])
    r2 = solve(P2, "ipopt", z0=start_eigen_slacks(P2, P2.z0))
    assert r2.success
    s2 = _stability_of(fem2, r2, clamped, r2.values["rho"])
    assert s2.stable and s2.lowest_eigenvalue >= margin * (1 - 1e-3)
    assert r2.distance < rb.distance


def test_bad_eigenvalue_bounds(soft):
    fem, terms, target, clamped = _squeezed_bar(soft)
    prov = LowestEigenvalue(fem, clamped)
    with pytest.raises(ProblemError, match="needs at least one pose"):
        EigenvalueBound({}, {}, {})
    with pytest.raises(ProblemError, match="needs a margin and a scale"):
        EigenvalueBound({0: prov}, {0: 0.0}, {0: 1.0})
    with pytest.raises(ProblemError, match="pose 2 of 1"):
        build_problem(fem, [*terms, EigenvalueBound({1: prov}, {1: 1e-3}, {1: 1.0})],
                      n_poses=1, x_init=target)
    P = _bounded(fem, terms, target, clamped, 1e-3)
    with pytest.raises(ValueError, match="stability rows|eigenvalue rows"):
        solve(P, "lbfgsb")
    with pytest.raises(ValueError, match="distinct integer indices"):
        LowestEigenvalue(fem, np.array([0, 0]))
    with pytest.raises(ValueError, match="distinct integer indices"):
        LowestEigenvalue(fem, np.array([fem.mesh.n_vertices]))
    with pytest.raises(ProblemError, match="0-based integers"):
        EigenvalueBound({1.0: prov}, {1.0: 1e-3}, {1.0: 1.0})
    with pytest.raises(ValueError, match="no eigen_slack block"):
        start_eigen_slacks(build_problem(fem, terms, n_poses=1, x_init=target), np.zeros(3))
    # an inverted state: the eigenvalue is not known (NaN), not an exception
    x = fem.mesh.vertices.copy()
    x[0] = x[1] + 5.0
    lam, v = prov(x.ravel(), np.zeros(fem.mesh.n_cells))
    assert np.isnan(lam) and v is None


def test_stage3_keeps_its_path_on_stable_equilibria(soft):
    """Stage 3 on the squeezed bar with two materials: the continuous optimum is the
    straight bar, an unstable equilibrium. With stability_bound that step is solved again
    with the lowest eigenvalue bounded; every usable step is then stable, the replaced
    solution is recorded with its negative eigenvalue, and the kept layout's pose is
    stable. Without it (the default) the continuous step is unstable."""
    from characterdesign.stages import Stage3Config, material_optimization, pose_stability

    fem, terms, target, clamped = _squeezed_bar(soft)
    fem = _two_materials(fem, soft)
    dist, *acts = terms
    cfg = dict(k_smooth=1e-3, max_outer=4, error_gate=False)
    st = material_optimization(fem, target, dist.points, acts,
                               Stage3Config(**cfg, stability_bound=True), x_init=target)
    assert st.bounded_poses == (1,)
    usable = [s for s in st.steps if "stable" in s]
    assert usable and all(s["stable"] for s in usable)
    replaced = [u for s in st.steps for u in s.get("unstable_solutions", [])]
    assert replaced and all(u["lowest_eigenvalue"] < 0 for u in replaced)
    assert all(s.get("bounded_poses") == [1] for s in usable)
    assert pose_stability(fem, acts, st.result.values, st.result.x, st.rho)[0].stable
    off = material_optimization(fem, target, dist.points, acts, Stage3Config(**cfg),
                                x_init=target)
    assert off.bounded_poses == () and all("unstable_solutions" not in s for s in off.steps)
    assert off.steps[0].get("stable") is False
