"""Reading and writing meshes: exact round trips, vertex order, clear errors, atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from characterdesign.mesh import Mesh, MeshError
from characterdesign.mesh_io import (
    MeshFileError,
    read_mesh,
    read_points,
    read_surface,
    write_mesh_vtu,
    write_obj,
)

SQUARE_V = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]])
SQUARE_C = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])


def tet_mesh() -> Mesh:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1.0]]) * 0.1
    return Mesh(v, np.array([[0, 1, 2, 3], [1, 2, 3, 4]]))


def icosphere():
    import pyvista as pv

    return pv.Icosphere(radius=1.0, nsub=1)


# ---------------------------------------------------------------- VTU round trips
def test_vtu_round_trip_2d(tmp_path):
    m = Mesh(SQUARE_V, SQUARE_C)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(5, 2))
    path = write_mesh_vtu(tmp_path / "m.vtu", m, point_data={"u": u},
                          cell_data={"material": np.arange(4)})
    back = read_mesh(path)
    assert back.dim == 2
    np.testing.assert_array_equal(back.vertices, m.vertices)
    np.testing.assert_array_equal(back.cells, m.cells)
    import pyvista as pv

    grid = pv.read(path)
    np.testing.assert_array_equal(grid.point_data["u"], u)
    np.testing.assert_array_equal(grid.cell_data["material"], np.arange(4))
    np.testing.assert_array_equal(grid.points[:, 2], 0.0)


def test_vtu_round_trip_3d(tmp_path):
    m = tet_mesh()
    rng = np.random.default_rng(1)
    m = Mesh(m.vertices + rng.normal(scale=1e-3, size=m.vertices.shape), m.cells)
    write_mesh_vtu(tmp_path / "t.vtu", m)
    back = read_mesh(tmp_path / "t.vtu", unit_scale=10.0)
    assert back.dim == 3
    np.testing.assert_allclose(back.vertices, 10.0 * m.vertices, rtol=1e-15)
    np.testing.assert_array_equal(read_mesh(tmp_path / "t.vtu").vertices, m.vertices)
    np.testing.assert_array_equal(back.cells, m.cells)
    np.testing.assert_array_equal(read_points(tmp_path / "t.vtu"), m.vertices)


def test_vtu_data_shape_checked(tmp_path):
    with pytest.raises(ValueError, match="5 rows"):
        write_mesh_vtu(tmp_path / "m.vtu", Mesh(SQUARE_V, SQUARE_C), point_data={"u": np.ones(3)})
    with pytest.raises(ValueError, match=r"\.vtu"):
        write_mesh_vtu(tmp_path / "m.vtk", Mesh(SQUARE_V, SQUARE_C))
    assert os.listdir(tmp_path) == []


def test_msh_tetrahedra(tmp_path):
    import igl

    m = tet_mesh()
    igl.writeMSH(str(tmp_path / "t.msh"), np.asarray(m.vertices, dtype=np.float64),
                 np.zeros((0, 3), dtype=np.int64), np.asarray(m.cells),
                 np.zeros(0, dtype=np.int64), np.ones(m.n_cells, dtype=np.int64))
    back = read_mesh(tmp_path / "t.msh")
    np.testing.assert_array_equal(back.cells, m.cells)
    np.testing.assert_allclose(back.vertices, m.vertices)


# ---------------------------------------------------------------- OBJ: exact order
def test_obj_points_order_and_values_preserved(tmp_path):
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(50, 3)) * 1e3
    pts[7] = pts[3]  # duplicates must stay duplicates
    write_obj(tmp_path / "pose.obj", pts)
    np.testing.assert_array_equal(read_points(tmp_path / "pose.obj"), pts)
    np.testing.assert_array_equal(read_points(tmp_path / "pose.obj", unit_scale=1e-3),
                                  pts * 1e-3)


def test_obj_with_texture_coordinates_keeps_file_order(tmp_path):
    """vtkOBJReader would duplicate and reorder these vertices; ours must not."""
    text = "\n".join([
        "# corners with different texture coordinates",
        "v 0 0 0", "v 1 0 0", "v 0 1 0", "v 1 1 0", "v 5 5 5",
        "vt 0 0", "vt 1 0", "vt 0 1", "vt 1 1", "vt 0.5 0.5", "vn 0 0 1",
        "g part", "usemtl skin",
        "f 3/1/1 2/2/1 1/3/1",
        "f 2/5/1 3/4/1 4/1/1",
        "f -1 -2 -3 -4",  # a quad with relative indices
        "",
    ])
    (tmp_path / "tex.obj").write_text(text)
    pts = read_points(tmp_path / "tex.obj")
    np.testing.assert_array_equal(pts, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 5, 5]])
    v, f = read_surface(tmp_path / "tex.obj")
    np.testing.assert_array_equal(f, [[2, 1, 0], [1, 2, 3], [4, 3, 2], [4, 2, 1]])


def test_obj_round_trip_surface_and_2d(tmp_path):
    s = icosphere()
    v = np.asarray(s.points, dtype=np.float64)
    f = s.faces.reshape(-1, 4)[:, 1:]
    write_obj(tmp_path / "s.obj", v, f)
    v2, f2 = read_surface(tmp_path / "s.obj")
    np.testing.assert_array_equal(v2, v)
    np.testing.assert_array_equal(f2, f)
    m = Mesh(SQUARE_V, SQUARE_C)
    write_obj(tmp_path / "flat.obj", m.vertices, m.cells)
    back = read_mesh(tmp_path / "flat.obj")
    assert back.dim == 2
    np.testing.assert_array_equal(back.vertices, m.vertices)
    assert read_points(tmp_path / "flat.obj").shape == (5, 2)
    assert read_points(tmp_path / "flat.obj", dim=3).shape == (5, 3)
    with pytest.raises(MeshFileError, match="z to be 0"):
        read_points(tmp_path / "s.obj", dim=2)


def test_ply_and_stl(tmp_path):
    s = icosphere()
    s.save(tmp_path / "s.ply")
    s.save(tmp_path / "s.stl")
    pts = np.asarray(s.points)
    np.testing.assert_allclose(read_points(tmp_path / "s.ply"), pts, rtol=1e-6)
    v, f = read_surface(tmp_path / "s.ply")
    np.testing.assert_array_equal(f, s.faces.reshape(-1, 4)[:, 1:])
    # STL: corners merged by first appearance; same triangles, same count
    v, f = read_surface(tmp_path / "s.stl")
    assert len(v) == s.n_points and len(f) == s.n_cells
    np.testing.assert_allclose(v[f], pts[s.faces.reshape(-1, 4)[:, 1:]], atol=1e-6)


# ---------------------------------------------------------------- errors
def test_missing_file_names_path(tmp_path):
    path = tmp_path / "nope.vtu"
    for reader in (read_mesh, read_surface, read_points):
        with pytest.raises(FileNotFoundError, match="nope.vtu"):
            reader(path)


def test_surface_given_as_mesh_suggests_tetrahedralize(tmp_path):
    s = icosphere()
    write_obj(tmp_path / "body.obj", s.points, s.faces.reshape(-1, 4)[:, 1:])
    with pytest.raises(MeshFileError, match=r"read_surface.*tetrahedralize_surface"):
        read_mesh(tmp_path / "body.obj")
    s.save(tmp_path / "body.vtk")
    with pytest.raises(MeshFileError, match="not in the plane z = 0"):
        read_mesh(tmp_path / "body.vtk")


def test_unreadable_files(tmp_path):
    (tmp_path / "bad.vtu").write_text("garbage")
    with pytest.raises(MeshFileError, match="bad.vtu"):
        read_mesh(tmp_path / "bad.vtu")
    (tmp_path / "bad.obj").write_text("garbage\n")
    with pytest.raises(MeshFileError, match="no vertices"):
        read_mesh(tmp_path / "bad.obj")
    (tmp_path / "bad2.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    with pytest.raises(MeshFileError, match="outside"):
        read_surface(tmp_path / "bad2.obj")
    assert read_points(tmp_path / "bad2.obj", dim=3).shape == (2, 3)  # faces are not needed
    (tmp_path / "bad.ply").write_text("garbage")
    with pytest.raises(MeshFileError, match="PLY"):
        read_surface(tmp_path / "bad.ply")
    (tmp_path / "bad.off").write_text("garbage")
    with pytest.raises(MeshFileError, match="OFF"):
        read_mesh(tmp_path / "bad.off")
    (tmp_path / "x.foo").write_text("1 2 3")
    with pytest.raises(MeshFileError, match="unsupported"):
        read_mesh(tmp_path / "x.foo")


def test_off_polygons_are_fan_triangulated(tmp_path):
    """libigl reads an all-quad OFF as (k, 4) faces: they are split as OBJ polygons are (the
    indices used to be regrouped into wrong triangles)."""
    V = [(0, 0), (1, 0), (1, 1), (0, 1), (2, 0), (2, 1), (3, 0), (3, 1)]
    quads = [(0, 1, 2, 3), (1, 4, 5, 2), (4, 6, 7, 5)]
    (tmp_path / "q.off").write_text(
        f"OFF\n{len(V)} {len(quads)} 0\n" + "".join(f"{x} {y} 0\n" for x, y in V)
        + "".join("4 " + " ".join(map(str, q)) + "\n" for q in quads))
    (tmp_path / "q.obj").write_text("".join(f"v {x} {y} 0\n" for x, y in V)
                                    + "".join("f " + " ".join(str(i + 1) for i in q) + "\n"
                                              for q in quads))
    off, obj = read_mesh(tmp_path / "q.off"), read_mesh(tmp_path / "q.obj")
    assert off.n_cells == 6
    np.testing.assert_array_equal(off.cells, obj.cells)
    assert off.volumes.sum() == pytest.approx(3.0)
    (tmp_path / "two.off").write_text(  # 2 quads: 8 indices, not a multiple of 3
        "OFF\n6 2 0\n" + "".join(f"{x} {y} 0\n" for x, y in V[:6])
        + "4 0 1 2 3\n4 1 4 5 2\n")
    assert read_mesh(tmp_path / "two.off").n_cells == 4


def test_mixed_cell_types_rejected(tmp_path):
    import pyvista as pv

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0], [1, 1, 0]])
    grid = pv.UnstructuredGrid({pv.CellType.TETRA: np.array([[0, 1, 2, 3]]),
                                pv.CellType.TRIANGLE: np.array([[1, 4, 2]])}, pts)
    grid.save(tmp_path / "mixed.vtu")
    with pytest.raises(MeshFileError, match="only tetrahedra or only triangles.*TETRA"):
        read_mesh(tmp_path / "mixed.vtu")


def test_invalid_mesh_in_file_names_file(tmp_path):
    import pyvista as pv

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    pv.UnstructuredGrid({pv.CellType.TETRA: np.array([[0, 2, 1, 3]])}, pts).save(
        tmp_path / "inv.vtu")
    with pytest.raises(MeshError, match=r"inv\.vtu.*inverted"):
        read_mesh(tmp_path / "inv.vtu")


def test_bad_unit_scale(tmp_path):
    write_obj(tmp_path / "p.obj", SQUARE_V)
    with pytest.raises(ValueError, match="unit_scale"):
        read_points(tmp_path / "p.obj", unit_scale=0)


# ---------------------------------------------------------------- atomic writes
def test_atomic_write_leaves_no_temp_files(tmp_path):
    m = Mesh(SQUARE_V, SQUARE_C)
    write_mesh_vtu(tmp_path / "m.vtu", m)
    write_obj(tmp_path / "m.obj", m.vertices, m.cells)
    write_obj(tmp_path / "m.obj", m.vertices, m.cells)  # overwrite in place
    assert sorted(os.listdir(tmp_path)) == ["m.obj", "m.vtu"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert (tmp_path / "m.vtu").stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_failed_write_keeps_old_file_and_no_temp(tmp_path, monkeypatch):
    import pyvista as pv

    m = Mesh(SQUARE_V, SQUARE_C)
    dest = write_mesh_vtu(tmp_path / "m.vtu", m)
    before = dest.read_bytes()

    def broken_save(self, filename, *args, **kwargs):
        with open(filename, "w") as fh:
            fh.write("half a file")
        raise OSError("disk full")

    monkeypatch.setattr(pv.UnstructuredGrid, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_mesh_vtu(dest, Mesh(SQUARE_V * 2, SQUARE_C))
    assert dest.read_bytes() == before
    assert os.listdir(tmp_path) == ["m.vtu"]


def test_write_into_missing_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="folder"):
        write_obj(tmp_path / "no" / "p.obj", SQUARE_V)
