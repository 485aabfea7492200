"""Stage 2: IMLS field (eq. 8), kernel force distribution (eq. 10), sliding pins (eq. 9-11)."""

import numpy as np
import pytest

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.materials import get_material
from characterdesign.problem import build_problem
from characterdesign.shapes import box3d, grid2d
from characterdesign.sliding import SlidingPins, imls_field, kernel_weights, support_radius
from characterdesign.solvers import solve
from characterdesign.stages import Stage2Config, actuator_locations
from tests.conftest import lagrangian_hessian_taylor_rates


@pytest.mark.parametrize("mesh", [grid2d(20, 3, 40.0, 6.0), box3d(10, 7, 10, (20.0, 14.0, 20.0))],
                         ids=["2d", "3d"])
def test_imls_is_zero_on_the_surface_and_grows_along_the_normal(mesh, rng):
    B = mesh.boundary_vertices
    # Points on flat faces away from edges: the top face y = max.
    top = B[np.isclose(mesh.vertices[B, 1], mesh.vertices[:, 1].max())]
    h = support_radius(mesh)
    far = np.all([(mesh.vertices[top, k] > h) & (mesh.vertices[top, k] < mesh.vertices[:, k].max() - h)
                  for k in [0] + ([2] if mesh.dim == 3 else [])], axis=0)
    inner = top[far]
    assert inner.size > 0
    P = mesh.vertices[inner]
    n = np.zeros(mesh.dim)
    n[1] = 1.0
    np.testing.assert_allclose(imls_field(mesh, P), 0.0, atol=1e-12)
    for t in (0.2, 0.5, 1.0):
        np.testing.assert_allclose(imls_field(mesh, P + t * n), t, rtol=1e-9)
        np.testing.assert_allclose(imls_field(mesh, P - t * n), -t, rtol=1e-9)


def test_kernel_distribution_sums_to_the_force(rng):
    mesh = grid2d(20, 3, 40.0, 6.0)
    for _ in range(5):
        p = np.array([rng.uniform(5, 35), 6.0])
        idx, w = kernel_weights(mesh, p)
        assert np.all(w > 0) and w.sum() == pytest.approx(1.0, abs=1e-14)
        q = rng.standard_normal(2)
        np.testing.assert_allclose((w[:, None] * q).sum(axis=0), q, atol=1e-14)
        # the weighted point of the rest vertices stays near p (smooth, local)
        assert np.linalg.norm(w @ mesh.vertices[idx] - p) < support_radius(mesh)
        # eq. 10's kernel: w_k proportional to (1 - r_k^2 / h^2)^4
        h = support_radius(mesh)
        r2 = ((mesh.vertices[idx] - p) ** 2).sum(axis=1)
        phi = (1 - r2 / h**2) ** 4
        np.testing.assert_allclose(w, phi / phi.sum(), rtol=1e-12)
    # Mid-edge (x = 21, between the vertices at 20 and 22): the two nearest get equal weights.
    idx, w = kernel_weights(mesh, np.array([21.0, 6.0]))
    near = np.argsort(np.abs(mesh.vertices[idx, 0] - 21.0))[:2]
    assert w[near[0]] == pytest.approx(w[near[1]], rel=1e-12) and w[near].min() == w.max()


def test_the_problems_sliding_force_is_eq10s_kernel_distribution(rng):
    """The force the built problem applies for a sliding pin (its 'slide' contribution, a
    function of the location and the force) is eq. 10's: q times kernel_weights at that
    location, on the same vertices, the weights summing to 1 (the numeric kernel_weights alone
    was tested before, not the symbolic one the NLP uses)."""
    from characterdesign.problem import BuildContext

    mesh = grid2d(20, 3, 40.0, 6.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    locs = np.array([[12.3, 6.0], [40.0, 2.7]])
    pins = SlidingPins(locs, np.zeros((1, 2, 2)))
    ctx = BuildContext(fem, 1, mesh.vertices[None])
    for blk in pins.blocks(ctx):
        ctx._add_block(blk)
    slides = [c for c in pins.contributions(ctx) if c.kind == "force"]
    assert len(slides) == 2
    for c in slides:
        j = int(c.label.split()[2].split("[")[0])
        for loc in (locs[j], locs[j] + [0.4, -0.3]):  # at and off the rest location
            q = rng.standard_normal(2)
            F = np.asarray(c.function(np.concatenate([loc, q]))).reshape(-1, 2)
            verts = c.rows.reshape(-1, 2)[:, 0] // 2
            idx, w = kernel_weights(mesh, loc)
            want = np.zeros((verts.size, 2))
            pos = {v: k for k, v in enumerate(verts)}
            assert set(idx) <= set(pos)
            for v, wk in zip(idx, w):
                want[pos[v]] = wk * q
            np.testing.assert_allclose(F, want, rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(F.sum(axis=0), q, rtol=1e-12)


def _planted(point):
    mesh = grid2d(20, 3, 40.0, 6.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    idx, w = kernel_weights(mesh, point)
    f = np.zeros_like(V)
    f[idx] = np.outer(w, [0.1, 0.3]) * fem.force_scale
    X = simulate(fem, Loading(forces=f, prescribed_vertices=left,
                              prescribed_positions=V[left])).x[None]
    return fem, X, left


def _pin_between_vertices():
    """Targets from a force at p, a point inside a boundary edge (x = 21, between vertices at
    20 and 22), and the solve with the pin at the vertex nearest to it."""
    p = np.array([21.0, 6.0])
    fem, X, left = _planted(p)
    mesh = fem.mesh
    B = mesh.boundary_vertices
    start = int(B[np.argmin(np.linalg.norm(mesh.vertices[B] - [20.0, 6.0], axis=1))])
    terms = [TargetDistance(X[:, B], B), PinActuators([start]), ClampActuators([left])]
    r1 = solve(build_problem(fem, terms, n_poses=1), "ipopt-gn")
    return p, fem, X, left, mesh, B, start, r1


def test_stage2_moves_a_pin_between_vertices():
    """The pin starts at the vertex nearest to the planted point and slides to it."""
    p, fem, X, left, mesh, B, start, r1 = _pin_between_vertices()
    e1 = np.linalg.norm(r1.x[0, B] - X[0, B], axis=1).max()
    st = actuator_locations(fem, X[:, B], B, mesh.vertices[[start]],
                            r1.values["pin_forces"].reshape(1, 1, 2), Stage2Config(),
                            other_terms=[ClampActuators([left])], x_init=r1.x,
                            start_distance=r1.distance)
    assert st.accepted and st.result.success
    h_edge = mesh.boundary_edge_length
    assert np.linalg.norm(st.locations[0] - p) < 0.1 * h_edge
    e2 = np.linalg.norm(st.result.x[0, B] - X[0, B], axis=1).max()
    assert e2 <= 0.1 * e1, (e1, e2)


def test_rounds_whose_solve_failed_do_not_count(monkeypatch):
    """Every round capped at 2 IPOPT iterations (so none converges): the stage keeps the
    start layout, says why, and does not fail on a start given by positions only."""
    import characterdesign.stages as stages_mod

    p, fem, X, left, mesh, B, start, r1 = _pin_between_vertices()
    real = stages_mod.solve
    monkeypatch.setattr(stages_mod, "solve",
                        lambda prob, name, **kw: real(prob, name, max_iter=2, **kw))
    for start_distance, start_x in ((r1.distance, r1.x), (None, r1.x), (None, None)):
        st = actuator_locations(fem, X[:, B], B, mesh.vertices[[start]],
                                r1.values["pin_forces"].reshape(1, 1, 2), Stage2Config(),
                                other_terms=[ClampActuators([left])], x_init=r1.x,
                                start_distance=start_distance, start_x=start_x)
        assert not st.accepted
        assert "no round converged" in st.status and "did not converge" in st.status


def test_move_factor_bounds_each_rounds_move():
    """move_factor sets how far a pin may move per round (a box of half-width move_factor x
    h): with 0.1 no round moves it further, and it still reaches the planted point in more
    rounds."""
    from characterdesign.sliding import support_radius

    with pytest.raises(ValueError, match="move_factor"):
        Stage2Config(move_factor=0.0)
    p, fem, X, left, mesh, B, start, r1 = _pin_between_vertices()
    h = support_radius(mesh)
    cfg = Stage2Config(move_factor=0.1, min_decrease=0.0)
    st = actuator_locations(fem, X[:, B], B, mesh.vertices[[start]],
                            r1.values["pin_forces"].reshape(1, 1, 2), cfg,
                            other_terms=[ClampActuators([left])], x_init=r1.x,
                            start_distance=r1.distance)
    assert len(st.rounds) >= 2
    assert max(r["max_move"] for r in st.rounds) <= 0.1 * h * np.sqrt(2) * (1 + 1e-9)
    assert np.linalg.norm(st.locations[0] - p) < 0.1 * mesh.boundary_edge_length
    assert "max_rounds" not in st.status  # it settled before the limit
    # Cut at 2 rounds while still sliding at the move limit: the status says so.
    short = actuator_locations(fem, X[:, B], B, mesh.vertices[[start]],
                               r1.values["pin_forces"].reshape(1, 1, 2),
                               Stage2Config(move_factor=0.1, min_decrease=0.0, max_rounds=2),
                               other_terms=[ClampActuators([left])], x_init=r1.x,
                               start_distance=r1.distance)
    assert len(short.rounds) == 2 and short.accepted
    assert "stopped at max_rounds (2) before the locations settled" in short.status
    assert f"limit {0.1 * h:.3g} per round" in short.status
    assert "raise [stage2].max_rounds" in short.status


def test_sliding_pin_terms_derivatives(rng):
    fem, X, left = _planted(np.array([21.0, 6.0]))
    mesh = fem.mesh
    B = mesh.boundary_vertices
    locs = np.array([[19.3, 6.0], [24.0, 6.0]])
    sp_ = SlidingPins(locs, 0.05 * fem.force_scale * rng.standard_normal((2, 2, 2)), k_rep=5.0,
                      eps_rep=6.0)
    X2 = np.concatenate([X, X + 0.1])  # two poses: their pin terms share one Function
    P = build_problem(fem, [TargetDistance(X2[:, B] + 0.2, B), sp_, ClampActuators([left])],
                      n_poses=2, x_init=X2)
    rates = lagrangian_hessian_taylor_rates(P, rng, z_noise=1e-4, step=1e-3)
    assert np.all(rates > 1.8), rates


def test_pin_off_the_surface_is_an_error():
    fem, X, left = _planted(np.array([21.0, 6.0]))
    B = fem.mesh.boundary_vertices
    far = SlidingPins(np.array([[21.0, 40.0]]), np.zeros((1, 1, 2)))
    from characterdesign.problem import ProblemError

    with pytest.raises(ProblemError, match="not within"):
        build_problem(fem, [TargetDistance(X[:, B], B), far], n_poses=1)


def test_pipeline_locations_stage_on_bar2d(tmp_path):
    """bar2d's 4 hand-placed pins slide (stage 2); E_d never grows, and the re-simulation
    holding the pins' kernel-weighted points reproduces the optimizer's poses."""
    from pathlib import Path

    from characterdesign.io import load_model
    from characterdesign.pipeline import design_model

    model = load_model(Path(__file__).resolve().parents[1] / "models" / "bar2d")
    run = design_model(model, stages=["actuation", "locations"])
    first, second = run.stages
    assert second.name == "locations" and second.details.accepted
    assert second.result.distance <= first.result.distance
    assert max(e["max"] for e in second.errors) < max(e["max"] for e in first.errors)
    assert second.resim["ok"], second.resim


def test_planted_strings_recovered():
    """Targets from known string tensions and anchors on a ring (a tower, base fixed); the
    strings start at the nearest vertices with anchors 9 degrees off and half the tensions."""
    from characterdesign.forward import StringLoad
    from characterdesign.sliding import SlidingStrings

    mesh = grid2d(4, 20, 8.0, 40.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    base = np.flatnonzero(np.isclose(V[:, 1], 0))
    c, R = np.array([4.0, 20.0]), 40.0
    L_true = np.array([[0.0, 35.0], [8.0, 29.0]])
    ang = np.deg2rad([170.0, 10.0])
    A_true = c + R * np.c_[np.cos(ang), np.sin(ang)]
    K_true = np.array([[0.3, 0.05], [0.02, 0.25]]) * fem.force_scale
    X = []
    for i in range(2):
        loads = [StringLoad(*kernel_weights(mesh, L_true[j]), A_true[j], K_true[i, j])
                 for j in range(2)]
        X.append(simulate(fem, Loading(prescribed_vertices=base, prescribed_positions=V[base],
                                       strings=loads)).x)
    X = np.array(X)
    l0 = np.array([V[B][np.argmin(np.linalg.norm(V[B] - p, axis=1))] for p in L_true])
    a0 = c + R * np.c_[np.cos(ang + 0.15), np.sin(ang + 0.15)]
    ss = SlidingStrings(l0, a0, 0.5 * K_true, centre=c, radius=R, k_dir=0.0)
    P = build_problem(fem, [TargetDistance(X[:, B], B), ss, ClampActuators([base], fixed=True)],
                      n_poses=2, x_init=X)
    for solver in ("ipopt-gn", "ipopt"):
        r = solve(P, solver)
        assert r.success, r.status
        loc, anc, ten = ss.values_of(r.values, 2, 2)
        assert np.all(ten >= 0)
        np.testing.assert_allclose(np.linalg.norm(anc - c, axis=1), R, rtol=1e-6)
        assert np.linalg.norm(r.x[:, B] - X[:, B], axis=2).max() < 1e-4 * mesh.bbox_size
        np.testing.assert_allclose(loc, L_true, atol=1e-3)
        np.testing.assert_allclose(ten, K_true, rtol=1e-3)


def test_planted_strings_recovered_3d():
    """3D: a 6 x 6 x 24 mm column, base fixed, two strings to anchors on a horizontal ring
    (plane normal z) above it; targets from known tensions and anchors, recovered from anchors
    10 degrees off and half the tensions (attachment points at vertices)."""
    from characterdesign.forward import StringLoad
    from characterdesign.sliding import SlidingStrings

    mesh = box3d(2, 2, 8, (6.0, 6.0, 24.0))
    fem = FemModel(mesh, get_material("silicone"), unit="mm")
    V, B = mesh.vertices, mesh.boundary_vertices
    base = np.flatnonzero(np.isclose(V[:, 2], 0))
    c, R, m = np.array([3.0, 3.0, 30.0]), 30.0, np.array([0.0, 0.0, 1.0])
    L_true = np.array([[0.0, 3.0, 21.0], [6.0, 3.0, 18.0]])
    ang = np.deg2rad([160.0, 20.0])
    A_true = c + R * np.c_[np.cos(ang), np.sin(ang), np.zeros(2)]
    K_true = np.array([[0.05, 0.01], [0.005, 0.04]]) * fem.force_scale
    X = []
    for i in range(2):
        loads = [StringLoad(*kernel_weights(mesh, L_true[j]), A_true[j], K_true[i, j])
                 for j in range(2)]
        X.append(simulate(fem, Loading(prescribed_vertices=base, prescribed_positions=V[base],
                                       strings=loads)).x)
    X = np.array(X)
    assert np.linalg.norm(X - V, axis=2).max() > 1.0  # the strings do move the column
    a0 = c + R * np.c_[np.cos(ang + 0.17), np.sin(ang + 0.17), np.zeros(2)]
    ss = SlidingStrings(L_true, a0, 0.5 * K_true, centre=c, radius=R, plane_normal=m,
                        k_dir=0.0, fixed_locations=True)
    P = build_problem(fem, [TargetDistance(X[:, B], B), ss, ClampActuators([base], fixed=True)],
                      n_poses=2, x_init=X)
    r = solve(P, "ipopt")
    assert r.success, r.status
    loc, anc, ten = ss.values_of(r.values, 2, 3)
    assert np.all(ten >= 0)
    np.testing.assert_allclose(np.linalg.norm((anc - c)[:, :2], axis=1), R, rtol=1e-6)
    np.testing.assert_allclose((anc - c)[:, 2], 0.0, atol=1e-6 * R)
    assert np.linalg.norm(r.x[:, B] - X[:, B], axis=2).max() < 1e-4 * mesh.bbox_size
    np.testing.assert_allclose(ten, K_true, rtol=1e-3, atol=1e-6 * fem.force_scale)


def test_string_terms_derivatives(rng):
    from characterdesign.sliding import SlidingStrings

    mesh = grid2d(4, 10, 8.0, 20.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    base = np.flatnonzero(np.isclose(V[:, 1], 0))
    ss = SlidingStrings(np.array([[0.0, 17.0], [8.0, 13.0]]),
                        np.array([[-20.0, 25.0], [28.0, 18.0]]),
                        np.full((2, 2), 0.1 * fem.force_scale), centre=[4.0, 10.0],
                        radius=26.0, k_dir=1e-2, k_rep=1.0, eps_rep=6.0)
    # Two poses: both poses' string terms share one casadi Function, differentiated once.
    T = V[B] + 0.3 * rng.standard_normal((2, B.size, 2))
    P = build_problem(fem, [TargetDistance(T, B), ss, ClampActuators([base], fixed=True)],
                      n_poses=2)
    rates = lagrangian_hessian_taylor_rates(P, rng, z_noise=1e-4, step=1e-3)
    assert np.all(rates > 1.8), rates


def test_shared_functions_build_the_same_problem(rng, monkeypatch):
    """Contributions that share a casadi Function (one per pose, per string pair) are
    differentiated once per build; the NLP functions are the same as with each contribution
    differentiated on its own."""
    import characterdesign.problem as problem
    from characterdesign.sliding import SlidingStrings

    mesh = grid2d(4, 10, 8.0, 20.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    base = np.flatnonzero(np.isclose(V[:, 1], 0))
    top = np.flatnonzero(np.isclose(V[:, 1], 20.0))

    def build():
        ss = SlidingStrings(np.array([[0.0, 17.0], [8.0, 13.0]]),
                            np.array([[-20.0, 25.0], [28.0, 18.0]]),
                            np.full((3, 2), 0.1 * fem.force_scale), centre=[4.0, 10.0],
                            radius=26.0, k_dir=1e-2, k_rep=1.0, eps_rep=6.0)
        T = V[B] + 0.3 * np.random.default_rng(3).standard_normal((3, B.size, 2))
        return build_problem(fem, [TargetDistance(T, B), ss, PinActuators(top[[0, -1]]),
                                   ClampActuators([base])], n_poses=3)

    shared = build()
    monkeypatch.setattr(problem, "_SHARE_FUNCTIONS", False)
    alone = build()
    assert shared.n_variables == alone.n_variables
    z = shared.z0 + 1e-3 * rng.standard_normal(shared.n_variables)
    lam = rng.standard_normal(shared.n_constraints)
    for name, args in (("f", (z,)), ("g", (z,)), ("jac_g", (z,)), ("hess_lag", (z, 1.0, lam))):
        for a, b in zip(shared.functions[name].call(list(args)),
                        alone.functions[name].call(list(args))):
            assert a.sparsity() == b.sparsity(), name
            np.testing.assert_array_equal(np.asarray(a.nonzeros()), np.asarray(b.nonzeros()))


def test_rounds_stop_on_a_small_or_forecast_small_gain():
    """Stage 2's stop rule on objective sequences: a gain below min_decrease stops, and so does
    a geometric decay whose next gain is forecast below it; rising or steady gains go on."""
    from characterdesign.stages import _small_gain

    def rounds(objs):
        return [{"objective": o} for o in objs]

    assert not _small_gain(rounds([1.0]), 0.02)
    assert _small_gain(rounds([1.0, 0.99]), 0.02)  # 1 % gain
    assert not _small_gain(rounds([1.0, 0.9]), 0.02)
    # grampolo3d's gains 30, 22, 11, 3.9 %: forecast 1.4 % after the fourth
    objs = [0.06876, 0.04834, 0.03757, 0.03348, 0.03219]
    assert [_small_gain(rounds(objs[:k]), 0.02) for k in range(2, 6)] == [False] * 3 + [True]
    assert not _small_gain(rounds([1.0, 0.9, 0.81, 0.729]), 0.02)  # steady 10 % gains
    assert not _small_gain(rounds([1.0, 0.97, 0.9]), 0.02)  # growing gains
    assert not _small_gain(rounds([1.0, 0.9, 0.8]), 0.0)  # 0 disables the rule


@pytest.mark.parametrize("mesh", [grid2d(20, 3, 40.0, 6.0), box3d(10, 7, 10, (20.0, 14.0, 20.0))],
                         ids=["2d", "3d"])
def test_neighbourhood_covers_the_kernel_at_every_reachable_location(mesh):
    """A pin's location may reach any corner of its box l0 +- move; the neighbourhood holds
    every vertex of the kernel there, so the problem's eq. 10 weights are the full kernel's."""
    import itertools

    B = mesh.boundary_vertices
    l0 = mesh.vertices[B[len(B) // 3]]
    pins = SlidingPins(l0[None], np.zeros((1, 1, mesh.dim)))
    h, move, _ = pins._params(mesh)
    nb = set(pins.neighbourhoods(mesh)[0].tolist())
    for signs in itertools.product((-1.0, 1.0), repeat=mesh.dim):
        corner = l0 + move * np.array(signs)
        idx, w = kernel_weights(mesh, corner, h)
        assert set(idx[w > 0].tolist()) <= nb


def test_round_gate_keeps_the_best_round_that_worsens_no_pose():
    """A round counts only if its E_d and every pose's max and mean error stay at or below
    the start's; the counting round of lowest E_d is kept."""
    from types import SimpleNamespace

    from characterdesign.stages import _RoundGate

    T = np.zeros((2, 3, 2))  # two poses, three tracked points at the origin

    def at(offsets):  # positions of 3 vertices: pose i's points at distance offsets[i]
        return np.array([[[o, 0.0]] * 3 for o in offsets])

    def result(offsets, success=True):
        x = at(offsets)
        return SimpleNamespace(x=x, distance=0.5 * float(np.sum(x**2)), success=success,
                               status="Solve_Succeeded" if success else
                               "Maximum_Iterations_Exceeded")

    gate = _RoundGate(TargetDistance(T, np.arange(3)), result([1.0, 1.0]).distance,
                      at([1.0, 1.0]))
    assert gate.offer(0, result([0.9, 1.0]), "r0")
    assert not gate.offer(1, result([0.1, 1.2]), "r1")  # lower E_d, but pose 2 got worse
    assert gate.offer(2, result([0.8, 0.95]), "r2")
    assert not gate.offer(3, result([1.5, 0.1]), "r3")  # E_d above the start
    # A solve that did not converge is off equilibrium: its lower E_d does not count.
    assert not gate.offer(4, result([0.1, 0.1], success=False), "r4")
    assert gate.best[0] == 2 and gate.best[2] == "r2"
    assert "round 1: pose 2 max error 1.2 above the start's 1" in gate.why(2)
    assert "round 3: E_d" in gate.why(2)
    assert "round 4: its solve did not converge (Maximum_Iterations_Exceeded)" in gate.why(2)
    # Without start positions only E_d counts.
    gate = _RoundGate(TargetDistance(T, np.arange(3)), 3.0, None)
    assert gate.offer(0, result([0.1, 1.2]), "r0") and not gate.offer(1, result([2.0, 0.0]), "r1")


def test_imls_term_is_the_field_at_every_reachable_location_for_a_large_move():
    """With move = 3 h a location can reach h + 3 h sqrt(2) from where the problem was built:
    eq. 9's term must still use every boundary point within h of it (it used a fixed 3 h
    set: 4.09 instead of the field's 1.20 near the bar's corner)."""
    import itertools

    import casadi as ca

    from characterdesign.problem import BuildContext

    mesh = grid2d(20, 3, 40.0, 6.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    h = support_radius(mesh)
    l0 = np.array([4.0, 6.0])  # near the corner (0, 6)
    pins = SlidingPins(l0[None], np.zeros((1, 1, 2)), move=3 * h)
    ctx = BuildContext(fem, 1, mesh.vertices[None])
    for blk in pins.blocks(ctx):
        ctx._add_block(blk)
    term = next(c for c in pins.contributions(ctx) if c.label.startswith("E_IMLS"))
    checked = 0
    for a, b in itertools.product(np.linspace(-1, 1, 9), repeat=2):  # over the box l0 +- 3 h
        p = l0 + 3 * h * np.array([a, b])
        field = float(imls_field(mesh, p[None], h)[0])
        if not np.isfinite(field):
            continue  # farther than h from every boundary vertex: no field there
        value = float(term.function(ca.DM(p)))
        assert value == pytest.approx(pins.k_imls * field**2, rel=1e-9, abs=1e-12), (a, b)
        checked += 1
    assert checked > 20
