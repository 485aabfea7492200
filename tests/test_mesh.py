"""Validation and derived topology of :class:`characterdesign.mesh.Mesh`."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from characterdesign.mesh import Mesh, MeshError, simplex_volumes


# ---------------------------------------------------------------- small structured meshes
def square_mesh(n: int = 3, size: float = 1.0) -> Mesh:
    """n x n grid of squares on [0, size]^2, each split into two CCW triangles."""
    x = np.linspace(0.0, size, n + 1)
    xx, yy = np.meshgrid(x, x, indexing="ij")
    v = np.column_stack([xx.ravel(), yy.ravel()])
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    cells = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return Mesh(v, cells)


def cube_mesh(n: int = 2, size: float = 1.0) -> Mesh:
    """n^3 grid of cubes on [0, size]^3, each split into the 6 Kuhn tetrahedra."""
    x = np.linspace(0.0, size, n + 1)
    g = np.stack(np.meshgrid(x, x, x, indexing="ij"), axis=-1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    cells = []
    for i, j, k in itertools.product(range(n), repeat=3):
        for perm in itertools.permutations(range(3)):
            corner = np.array([i, j, k])
            path = [tuple(corner)]
            for axis in perm:
                corner = corner.copy()
                corner[axis] += 1
                path.append(tuple(corner))
            cells.append([idx[p] for p in path])
    cells = np.array(cells)
    neg = simplex_volumes(g, cells) < 0
    cells[neg] = cells[neg][:, [1, 0, 2, 3]]  # test-data construction: make all positive
    return Mesh(g, cells)


# ---------------------------------------------------------------- validation errors
TRI_V = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
TRI_C = np.array([[0, 1, 2], [0, 2, 3]])


def test_valid_two_triangles():
    m = Mesh(TRI_V, TRI_C)
    assert m.dim == 2 and m.n_vertices == 4 and m.n_cells == 2
    np.testing.assert_allclose(m.volumes, [0.5, 0.5])


def test_non_finite_coordinates_named():
    v = TRI_V.copy()
    v[2, 1] = np.nan
    with pytest.raises(MeshError, match=r"non-finite coordinates at vertices 2"):
        Mesh(v, TRI_C)
    v[2, 1] = np.inf
    with pytest.raises(MeshError, match="non-finite"):
        Mesh(v, TRI_C)


def test_out_of_range_index_named():
    c = TRI_C.copy()
    c[1, 2] = 7
    with pytest.raises(MeshError, match=r"elements 1 have vertex indices outside \[0, 3\]"):
        Mesh(TRI_V, c)
    c[1, 2] = -1
    with pytest.raises(MeshError, match="outside"):
        Mesh(TRI_V, c)


def test_repeated_index_named():
    c = TRI_C.copy()
    c[0] = [0, 1, 1]
    with pytest.raises(MeshError, match=r"elements 0 repeat a vertex index"):
        Mesh(TRI_V, c)


def test_degenerate_element_named():
    v = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    c = np.array([[0, 1, 3], [0, 1, 2]])  # element 1 is collinear
    with pytest.raises(MeshError, match=r"elements 1 are degenerate"):
        Mesh(v, c)


def test_degenerate_tetrahedron_named():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1.0]])
    c = np.array([[0, 1, 2, 4], [0, 1, 2, 3]])  # element 1 is flat
    with pytest.raises(MeshError, match=r"elements 1 are degenerate"):
        Mesh(v, c)


def test_inverted_element_named_and_not_reoriented():
    c = np.array([[0, 1, 2], [0, 3, 2]])  # element 1 is clockwise
    c_before = c.copy()
    with pytest.raises(MeshError, match=r"elements 1 are inverted \(negative area\)"):
        Mesh(TRI_V, c)
    np.testing.assert_array_equal(c, c_before)  # the user's array is untouched


def test_inverted_tetrahedron_named():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    with pytest.raises(MeshError, match=r"elements 0 are inverted \(negative volume\)"):
        Mesh(v, np.array([[0, 2, 1, 3]]))


def test_unreferenced_vertex_named():
    v = np.vstack([TRI_V, [[5.0, 5.0]]])
    with pytest.raises(MeshError, match=r"vertices 4 are not referenced"):
        Mesh(v, TRI_C)


def test_2d_mesh_not_in_z0():
    v3 = np.column_stack([TRI_V, [0.0, 0.0, 0.1, 0.0]])
    with pytest.raises(MeshError, match=r"z = 0.*vertices 2"):
        Mesh.from_arrays(v3, TRI_C)
    m = Mesh.from_arrays(np.column_stack([TRI_V, np.zeros(4)]), TRI_C)
    assert m.dim == 2


def test_shape_errors():
    with pytest.raises(MeshError, match=r"shape \(n, 2\) or \(n, 3\)"):
        Mesh(np.zeros((4, 4)), TRI_C)
    with pytest.raises(MeshError, match="tetrahedra"):
        Mesh(np.zeros((4, 3)), TRI_C)
    with pytest.raises(MeshError, match="no elements"):
        Mesh(TRI_V, np.zeros((0, 3), dtype=int))
    with pytest.raises(MeshError, match="integer"):
        Mesh(TRI_V, TRI_C + 0.5)


def test_facet_shared_by_three_triangles():
    v = np.array([[0, 0], [1, 0], [0.5, 1], [0.5, -1], [0.7, 2.0]])
    c = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge 0-1 in three triangles
    with pytest.raises(MeshError, match=r"non-manifold.*1 facets.*elements 0, 1, 2"):
        Mesh(v, c)


def test_facet_shared_by_three_tetrahedra():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1], [0.2, 0.2, -1], [0.3, 0.3, 2]])
    c = np.array([[0, 1, 2, 3], [0, 2, 1, 4], [0, 1, 2, 5]])
    with pytest.raises(MeshError, match="non-manifold"):
        Mesh(v, c)


def test_overlapping_elements_named():
    """Two positively oriented elements sharing a facet in the same order lie on one side of
    it: a duplicate (here a cyclic renumbering) or a fold. Both were accepted before."""
    with pytest.raises(MeshError, match=r"overlapping elements: 3 facets.*elements 0, 1"):
        Mesh(np.array([[0, 0], [1, 0], [0, 1.0]]), np.array([[0, 1, 2], [1, 2, 0]]))
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.2, 0.5]])
    with pytest.raises(MeshError, match=r"overlapping elements: 1 facets"):
        Mesh(v, np.array([[0, 1, 2, 3], [0, 1, 2, 4]]))  # both above the face 0-1-2
    Mesh(np.vstack([v[:4], [0.2, 0.2, -0.5]]), np.array([[0, 1, 2, 3], [0, 2, 1, 4]]))


def test_coincident_vertices_named():
    """Two squares whose shared side has its own vertices in each: a crack, not one body."""
    v = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [1, 0], [2, 0], [2, 1], [1, 1.0]])
    c = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    with pytest.raises(MeshError, match=r"2 vertices repeat the coordinates.*1-4, 2-7"):
        Mesh(v, c)


def test_arrays_are_read_only_copies():
    v = TRI_V.copy()
    m = Mesh(v, TRI_C)
    v[0, 0] = 99.0
    assert m.vertices[0, 0] == 0.0
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0
    with pytest.raises(ValueError):
        m.cells[0, 0] = 1
    for name in ("boundary_facets", "boundary_facet_owner", "boundary_vertices", "facet_normals",
                 "facet_sizes", "vertex_normals", "volumes"):
        arr = getattr(m, name)
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = arr[0]


# ---------------------------------------------------------------- boundary and normals, 2D
def test_square_boundary_closed():
    n = 4
    m = square_mesh(n)
    bf = m.boundary_facets
    assert bf.shape == (4 * n, 2)
    # every boundary vertex starts exactly one edge and ends exactly one: closed, oriented loop
    assert np.all(np.bincount(bf[:, 0], minlength=m.n_vertices)[m.boundary_vertices] == 1)
    assert np.all(np.bincount(bf[:, 1], minlength=m.n_vertices)[m.boundary_vertices] == 1)
    assert np.all(np.bincount(bf.ravel())[m.boundary_vertices] == 2)
    assert m.boundary_vertices.size == 4 * n
    np.testing.assert_allclose(m.facet_sizes.sum(), 4.0)
    np.testing.assert_allclose(m.boundary_edge_length, 1.0 / n)


def _divergence_check(m: Mesh) -> None:
    """sum over boundary facets of size * n_k * centroid_k = volume, for each axis k."""
    centroid = m.vertices[m.boundary_facets].mean(axis=1)  # (k, d)
    flux = (m.facet_sizes[:, None] * m.facet_normals * centroid).sum(axis=0)  # (d,)
    np.testing.assert_allclose(flux, m.volumes.sum(), rtol=1e-12)
    # closed boundary: normals integrate to zero
    np.testing.assert_allclose((m.facet_sizes[:, None] * m.facet_normals).sum(axis=0), 0,
                               atol=1e-12)


def test_square_normals_outward():
    m = square_mesh(3, size=2.0)
    _divergence_check(m)
    mid = m.vertices[m.boundary_facets].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.facet_normals, mid - [1.0, 1.0]) > 0)
    np.testing.assert_allclose(np.linalg.norm(m.facet_normals, axis=1), 1.0)


def test_vertex_normals():
    m = square_mesh(2)
    vn = m.vertex_normals
    interior = np.setdiff1d(np.arange(m.n_vertices), m.boundary_vertices)
    np.testing.assert_array_equal(vn[interior], 0.0)
    np.testing.assert_allclose(np.linalg.norm(vn[m.boundary_vertices], axis=1), 1.0)
    corner = int(np.flatnonzero((m.vertices == [1.0, 1.0]).all(axis=1))[0])
    np.testing.assert_allclose(vn[corner], [np.sqrt(0.5), np.sqrt(0.5)])


# ---------------------------------------------------------------- boundary and normals, 3D
def test_cube_boundary_closed_and_outward():
    n = 2
    m = cube_mesh(n, size=1.5)
    np.testing.assert_allclose(m.volumes.sum(), 1.5**3)
    bf = m.boundary_facets
    assert bf.shape == (6 * 2 * n * n, 3)
    # each boundary edge lies in exactly two boundary triangles, traversed once each way
    half = np.concatenate([bf[:, [0, 1]], bf[:, [1, 2]], bf[:, [2, 0]]])
    _, counts = np.unique(np.sort(half, axis=1), axis=0, return_counts=True)
    assert np.all(counts == 2)
    _, dcounts = np.unique(half, axis=0, return_counts=True)
    assert np.all(dcounts == 1)
    _divergence_check(m)
    centroid = m.vertices[bf].mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", m.facet_normals, centroid - 0.75) > 0)
    np.testing.assert_allclose(m.facet_sizes.sum(), 6 * 1.5**2)
    assert m.boundary_facet_owner.shape == (bf.shape[0],)
    # the owner really contains the facet
    for f, e in zip(bf, m.boundary_facet_owner):
        assert set(f) <= set(m.cells[e])


def test_single_tet_normals():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    m = Mesh(v, np.array([[0, 1, 2, 3]]))
    _divergence_check(m)
    assert m.adjacency.nnz == 0


# ---------------------------------------------------------------- adjacency, size
@pytest.mark.parametrize("make", [lambda: square_mesh(3), lambda: cube_mesh(2)])
def test_adjacency_symmetric_with_facet_counts(make):
    m = make()
    a = m.adjacency
    assert a.shape == (m.n_cells, m.n_cells)
    assert (a != a.T).nnz == 0
    assert np.all(a.diagonal() == 0)
    assert set(np.unique(a.data)) == {1.0}
    d = m.dim
    n_boundary = m.boundary_facets.shape[0]
    n_interior = (m.n_cells * (d + 1) - n_boundary) // 2
    assert a.nnz == 2 * n_interior
    # elements with a boundary facet have fewer than d + 1 neighbours
    deg = np.asarray(a.sum(axis=1)).ravel()
    n_bfacets = np.bincount(m.boundary_facet_owner, minlength=m.n_cells)
    np.testing.assert_array_equal(deg + n_bfacets, d + 1)


def test_adjacency_two_triangles():
    m = Mesh(TRI_V, TRI_C)
    np.testing.assert_array_equal(m.adjacency.toarray(), [[0, 1], [1, 0]])


def test_bbox_size():
    assert square_mesh(2, size=3.0).bbox_size == pytest.approx(3.0)
    v = np.array([[0, 0], [4, 0], [0, 1.0]])
    assert Mesh(v, np.array([[0, 1, 2]])).bbox_size == pytest.approx(4.0)
    assert cube_mesh(1, size=0.5).bbox_size == pytest.approx(0.5)


@settings(max_examples=25, deadline=None)
@given(
    angle=st.floats(-np.pi, np.pi),
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 0.1),
    shift=st.tuples(*[st.floats(-10, 10)] * 3),
    scale=st.floats(0.1, 10),
)
def test_rigid_motion_keeps_invariants(angle, axis, shift, scale):
    """Rotating, scaling and shifting a cube keeps validity, volume ratio and the boundary."""
    base = cube_mesh(1)
    k = np.asarray(axis) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx
    m = Mesh(scale * base.vertices @ r.T + np.asarray(shift), base.cells)
    np.testing.assert_allclose(m.volumes.sum(), scale**3, rtol=1e-9)
    np.testing.assert_array_equal(m.boundary_facets, base.boundary_facets)
    _divergence_check_loose(m)


def _divergence_check_loose(m: Mesh) -> None:
    c = m.vertices[m.boundary_facets].mean(axis=1)
    flux = (m.facet_sizes[:, None] * m.facet_normals * c).sum(axis=0)
    np.testing.assert_allclose(flux, m.volumes.sum(), rtol=1e-8)


def test_a_clockwise_mesh_is_named_as_a_whole():
    """Every triangle clockwise (a mesh exported the other way round): one instruction instead
    of the list 0, 1, 2, ...; the same for a mesh of left-handed tetrahedra. One inverted
    element among others is still named by index."""
    m = square_mesh(3)
    with pytest.raises(MeshError, match=r"^every triangle is clockwise: reverse each face's "
                                        r"vertex order$"):
        Mesh(m.vertices, m.cells[:, ::-1])
    c = cube_mesh(2)
    with pytest.raises(MeshError, match=r"^every tetrahedron is inverted \(left-handed\): "
                                        r"swap two vertices of each"):
        Mesh(c.vertices, c.cells[:, [0, 1, 3, 2]])
    cells = m.cells.copy()
    cells[4] = cells[4, ::-1]
    with pytest.raises(MeshError, match=r"elements 4 are inverted \(negative area\)"):
        Mesh(m.vertices, cells)
