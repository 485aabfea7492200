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
    # A layout mesh that gave no layout (its solve failed) leaves the homogeneous layout.
    st = transferred_materials(fem, X[:, B], B, [pins, clamp], Stage3Config(), None,
                               fem.mesh, x_init=homog.x, start=homog, why_none="it failed")
    assert st.chosen == "homogeneous start" and st.layout_mesh["failed"] == "it failed"
    assert st.result.success and st.result.distance == pytest.approx(homog.distance)
    assert st.stop_reason == "step_failed" and st.stopped == "it failed"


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
    """A layout model folder without model.toml, or one that is not a version of the model
    (other poses), is named by the model check; the layout model's files enter stage 3's
    checkpoint key."""
    from characterdesign.io import load_model, validate_model
    from characterdesign.pipeline import stage_key

    d = tmp_path / "bar"
    toml = pinned_bar_toml("bar", '"actuation", "materials"')
    write_pinned_bar_model(d, toml + '[stage3]\nlayout_model = "coarse"\n')
    rep = validate_model(d)
    assert any("coarse holds no model.toml" in p for p in rep.problems), rep.problems
    write_pinned_bar_model(d / "coarse", toml.replace('"pose1.obj", "pose2.obj"', '"pose1.obj"'),
                           displacements=(((0, 0), (0, 4)),))
    rep = validate_model(d)
    assert rep.problems == ["[stage3].layout_model 'coarse' is not a version of this model: "
                            "its poses ['pose1'], the model's ['pose1', 'pose2']"], rep.problems
    (d / "coarse" / "model.toml").write_text(toml.replace('soft = "silicone"',
                                                          'soft = "tangoblack"'))
    assert validate_model(d).ok, validate_model(d).problems  # its materials are not used
    model = load_model(d)
    keys = [stage_key(model, "ipopt", {}, s) for s in (["actuation"], ["actuation", "materials"])]
    with open(d / "coarse" / "pose1.obj", "a") as fh:
        fh.write("# edited\n")
    assert stage_key(model, "ipopt", {}, ["actuation"]) == keys[0]
    assert stage_key(model, "ipopt", {}, ["actuation", "materials"]) != keys[1]
    from characterdesign.sweep import model_hash

    h = model_hash(d)
    with open(d / "coarse" / "pose2.obj", "a") as fh:
        fh.write("# edited\n")
    assert model_hash(d) != h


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


def test_interpolated_positions_in_2d_inside_and_outside():
    coarse = grid2d(4, 2, 8.0, 4.0)
    A, b = np.array([[0.9, -0.3], [0.2, 1.1]]), np.array([1.0, -2.0])
    x = (coarse.vertices @ A.T + b)[None]
    pts = np.array([[0.1, 0.1], [7.9, 3.9], [4.0, 2.0], [-1.0, 2.0], [9.0, -0.5]])
    np.testing.assert_allclose(interpolated_positions(coarse, x, pts)[0], pts @ A.T + b,
                               atol=1e-12)


def test_layout_actuators_carry_pins_and_clamps_to_another_mesh():
    """Pins go to their rest points on the layout mesh's surface (eq. 10 weights there, their
    forces kept), clamps to the layout model's groups of the same boxes; a group count that
    differs is refused."""
    from types import SimpleNamespace

    from characterdesign.pipeline import UnsupportedModelError, layout_actuators

    fine, coarse = box3d(8, 2, 2, (8.0, 2.0, 2.0)), box3d(4, 1, 1, (8.0, 2.0, 2.0))

    def groups(mesh, x0):
        return [np.flatnonzero(np.isclose(mesh.vertices[:, 0], x0))]

    tip = int(np.flatnonzero(np.all(np.isclose(fine.vertices, [8.0, 1.0, 2.0]), axis=1))[0])
    q = np.array([[[0.0, 0.1, -0.2]]])
    model = SimpleNamespace(name="box", mesh=fine, fixed_groups=groups(fine, 0.0),
                            clamp_groups=[])
    sub = SimpleNamespace(name="box_coarse", mesh=coarse, fixed_groups=groups(coarse, 0.0),
                          clamp_groups=[])
    pins, base = layout_actuators(model, sub, [PinActuators([tip], init=q),
                                               ClampActuators(model.fixed_groups, fixed=True)])
    np.testing.assert_allclose(pins.locations, [[8.0, 1.0, 2.0]], atol=1e-9)  # on an edge there
    W = pins.weight_matrix(coarse.n_vertices)
    assert W.shape == (1, coarse.n_vertices)
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0)
    np.testing.assert_array_equal(pins.init, q)
    assert base.fixed and np.array_equal(base.groups[0], sub.fixed_groups[0])
    sub.fixed_groups = groups(coarse, 0.0) + groups(coarse, 8.0)
    with pytest.raises(UnsupportedModelError, match="layout mesh has 2 fixed groups, the "
                                                    "model's mesh 1"):
        layout_actuators(model, sub, [ClampActuators(model.fixed_groups, fixed=True)])


def test_carried_state_moves_clamped_vertices_rigidly():
    """From a layout mesh's state whose clamp turned 0.5 rad, the model's clamped vertices
    (another group, another centroid) start exactly on a rigid motion fitted to the
    interpolated positions, and a fixed base exactly at rest."""
    from types import SimpleNamespace

    from characterdesign.actuators import rotation_matrix
    from characterdesign.stages import _carried_state

    fine, coarse = box3d(6, 2, 2, (6.0, 2.0, 2.0)), box3d(3, 1, 1, (6.0, 2.0, 2.0))
    R = rotation_matrix(np.array([0.0, 0.0, 0.5]), 3)
    Xc = coarse.vertices
    s = Xc[:, 0:1] / 6.0  # the right end turns, the left stays
    x_c = (1 - s) * Xc + s * (Xc @ R.T + [0.3, 0.1, 0.0])
    right = [np.flatnonzero(fine.vertices[:, 0] > 5.4)]
    left = [np.flatnonzero(fine.vertices[:, 0] < 0.1)]
    clamp, base = ClampActuators(right), ClampActuators(left, fixed=True)
    x, vals = _carried_state(fine, [clamp, base], coarse, SimpleNamespace(x=x_c[None]),
                             {"clamp_motion": np.zeros(6)})
    m = vals["clamp_motion"].reshape(1, 1, 6)
    np.testing.assert_allclose(x[0, right[0]], clamp.path(m[0], fine.vertices, 3)(1.0),
                               atol=1e-12)
    np.testing.assert_allclose(m[0, 0, :3], [0.0, 0.0, 0.5], atol=0.05)
    np.testing.assert_array_equal(x[0, left[0]], fine.vertices[left[0]])


def test_layout_edge_length_fac_tetrahedralizes_the_rest_surface_coarser(tmp_path):
    """A closed-surface model's layout mesh: its rest surface tetrahedralized again with the
    coarser edge length, cached with its record; the same targets and a fixed base of the
    same box; stage 3's checkpoint key covers the cache; a finer edge length is refused."""
    from characterdesign.io import load_model, validate_model
    from characterdesign.mesh_io import write_obj
    from characterdesign.pipeline import layout_model, stage_key

    box = box3d(8, 2, 2, (16.0, 4.0, 4.0))
    F = box.boundary_facets
    used = np.unique(F)
    V = box.vertices[used]
    F = np.searchsorted(used, F)
    d = tmp_path / "box"
    d.mkdir()
    write_obj(d / "rest.obj", V, F)
    P = V.copy()
    P[:, 2] += 0.02 * V[:, 0] ** 2 / 16.0  # a slight bend
    write_obj(d / "pose1.obj", P, F)
    tip = int(np.flatnonzero(np.all(np.isclose(V, [16.0, 2.0, 4.0]), axis=1))[0])
    toml = f"""name = "box"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj"]
stages = ["actuation", "materials"]
[materials]
soft = "tangoblack"
stiff = "veroclear"
[actuators]
kind = "pin"
vertices = [{tip}]
fixed_boxes = [[-1.0, -1.0, -1.0, 0.5, 5.0, 5.0]]
[meshing]
edge_length_fac = 0.06
[stage3]
layout_edge_length_fac = 0.2
"""
    (d / "model.toml").write_text(toml)
    rep = validate_model(d)
    assert rep.ok, rep.problems
    model = load_model(d)
    key = stage_key(model, "ipopt", {}, ["actuation", "materials"])
    cfg = Stage3Config(layout_edge_length_fac=0.2)
    sub = layout_model(model, cfg)
    assert sub.mesh.n_cells < model.mesh.n_cells, (sub.mesh, model.mesh)
    assert (d / "stage3_tets.vtu").is_file() and (d / "stage3_tets.vtu.json").is_file()
    np.testing.assert_array_equal(sub.targets, model.targets)
    assert len(sub.fixed_groups) == 1
    np.testing.assert_array_less(sub.mesh.vertices[sub.fixed_groups[0], 0], 0.5 + 1e-9)
    assert stage_key(model, "ipopt", {}, ["actuation", "materials"]) != key  # the cache
    # A design run makes the cache before it keys stage 3: a rerun restores every stage.
    from characterdesign.pipeline import design_model

    (d / "stage3_tets.vtu").unlink()
    (d / "stage3_tets.vtu.json").unlink()
    first = design_model(load_model(d), checkpoint_dir=tmp_path / "out")
    st3 = first.final.details
    assert st3.layout_mesh["elements"] < model.mesh.n_cells
    msgs = []
    again = design_model(load_model(d), checkpoint_dir=tmp_path / "out", progress=msgs.append)
    assert all(st.restored for st in again.stages), msgs
    np.testing.assert_array_equal(again.final.details.rho, st3.rho)
    (d / "model.toml").write_text(toml.replace("layout_edge_length_fac = 0.2",
                                               "layout_edge_length_fac = 0.05"))
    rep = validate_model(d)
    assert any("layout_edge_length_fac 0.05 must be larger than [meshing] edge_length_fac "
               "0.06" in p for p in rep.problems), rep.problems
