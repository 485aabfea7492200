"""Stage 3 on a layout mesh: the layout optimized on a coarser mesh of the same shape,
transferred to the model's mesh and re-solved there (``[stage3] layout_edge_length_fac``)."""

import numpy as np
import pytest

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.materials import Material, get_material
from characterdesign.problem import build_problem
from characterdesign.shapes import box3d, grid2d
from characterdesign.solvers import solve
from characterdesign.stages import (Stage3Config, element_map, interpolated_positions,
                                    material_optimization, transferred_materials)
from tests.conftest import pinned_bar_toml, write_pinned_bar_model


def _barycentric(mesh, cells, points):
    """Barycentric coordinates (k, d + 1) of ``points`` in the given ``cells`` of ``mesh``."""
    X = mesh.vertices[mesh.cells[cells]]  # (k, d + 1, d)
    T = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))
    lam = np.linalg.solve(T, (points - X[:, 0])[..., None])[..., 0]
    return np.column_stack([1 - lam.sum(axis=1), lam])


@pytest.mark.parametrize("coarse, fine", [
    (grid2d(6, 2, 12.0, 4.0), grid2d(18, 5, 12.0, 4.0)),
    (box3d(3, 1, 1, (6.0, 2.0, 2.0)), box3d(7, 3, 2, (6.0, 2.0, 2.0)))])
def test_element_map_finds_the_element_holding_each_centroid(coarse, fine):
    cell, outside = element_map(coarse, fine)
    assert outside == 0 and cell.shape == (fine.n_cells,)
    cen = fine.vertices[fine.cells].mean(axis=1)
    assert _barycentric(coarse, cell, cen).min() > -1e-9


def test_element_map_takes_the_nearest_element_outside():
    coarse = grid2d(4, 2, 8.0, 4.0)
    fine = grid2d(10, 4, 10.0, 4.0)
    fine = type(fine)(fine.vertices - [1.0, 0.0], fine.cells)  # x from -1 to 9
    cell, outside = element_map(coarse, fine)
    cen = fine.vertices[fine.cells].mean(axis=1)
    out = (cen[:, 0] < 0) | (cen[:, 0] > 8)
    assert outside == int(out.sum()) > 0
    # an outside centroid gets an element at the near end of the coarse mesh
    ends = coarse.vertices[coarse.cells[cell[out]]][:, :, 0]
    near = np.where(cen[out, 0] < 0, ends.min(axis=1) == 0, ends.max(axis=1) == 8)
    assert near.all()
    inside = ~out
    assert _barycentric(coarse, cell[inside], cen[inside]).min() > -1e-9
    with pytest.raises(ValueError, match="layout mesh is 3D, the model's mesh 2D"):
        element_map(box3d(1, 1, 1), coarse)


def _bar(nx: int, ny: int):
    """A 48 x 6 mm bar clamped at the left, pinned at the tip: (fem, B, pins, clamp)."""
    soft = get_material("silicone")
    stiff = Material("stiff", mu=30 * soft.mu, kappa=30 * soft.kappa)
    mesh = grid2d(nx, ny, 48.0, 6.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    tip = np.flatnonzero(np.isclose(V[:, 0], 48.0))
    return fem, mesh.boundary_vertices, PinActuators(tip), ClampActuators([left])


def test_transferred_layout_reaches_planted_targets():
    """Targets from a known layout (stiff left half) on the fine bar; the layout optimized
    on a bar of half the resolution, transferred and re-solved on the fine one, gets to at
    most a quarter of the fine homogeneous error; the homogeneous start competes."""
    fem, B, pins, clamp = _bar(24, 4)
    V = fem.mesh.vertices
    rho_true = (V[fem.mesh.cells].mean(axis=1)[:, 0] < 24.0).astype(float)
    f = np.zeros_like(V)
    tip = pins.vertices
    f[tip, 1] = 0.2 * fem.force_scale / tip.size
    left = clamp.groups[0]
    X = simulate(fem, Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left]),
                 rho_true).x[None]
    homog = solve(build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1,
                                x_init=X), "ipopt")
    assert homog.success, homog.status
    # the coarse bar's vertices are fine vertices: its targets are theirs
    fem_c, B_c, pins_c, clamp_c = _bar(12, 2)
    idx = np.array([np.flatnonzero(np.all(np.isclose(V, p), axis=1))[0]
                    for p in fem_c.mesh.vertices])
    X_c = X[:, idx]
    homog_c = solve(build_problem(fem_c, [TargetDistance(X_c[:, B_c], B_c), pins_c, clamp_c],
                                  n_poses=1, x_init=X_c), "ipopt")
    assert homog_c.success, homog_c.status
    layout = material_optimization(fem_c, X_c[:, B_c], B_c, [pins_c, clamp_c], Stage3Config(),
                                   x_init=homog_c.x, start=homog_c)
    assert layout.rho.any()
    st = transferred_materials(fem, X[:, B], B, [pins, clamp], Stage3Config(), layout,
                               fem_c.mesh, x_init=homog.x, start=homog)
    assert st.result.success and st.chosen.startswith("the layout mesh's k_mat step"), st.chosen
    assert st.result.distance <= 0.25 * st.start_distance, (st.result.distance,
                                                            st.start_distance)
    assert st.start_distance == pytest.approx(homog.distance, rel=1e-6)
    assert set(np.unique(st.rho)) <= {0.0, 1.0} and st.rho.shape == (fem.mesh.n_cells,)
    info = st.layout_mesh
    assert info["elements"] == fem_c.mesh.n_cells and info["outside_centroids"] == 0
    assert info["distance"] == layout.result.distance
    assert info["transferred"]["distance"] == st.result.distance
    assert st.steps == layout.steps
    assert st.total_iterations > layout.total_iterations
    # the problem is the fine layout's: its state is the re-solved one
    np.testing.assert_array_equal(st.problem.rho(st.result.z), st.rho)


def test_all_soft_layout_keeps_the_homogeneous_start():
    """A layout mesh whose own winner is the homogeneous start transfers nothing."""
    fem, B, pins, clamp = _bar(8, 2)
    X = fem.mesh.vertices[None].copy()
    X[0, :, 1] += 0.02 * fem.mesh.vertices[:, 0] ** 2 / 48.0
    homog = solve(build_problem(fem, [TargetDistance(X[:, B], B), pins, clamp], n_poses=1,
                                x_init=X), "ipopt")
    layout = material_optimization(fem, X[:, B], B, [pins, clamp], Stage3Config(),
                                   x_init=homog.x, start=homog)
    import dataclasses

    layout = dataclasses.replace(layout, rho=np.zeros_like(layout.rho),
                                 chosen="homogeneous start")
    st = transferred_materials(fem, X[:, B], B, [pins, clamp], Stage3Config(), layout,
                               fem.mesh, x_init=homog.x, start=homog)
    assert st.chosen == "homogeneous start" and not st.rho.any()
    assert st.layout_mesh["transferred"] is None


def test_layout_mesh_settings_are_checked():
    for bad, msg in (({"layout_edge_length_fac": -0.1}, "layout_edge_length_fac must be None"),
                     ({"layout_edge_length_fac": 1.5}, "lie in"),
                     ({"layout_epsilon": 0.0}, "layout_epsilon must be > 0"),
                     ({"layout_cache": "sub/x.vtu"}, "layout_cache must be a file name"),
                     ({"layout_cache": "x.obj"}, "ending in .vtu"),
                     ({"layout_edge_length_fac": "0.03"}, "must be a number"),
                     ({"layout_model": "/abs/medium"}, "relative to the model's"),
                     ({"layout_model": "medium", "layout_edge_length_fac": 0.05},
                      "not both")):
        with pytest.raises(ValueError, match=msg):
            Stage3Config(**bad)
    assert Stage3Config(layout_edge_length_fac=0.0).layout_edge_length_fac == 0.0


def test_layout_mesh_needs_a_surface_model(tmp_path):
    """A 2D model's rest is its triangle mesh, not a surface to tetrahedralize again: the
    model check names it."""
    from characterdesign.io import validate_model

    d = tmp_path / "bar"
    write_pinned_bar_model(d, pinned_bar_toml("bar", '"actuation", "materials"')
                           + "[stage3]\nlayout_edge_length_fac = 0.05\n")
    rep = validate_model(d)
    assert any("is not a closed 3D surface" in p for p in rep.problems), rep.problems


def test_layout_model_must_exist_and_match(tmp_path):
    """A layout model folder without model.toml is named by the model check; one that is
    not a version of the model (other poses, materials) is refused when stage 3 loads it."""
    from characterdesign.io import load_model, validate_model
    from characterdesign.pipeline import UnsupportedModelError, layout_model

    d = tmp_path / "bar"
    toml = pinned_bar_toml("bar", '"actuation", "materials"')
    write_pinned_bar_model(d, toml + '[stage3]\nlayout_model = "coarse"\n')
    rep = validate_model(d)
    assert any("coarse holds no model.toml" in p for p in rep.problems), rep.problems
    write_pinned_bar_model(d / "coarse", toml.replace('"pose1.obj", "pose2.obj"', '"pose1.obj"')
                           .replace('soft = "silicone"', 'soft = "tangoblack"'),
                           displacements=(((0, 0), (0, 4)),))
    assert validate_model(d).ok, validate_model(d).problems
    model = load_model(d)
    with pytest.raises(UnsupportedModelError, match=r"not a version of it: poses \('pose1',\)"
                       r".*materials"):
        layout_model(model, Stage3Config(layout_model="coarse"))
    # stage 3's checkpoint key covers the layout model's files, the earlier stages' does not
    from characterdesign.pipeline import stage_key

    keys = [stage_key(model, "ipopt", {}, s) for s in (["actuation"], ["actuation", "materials"])]
    with open(d / "coarse" / "pose1.obj", "a") as fh:
        fh.write("# edited\n")
    assert stage_key(model, "ipopt", {}, ["actuation"]) == keys[0]
    assert stage_key(model, "ipopt", {}, ["actuation", "materials"]) != keys[1]


def test_interpolated_positions_reproduce_an_affine_motion():
    """Linear elements carry an affine deformation exactly, inside the layout mesh and (the
    nearest element's map extended) outside it."""
    coarse = box3d(3, 2, 1, (6.0, 2.0, 2.0))
    A = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.2]])
    b = np.array([0.5, -1.0, 2.0])
    x = np.stack([coarse.vertices @ A.T + b, coarse.vertices * 2.0])
    pts = np.array([[0.3, 0.4, 1.9], [5.9, 1.5, 0.1], [3.0, 1.0, 1.0], [6.5, 1.0, 1.0],
                    [-0.4, -0.2, 0.5]])
    got = interpolated_positions(coarse, x, pts)
    np.testing.assert_allclose(got[0], pts @ A.T + b, atol=1e-12)
    np.testing.assert_allclose(got[1], 2.0 * pts, atol=1e-12)
