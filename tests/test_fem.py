"""FEM physics and derivatives: rest state, rigid invariance, patch test, uniaxial stretch,
Taylor tests of energy -> force -> stiffness, inverted elements."""

import numpy as np
import pytest
from scipy.optimize import brentq

from characterdesign.fem import FemModel
from characterdesign.materials import Material
from characterdesign.shapes import box3d, grid2d


def _rot(dim, rng):
    if dim == 2:
        a = rng.uniform(0, 2 * np.pi)
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("which", ["fem2d", "fem3d"])
def test_rest_state_is_stress_free(which, request, rng):
    fem = request.getfixturevalue(which)
    x = fem.mesh.vertices
    rho = rng.random(fem.mesh.n_cells)
    assert fem.energy(x, rho) == pytest.approx(0.0, abs=1e-15)
    assert np.max(np.abs(fem.grad(x, rho))) < 1e-12 * fem.force_scale


@pytest.mark.parametrize("which", ["fem2d", "fem3d"])
def test_rigid_motion_invariance(which, request, rng):
    fem = request.getfixturevalue(which)
    x = fem.mesh.vertices + 0.05 * rng.standard_normal(fem.mesh.vertices.shape)
    rho = rng.random(fem.mesh.n_cells)
    R = _rot(fem.dim, rng)
    t = rng.standard_normal(fem.dim) * 10
    xr = x @ R.T + t
    e, er = fem.energy(x, rho), fem.energy(xr, rho)
    assert er == pytest.approx(e, rel=1e-10)
    f = fem.grad(x, rho).reshape(-1, fem.dim)
    fr = fem.grad(xr, rho).reshape(-1, fem.dim)
    np.testing.assert_allclose(fr, f @ R.T, atol=1e-10 * np.abs(f).max())


@pytest.mark.parametrize("dim", [2, 3])
def test_patch_test_affine_deformation_has_no_interior_forces(dim, soft, stiff, rng):
    """Any affine map x = A X + b gives zero nodal force at every interior vertex."""
    mesh = grid2d(6, 6) if dim == 2 else box3d(3, 3, 3, (1.0, 1.0, 1.0))
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0 if dim == 2 else None)
    A = np.eye(dim) + 0.2 * rng.standard_normal((dim, dim))
    A *= np.sign(np.linalg.det(A))
    x = mesh.vertices @ A.T + 1.0
    f = fem.grad(x, rng.random(mesh.n_cells) * 0 + 0.4).reshape(-1, dim)
    interior = np.setdiff1d(np.arange(mesh.n_vertices), mesh.boundary_vertices)
    assert interior.size > 0
    assert np.max(np.abs(f[interior])) < 1e-10 * np.abs(f).max()


def test_uniaxial_stretch_2d_closed_form(soft):
    """2D incompressible plane stress: Psi = mu (l1^2 + l2^2 + 1/(l1 l2)^2 - 3).

    Traction-free sides need P22 = 2 mu (l2 - 1/(l1^2 l2^3)) = 0, i.e. l2 = l1^(-1/2); the
    end force is P11 H t with P11 = 2 mu (l1 - 1/(l1^3 l2^2)), in newtons for mm input.
    """
    L, H, t = 10.0, 2.0, 5.0
    fem = FemModel(grid2d(10, 4, L, H), soft, unit="mm", thickness=t)
    lam = 1.7
    lam2 = lam ** -0.5
    x = fem.mesh.vertices * np.array([lam, lam2])
    f = fem.grad(x).reshape(-1, 2)
    V = fem.mesh.vertices
    right = np.flatnonzero(np.isclose(V[:, 0], L))
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    mu = soft.mu
    P11 = 2 * mu * (lam - 1 / (lam**3 * lam2**2))
    expected = P11 * (H * 1e-3) * (t * 1e-3)
    assert f[right, 0].sum() == pytest.approx(expected, rel=1e-8)
    assert f[left, 0].sum() == pytest.approx(-expected, rel=1e-8)
    sides = np.setdiff1d(np.arange(len(V)), np.r_[left, right])
    assert np.max(np.abs(f[sides])) < 1e-8 * expected
    W = mu * (lam**2 + lam2**2 + 1 / (lam * lam2) ** 2 - 3) * L * H * t * 1e-9
    assert fem.energy(x) == pytest.approx(W, rel=1e-10)


def test_uniaxial_stretch_3d_closed_form(soft):
    """3D: Psi = mu (J^-2/3 I1 - 3) + kappa/2 (J - 1)^2 with F = diag(l, a, a); the lateral
    stretch a solves P22(l, a) = 0, then P11 is the end traction (forces in newtons)."""
    mu, kappa = soft.mu, soft.kappa
    size = (4.0, 1.0, 1.0)
    fem = FemModel(box3d(4, 2, 2, size), soft, unit="mm")
    lam = 1.5

    def P(l, a):
        J = l * a * a
        I1 = l * l + 2 * a * a
        c = J ** (-2 / 3)
        p11 = mu * c * (2 * l - 2 / 3 * I1 / l) + kappa * (J - 1) * a * a
        p22 = mu * c * (2 * a - 2 / 3 * I1 / a) + kappa * (J - 1) * l * a
        return p11, p22

    a = brentq(lambda a: P(lam, a)[1], 0.3, 1.2, xtol=1e-15)
    x = fem.mesh.vertices * np.array([lam, a, a])
    f = fem.grad(x).reshape(-1, 3)
    V = fem.mesh.vertices
    right = np.flatnonzero(np.isclose(V[:, 0], size[0]))
    expected = P(lam, a)[0] * size[1] * size[2] * 1e-6
    assert f[right, 0].sum() == pytest.approx(expected, rel=1e-8)
    lateral = np.flatnonzero(~np.isclose(V[:, 0], size[0]) & ~np.isclose(V[:, 0], 0))
    assert np.max(np.abs(f[lateral])) < 1e-8 * expected


def _taylor_rates(F, G, x, dx, hs):
    """Remainders |F(x + h dx) - F(x) - h G(x) dx| for halving h."""
    F0, G0 = F(x), G(x)
    return [np.max(np.abs(F(x + h * dx) - F0 - h * G0(dx) if callable(G0)
                          else F(x + h * dx) - F0 - h * (G0 @ dx))) for h in hs]


@pytest.mark.parametrize("which", ["fem2d", "fem3d"])
def test_taylor_energy_force_stiffness(which, request, rng):
    fem = request.getfixturevalue(which)
    x = (fem.mesh.vertices + 0.03 * rng.standard_normal(fem.mesh.vertices.shape)).ravel()
    rho = rng.uniform(0.1, 0.9, fem.mesh.n_cells)
    dx = rng.standard_normal(x.size)
    hs = 1e-2 / 2.0 ** np.arange(4)
    e = lambda z: np.array([fem.energy(z, rho) / fem.energy_to_joule])  # noqa: E731
    r1 = _taylor_rates(e, lambda z: fem.grad(z, rho)[None, :], x, dx, hs)
    r2 = _taylor_rates(lambda z: fem.grad(z, rho), lambda z: fem.stiffness(z, rho), x, dx, hs)
    for r in (r1, r2):
        rates = np.log2(np.array(r[:-1]) / np.array(r[1:]))
        assert np.all(rates > 1.8), rates


def test_material_interpolation_is_eq15(fem2d, rng):
    x = fem2d.mesh.vertices + 0.03 * rng.standard_normal(fem2d.mesh.vertices.shape)
    rho = rng.random(fem2d.mesh.n_cells)
    e0, e1 = fem2d.energy(x, 0.0), fem2d.energy(x, 1.0)
    # Element-wise linearity summed: the energy for a uniform rho is the interpolation.
    assert fem2d.energy(x, 0.3) == pytest.approx(0.3 * e1 + 0.7 * e0, rel=1e-12)
    assert e1 > e0 > 0
    # Per element: the energy is affine in each rho_e, so with the one-hot layouts
    # E(rho) = E(0) + sum_e rho_e (E(onehot_e) - E(0)); checked on a few elements.
    m = fem2d.mesh.n_cells
    some = rng.choice(m, size=5, replace=False)
    r = np.zeros(m)
    r[some] = rho[some]
    gain = [fem2d.energy(x, np.eye(m)[e]) - e0 for e in some]
    assert fem2d.energy(x, r) == pytest.approx(e0 + float(np.dot(rho[some], gain)), rel=1e-12)
    assert all(gk > 0 for gk in gain)  # each stiffened element adds energy


@pytest.mark.parametrize("dim", [2, 3])
def test_geometric_interpolation_ends_at_the_base_materials(dim, soft, stiff, rng):
    """Stage 3's default interpolation (eq. 15 with w = (c^rho - 1)/(c - 1)): rho = 0 is the
    soft material, rho = 1 the stiff one, and with every parameter of the stiff material c
    times the soft one's (here c = 4), rho = 1/2 is the soft energy times sqrt(c)."""
    from characterdesign.fem import interpolation_weight

    mesh = grid2d(6, 2) if dim == 2 else box3d(3, 1, 1)
    kw = {"unit": "mm", **({"thickness": 5.0} if dim == 2 else {})}
    geo = FemModel(mesh, soft, stiff, interpolation="geometric", **kw)
    lin = FemModel(mesh, soft, stiff, **kw)
    x = mesh.vertices + 0.05 * rng.standard_normal(mesh.vertices.shape)
    assert interpolation_weight(0.0, soft, stiff, "geometric") == 0.0
    assert interpolation_weight(1.0, soft, stiff, "geometric") == pytest.approx(1.0, abs=1e-15)
    e_soft, e_stiff = lin.energy(x, 0.0), lin.energy(x, 1.0)
    assert e_stiff == pytest.approx(4.0 * e_soft, rel=1e-12)
    assert geo.energy(x, 0.0) == pytest.approx(e_soft, rel=1e-12)
    assert geo.energy(x, 1.0) == pytest.approx(e_stiff, rel=1e-12)
    assert geo.energy(x, 0.5) == pytest.approx(2.0 * e_soft, rel=1e-12)
    np.testing.assert_allclose(geo.grad(x, 1.0), lin.grad(x, 1.0), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("which", ["fem2d", "fem3d"])
def test_inverted_element_gives_no_finite_energy(which, request):
    fem = request.getfixturevalue(which)
    x = fem.mesh.vertices.copy()
    c = fem.mesh.cells[0]
    x[c[0]] = x[c[1:]].mean(axis=0) * 2 - x[c[0]]  # reflect vertex 0 through the facet
    assert np.min(fem.jdet(x)) <= 0
    assert not np.isfinite(fem.energy(x))
    assert np.isnan(fem.grad(x)).any()
    assert np.isnan(fem.stiffness(x).data).any()


def test_bad_fem_inputs(soft):
    mesh = grid2d(2, 2)
    with pytest.raises(ValueError, match="thickness"):
        FemModel(mesh, soft, unit="mm")
    with pytest.raises(ValueError, match="unit"):
        FemModel(mesh, soft, unit="furlong", thickness=1.0)
    with pytest.raises(ValueError, match="mu"):
        Material("bad", mu=-1.0, kappa=1.0)


@pytest.fixture
def kernel_cache(tmp_path, monkeypatch):
    """A fresh kernel cache folder and no in-process memo of built kernels."""
    from characterdesign import codegen, fem as fem_module

    monkeypatch.setenv("CHARACTERDESIGN_CACHE", str(tmp_path / "cache"))
    fem_module._element_kernels.cache_clear()
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_warned", set())
    yield tmp_path / "cache" / "kernels"
    fem_module._element_kernels.cache_clear()


@pytest.mark.parametrize("dim,interpolation", [(2, "linear"), (3, "geometric")])
def test_compiled_kernels_agree_with_the_virtual_machine(dim, interpolation, soft, stiff, rng,
                                                         kernel_cache):
    from characterdesign.codegen import _compiler

    if _compiler() is None:  # the same lookup as the library's (CC, cc, gcc)
        pytest.skip("no C compiler on this machine (CI has one, so this runs there)")
    mesh = grid2d(5, 3) if dim == 2 else box3d(3, 2, 2, (1.0, 1.0, 1.0))
    kw = dict(unit="mm", thickness=5.0 if dim == 2 else None, interpolation=interpolation)
    vm = FemModel(mesh, soft, stiff, compiled=False, **kw)
    cc = FemModel(mesh, soft, stiff, compiled=True, **kw)
    assert not vm.kernels.is_compiled and cc.kernels.is_compiled
    assert len(list(kernel_cache.glob("kernels_*.so"))) == 1
    x = mesh.vertices + 0.05 * rng.standard_normal(mesh.vertices.shape)
    rho = rng.random(mesh.n_cells)
    assert cc.energy(x, rho) == pytest.approx(vm.energy(x, rho), rel=1e-13)
    np.testing.assert_allclose(cc.grad(x, rho), vm.grad(x, rho), rtol=0,
                               atol=1e-13 * np.abs(vm.grad(x, rho)).max())
    Kv, Kc = vm.stiffness(x, rho), cc.stiffness(x, rho)
    assert abs(Kv - Kc).max() <= 1e-13 * abs(Kv).max()
    # The multiplier-weighted third derivatives (exact Lagrangian Hessian) as well.
    xe = x[mesh.cells[0]].ravel()
    geo = np.asarray(vm.geo[:, 0]).ravel()
    lam = rng.standard_normal(xe.size)
    hv = np.asarray(vm.kernels.hess_lag(xe, geo, rho[0], lam))
    hc = np.asarray(cc.kernels.hess_lag(xe, geo, rho[0], lam))
    np.testing.assert_allclose(hc, hv, rtol=0, atol=1e-13 * np.abs(hv).max())
    assert np.isnan(cc.grad(np.where(np.arange(mesh.n_vertices)[:, None] == mesh.cells[0][0],
                                     x[mesh.cells[0][1:]].mean(0) * 2 - x, x))).any()
    # A second model with the same materials reuses the library (nothing compiled again).
    from characterdesign import fem as fem_module

    fem_module._element_kernels.cache_clear()
    again = FemModel(mesh, soft, stiff, compiled=True, **kw)
    assert again.kernels.is_compiled
    assert len(list(kernel_cache.glob("kernels_*.so"))) == 1


def test_compiled_kernels_fall_back_without_a_compiler(soft, stiff, monkeypatch, caplog,
                                                       kernel_cache):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with caplog.at_level("WARNING", logger="characterdesign.codegen"):
        fem = FemModel(grid2d(3, 2), soft, stiff, unit="mm", thickness=5.0, compiled=True)
    assert not fem.kernels.is_compiled
    assert "no C compiler" in caplog.text
    assert fem.energy(fem.mesh.vertices * 1.1) > 0
    monkeypatch.setenv("CHARACTERDESIGN_COMPILE", "sometimes")
    with pytest.raises(ValueError, match="CHARACTERDESIGN_COMPILE"):
        FemModel(grid2d(3, 2), soft, stiff, unit="mm", thickness=5.0)


def test_cc_may_hold_arguments(monkeypatch):
    """CC="ccache gcc" or "gcc -O0" names a command with arguments (it was looked up whole,
    and taken for a missing compiler)."""
    import shutil

    from characterdesign.codegen import _compiler

    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("CC", f"{gcc} -O0")
    assert _compiler() == [gcc, "-O0"]
    monkeypatch.setenv("CC", "/nonexistent/cc -O0")
    assert _compiler() is None


def test_pose_weights_are_checked():
    from characterdesign.actuators import TargetDistance
    from characterdesign.problem import ProblemError

    T = np.zeros((2, 3, 2))
    TargetDistance(T, np.arange(3), pose_weights=[1.0, 2.0])
    for bad in ([1.0, 2.0, 99.0], [-1.0, 1.0], [1.0], [np.nan, 1.0]):
        with pytest.raises(ProblemError, match="pose_weights"):
            TargetDistance(T, np.arange(3), pose_weights=bad)


def test_table1_errors_and_weighted_distance_by_hand(fem2d):
    """Table 1's metric on known offsets (3, 4 and 5 mm: max 5, mean 4, not the RMS), and
    eq. 3's E_d with pose weights [1, 2]: 1/2 (|d_0|^2 + 2 |d_1|^2), as the built problem
    evaluates it."""
    from characterdesign.actuators import PinActuators, TargetDistance
    from characterdesign.problem import build_problem

    X = fem2d.mesh.vertices
    pts = np.array([0, 5, 9])
    off = np.array([[3.0, 0.0], [0.0, 4.0], [3.0, 4.0]])
    T = np.stack([X[pts] + off, X[pts] - 0.5 * off])
    td = TargetDistance(T, pts, pose_weights=[1.0, 2.0])
    x = np.stack([X, X])
    np.testing.assert_allclose(td.pose_errors(x), [[5.0, 4.0], [2.5, 2.0]], rtol=1e-12)
    P = build_problem(fem2d, [td, PinActuators(pts)], n_poses=2, x_init=x)
    d0, d1 = (off**2).sum(), (0.25 * off**2).sum()
    assert P.distance_objective(P.pack(x)) == pytest.approx(0.5 * (d0 + 2.0 * d1), rel=1e-12)


def test_compiled_gradient_kernel_is_differentiable_and_solves_the_same(soft, stiff, rng,
                                                                       kernel_cache):
    """The compiled element gradient carries its compiled Jacobian: an expression built from
    it differentiates to the virtual machine's derivative, and IPOPT (whose nlpsol
    differentiates the equilibrium rows when it is created) takes the same path."""
    import casadi as ca

    from characterdesign.actuators import PinActuators, TargetDistance
    from characterdesign.codegen import _compiler
    from characterdesign.problem import build_problem
    from characterdesign.solvers import solve

    if _compiler() is None:
        pytest.skip("no C compiler on this machine (CI has one, so this runs there)")
    mesh = grid2d(6, 3)
    vm = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0, compiled=False)
    cc = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0, compiled=True)
    assert cc.kernels.grad.is_a("External") and not vm.kernels.grad.is_a("External")
    x = ca.MX.sym("x", vm.n_dof)
    rho = ca.DM(rng.random(mesh.n_cells))
    x0 = (mesh.vertices + 0.03 * rng.standard_normal(mesh.vertices.shape)).ravel()
    jac = {name: np.asarray(ca.Function("j", [x], [ca.jacobian(f.grad_expr(x, rho), x)])(x0))
           for name, f in (("vm", vm), ("cc", cc))}
    np.testing.assert_allclose(jac["cc"], jac["vm"], rtol=0,
                               atol=1e-13 * np.abs(jac["vm"]).max())
    # The compiled energy differentiates too: its gradient is the force kernel's value.
    ge = np.asarray(ca.Function("ge", [x], [ca.gradient(cc.energy_expr(x, rho), x)])(x0)).ravel()
    gk = np.asarray(ca.Function("gk", [x], [cc.grad_expr(x, rho)])(x0)).ravel()
    np.testing.assert_allclose(ge, gk, rtol=0, atol=1e-12 * np.abs(gk).max())
    # One pinned pose: the same IPOPT solve with either kernel set.
    targets = (mesh.vertices + np.c_[np.zeros(mesh.n_vertices), 0.02 * mesh.vertices[:, 0] ** 2]
               )[None]
    pins = np.flatnonzero(mesh.vertices[:, 0] > mesh.vertices[:, 0].max() - 1e-9)
    fixed = np.flatnonzero(mesh.vertices[:, 0] < 1e-9)
    from characterdesign.actuators import ClampActuators

    out = {}
    for name, f in (("vm", vm), ("cc", cc)):
        prob = build_problem(f, [TargetDistance(targets, np.arange(mesh.n_vertices)),
                                 PinActuators(pins), ClampActuators([fixed], fixed=True)],
                             n_poses=1)
        out[name] = solve(prob, "ipopt")
    assert out["cc"].success and out["vm"].success
    assert out["cc"].iterations == out["vm"].iterations
    assert out["cc"].objective == pytest.approx(out["vm"].objective, rel=1e-10)


@pytest.mark.parametrize("compiled", [False, True])
def test_numeric_functions_are_thread_safe_and_survive_pickling(compiled, soft, stiff, rng,
                                                                kernel_cache):
    """The numeric FEM functions evaluate into per-thread buffers: concurrent calls from
    several threads, and a pickled copy, give the plain casadi calls' values."""
    import pickle
    from concurrent.futures import ThreadPoolExecutor

    from characterdesign.codegen import _compiler

    if compiled and _compiler() is None:
        pytest.skip("no C compiler on this machine (CI has one, so this runs there)")
    fem2d = FemModel(grid2d(12, 3), soft, stiff, unit="mm", thickness=5.0, compiled=compiled)
    assert fem2d.kernels.is_compiled == compiled
    V = fem2d.mesh.vertices
    xs = [V + 0.02 * rng.standard_normal(V.shape) for _ in range(8)]
    rho = rng.random(fem2d.mesh.n_cells)
    fns = fem2d.functions

    def plain(x):
        return (float(fns["energy"](x.ravel(), rho)),
                np.asarray(fns["grad"](x.ravel(), rho)).ravel(),
                np.asarray(fns["stiffness"](x.ravel(), rho).sparse().toarray()),
                np.asarray(fns["jdet"](x.ravel())).ravel())

    def buffered(f, x):
        return f.energy(x, rho), f.grad(x, rho), f.stiffness(x, rho).toarray(), f.jdet(x)

    want = [plain(x) for x in xs]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda x: buffered(fem2d, x), xs * 5))
    copy = pickle.loads(pickle.dumps(fem2d))
    got += [buffered(copy, x) for x in xs]
    for k, g in enumerate(got):
        w = want[k % len(xs)]
        assert g[0] == w[0]
        for a, b in zip(g[1:], w[1:]):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="positions of shape"):
        fem2d.grad(V[:-1], rho)
    with pytest.raises(ValueError, match="positions of shape"):
        fem2d.energy(V.T, rho)  # the right size, transposed


@pytest.mark.parametrize("upper", [False, True])
def test_triplet_assembler_sums_duplicates_into_one_reused_function(upper, rng):
    """TripletAssembler sums repeated (row, col) triplets with their weights (upper: only
    row <= col kept), the same through its symbolic call (one casadi Function per assembler,
    made at the first call and reused) as through the plain product with its scatter and
    through scipy."""
    import casadi as ca
    import scipy.sparse as sp

    from characterdesign.fem import TripletAssembler

    n, t = 7, 60
    rows, cols = rng.integers(0, n, t), rng.integers(0, n, t)
    w = rng.uniform(0.5, 2.0, t)
    vals = rng.standard_normal(t)
    asm = TripletAssembler(rows, cols, (n, n), upper=upper, weights=w)
    keep = rows <= cols if upper else np.ones(t, bool)
    ref = sp.coo_matrix((w[keep] * vals[keep], (rows[keep], cols[keep])), shape=(n, n)).toarray()
    v = ca.MX.sym("v", t)
    first = asm(v)
    fn = asm._fn
    second = asm(v)
    assert asm._fn is fn and first.sparsity() == second.sparsity() == asm.sparsity
    F = ca.Function("F", [v], [second])
    plain = ca.Function("P", [v], [ca.MX(asm.sparsity, ca.mtimes(asm.scatter, v))])
    got = np.asarray(F(vals))
    np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-14)
    assert np.array_equal(got, np.asarray(plain(vals)))  # the same product, bit for bit
    np.testing.assert_allclose(asm.numeric(vals).toarray(), ref, rtol=1e-14, atol=1e-14)
