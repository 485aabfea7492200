"""Stage 3: material optimization (eq. 15-18) on the bundled question mark and a planted
two-material layout; material regularizers and islands."""

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.cli import main
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.materials import Material, get_material
from characterdesign.problem import build_problem
from characterdesign.regularizers import (BinaryPenalty, MaterialWeights, SmoothMaterial,
                                          SoftMaterial)
from characterdesign.shapes import grid2d
from characterdesign.solvers import solve
from characterdesign.stages import Stage3Config, material_islands, material_optimization
from tests.conftest import lagrangian_hessian_taylor_rates

QM = Path(__file__).resolve().parents[1] / "models" / "questionmark2d"


def test_questionmark_materials_halve_the_error(tmp_path):
    out = tmp_path / "qm"
    assert main(["-q", "design", str(QM), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    homog, mat = d["stages"]
    assert homog["name"] == "user_layout" and mat["name"] == "materials"
    e0, e1 = homog["errors"][0], mat["errors"][0]
    assert e1["max"] <= 0.5 * e0["max"] and e1["mean"] <= 0.5 * e0["mean"], (e0, e1)
    assert mat["stage3"]["binary"]
    assert 0 < mat["stage3"]["stiff_elements"] < d["elements"]
    assert mat["resimulation"]["ok"] and mat["resimulation"]["relative"] < 1e-6
    import pyvista as pv

    rho = np.asarray(pv.read(out / "poses.vtu").cell_data["material_rho"])
    assert set(np.unique(rho)) <= {0.0, 1.0}
    fab = d["fabrication"]
    assert fab["relabelled_elements"] == []
    for name in fab["files"].values():
        assert (out / name).is_file()
    assert any(name.endswith(".dxf") for name in fab["files"].values())


def _planted():
    """A bar with a known layout (stiff left half), clamped at the left, pulled at the tip by
    known pins: (fem, targets, tracked B, pins, clamp, homogeneous solution)."""
    soft = get_material("silicone")
    stiff = Material("stiff", mu=30 * soft.mu, kappa=30 * soft.kappa)
    mesh = grid2d(24, 3, 48.0, 6.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    tip = np.flatnonzero(np.isclose(V[:, 0], 48.0))
    centre = V[mesh.cells].mean(axis=1)
    rho_true = (centre[:, 0] < 24.0).astype(float)
    f = np.zeros_like(V)
    f[tip, 1] = 0.4 * fem.force_scale / tip.size
    X = simulate(fem, Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left]),
                 rho_true).x[None]
    B = mesh.boundary_vertices
    pins = PinActuators(tip)
    clamp = ClampActuators([left])
    # The homogeneous fit has several local optima (E_d 51.01, 52.15, 68.16 from different
    # solvers and starts). ipopt-gn from the rest shape found 51.01 in 80 iterations, but
    # when a trial forward solver moved the targets by 4e-7 mm (within the solver's
    # tolerance), it stopped unconverged after 500. The exact Hessian from the targets, as
    # the pipeline starts, reaches 51.01 from both sets of targets.
    homog = solve(build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1,
                                x_init=X), "ipopt")
    assert homog.success, homog.status
    return fem, X, B, pins, clamp, homog


def test_planted_layout_is_approached():
    """Targets from a known layout (stiff left half) and known pins: the material stage gets
    to at most a quarter of the homogeneous error."""
    fem, X, B, pins, clamp, homog = _planted()
    e0 = np.linalg.norm(homog.x[0, B] - X[0, B], axis=1).max()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x)
    e1 = np.linalg.norm(st.result.x[0, B] - X[0, B], axis=1).max()
    assert st.binary and st.result.success
    assert e1 <= 0.25 * e0, (e0, e1)
    assert set(np.unique(st.rho)) <= {0.0, 1.0}
    # The first k_mat is relative: R_mat of an all-gray layout = k_mat_rel x the continuous
    # objective; the homogeneous start competed and lost.
    s0, s1 = st.steps[:2]
    assert s1["k_mat"] == pytest.approx(4.0 * Stage3Config().k_mat_rel * s0["objective"])
    assert st.chosen.startswith("k_mat step") and st.result.distance < st.start_distance
    assert st.start_distance == pytest.approx(homog.distance, rel=1e-6)
    # The error gate let the winner through: no pose is worse than the homogeneous start.
    dist = TargetDistance(X[:, B], B)
    assert np.all(dist.pose_errors(st.result.x) <= dist.pose_errors(homog.x))
    assert st.gated == ()


def test_worse_pose_names_the_first_worse_error():
    from characterdesign.stages import _worse_pose

    start = np.array([[0.5, 0.1], [0.6, 0.2]])
    assert _worse_pose(start.copy(), start) == ""
    assert _worse_pose(start * 0.9, start) == ""
    e = start.copy()
    e[1, 0] = 0.7
    assert _worse_pose(e, start) == "pose 2 max error 0.7 above the start's 0.6"
    e = start * 0.5
    e[0, 1] = 0.11
    assert _worse_pose(e, start) == "pose 1 mean error 0.11 above the start's 0.1"


def test_error_gate_turns_layouts_away(monkeypatch):
    """A layout that makes some pose worse than the homogeneous start does not compete,
    however low its E_d: with every snapped layout judged worse, the start is kept, and the
    turned-away layouts are listed; error_gate=false lets the lowest E_d win again."""
    import characterdesign.stages as stages

    fem, X, B, pins, clamp, homog = _planted()
    monkeypatch.setattr(stages, "_worse_pose", lambda e, s: "pose 1 max error (test)")
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x)
    assert st.chosen == "homogeneous start" and not st.rho.any()
    assert st.gated and all(why == "pose 1 max error (test)" for _, why in st.gated)
    assert all(lab.startswith("k_mat step") for lab, _ in st.gated)
    assert st.result.distance == pytest.approx(st.start_distance)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(error_gate=False),
                               x_init=homog.x)
    assert st.chosen.startswith("k_mat step") and st.gated == ()
    assert st.result.distance < st.start_distance


def test_unstable_layouts_do_not_compete(monkeypatch):
    """A layout whose pose is an unstable equilibrium is turned away (listed with the
    reason) and the next is checked: with every layout with stiff elements judged unstable
    the homogeneous start is kept; stable_only=false lets the lowest E_d win again. The
    planted case's winner passes the real check (test_planted_layout_is_approached)."""
    import characterdesign.stages as stages
    from characterdesign.forward import Stability

    fem, X, B, pins, clamp, homog = _planted()
    real = stages.pose_stability
    seen = []

    def judged(fem_, acts, values, x, rho):
        if np.all((rho == 0) | (rho == 1)):  # a snapped layout (steps are checked too)
            seen.append(real(fem_, acts, values, x, rho))
        return [Stability(not rho.any(), -1.0 if rho.any() else 1.0, 10.0, 0.0)]

    monkeypatch.setattr(stages, "pose_stability", judged)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x)
    assert st.chosen == "homogeneous start" and not st.rho.any()
    assert st.gated and all(lab.startswith("k_mat step") for lab, _ in st.gated)
    assert all(why == "pose 1 is an unstable equilibrium (lowest stiffness eigenvalue -1 "
               "N/unit, -0.1 of the mean diagonal)" for _, why in st.gated)
    # the real check ran on each, and found the planted layouts stable
    assert len(seen) == len(st.gated) + 1 and all(s[0].stable for s in seen)
    # each usable k_mat step was checked too (with k_mat > 0 its weights are gray here)
    assert all(s.get("stable") is False and s.get("lowest_eigenvalue") == -1.0
               for s in st.steps)
    st = material_optimization(fem, X[:, B], B, [pins, clamp],
                               Stage3Config(stable_only=False), x_init=homog.x)
    assert st.chosen.startswith("k_mat step") and st.gated == ()
    # none stable: the lowest E_d is kept, as without the check, and none is listed
    monkeypatch.setattr(stages, "pose_stability",
                        lambda *a: [Stability(False, -1.0, 10.0, 0.0)])
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x)
    assert st.chosen.startswith("k_mat step") and st.gated == ()
    assert st.result.distance < st.start_distance


@pytest.mark.slow
def test_stage3_never_worse_than_the_homogeneous_start(tmp_path):
    """Coarse palmy2d (pins, fixed foot): the binary layout of the last k_mat step alone is
    not the best one; stage 3 keeps the best snapped layout of its path, which beats the
    homogeneous stage-2 design."""
    import runpy

    from characterdesign.io import load_model
    from characterdesign.pipeline import design_model

    root = Path(__file__).resolve().parents[1]
    runpy.run_path(str(root / "models" / "palmy2d" / "make_model.py"))["build"](
        tmp_path / "palmy", coarse=True)
    # The bundled model's [stage3] settings are tuned for its 2,728 triangles (k_smooth 1.0,
    # three k_mat steps growing 5x, no error gate); this test runs Stage3Config's defaults on
    # these 268, except the model's max_seconds (120 s, which this run ends far below). With
    # k_smooth 0.3 instead of 0.01 the defaults gave a layout of lower E_d but slightly larger
    # errors (worst max 1.778 -> 1.806 mm).
    model = load_model(tmp_path / "palmy", overrides={
        "stage3.k_smooth": 0.01, "stage3.freeze_tol": 0.0, "stage3.k_mat_factor": 3.0,
        "stage3.max_outer": 20, "stage3.error_gate": True, "fabrication.pin_hole_diameter": 3.0})
    run = design_model(model, stages=["actuation", "locations", "materials"])
    st3 = run.final.details
    prev = run.stages[-2]
    assert st3.start_distance <= prev.result.distance * (1 + 1e-6)
    assert st3.result.distance <= st3.start_distance
    assert st3.result.success and set(np.unique(st3.rho)) <= {0.0, 1.0}
    assert max(e["max"] for e in run.final.errors) <= max(e["max"] for e in prev.errors)
    assert run.final.resim["ok"]
    # The model's pin-hole diameter reaches the mould drawing.
    from characterdesign.pipeline import write_results

    out = write_results(run, tmp_path / "res", render=False)
    svg = (out / "fabrication" / "outline.svg").read_text()  # whatever the layout
    assert svg.count("<circle") == svg.count('r="1.5"') >= 3  # palmy2d: 3-5 pins


def _material_terms(rng, interpolation="geometric"):
    """A small clamped strip with pins, free material weights, R_smooth and R_soft:
    (fem, terms without R_mat)."""
    soft = get_material("silicone")
    stiff = Material("stiff", mu=50 * soft.mu, kappa=50 * soft.kappa)
    mesh = grid2d(8, 2, 16.0, 4.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0, interpolation=interpolation)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    B = mesh.boundary_vertices
    T = (V[B] + 0.5 * rng.standard_normal(V[B].shape))[None]
    return fem, [TargetDistance(T, B), PinActuators(B[-2:]), ClampActuators([left]),
                 MaterialWeights(rng.uniform(0.2, 0.8, mesh.n_cells)), SmoothMaterial(0.2),
                 SoftMaterial(0.1)]


@pytest.mark.parametrize("interpolation", ["linear", "geometric"])
def test_material_terms_derivatives(interpolation, rng):
    fem, terms = _material_terms(rng, interpolation)
    P = build_problem(fem, terms + [BinaryPenalty(0.3)], n_poses=1)
    rates = lagrangian_hessian_taylor_rates(P, rng, z_noise=1e-3, step=1e-2)
    assert np.all(rates > 1.8), rates



def test_material_regularizers_by_hand():
    """Eq. 16-18 on a 6 x 2 grid (24 triangles): a constant layout is smooth (R_smooth 0);
    one stiff element j gives R_smooth = L^2 k / m (1 + sum over its facet neighbours i of
    1 / deg(i)^2), each neighbour's mean taken over its own neighbours; R_soft and R_mat
    count rho^2 and rho (1 - rho)."""
    from characterdesign.problem import BuildContext

    soft = get_material("silicone")
    fem = FemModel(grid2d(6, 2), soft, Material("stiff", mu=4 * soft.mu, kappa=4 * soft.kappa),
                   unit="mm", thickness=5.0)
    mesh = fem.mesh
    ctx = BuildContext(fem, 1, mesh.vertices[None])
    for blk in MaterialWeights(0.5).blocks(ctx):
        ctx._add_block(blk)
    m, L2 = mesh.n_cells, mesh.bbox_size ** 2

    def value(term, rho):
        (c,) = term.contributions(ctx)
        return float(c.function(rho))

    A = mesh.adjacency.tocsr()
    deg = np.diff(A.indptr)
    for j in (0, m // 2):  # a corner element and an inner one
        rho = np.zeros(m)
        rho[j] = 1.0
        nbrs = A.indices[A.indptr[j]:A.indptr[j + 1]]
        want = 1.0 + sum(1.0 / deg[i] ** 2 for i in nbrs)
        assert value(SmoothMaterial(0.7), rho) == pytest.approx(L2 * 0.7 / m * want, rel=1e-12)
    assert value(SmoothMaterial(0.7), np.full(m, 0.3)) == pytest.approx(0.0, abs=1e-12)
    rho = np.linspace(0.0, 1.0, m)
    assert value(SoftMaterial(0.2), rho) == pytest.approx(L2 * 0.2 / m * (rho**2).sum())
    assert value(BinaryPenalty(3.0), rho) == pytest.approx(
        L2 * 3.0 / m * (rho * (1 - rho)).sum())


def test_smoothness_hessian_given_equals_casadis(rng, monkeypatch):
    """R_smooth gives its constant Hessian (2 M^T M, scaled) instead of letting casadi
    differentiate it: the built problems agree with the differentiated one at a random point
    (values, Jacobians, both Hessians); a given Hessian that is not symmetric, has the wrong
    shape or belongs to a force is refused."""
    import casadi as ca
    import scipy.sparse as sp

    import characterdesign.problem as problem_mod
    from characterdesign.problem import Contribution, ProblemError

    monkeypatch.setattr(problem_mod, "_SMALL_CACHE", {})  # differentiate both anew
    monkeypatch.setattr(problem_mod, "_COMPILE_CACHE", {})
    fem, terms = _material_terms(rng, "geometric")
    given = build_problem(fem, terms, n_poses=1)
    monkeypatch.setattr(SmoothMaterial, "hessian", lambda self, ctx: None)
    derived = build_problem(fem, terms, n_poses=1)
    z = given.z0 * (1 + 0.01 * rng.standard_normal(given.n_variables))
    lam = rng.standard_normal(given.n_constraints)
    a, b = _function_values(given, z, lam), _function_values(derived, z, lam)
    for key in a:
        for u, v in zip(a[key], b[key]):
            np.testing.assert_allclose(u, v, rtol=1e-12, atol=1e-12 * max(np.abs(v).max(), 1))
    v = ca.SX.sym("v", 3)
    f = ca.Function("q", [v], [ca.sumsqr(v)])
    for H, kind, match in ((sp.csc_matrix(np.triu(np.ones((3, 3)))), "objective", "symmetric"),
                           (sp.identity(2), "objective", "expected 3 x 3"),
                           (sp.identity(3), "force", "only an objective")):
        c = Contribution(kind=kind, variables=np.arange(3), function=f, hessian=H,
                         rows=np.arange(1) if kind == "force" else None, label="q")
        with pytest.raises(ProblemError, match=match):
            problem_mod._given_hessian(c, 3)

def _function_values(P, z, lam):
    out = {}
    for key, args in (("f", [z]), ("E_d", [z]), ("grad_f", [z]), ("g", [z]), ("jac_g", [z]),
                      ("hess_lag", [z, 0.7, lam]), ("hess_lag_gn", [z, 0.7, lam])):
        out[key] = [np.asarray(v.full() if hasattr(v, "full") else v, dtype=float)
                    for v in P.functions[key].call(args)]
    return out


@pytest.mark.parametrize("cached", [False, True])
def test_parameters_change_weights_without_a_new_build(rng, monkeypatch, cached):
    """Regularizer weights made problem parameters (stage 3's k_mat): the problem bound to
    other values (all or some of them) evaluates as a problem built with those weights (to
    rounding), without differentiating anything again, keeps its variables and sparsity, and
    reports the new weights; bad names and values are refused. ``cached``: the contributions
    go through the process-wide compile cache, after a plain R_mat of the same key."""
    import characterdesign.problem as problem_mod
    from characterdesign.problem import ProblemError, Term

    if cached:
        monkeypatch.setattr(problem_mod, "_COMPILE_CACHE_MIN_VARIABLES", 0)
    fem, base = _material_terms(rng)
    base = base[:-1]  # R_soft is a parameter below

    def fresh(k_mat, k_soft):
        return build_problem(fem, base + [SoftMaterial(k_soft), BinaryPenalty(k_mat)],
                             n_poses=1)

    if cached:
        fresh(1.0, 1.0)  # the unit-weight functions' cache keys, built without parameters
    P = build_problem(fem, base + [SoftMaterial(0.1, parameter="k_soft"),
                                   BinaryPenalty(0.3, parameter="k_mat")], n_poses=1)
    assert P.parameters == {"k_soft": 0.1, "k_mat": 0.3}
    z = P.z0 + 1e-4 * rng.standard_normal(P.n_variables)
    lam = rng.standard_normal(P.n_constraints)

    cases = (({}, (0.3, 0.1)), ({"k_mat": 0.0}, (0.0, 0.1)),
             ({"k_mat": 2.5, "k_soft": 0.7}, (2.5, 0.7)), ({"k_soft": 0.02}, (0.3, 0.02)))
    refs = [fresh(*weights) for _, weights in cases]
    reference_1 = fresh(1.0, 0.1)
    real_differentiate = problem_mod._differentiate

    def no_differentiation(*a, **k):
        raise AssertionError("with_parameters differentiated a contribution")

    monkeypatch.setattr(problem_mod, "_differentiate", no_differentiation)
    for (values, (k_mat, k_soft)), ref in zip(cases, refs):
        bound = P.with_parameters(**values)
        assert bound.parameters == {"k_soft": k_soft, "k_mat": k_mat}
        assert [t.weight for t in bound.terms[-2:]] == [k_soft, k_mat]
        assert bound.terms[-1].describe() == {"term": "BinaryPenalty", "weight": k_mat,
                                              "parameter": "k_mat"}
        assert [t.weight for t in P.terms[-2:]] == [0.1, 0.3]  # the original is unchanged
        got, want = _function_values(bound, z, lam), _function_values(ref, z, lam)
        for key in want:
            for a, b in zip(got[key], want[key]):
                assert a.shape == b.shape
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14 * np.abs(b).max(),
                                           err_msg=key)
        for key in ("jac_g", "hess_lag", "ipopt_jac_g", "ipopt_hess_lag"):
            F, G = bound.functions[key], ref.functions[key]
            assert F.sparsity_out(F.n_out() - 1) == G.sparsity_out(G.n_out() - 1), key
    # the bound problem solves as the fresh one
    r1 = solve(P.with_parameters(k_mat=1.0), "ipopt")
    r2 = solve(reference_1, "ipopt")
    assert r1.success and r2.success
    assert r1.objective == pytest.approx(r2.objective, rel=1e-8)
    assert P.with_parameters() is P and P.with_parameters(k_mat=0.3) is P  # already bound
    with pytest.raises(ProblemError, match=r"unknown problem parameter.*k_smooth.*has: k_mat"):
        P.with_parameters(k_smooth=1.0)
    for bad, match in ((float("nan"), "finite"), ("1", "real number"), (True, "real number"),
                       (np.ones(2), "real number"), (-1.0, ">= 0")):
        with pytest.raises(ProblemError, match=match):
            P.with_parameters(k_mat=bad)
    monkeypatch.setattr(problem_mod, "_differentiate", real_differentiate)
    with pytest.raises(ProblemError, match="has: none"):
        fresh(1.0, 1.0).with_parameters(k_mat=1.0)
    with pytest.raises(ProblemError, match="declared by two terms"):
        build_problem(fem, base + [BinaryPenalty(1.0, parameter="w"),
                                   SoftMaterial(1.0, parameter="w")], n_poses=1)

    class Declares(Term):
        def parameters(self):
            return {"w": 1.0}

    with pytest.raises(ProblemError, match="used by no contribution"):
        build_problem(fem, base + [Declares()], n_poses=1)
    with pytest.raises(NotImplementedError, match="no with_parameters"):
        Declares().with_parameters({"w": 2.0})
    with pytest.raises(ProblemError, match="non-empty name"):
        BinaryPenalty(1.0, parameter="")


def test_k_mat_steps_share_one_build(monkeypatch):
    """Stage 3 builds the continuous and the k_mat steps' problem once and binds each step's
    k_mat to it (0 for the continuous solve)."""
    import characterdesign.stages as stages_mod

    builds, solved = [], []
    real_build, real_solve = stages_mod.build_problem, stages_mod.solve

    def counting_build(fem, terms, **kw):
        builds.append([type(t).__name__ for t in terms])
        return real_build(fem, terms, **kw)

    def recording_solve(problem, solver, **kw):
        solved.append(dict(problem.parameters))
        return real_solve(problem, solver, **kw)

    monkeypatch.setattr(stages_mod, "build_problem", counting_build)
    monkeypatch.setattr(stages_mod, "solve", recording_solve)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x,
                               start=homog)
    k_steps = [s["k_mat"] for s in st.steps if s["k_mat"] > 0]
    assert len(k_steps) >= 2
    assert sum("BinaryPenalty" in b for b in builds) == 1
    assert sum("MaterialWeights" in b for b in builds) == 1  # no build of its own for k_mat 0
    assert [p["k_mat"] for p in solved if "k_mat" in p] == [0.0] + k_steps
    assert st.binary and st.result.success


def _fixed_weights(problem) -> np.ndarray:
    """Mask of the material weights a problem holds fixed (lower bound = upper bound)."""
    off, blk = problem.blocks["rho"]
    return problem.lbz[off:off + blk.size] == problem.ubz[off:off + blk.size]


def test_freeze_tol_fixes_decided_weights_at_their_bounds(monkeypatch):
    """With ``freeze_tol``, each k_mat step holds the weights that were within the tolerance of
    a bound in the step before at that bound (lower = upper bound), the solution has them
    there exactly, the fixed set only grows, and the stage still ends binary."""
    import characterdesign.stages as stages_mod

    tol = 1e-4
    seen = []  # per k_mat step: (rho of the warm start, fixed mask, rho of the solution)
    real_solve = stages_mod.solve

    def recording_solve(problem, solver, warm_start=None, **kw):
        res = real_solve(problem, solver, warm_start=warm_start, **kw)
        if problem.parameters.get("k_mat", 0) > 0:
            seen.append((warm_start.values["rho"], _fixed_weights(problem), res.values["rho"]))
        return res

    monkeypatch.setattr(stages_mod, "solve", recording_solve)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(freeze_tol=tol),
                               x_init=homog.x, start=homog)
    k_steps = [s for s in st.steps if s["k_mat"] > 0]
    assert len(seen) == len(k_steps) >= 2
    last = np.zeros(fem.mesh.n_cells, dtype=bool)
    for (rho_warm, fixed, rho), step in zip(seen, k_steps):
        np.testing.assert_array_equal(fixed, rho_warm * (1 - rho_warm) < tol)
        np.testing.assert_array_equal(rho[fixed], (rho_warm[fixed] >= 0.5).astype(float))
        assert np.all(fixed[last]) and step["fixed_elements"] == fixed.sum()
        last = fixed
    assert last.sum() > 0 and not np.all(seen[0][1])  # some fixed, not all from the start
    assert st.binary and st.result.success and set(np.unique(st.rho)) <= {0.0, 1.0}
    assert "fixed_elements" not in st.steps[0]  # the continuous solve fixes nothing


def test_islands_are_reported():
    mesh = grid2d(6, 6, 6.0, 6.0)
    rho = np.zeros(mesh.n_cells)
    rho[[0, 1]] = 1.0  # a two-element stiff island in the corner
    isl = material_islands(mesh, rho, max_size=4)
    assert [(m, sorted(e.tolist())) for m, e in isl] == [(1, [0, 1])]
    assert material_islands(mesh, rho, max_size=1) == []  # above the size: not an island
    assert [len(e) for _, e in material_islands(mesh, rho, max_size=2)] == [2]  # at the size
    # A soft island inside stiff material is one too.
    inv = 1.0 - rho
    assert [(m, sorted(e.tolist())) for m, e in material_islands(mesh, inv, max_size=4)] == \
        [(0, [0, 1])]
    # Elements that touch only at a vertex are separate regions (connection: shared facets).
    c = mesh.vertices[mesh.cells].mean(axis=1)
    a = int(np.argmin(np.linalg.norm(c - [2.6, 2.7], axis=1)))
    corner = np.flatnonzero(np.isin(mesh.cells, mesh.cells[a]).sum(axis=1) == 1)
    b = int(corner[np.argmax(np.linalg.norm(c[corner] - c[a], axis=1))])
    rho2 = np.zeros(mesh.n_cells)
    rho2[[a, b]] = 1.0
    regions = material_islands(mesh, rho2, max_size=4)
    assert sorted(len(e) for _, e in regions) == [1, 1], regions


@pytest.mark.parametrize("track_best", [True, False])
def test_time_budget_ends_the_continuation(track_best):
    """A budget that is spent at once still runs the continuous solve (at least 1 s), then no
    k_mat step starts; the continuous layout is snapped and its converged re-solve competes
    with the homogeneous start, which the budget never cuts."""
    fem, X, B, pins, clamp, homog = _planted()
    cfg = Stage3Config(max_seconds=1e-6, track_best=track_best)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], cfg, x_init=homog.x,
                               start=homog)
    assert len(st.steps) == 1 and st.steps[0]["k_mat"] == 0
    assert "time budget" in st.stopped and st.stop_reason == "budget", st.stopped
    assert st.result.success and set(np.unique(st.rho)) <= {0.0, 1.0}
    if track_best:
        assert st.start_distance == pytest.approx(homog.distance, rel=1e-6)
        assert st.result.distance <= st.start_distance


def test_the_time_budget_reaches_the_alm_solves(monkeypatch):
    """``max_seconds`` bounds ALM's solves too (its ``time_limit``; it was ignored): the
    continuous solve gets what is left of the budget (at least 1 s)."""
    import characterdesign.stages as stages_mod

    real = stages_mod.solve
    limits = []

    def spy(problem, solver, **kw):
        if "rho" in problem.unpack(problem.z0):  # the continuation's solves
            limits.append((solver, kw.get("time_limit")))
        return real(problem, solver, **kw)

    monkeypatch.setattr(stages_mod, "solve", spy)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp],
                               Stage3Config(max_seconds=1e-6, solver="alm"), x_init=homog.x,
                               start=homog)
    assert limits and limits[0][0] == "alm" and limits[0][1] == pytest.approx(1.0, abs=0.05)
    assert "time budget" in st.stopped and st.stop_reason == "budget", st.stopped


@pytest.mark.parametrize("share", [None, 1.0])
def test_snapped_re_solves_share_the_time_budget(monkeypatch, share):
    """With ``max_seconds`` each snapped layout's re-solve gets what is left of the budget, at
    least SNAP_BUDGET_SHARE of it, and not the whole budget again (palmy2d with 60 s took
    70-148 s that way); the homogeneous start is never cut. With the share set to 1 the
    floor is what every snap gets."""
    import characterdesign.stages as stages_mod

    real = stages_mod.solve
    walls = []  # max_wall_time of each re-solve of a fixed layout (None: not cut)

    def spy(problem, solver, **kw):
        if "rho" not in problem.unpack(problem.z0):
            walls.append((kw.get("options") or {}).get("max_wall_time"))
        return real(problem, solver, **kw)

    monkeypatch.setattr(stages_mod, "solve", spy)
    if share is not None:
        monkeypatch.setattr(stages_mod, "SNAP_BUDGET_SHARE", share)
    fem, X, B, pins, clamp, homog = _planted()
    budget = 600.0
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(max_seconds=budget),
                               x_init=homog.x, start=homog)
    assert st.binary and not st.stopped and st.stop_reason == ""
    assert walls[0] is None  # the homogeneous start
    snaps = walls[1:]
    assert len(snaps) >= 2, walls
    if share is None:
        assert all(stages_mod.SNAP_BUDGET_SHARE * budget <= w < budget for w in snaps), snaps
        assert snaps == sorted(snaps, reverse=True)  # the rest of one budget, shrinking
    else:
        assert snaps == [budget] * len(snaps)


@pytest.mark.parametrize("freeze_tol", [None, 0, 1e-4])
def test_failed_k_mat_step_is_retried_with_a_smaller_increment(monkeypatch, freeze_tol):
    """A k_mat step that fails (staged: the first one's result is marked failed, far off
    equilibrium) is solved again from the last usable step with half the log increment; the
    continuation goes on from there. With ``freeze_tol`` the retry fixes the weights the
    failed attempt fixed (both from the last usable step); None and 0 fix none."""
    import dataclasses

    import characterdesign.stages as stages_mod

    real = stages_mod.solve
    calls = {"k_mat": 0}
    fixed = []  # per k_mat solve: the rho block's mask of lower = upper bound

    def fail_first_k_mat(problem, solver, **kw):
        res = real(problem, solver, **kw)
        if problem.parameters.get("k_mat", 0.0) > 0:  # a k_mat step (not the continuous one)
            fixed.append(_fixed_weights(problem))
            calls["k_mat"] += 1
            if calls["k_mat"] == 1:
                return dataclasses.replace(res, success=False, status="Staged_Failure",
                                           max_residual=10.0)
        return res

    monkeypatch.setattr(stages_mod, "solve", fail_first_k_mat)
    fem, X, B, pins, clamp, homog = _planted()
    cfg = Stage3Config(freeze_tol=freeze_tol)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], cfg, x_init=homog.x,
                               start=homog)
    i = next(j for j, s in enumerate(st.steps) if s["status"] == "Staged_Failure")
    # The retry: half the log step from the last usable k_mat (k_i / factor).
    assert st.steps[i + 1]["k_mat"] == pytest.approx(st.steps[i]["k_mat"]
                                                     / cfg.k_mat_factor ** 0.5)
    assert st.binary and st.result.success and st.stopped == ""
    assert st.result.distance < st.start_distance
    if not freeze_tol:
        assert not any(f.any() for f in fixed)
        assert all("fixed_elements" not in s for s in st.steps)
    else:
        np.testing.assert_array_equal(fixed[1], fixed[0])  # the retry: the same fixed set
        assert fixed[0].any() and fixed[-1].sum() > fixed[0].sum()
    with pytest.raises(ValueError, match="max_retries"):
        Stage3Config(max_retries=-1)


def test_binary_step_re_solves_a_layout_seen_from_a_gray_step(monkeypatch):
    """A layout first snapped from a gray step is solved again from a binary step whose own
    solution is clearly better (the re-solve is local). Staged: the first re-solve of every
    non-homogeneous layout reports a poor E_d; the binary step's re-solve of the same layout
    then wins with its real E_d."""
    import dataclasses

    import characterdesign.stages as stages_mod

    real = stages_mod.solve
    solved_layouts = []

    def poor_first_snap(problem, solver, **kw):
        res = real(problem, solver, **kw)
        rho = problem.rho(problem.z0)
        if "rho" not in problem.blocks and rho is not None and rho.any():
            key = rho.astype(bool).tobytes()
            first = key not in solved_layouts
            solved_layouts.append(key)
            if first:
                return dataclasses.replace(res, distance=1e6 * res.distance + 1.0)
        return res

    monkeypatch.setattr(stages_mod, "solve", poor_first_snap)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(), x_init=homog.x,
                               start=homog)
    assert st.binary
    assert len(solved_layouts) > len(set(solved_layouts))  # one layout was solved twice
    assert st.chosen == f"k_mat step {len(st.steps) - 1}"  # the binary step's re-solve won
    assert st.result.distance < 1.0 and st.result.distance < st.start_distance


def test_cut_step_is_snapped_and_competes(monkeypatch):
    """A continuous solve that the budget cuts far from equilibrium ends the continuation, but
    its layout is snapped and re-solved, and the stopped message says what happened. (The cut
    is staged: the continuous solve gets 3 iterations and IPOPT's wall-time status.)"""
    import dataclasses

    import characterdesign.stages as stages_mod
    from characterdesign.stages import _cut_by_time

    real = stages_mod.solve

    def cut_continuous(problem, solver, **kw):
        if "rho" in problem.unpack(problem.z0):  # a layout step, not a snapped re-solve
            kw.setdefault("options", {})["max_iter"] = 3
            return dataclasses.replace(real(problem, solver, **kw),
                                       status="Maximum_WallTime_Exceeded", success=False)
        return real(problem, solver, **kw)

    monkeypatch.setattr(stages_mod, "solve", cut_continuous)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(max_seconds=30.0),
                               x_init=homog.x, start=homog)
    assert len(st.steps) == 1 and st.steps[0]["snapped_distance"] is not None
    assert "cut the k_mat 0 step" in st.stopped and "re-solved to E_d" in st.stopped
    assert st.stop_reason == "budget"
    assert st.result.success and st.result.distance <= st.start_distance
    assert _cut_by_time("time limit 5 s reached (stationarity 1.0e-03)")
    assert not _cut_by_time("Maximum_Iterations_Exceeded")


def test_stage_configs_check_types_and_solver_names():
    """The dataclasses themselves (not only model.toml's reader) name the field of a value of
    the wrong type, NaN, or an unknown solver (these were accepted, or failed inside numpy)."""
    from characterdesign.stages import Stage1Config, Stage2Config

    bad = [(Stage3Config, {"solver": "nope"}, "Stage3Config.solver must be one of ipopt"),
           (Stage2Config, {"solver": "x"}, "Stage2Config.solver must be one of"),
           (Stage1Config, {"count": (1, 3), "string_solver": "foo"}, "string_solver"),
           (Stage3Config, {"max_outer": 2.5}, "max_outer must be an integer, got 2.5"),
           (Stage3Config, {"max_outer": True}, "max_outer must be an integer"),
           (Stage2Config, {"eps_rep": float("nan")}, "eps_rep must be a number or None"),
           (Stage3Config, {"k_smooth": "0.1"}, "k_smooth must be a number, got '0.1'"),
           (Stage3Config, {"k_soft": None}, "k_soft must be a number, got None"),
           (Stage2Config, {"k_imls": "x"}, "k_imls must be a number"),
           (Stage3Config, {"island_size": -3}, "island_size must be >= 0"),
           (Stage3Config, {"manifold": 1}, "manifold must be true or false")]
    for cls, kw, msg in bad:
        with pytest.raises(ValueError, match=re.escape(msg)):
            cls(**kw)
    assert Stage3Config(solver="lbfgsb", max_outer=np.int64(3), k_smooth=1).max_outer == 3


def test_bad_stage3_settings():
    with pytest.raises(ValueError, match="max_seconds"):
        Stage3Config(max_seconds=0.0)
    with pytest.raises(ValueError, match="max_seconds"):
        Stage3Config(max_seconds=True)
    with pytest.raises(ValueError, match="snap_max_iter"):
        Stage3Config(snap_max_iter=-1)
    with pytest.raises(ValueError, match="step_max_iter"):
        Stage3Config(step_max_iter=True)
    assert Stage3Config(snap_max_iter=0).snap_max_iter == 0   # 0: no cap (TOML has no None)
    assert Stage3Config(step_max_iter=np.int64(5)).step_max_iter == 5
    with pytest.raises(ValueError, match="continuous_max_iter"):
        Stage3Config(continuous_max_iter=0)
    with pytest.raises(ValueError, match="k_soft"):
        Stage3Config(k_soft=-1.0)
    with pytest.raises(ValueError, match="interpolation"):
        Stage3Config(interpolation="cubic")
    with pytest.raises(ValueError, match="manifold"):
        Stage3Config(manifold="yes")
    with pytest.raises(ValueError, match="error_gate"):
        Stage3Config(error_gate=1)
    assert Stage3Config().manifold  # fabricable layouts by default
    for bad in (0.0, 1.0, True, "0.5"):
        with pytest.raises(ValueError, match="shift_decrease"):
            Stage3Config(shift_decrease=bad)
    with pytest.raises(ValueError, match="shift_always"):
        Stage3Config(shift_always="yes")
    for bad in (0.25, -1e-4, True, "1e-4"):
        with pytest.raises(ValueError, match="freeze_tol"):
            Stage3Config(freeze_tol=bad)
    assert Stage3Config(freeze_tol=0).freeze_tol == 0  # 0: off (TOML has no None)


def test_equilibrium_start_is_the_layouts_equilibrium_with_the_pins_held():
    """A binary layout's re-optimization starts from its own equilibrium: the free vertices
    balanced for that layout, the pin and clamp vertices where the given positions have
    them."""
    from characterdesign.stages import equilibrium_start

    fem, X, B, pins, clamp, homog = _planted()
    rho = np.zeros(fem.mesh.n_cells)
    rho[: fem.mesh.n_cells // 3] = 1.0
    x, values, solved = equilibrium_start(fem, [pins, clamp], homog.values, homog.x, rho)
    assert solved == 1
    held = np.concatenate([pins.vertices, clamp.groups[0]])
    np.testing.assert_array_equal(x[0, held], homog.x[0, held])
    free = np.setdiff1d(np.arange(fem.mesh.n_vertices), held)
    g = fem.grad(x[0], rho).reshape(-1, 2)
    g_old = fem.grad(homog.x[0], rho).reshape(-1, 2)
    assert np.abs(g[free]).max() < 1e-8 * fem.force_scale * 30
    assert np.abs(g_old[free]).max() > 1e-3 * fem.force_scale  # the old positions were not
    # The pin forces are the ones that hold the pins there: the start is feasible.
    q = values[pins.block].reshape(len(pins.vertices), 2)
    np.testing.assert_allclose(q, g[pins.vertices], atol=1e-12 * fem.force_scale)
    prob = build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1, x_init=x,
                         fixed_rho=rho, block_init=values)
    assert prob.max_residual(prob.z0) < 1e-8 * 30
    old = build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1, x_init=x,
                        fixed_rho=rho, block_init=homog.values)
    assert old.max_residual(old.z0) > 1e-3  # with the gray layout's forces it was not
    # Pins' "lsq" start evaluates the internal force with the problem's fixed layout too.
    lsq = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins.vertices), clamp],
                        n_poses=1, x_init=x, fixed_rho=rho,
                        block_init={k: v for k, v in values.items() if k != pins.block})
    assert lsq.max_residual(lsq.z0) < 1e-8 * 30


def test_shift_always_factorizes_only_shifted_kkt_matrices(caplog):
    """IPOPT's ``shift_always`` (one free variable that appears nowhere, so IPOPT classifies
    the Hessian as degenerate), on the planted bar's continuous layout problem: from the
    fourth iteration on every KKT matrix is shifted, the optimum is the same, and the result
    has the problem's own sizes; without it, IPOPT factorized unshifted matrices too."""
    import logging

    from characterdesign.regularizers import MaterialWeights, SmoothMaterial, SoftMaterial
    from characterdesign.solvers.ipopt import solve_ipopt

    fem, X, B, pins, clamp, homog = _planted()
    fem = fem.with_interpolation("geometric")
    P = build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp, MaterialWeights(0.5),
                            SoftMaterial(1e-5), SmoothMaterial(1e-2)], n_poses=1, x_init=homog.x)
    a = solve_ipopt(P)
    with caplog.at_level(logging.WARNING, logger="characterdesign.solvers.ipopt"):
        b = solve_ipopt(P, shift_always=True)
    # The free variable stays at 0 (its gradient entry once was left unset: it drifted).
    assert "free variable" not in caplog.text
    assert a.success and b.success, (a.status, b.status)
    assert b.objective == pytest.approx(a.objective, rel=1e-5)
    assert b.z.shape == b.bound_multipliers.shape == (P.n_variables,)
    assert b.multipliers.shape == (P.n_constraints,)
    assert any(h["regularization"] == 0 for h in a.history[4:])
    assert len(b.history) > 5 and all(h["regularization"] > 0 for h in b.history[4:])
    c = solve_ipopt(P, shift_always=True, warm_start=b)
    assert c.success and c.iterations <= 3
    assert c.objective == pytest.approx(b.objective, rel=1e-8)


@pytest.mark.parametrize("shift", [True, False])
def test_stage3_solves_get_shift_always(monkeypatch, shift):
    """Every IPOPT solve of stage 3 gets ``shift_always`` from its config, and with it
    ``perturb_dec_fact`` = ``shift_decrease``, on top of the step's own options (its
    ``mumps_pivot_order`` and caps stay)."""
    import characterdesign.stages as stages_mod

    fem, X, B, pins, clamp, homog = _planted()
    calls = []
    real = stages_mod.solve

    def spy(prob, solver, **kw):
        calls.append(kw)
        return real(prob, solver, **kw)

    monkeypatch.setattr(stages_mod, "solve", spy)
    cfg = Stage3Config(shift_always=shift, shift_decrease=0.5, step_max_iter=300)
    material_optimization(fem, X[:, B], B, [pins, clamp], cfg, x_init=homog.x, start=homog)
    assert len(calls) >= 3
    assert all(kw["shift_always"] is shift for kw in calls)
    for kw in calls:
        opts = kw.get("options") or {}
        assert ("perturb_dec_fact" in opts) is shift
        if shift:
            assert opts["perturb_dec_fact"] == 0.5
    steps = [kw["options"] for kw in calls if "mumps_pivot_order" in (kw.get("options") or {})]
    assert steps and any(o.get("max_iter") == 300 for o in steps)


def test_diverging_k_mat_steps_are_stopped_and_retried(monkeypatch):
    """The k_mat steps (and only they) get ``stop_diverged`` from the config; a step it stops
    counts as failed: the stage retries smaller increments, then ends the continuation at the
    step before, and says so."""
    import characterdesign.stages as stages_mod
    from characterdesign.solvers.ipopt import DIVERGED_STATUS

    fem, X, B, pins, clamp, homog = _planted()
    calls = []
    real = stages_mod.solve

    def spy(prob, solver, **kw):
        calls.append((prob.parameters.get("k_mat", 0.0), kw.get("stop_diverged")))
        return real(prob, solver, **kw)

    monkeypatch.setattr(stages_mod, "solve", spy)
    cfg = Stage3Config(diverge_iterations=2, diverge_residual=1e-30, max_retries=1)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], cfg, x_init=homog.x,
                               start=homog)
    kmat = [(k, sd) for k, sd in calls if k > 0]
    assert kmat and all(sd == (2, 1e-30) for _, sd in kmat)
    assert all(sd is None for k, sd in calls if k == 0)  # continuous solve, snaps
    failed = [s for s in st.steps if s["status"] == DIVERGED_STATUS]
    # stopped at iterate 1 (iterates 0 and 1 above the bound); the last two steps are the
    # failed step and its one retry (a step that converged at iterate 0 was never stopped)
    assert len(failed) >= 2 and all(s["iterations"] == 1 for s in failed)
    assert [s["status"] for s in st.steps[-2:]] == [DIVERGED_STATUS] * 2
    assert "Stopped_Diverging" in st.stopped and "after 1 smaller retries" in st.stopped
    assert st.stop_reason == "step_failed"
    for bad in (dict(diverge_iterations=-1), dict(diverge_residual=0.0),
                dict(diverge_residual=float("inf"))):
        with pytest.raises(ValueError, match="diverge"):
            Stage3Config(**bad)
    for name in ("track_best", "equilibrium_start"):  # "False" from a --set would be truthy
        with pytest.raises(ValueError, match=name):
            Stage3Config(**{name: "False"})
    # off: no step gets it
    calls.clear()
    material_optimization(fem, X[:, B], B, [pins, clamp],
                          Stage3Config(diverge_iterations=0, max_outer=2), x_init=homog.x,
                          start=homog)
    assert calls and all(sd is None for _, sd in calls)


def test_gauss_newton_then_exact_forwards_shift_always(monkeypatch):
    """ipopt-gn-exact hands ``shift_always`` to each of its sub-solves."""
    from characterdesign.solvers import ipopt as ipopt_mod

    fem, X, B, pins, clamp, homog = _planted()
    P = build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1, x_init=X)
    seen = []
    real = ipopt_mod.solve_ipopt

    def spy(problem, **kw):
        seen.append((kw.get("hessian"), kw.get("shift_always")))
        return real(problem, **kw)

    monkeypatch.setattr(ipopt_mod, "solve_ipopt", spy)
    ipopt_mod.solve_ipopt_gn_exact(P, shift_always=True, switch_min_iterations=2,
                                   switch_residual=1e9)
    assert [h for h, _ in seen][:2] == ["gauss-newton", "exact"]
    assert all(flag is True for _, flag in seen)


def test_every_solvers_iteration_limit_is_recognised():
    """A capped k_mat step near equilibrium still leads the path: the iteration limits of
    the ALM and of L-BFGS-B count as IPOPT's does (only IPOPT's was recognised)."""
    from characterdesign.stages import _at_iteration_limit

    for status in ("Maximum_Iterations_Exceeded", "maximum Newton iterations reached",
                   "maximum outer iterations reached",
                   "L-BFGS-B stopped: STOP: TOTAL NO. OF ITERATIONS REACHED LIMIT "
                   "(stationarity 1.2e-03)"):
        assert _at_iteration_limit(status), status
    for status in ("Solve_Succeeded", "line search failed", "Stopped_Diverging",
                   "Newton matrix could not be made positive definite"):
        assert not _at_iteration_limit(status), status


def test_max_outer_ending_before_binary_is_reported():
    """A continuation cut by ``max_outer`` before every weight is binary says so in
    ``stopped``, which a sweep does not count as a time-budget stop."""
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(max_outer=1),
                               x_init=homog.x, start=homog)
    assert len(st.steps) == 2 and not st.binary  # the continuous solve and one k_mat step
    assert st.stopped.startswith("the continuation ended after max_outer (1) k_mat steps")
    assert "binary_eps" in st.stopped and st.stop_reason == "max_outer"
    from characterdesign.pipeline import _stage3_dict
    from characterdesign.sweep import _budget_stopped

    assert not _budget_stopped(_stage3_dict(st))  # a sweep does not count it as a budget stop


def _edited_snaps(monkeypatch, edit):
    """Stage 3's solves with every k_mat step's snapped re-solve passed through
    ``edit(result, n)`` (n: how many snaps came before it). Returns the list of the snaps'
    reported E_d, filled as they run."""
    from characterdesign import stages

    real, snaps = stages.solve, []

    def solve(prob, *a, **kw):
        res = real(prob, *a, **kw)
        if prob.fixed_rho is not None and np.any(prob.fixed_rho):  # a k_mat step's snap
            res = edit(res, len(snaps))
            snaps.append(res.distance)
        return res

    monkeypatch.setattr(stages, "solve", solve)
    return snaps


@pytest.mark.parametrize("patience", [1, 2])
def test_snap_patience_ends_the_continuation_when_snaps_stop_improving(monkeypatch, patience):
    """``snap_patience``: the continuation ends once that many new snapped layouts in a row
    were no better than the best one before them, and the best one is kept. The planted bar's
    new snaps improve (its k_mat steps 1 and 4; steps 2-3 and 5 snap to a layout seen
    before, which does not count), so their re-solves are reported 1 mm^2 worse per earlier
    snap: step 4's is then no better than step 1's. (The binary step 6 re-solves its layout
    from its own solution, a third snap, and ends the path anyway.)"""
    fem, X, B, pins, clamp, homog = _planted()
    snaps = _edited_snaps(monkeypatch, lambda res, n: dataclasses.replace(
        res, distance=res.distance + float(n)))  # 1 mm^2 worse per earlier snap
    full = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(),
                                 x_init=homog.x, start=homog)
    new = [i for i, s in enumerate(full.steps) if s.get("snapped_distance") is not None]
    assert new == [1, 4, 6], full.steps  # 6: the binary step's own re-solve of its layout
    assert full.binary and full.stop_reason == "" and len(full.steps) == 7
    snaps.clear()
    st = material_optimization(fem, X[:, B], B, [pins, clamp],
                               Stage3Config(snap_patience=patience), x_init=homog.x,
                               start=homog)
    if patience == 1:  # ends after step 4, the first new snap no better than step 1's
        assert st.stop_reason == "patience" and not st.binary, st.stopped
        assert st.stopped.startswith("the snapped layout of k_mat step 4 was no better "
                                     "than k_mat step 1's"), st.stopped
        assert len(st.steps) == 5 and st.total_iterations < full.total_iterations
    else:  # the second worse snap is the binary step's, which ends the path anyway
        assert st.stop_reason == "" and st.binary and len(st.steps) == len(full.steps)
    assert st.chosen == full.chosen == "k_mat step 1"
    np.testing.assert_array_equal(st.rho, full.rho)
    with pytest.raises(ValueError, match="snap_patience"):
        Stage3Config(snap_patience=-1)
    with pytest.raises(ValueError, match="snap_patience needs track_best"):
        Stage3Config(snap_patience=1, track_best=False)


@pytest.mark.parametrize("status", ["Maximum_Iterations_Exceeded", "Maximum_WallTime_Exceeded"])
def test_snap_patience_counts_failed_snaps_but_not_those_the_budget_cut(monkeypatch, status):
    """A new snap whose re-solve did not converge counts as no better (and ``stopped`` says
    it did not converge); one the time budget cut does not count (with a budget, the budget
    ends the path then; here there is none, and the path goes on). The planted bar's second
    new snap (k_mat step 4) is reported with the status."""
    fem, X, B, pins, clamp, homog = _planted()
    _edited_snaps(monkeypatch, lambda res, n: dataclasses.replace(
        res, success=False, status=status) if n == 1 else res)
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(snap_patience=1),
                               x_init=homog.x, start=homog)
    assert st.steps[4].get("snapped_distance") is not None  # step 4's snap was re-solved
    if status == "Maximum_Iterations_Exceeded":
        assert st.stop_reason == "patience" and len(st.steps) == 5, st.stopped
        assert st.stopped.startswith("the snapped layout of k_mat step 4 (its re-solve did not "
                                     "converge) was no better than k_mat step 1's"), st.stopped
    else:  # not counted: the path goes on to the binary step
        assert st.stop_reason == "" and st.binary and len(st.steps) == 7, st.stopped


def test_budget_stops_are_told_by_stop_reason_or_an_old_records_text():
    from characterdesign.sweep import _budget_stopped

    text = "the time budget (60 s) ended the continuation after 3 step(s)"
    assert _budget_stopped({"stopped": text, "stop_reason": "budget"})
    assert _budget_stopped({"stopped": text})  # design.json before stop_reason (0.3.21)
    assert not _budget_stopped({"stopped": "the continuation ended after max_outer (3) k_mat "
                                           "steps", "stop_reason": "max_outer"})
    assert not _budget_stopped({"stopped": "", "stop_reason": ""})


def test_max_outer_ending_on_a_failed_step_names_the_failure(monkeypatch):
    """When the last outer step fails and its retry would need one more step than
    ``max_outer`` allows, ``stopped`` names the failure, not the unfinished binarization."""
    import dataclasses

    import characterdesign.stages as stages_mod

    real = stages_mod.solve

    def fail_k_mat(problem, solver, **kw):
        res = real(problem, solver, **kw)
        if problem.parameters.get("k_mat", 0.0) > 0:  # a k_mat step (not a snap)
            return dataclasses.replace(res, success=False, status="Staged_Failure",
                                       max_residual=10.0)
        return res

    monkeypatch.setattr(stages_mod, "solve", fail_k_mat)
    fem, X, B, pins, clamp, homog = _planted()
    st = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(max_outer=1),
                               x_init=homog.x, start=homog)
    assert st.steps[-1]["status"] == "Staged_Failure"
    assert "step failed (Staged_Failure" in st.stopped
    assert "max_outer (1) left no step for its retry" in st.stopped
    assert "binary_eps" not in st.stopped and st.stop_reason == "step_failed"
