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


def test_a_path_solve_that_failed_does_not_select(planted, monkeypatch):
    """The first solve whose count is in the range is marked as not converged: its active set
    is not taken, another k_sparse inside the bracket is solved instead (before, the failed
    point selected the pins)."""
    import dataclasses

    import characterdesign.stages as stages_mod

    fem, X, _ = planted
    B = fem.mesh.boundary_vertices
    real = stages_mod._SparsityPath.solve
    seen, failed = [], []

    def first_in_range_fails(self, k):
        pt = real(self, k)
        seen.append((k, pt.n_active))
        if not failed and 2 <= pt.n_active <= 4:
            failed.append(k)
            pt = dataclasses.replace(pt, success=False)
            self.path[-1] = pt
        return pt

    monkeypatch.setattr(stages_mod._SparsityPath, "solve", first_in_range_fails)
    r = initial_actuation(fem, X[:, B], B, Stage1Config(count=(2, 4)), x_init=X)
    assert failed, seen
    assert r.in_range and "did not converge" not in r.status, r.status
    chosen = float(r.status.rsplit("k_sparse ", 1)[1])
    assert not np.isclose(chosen, failed[0], rtol=1e-2), (seen, r.status)
    assert len({k for k, _ in seen}) == len(seen), seen  # no weight solved twice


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


# ---------------------------------------------------------------- string candidates
def _string_tower(dim):
    """A tower (2D 8 x 40 mm, or 3D 6 x 6 x 24 mm), base fixed, and a support ring."""
    from characterdesign.materials import get_material
    from characterdesign.shapes import box3d

    if dim == 2:
        mesh = grid2d(4, 20, 8.0, 40.0)
        fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
        ring = {"centre": np.array([4.0, 20.0]), "radius": 40.0}
    else:
        mesh = box3d(2, 2, 8, (6.0, 6.0, 24.0))
        fem = FemModel(mesh, get_material("silicone"), unit="mm")
        ring = {"centre": np.array([3.0, 3.0, 30.0]), "radius": 30.0,
                "normal": np.array([0.0, 0.0, 1.0])}
    up = dim - 1
    base = np.flatnonzero(np.isclose(mesh.vertices[:, up], 0))
    return mesh, fem, ring, base


@pytest.mark.parametrize("dim", [2, 3])
def test_candidate_strings_derivatives(dim, rng):
    """Taylor test of the string candidates' forces, eq. 13 and eq. 14 together with the
    tension sparsity (eq. 7): the Lagrangian Hessian is exact."""
    from characterdesign.actuators import ClampActuators, TargetDistance
    from characterdesign.problem import build_problem
    from characterdesign.regularizers import SparseForces
    from characterdesign.sliding import CandidateStrings
    from characterdesign.stages import candidate_string_start
    from tests.conftest import lagrangian_hessian_taylor_rates

    mesh, fem, ring, base = _string_tower(dim)
    B = mesh.boundary_vertices
    cand = B[~np.isin(B, base)][::3]
    a0, k0 = candidate_string_start(fem, cand, None, ring, 2)
    k0 = k0 + 0.05 * fem.force_scale * rng.random(k0.shape)  # away from zero
    cs = CandidateStrings(cand, a0 + 0.5 * rng.standard_normal(a0.shape), k0,
                          centre=ring["centre"], radius=ring["radius"],
                          plane_normal=ring.get("normal"), k_dir=1e-2)
    T = mesh.vertices[B] + 0.3 * rng.standard_normal((2,) + mesh.vertices[B].shape)
    P = build_problem(fem, [TargetDistance(T, B), cs, SparseForces(cs, 1e-3, eps=1e-2),
                            ClampActuators([base], fixed=True)], n_poses=2)
    rates = lagrangian_hessian_taylor_rates(P, rng, z_noise=1e-4, step=1e-3)
    assert np.all(rates > 1.8), rates


def test_distance_is_eq_3_alone_beside_the_string_direction_penalty(rng):
    """E_d (the problem's distance objective, every result's ``distance``) is eq. 3: eq. 14's
    E_dir contributions, whose labels also begin with "E_d", are not part of it."""
    from characterdesign.actuators import ClampActuators, TargetDistance
    from characterdesign.problem import build_problem
    from characterdesign.sliding import CandidateStrings
    from characterdesign.stages import candidate_string_start

    mesh, fem, ring, base = _string_tower(2)
    B = mesh.boundary_vertices
    cand = B[~np.isin(B, base)][::3]
    a0, k0 = candidate_string_start(fem, cand, None, ring, 1)
    cs = CandidateStrings(cand, a0 + 2.0 * rng.standard_normal(a0.shape), k0,
                          centre=ring["centre"], radius=ring["radius"], k_dir=1.0)
    T = mesh.vertices[B][None] + 0.3 * rng.standard_normal((1,) + mesh.vertices[B].shape)
    dist = TargetDistance(T, B)
    clamp = ClampActuators([base], fixed=True)
    with_strings = build_problem(fem, [dist, cs, clamp], n_poses=1)
    alone = build_problem(fem, [dist, clamp], n_poses=1)
    d = with_strings.distance_objective(with_strings.z0)
    assert d > 0 and d == pytest.approx(alone.distance_objective(alone.z0), rel=1e-12)
    assert with_strings.objective(with_strings.z0) / with_strings.obj_scale > 1.01 * d


def test_string_candidates_find_the_planted_strings(monkeypatch):
    """Targets from two known strings (attached at vertices, anchors on the ring, tensions per
    pose); stage 1 with string candidates selects those two places, and its debiased layout
    is a string layout: tensions >= 0, anchors on the ring, poses close to the targets. Every
    solve of string candidates uses ``string_solver`` (the exact Hessian), not ``solver``."""
    import characterdesign.stages as stages_mod
    from characterdesign.actuators import ClampActuators
    from characterdesign.forward import StringLoad
    from characterdesign.sliding import SlidingStrings

    mesh, fem, ring, base = _string_tower(2)
    V, B = mesh.vertices, mesh.boundary_vertices
    true = np.array([int(B[np.argmin(np.linalg.norm(V[B] - p, axis=1))])
                     for p in ([0.0, 34.0], [8.0, 28.0])])
    ang = np.deg2rad([165.0, 5.0])
    A = ring["centre"] + ring["radius"] * np.c_[np.cos(ang), np.sin(ang)]
    K = np.array([[0.3, 0.05], [0.02, 0.25]]) * fem.force_scale
    X = np.array([simulate(fem, Loading(
        prescribed_vertices=base, prescribed_positions=V[base],
        strings=[StringLoad(np.array([true[j]]), np.ones(1), A[j], K[i, j])
                 for j in range(2)])).x for i in range(2)])
    moved = np.linalg.norm(X[:, B] - V[B], axis=2).max()
    assert moved > 2.0  # the strings do bend the tower
    # (At k_sparse 1e-3 a third, weak string at the top corner is active too; a range of
    # exactly 2 makes the driver go on to the k where only the planted two remain.)
    used, real = [], stages_mod.solve
    monkeypatch.setattr(stages_mod, "solve",
                        lambda prob, solver, **kw: used.append(solver) or real(prob, solver, **kw))
    r = initial_actuation(fem, X[:, B], B, Stage1Config(count=(2, 2), solver="ipopt-gn"),
                          x_init=X, other_terms=[ClampActuators([base], fixed=True)], ring=ring)
    assert used and set(used) == {"ipopt"}, used
    assert r.in_range and r.vertices.size == 2, r.status
    assert set(r.vertices.tolist()) == set(true.tolist())
    assert isinstance(r.pins, SlidingStrings)
    loc, anc, ten = r.pins.values_of(r.result.values, 2, 2)
    assert r.result.success and np.all(ten >= 0) and r.forces.shape == (2, 2)
    np.testing.assert_allclose(np.linalg.norm(anc - ring["centre"], axis=1), ring["radius"],
                               rtol=1e-6)
    # The debiased strings spread their pull over the kernel support around the vertex
    # (eq. 10), the planted ones pulled the vertex alone: close, not exact (0.45 of 29 mm).
    err = np.linalg.norm(r.result.x[:, B] - X[:, B], axis=2).max()
    assert err < 0.03 * moved, (err, moved)


def test_string_candidates_must_lie_on_the_boundary():
    from characterdesign.actuators import TargetDistance
    from characterdesign.problem import ProblemError, build_problem
    from characterdesign.sliding import CandidateStrings

    mesh, fem, ring, base = _string_tower(2)
    inner = np.setdiff1d(np.arange(mesh.n_vertices), mesh.boundary_vertices)[:2]
    cs = CandidateStrings(inner, np.zeros((2, 2)), np.zeros((1, 2)), centre=ring["centre"],
                          radius=ring["radius"])
    B = mesh.boundary_vertices
    with pytest.raises(ProblemError, match="boundary vertices"):
        build_problem(fem, [TargetDistance(mesh.vertices[B][None], B), cs], n_poses=1)


def test_crowded_actuators_are_named():
    """Stage 1's note on actuators closer than the kernel radius h (a newcomer's strip got
    three pins side by side at its tip, reported as a 3-pin design): the pairs are named;
    spread pins give no note."""
    from characterdesign.sliding import support_radius
    from characterdesign.stages import _crowded_pairs

    mesh = grid2d(20, 4, 100.0, 10.0)
    B = mesh.boundary_vertices
    X = mesh.vertices
    h = support_radius(mesh)
    tip = B[np.argsort(-X[B, 0])[:3]]  # three boundary vertices at x = 100
    assert np.ptp(X[tip, 1]) < h
    note = _crowded_pairs(mesh, tip)
    assert note.count("-") == 3 and f"{tip[0]}-{tip[1]}" in note
    spread = B[[np.argmin(X[B, 0]), np.argmax(X[B, 0])]]
    assert _crowded_pairs(mesh, spread) == "" and _crowded_pairs(mesh, tip[:1]) == ""
