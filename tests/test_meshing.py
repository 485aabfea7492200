"""Meshing: outlines -> triangles, surfaces -> tetrahedra, surface checks and repairs.

fTetWild is not deterministic, so the 3D tests check invariants (validity, positive volumes,
total volume, closed boundary), never exact meshes.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from characterdesign.mesh import Mesh
from characterdesign.meshing import (
    SurfaceError,
    SurfaceReport,
    check_surface,
    decimate_surface,
    repair_surface,
    tetrahedralize_surface,
    triangulate_outline,
)

OUTER = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [1.0, 1.5], [0.0, 1.0]])  # area 2.5
HOLE = np.array([[0.5, 0.25], [0.5, 0.75], [1.0, 0.75], [1.0, 0.25]])  # area 0.25


def shoelace(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def boundary_loops(m: Mesh) -> int:
    """Number of closed loops formed by the 2D boundary edges."""
    e = m.boundary_facets
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(m.n_vertices,) * 2)
    n, labels = connected_components(g, directed=False)
    return np.unique(labels[m.boundary_vertices]).size


def min_angles_deg(m: Mesh) -> np.ndarray:
    x = m.vertices[m.cells]  # (m, 3, 2)
    out = []
    for i in range(3):
        a = x[:, (i + 1) % 3] - x[:, i]
        b = x[:, (i + 2) % 3] - x[:, i]
        cos = np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        out.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return np.min(out, axis=0)


def mean_edge_length(m: Mesh) -> float:
    x = m.vertices[m.cells]
    return float(np.mean(np.linalg.norm(x - np.roll(x, 1, axis=1), axis=2)))


# ====================================================================== 2D
def test_outline_with_hole():
    m = triangulate_outline(OUTER, [HOLE], edge_length=0.15)
    assert isinstance(m, Mesh) and m.dim == 2
    assert np.all(m.volumes > 0)
    np.testing.assert_allclose(m.volumes.sum(), shoelace(OUTER) - shoelace(HOLE), rtol=1e-12)
    bf = m.boundary_facets
    assert np.all(np.bincount(bf.ravel())[m.boundary_vertices] == 2)
    assert boundary_loops(m) == 2
    # the boundary normals point out of the material (divergence theorem)
    c = m.vertices[bf].mean(axis=1)
    np.testing.assert_allclose((m.facet_sizes[:, None] * m.facet_normals * c).sum(axis=0),
                               m.volumes.sum(), rtol=1e-12)
    # every input point is a mesh vertex
    for p in np.vstack([OUTER, HOLE]):
        assert np.min(np.linalg.norm(m.vertices - p, axis=1)) == 0.0
    assert min_angles_deg(m).min() >= 30.0 - 1e-6


@pytest.mark.parametrize("h", [0.1, 0.2])
def test_edge_length_roughly_respected(h):
    m = triangulate_outline(OUTER, edge_length=h)
    assert 0.5 * h < mean_edge_length(m) < 1.2 * h
    assert m.volumes.max() <= np.sqrt(3) / 4 * h**2 * (1 + 1e-9)


def test_max_area_and_finer_mesh():
    coarse = triangulate_outline(OUTER, max_area=0.05)
    fine = triangulate_outline(OUTER, max_area=0.005)
    assert fine.n_cells > coarse.n_cells
    assert fine.volumes.max() <= 0.005 * (1 + 1e-9)


def test_orientation_and_closing_point_do_not_matter():
    a = triangulate_outline(OUTER, [HOLE], max_area=0.05)
    b = triangulate_outline(np.vstack([OUTER[::-1], OUTER[-1:]]), [HOLE[::-1]], max_area=0.05)
    assert np.all(b.volumes > 0)
    np.testing.assert_allclose(a.volumes.sum(), b.volumes.sum(), rtol=1e-12)


def test_island_inside_hole():
    big = np.array([[0, 0], [10, 0], [10, 10], [0, 10.0]])
    hole = np.array([[2, 2], [8, 2], [8, 8], [2, 8.0]])
    island = np.array([[4, 4], [6, 4], [6, 6], [4, 6.0]])
    m = triangulate_outline([big, island], [hole], max_area=2.0)
    np.testing.assert_allclose(m.volumes.sum(), 100 - 36 + 4)
    assert boundary_loops(m) == 3


def test_no_refinement_without_size():
    m = triangulate_outline([[0, 0], [1, 0], [1, 1], [0, 1]], min_angle=None)
    assert m.n_vertices == 4 and m.n_cells == 2


@pytest.mark.parametrize(
    "outer, holes, match",
    [
        ([[0, 0], [1, 1], [1, 0], [0, 1]], (), "self-intersecting"),
        ([[0, 0], [1, 0]], (), "at least 3"),
        ([[0, 0], [1, 0], [np.nan, 1]], (), "non-finite"),
        ([[0, 0], [1, 0], [1, 0], [0, 1]], (), "zero-length"),
        ([[0, 0], [1, 0], [2, 0]], (), "folds back"),
        (OUTER, [HOLE + 5.0], "hole 0 is not inside"),
        (OUTER, [HOLE, HOLE + [0.3, 0.0]], "self-intersecting"),
        (OUTER, [np.array([[1.5, 0.5], [2.5, 0.5], [2.5, 0.7]])], "self-intersecting"),
        ([OUTER, OUTER * 0.2 + 0.2], (), "inside another outer loop"),
        (np.zeros((4, 3)), (), r"\(k, 2\)"),
    ],
)
def test_bad_outlines(outer, holes, match):
    with pytest.raises(ValueError, match=match):
        triangulate_outline(np.asarray(outer, dtype=float), holes)


@settings(max_examples=20, deadline=None)
@given(
    radii=st.lists(st.floats(0.5, 1.0), min_size=6, max_size=24),
    hole_scale=st.floats(0.05, 0.2),
    clockwise=st.booleans(),
)
def test_star_polygons_with_hole(radii, hole_scale, clockwise):
    """Any star-shaped polygon (with a small central square hole) meshes to its exact area."""
    t = np.linspace(0, 2 * np.pi, len(radii), endpoint=False)
    outer = np.column_stack([np.cos(t), np.sin(t)]) * np.asarray(radii)[:, None]
    if clockwise:
        outer = outer[::-1]
    hole = hole_scale * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1.0]])
    m = triangulate_outline(outer, [hole], max_area=0.05)
    assert np.all(m.volumes > 0)
    np.testing.assert_allclose(m.volumes.sum(), shoelace(outer) - shoelace(hole), rtol=1e-9)
    assert boundary_loops(m) == 2


def test_bad_size_parameters():
    with pytest.raises(ValueError, match="not both"):
        triangulate_outline(OUTER, max_area=0.1, edge_length=0.1)
    with pytest.raises(ValueError, match="edge_length"):
        triangulate_outline(OUTER, edge_length=-1)
    with pytest.raises(ValueError, match="min_angle"):
        triangulate_outline(OUTER, min_angle=40)


# ====================================================================== 3D surfaces
def icosphere(nsub: int = 1, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    import pyvista as pv

    s = pv.Icosphere(radius=radius, nsub=nsub)
    return np.asarray(s.points, dtype=np.float64), s.faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def polyhedron_volume(v, f) -> float:
    x = v[f]
    return float(np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6)


@pytest.fixture(scope="module")
def sphere():
    return icosphere(1)


@pytest.fixture(scope="module")
def sphere_tets(sphere, tmp_path_factory):
    v, f = sphere
    cwd = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("tetwild"))
    try:
        m = tetrahedralize_surface(v, f, edge_length_fac=0.2)
        leftovers = os.listdir(".")
    finally:
        os.chdir(cwd)
    return m, leftovers


def test_tetrahedralize_closed_surface(sphere, sphere_tets):
    v, f = sphere
    m, leftovers = sphere_tets
    assert isinstance(m, Mesh) and m.dim == 3
    assert np.all(m.volumes > 0)
    np.testing.assert_allclose(m.volumes.sum(), polyhedron_volume(v, f), rtol=0.02)
    bf = m.boundary_facets
    half = np.concatenate([bf[:, [0, 1]], bf[:, [1, 2]], bf[:, [2, 0]]])
    _, counts = np.unique(np.sort(half, axis=1), axis=0, return_counts=True)
    assert np.all(counts == 2)
    np.testing.assert_allclose(m.bbox_size, np.ptp(v, axis=0).max(), rtol=0.02)
    assert leftovers == []  # fTetWild's __tracked_surface.stl was cleaned up


def test_tetrahedralize_refuses_open_surface(sphere):
    v, f = sphere
    with pytest.raises(SurfaceError, match=r"surface is open: 3 boundary edges") as info:
        tetrahedralize_surface(v, f[1:])
    assert isinstance(info.value, ValueError)
    assert info.value.report is not None and not info.value.report.watertight


def test_tetrahedralize_refuses_inward_surface(sphere):
    v, f = sphere
    with pytest.raises(SurfaceError, match="inward"):
        tetrahedralize_surface(v, f[:, ::-1])


def test_tetrahedralize_refuses_a_part_that_faces_inward(sphere, tmp_path, monkeypatch):
    """A second, smaller sphere with reversed faces beside the first: the surface check sees
    a closed, positive total volume, and fTetWild drops the reversed part without a word.
    The volume comparison catches it."""
    from characterdesign.meshing import MeshingError

    v, f = sphere
    v2 = 0.5 * v + [3.0, 0.0, 0.0]
    V, F = np.vstack([v, v2]), np.vstack([f, f[:, ::-1] + len(v)])
    assert check_surface(V, F).ok  # total volume positive
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MeshingError, match="% off the surface's"):
        tetrahedralize_surface(V, F, edge_length_fac=0.2)


def test_check_closed_surface_ok(sphere):
    v, f = sphere
    r = check_surface(v, f)
    assert isinstance(r, SurfaceReport)
    assert r.ok and r.problems == []
    assert r.watertight and r.edge_manifold and r.vertex_manifold and r.consistently_oriented
    assert r.outward and r.n_components == 1 and r.n_self_intersecting_faces == 0
    assert (r.n_vertices, r.n_faces) == (42, 80)
    np.testing.assert_allclose(r.volume, polyhedron_volume(v, f))


def test_check_open_surface(sphere):
    v, f = sphere
    r = check_surface(v, f[1:])
    assert not r.watertight and r.n_boundary_edges == 3 and not r.ok
    assert any("open" in p for p in r.problems)


def test_check_non_manifold_edge(sphere):
    v, f = sphere
    e = f[0, :2]
    mid = v[e].mean(axis=0)
    fin = mid + 0.5 * mid / np.linalg.norm(mid)  # a fin sticking out of edge e
    r = check_surface(np.vstack([v, fin]), np.vstack([f, [e[0], e[1], len(v)]]))
    assert not r.edge_manifold and r.n_non_manifold_edges == 1
    assert any("non-manifold edges" in p for p in r.problems)


def test_check_non_manifold_vertex():
    tv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    assert check_surface(tv, tf).ok
    # a second tetrahedron touching the first only at vertex 0 (point-mirrored, so re-ordered)
    v = np.vstack([tv, -tv[1:]])
    f2 = np.where(tf == 0, 0, tf + 3)[:, ::-1]
    r = check_surface(v, np.vstack([tf, f2]))
    assert not r.vertex_manifold and r.n_non_manifold_vertices == 1
    assert r.edge_manifold and r.watertight and r.outward


def test_check_flipped_orientation(sphere):
    v, f = sphere
    r = check_surface(v, f[:, ::-1])
    assert r.consistently_oriented and not r.outward and r.volume < 0
    assert any("inward" in p for p in r.problems)
    f1 = f.copy()
    f1[5] = f1[5, ::-1]
    r = check_surface(v, f1)
    assert not r.consistently_oriented
    assert any("not consistently oriented" in p for p in r.problems)


def test_check_self_intersection_and_components(sphere):
    v, f = sphere
    two = np.vstack([f, f + len(v)])
    apart = check_surface(np.vstack([v, v + [5.0, 0, 0]]), two)
    assert apart.ok and apart.n_components == 2
    overlap = check_surface(np.vstack([v, v + [0.5, 0, 0]]), two)
    assert overlap.n_self_intersecting_faces > 0
    assert any("self-intersecting" in p for p in overlap.problems)


def test_check_triangle_soup_and_degenerate(sphere):
    v, f = sphere
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    r = check_surface(soup_v, soup_f)
    assert r.n_duplicate_vertices == len(soup_v) - len(v)
    assert r.n_self_intersecting_faces == 0  # touching along duplicated edges is no crossing
    assert any("duplicate vertices" in p for p in r.problems)
    f2 = np.vstack([f, [[0, 0, 1]]])
    assert check_surface(v, f2).n_degenerate_faces == 1


def test_check_rejects_non_arrays():
    with pytest.raises(SurfaceError, match=r"\(n, 3\)"):
        check_surface(np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(SurfaceError, match="outside"):
        check_surface(np.zeros((3, 3)), [[0, 1, 3]])


def test_repair_merges_duplicates(sphere):
    v, f = sphere
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    v2, f2, actions = repair_surface(soup_v, soup_f)
    assert any(f"merged {len(soup_v) - len(v)} duplicate vertices" in a for a in actions)
    assert len(v2) == len(v) and len(f2) == len(f)
    assert check_surface(v2, f2).ok
    # nothing to do -> nothing done
    v3, f3, actions = repair_surface(v, f)
    assert actions == []
    np.testing.assert_array_equal(f3, f)
    np.testing.assert_array_equal(v3, v)


def test_repair_only_when_asked(sphere):
    v, f = sphere
    _, _, actions = repair_surface(v[f].reshape(-1, 3), np.arange(3 * len(f)).reshape(-1, 3),
                                   remove_duplicates=False, reorient=False)
    assert actions == []


def test_repair_orientation_and_holes(sphere):
    v, f = sphere
    v2, f2, actions = repair_surface(v, f[:, ::-1])
    assert check_surface(v2, f2).ok and any("outward" in a for a in actions)
    f1 = f.copy()
    f1[5] = f1[5, ::-1]
    v2, f2, actions = repair_surface(v, f1)
    assert check_surface(v2, f2).ok and any("reversed 1 of 80" in a for a in actions)
    v2, f2, actions = repair_surface(v, f[1:], close_holes=True)
    assert check_surface(v2, f2).ok and any("closed 1 holes" in a for a in actions)


def test_decimate_keeps_a_closed_surface():
    v, f = icosphere(3)
    v2, f2 = decimate_surface(v, f, 200)
    assert len(f2) <= 210
    r = check_surface(v2, f2)
    assert r.ok
    np.testing.assert_allclose(r.volume, polyhedron_volume(v, f), rtol=0.1)
    with pytest.raises(ValueError, match="target_faces"):
        decimate_surface(v, f, 2)


# ====================================================================== size caps
def _no_meshing(*args, **kwargs):
    raise AssertionError("the mesher ran although the size asks for too many elements")


def test_edge_length_asking_for_too_many_triangles_is_refused_before_meshing(monkeypatch):
    """A 10 x 10 square at edge length 0.2 asks for 100 / (sqrt(3) / 4 * 0.04) = 5774
    triangles: above max_triangles=1000 it is refused before Triangle runs (a unit slip,
    edge length 1e-3, would ask for 2.3e8 and fill the memory), naming the estimate, the
    edge length and the outline's size; the default cap refuses the unit slip the same way."""
    import igl.triangle

    square = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)]
    monkeypatch.setattr(igl.triangle, "triangulate", _no_meshing)
    with pytest.raises(ValueError, match=r"2\.31e\+08 triangles.*max_triangles = 2000000"):
        triangulate_outline(square, edge_length=1e-3)  # refused long before Triangle
    with pytest.raises(ValueError, match=r"edge_length 0\.2 would make at least 5\.77e\+03 "
                                         r"triangles for an outline of 10 x 10 .*"
                                         r"max_triangles = 1000"):
        triangulate_outline(square, edge_length=0.2, max_triangles=1000)
    with pytest.raises(ValueError, match=r"max_area 0\.01 .*1e\+04 triangles"):
        triangulate_outline(square, max_area=0.01, max_triangles=1000)
    with pytest.raises(ValueError, match="max_triangles must be a positive integer"):
        triangulate_outline(square, edge_length=1.0, max_triangles=0)


def test_triangle_estimate_subtracts_the_holes():
    """A 10 x 10 frame around an 8 x 8 hole has area 36: at edge length 0.5 it asks for
    36 / 0.108 = 333 triangles, below a cap of 500 that the full square (924) exceeds; the
    mesh made stays within Triangle's usual 1.6 times the estimate."""
    square = np.array([(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)])
    hole = np.array([(1.0, 1.0), (1.0, 9.0), (9.0, 9.0), (9.0, 1.0)])
    with pytest.raises(ValueError, match="at least 924 triangles"):
        triangulate_outline(square, edge_length=0.5, max_triangles=500)
    m = triangulate_outline(square, [hole], edge_length=0.5, max_triangles=500)
    assert m.volumes.sum() == pytest.approx(36.0, rel=1e-12)
    assert 333 < m.n_cells < 2 * 333
    assert triangulate_outline(square, edge_length=0.5, max_triangles=None).n_cells > 500


def test_tet_edge_length_asking_for_too_many_tets_is_refused_before_meshing(sphere,
                                                                            monkeypatch):
    """The coarse unit icosphere (volume 3.66) at edge length fac 0.01 (of its diagonal
    3.46) asks for 3.66 / (0.0346^3 / (6 sqrt 2)) = 7.5e5 tets: above max_tets=1000 it is
    refused before fTetWild runs, with the edge length that fits."""
    import pytetwild

    v, f = sphere
    monkeypatch.setattr(pytetwild, "tetrahedralize", _no_meshing)
    with pytest.raises(ValueError, match=r"edge_length 0\.001 would make about 3\.1e\+10"):
        tetrahedralize_surface(v, f, edge_length=1e-3, check=False)  # the default cap
    with pytest.raises(ValueError, match=r"edge_length_fac 0\.01 \(edge length 0\.0346\) "
                                         r"would make about 7\.47e\+05 tetrahedra.*"
                                         r"max_tets = 1000.*edge_length_fac 0\.0907"):
        tetrahedralize_surface(v, f, edge_length_fac=0.01, max_tets=1000)
