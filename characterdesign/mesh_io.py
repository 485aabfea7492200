"""Reading and writing meshes, surfaces and point sets.

Formats
-------
- Triangles: ``.obj`` (own exact reader), ``.ply`` (pyvista), ``.stl`` (libigl), ``.off``
  (libigl). Triangles in z = 0 are a 2D simulation mesh; anything else is a surface, to be filled
  with :func:`characterdesign.meshing.tetrahedralize_surface`.
- Volume meshes: ``.vtu`` / ``.vtk`` / ``.vtp`` (pyvista), ``.msh`` (Gmsh 2.2, libigl).

Vertex order matters: target poses are matched to the rest mesh by vertex index, so every
reader here returns vertices exactly in file order and never merges or drops any. Two caveats:

- pyvista's OBJ reader (vtkOBJReader) duplicates and reorders vertices that carry per-corner
  texture coordinates or normals, and drops unreferenced ones; OBJ is therefore read by a small
  exact reader in this module.
- STL stores a triangle soup with no shared vertices. :func:`read_surface` and
  :func:`read_points` merge bitwise-equal corners, numbering vertices in order of first
  appearance; that order follows the face order of the file, which exporters do not promise to
  keep between poses. Use OBJ or PLY for poses.

Writers are atomic: they write a temporary file in the destination folder and move it into
place with :func:`os.replace`, so a crash never leaves a half-written file under the final name.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from characterdesign.mesh import Mesh, MeshError

log = logging.getLogger(__name__)

__all__ = [
    "MeshFileError",
    "read_mesh",
    "read_points",
    "read_surface",
    "write_mesh_vtu",
    "write_obj",
]

_SURFACE_SUFFIXES = (".obj", ".ply", ".stl", ".off")
_VTK_SUFFIXES = (".vtu", ".vtk", ".vtp")
_VOLUME_SUFFIXES = _VTK_SUFFIXES + (".msh",)

# VTK cell type ids used here.
_VTK_TRIANGLE = 5
_VTK_TETRA = 10


class MeshFileError(ValueError):
    """A file exists but cannot be read as what was asked for; the message names the file."""


# ====================================================================== helpers
def _existing(path) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"mesh file not found: {p}")
    if not p.is_file():
        raise MeshFileError(f"{p} is not a file")
    return p


def _check_scale(unit_scale: float) -> float:
    s = float(unit_scale)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"unit_scale must be positive and finite, got {unit_scale!r}")
    return s


def _read_obj(path: Path, *, with_faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Exact OBJ reader: ``v`` lines in file order, ``f`` lines fan-triangulated.

    Texture coordinates, normals, groups, materials and lines are ignored; negative (relative)
    face indices are resolved. ``with_faces=False`` skips (and does not check) the faces.
    """
    verts: list[tuple[float, float, float]] = []
    faces: list[tuple[int, int, int]] = []
    n_polygons = 0
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            pending = ""
            for lineno, raw in enumerate(fh, start=1):
                line = pending + raw.split("#", 1)[0].strip()
                if line.endswith("\\"):  # line continuation
                    pending = line[:-1] + " "
                    continue
                pending = ""
                if not line:
                    continue
                tok = line.split()
                if tok[0] == "v":
                    if len(tok) < 4:
                        raise MeshFileError(f"{path}:{lineno}: vertex needs 3 coordinates")
                    try:
                        verts.append((float(tok[1]), float(tok[2]), float(tok[3])))
                    except ValueError:
                        raise MeshFileError(f"{path}:{lineno}: bad vertex {line!r}") from None
                elif tok[0] == "f" and with_faces:
                    if len(tok) < 4:
                        raise MeshFileError(f"{path}:{lineno}: face needs 3 vertices")
                    idx = []
                    for t in tok[1:]:
                        try:
                            i = int(t.split("/", 1)[0])
                        except ValueError:
                            raise MeshFileError(f"{path}:{lineno}: bad face {line!r}") from None
                        if i == 0:
                            raise MeshFileError(f"{path}:{lineno}: face index 0 (OBJ is 1-based)")
                        idx.append(i - 1 if i > 0 else len(verts) + i)
                    if len(idx) > 3:
                        n_polygons += 1
                    faces.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    except UnicodeError as exc:  # pragma: no cover - errors="replace" avoids most of these
        raise MeshFileError(f"{path}: not a text OBJ file ({exc})") from None
    if not verts:
        raise MeshFileError(f"{path}: no vertices ('v' lines) found; is this an OBJ file?")
    v = np.array(verts, dtype=np.float64)
    f = np.array(faces, dtype=np.int64).reshape(-1, 3)
    bad = np.flatnonzero(((f < 0) | (f >= len(v))).any(axis=1))
    if bad.size:
        raise MeshFileError(
            f"{path}: faces {bad.tolist()[:10]} refer to vertices outside 1..{len(v)}"
        )
    if n_polygons:
        log.info("%s: fan-triangulated %d polygons with more than 3 vertices", path, n_polygons)
    return v, f


def _ply_vertex_count(path: Path) -> int | None:
    """Vertex count declared in a PLY header (the header is ASCII even for binary PLY)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    if not head.startswith(b"ply"):
        raise MeshFileError(f"{path}: not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    for line in head[: end if end >= 0 else None].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == b"element" and parts[1] == b"vertex":
            return int(parts[2])
    return None


def _read_vtk_dataset(path: Path):
    """Read with pyvista/VTK, turning VTK errors into MeshFileError and keeping them quiet."""
    import pyvista as pv

    try:
        with pv.vtk_verbosity("off"), pv.VtkErrorCatcher(raise_errors=True, send_to_logging=False):
            reader = pv.get_reader(str(path))
            alg = reader.reader
            if hasattr(alg, "SetDuplicatePointsForFaceTexture"):  # PLY: keep vertex order
                alg.SetDuplicatePointsForFaceTexture(False)
            alg.Update()
    except Exception as exc:  # VTKExecutionError, ValueError for unknown suffixes, ...
        first = str(exc).strip().splitlines()
        detail = first[1] if len(first) > 1 else (first[0] if first else type(exc).__name__)
        raise MeshFileError(f"cannot read {path}: {detail}") from exc
    data = pv.wrap(alg.GetOutputDataObject(0))
    if data is None or data.n_points == 0:
        raise MeshFileError(f"cannot read {path}: no points (empty or corrupt file)")
    return data


def _cells_by_type(data, path: Path) -> dict[int, np.ndarray]:
    """{vtk cell type id: (m, k) connectivity} of any pyvista dataset."""
    grid = data if hasattr(data, "celltypes") else data.cast_to_unstructured_grid()
    return {int(t): np.asarray(c, dtype=np.int64) for t, c in grid.cells_dict.items()}


def _cell_type_names(types) -> str:
    from pyvista import CellType

    names = []
    for t in sorted(types):
        try:
            names.append(CellType(t).name)
        except ValueError:
            names.append(f"type {t}")
    return ", ".join(names)


def _merge_first_appearance(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge bitwise-equal vertices (STL soups), numbered by first appearance."""
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return v[first[order]], rank[inverse.ravel()][f]


def _read_stl(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import igl

    try:
        v, f, _ = igl.readSTL(str(path))  # one vertex per triangle corner
    except Exception as exc:
        raise MeshFileError(f"cannot read {path} as STL: {exc}") from exc
    if len(f) == 0:
        raise MeshFileError(f"{path}: no triangles in STL file")
    v, f = _merge_first_appearance(np.asarray(v, dtype=np.float64), np.asarray(f, np.int64))
    log.info(
        "%s: merged STL corners into %d vertices in order of first appearance (STL has no "
        "vertex order; prefer OBJ/PLY for poses)", path, len(v),
    )
    return v, f


def _read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import igl

    with open(path, "rb") as fh:
        magic = fh.read(16).lstrip()
    if not any(magic.startswith(m) for m in (b"OFF", b"COFF", b"NOFF", b"CNOFF")):
        raise MeshFileError(f"{path}: not an OFF file (first line should be OFF)")
    try:
        v, f, _ = igl.readOFF(str(path))
    except Exception as exc:
        raise MeshFileError(f"cannot read {path} as OFF: {exc} (libigl reads OFF files whose "
                            "faces all have the same number of vertices)") from exc
    f = np.asarray(f, dtype=np.int64)
    if f.size == 0:
        f = f.reshape(0, 3)
    if f.ndim != 2 or f.shape[1] < 3:
        raise MeshFileError(f"{path}: OFF faces read as an array of shape {f.shape}; expected "
                            "polygons of at least 3 vertices")
    if f.shape[1] > 3:  # polygons (libigl keeps them whole): fan-triangulated, as OBJ's are
        k = f.shape[1]
        log.info("%s: fan-triangulated %d polygons of %d vertices", path, f.shape[0], k)
        f = np.concatenate([f[:, [0, j, j + 1]] for j in range(1, k - 1)], axis=1).reshape(-1, 3)
    return np.asarray(v, dtype=np.float64), f


def _read_msh(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import igl

    with open(path, "rb") as fh:
        if not fh.read(64).lstrip().startswith(b"$MeshFormat"):
            raise MeshFileError(f"{path}: not a Gmsh .msh file (no $MeshFormat)")
    try:
        out = igl.readMSH(str(path))
    except Exception as exc:
        raise MeshFileError(
            f"cannot read {path} as Gmsh .msh (libigl reads format 2.2): {exc}"
        ) from exc
    x, tri, tet = (np.asarray(a) for a in out[:3])
    return x.astype(np.float64), tri.astype(np.int64).reshape(-1, 3), tet.astype(
        np.int64
    ).reshape(-1, 4)


def _read_triangles(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(V (n, 3), F (k, 3)) from a triangle-surface file, vertices in file order."""
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return _read_obj(path)
    if suffix == ".stl":
        return _read_stl(path)
    if suffix == ".off":
        return _read_off(path)
    if suffix == ".ply":
        declared = _ply_vertex_count(path)
        data = _read_vtk_dataset(path)
        if declared is not None and data.n_points != declared:
            raise MeshFileError(
                f"{path}: the PLY reader returned {data.n_points} vertices, the header "
                f"declares {declared}; vertex order would not match the file"
            )
        return _triangles_of(data, path)
    raise MeshFileError(
        f"{path}: unsupported surface format {suffix!r}; use one of {_SURFACE_SUFFIXES}"
    )


def _triangles_of(data, path: Path) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(data.points, dtype=np.float64)
    cells = _cells_by_type(data, path)
    if not cells:
        return v, np.zeros((0, 3), dtype=np.int64)
    if set(cells) != {_VTK_TRIANGLE}:
        raise MeshFileError(
            f"{path}: expected only triangles, found {_cell_type_names(cells)}; triangulate "
            "the surface first"
        )
    return v, cells[_VTK_TRIANGLE]


# ====================================================================== readers
def read_mesh(path, *, unit_scale: float = 1.0) -> Mesh:
    """Read a simulation mesh: 2D triangles in z = 0 or 3D tetrahedra.

    Parameters
    ----------
    path : str or Path
        ``.obj``, ``.ply``, ``.stl``, ``.off`` (triangles, all z = 0) or ``.vtu``, ``.vtk``,
        ``.vtp``, ``.msh`` (tetrahedra, or triangles in z = 0).
    unit_scale : float, default 1
        Factor applied to the coordinates (e.g. 1e-3 for a file in mm when the model is in m).

    Returns
    -------
    Mesh

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    MeshFileError
        For an unreadable file, an unsupported format, mixed or unsupported cell types, or a
        triangle surface that is not in z = 0 (a surface is no volume mesh: read it with
        :func:`read_surface` and fill it with ``meshing.tetrahedralize_surface``).
    MeshError
        If the mesh itself is invalid (inverted or degenerate elements, ...); the message
        starts with the file name.
    """
    p = _existing(path)
    scale = _check_scale(unit_scale)
    suffix = p.suffix.lower()
    if suffix in _SURFACE_SUFFIXES:
        v, cells = _read_triangles(p)
        kind = "triangles"
    elif suffix == ".msh":
        v, tri, tet = _read_msh(p)
        if len(tet):  # boundary triangles in a .msh are tags of the tet mesh's faces
            v, cells, kind = v, tet, "tetrahedra"
        else:
            v, cells, kind = v, tri, "triangles"
    elif suffix in _VTK_SUFFIXES:
        data = _read_vtk_dataset(p)
        v = np.asarray(data.points, dtype=np.float64)
        by_type = _cells_by_type(data, p)
        if set(by_type) == {_VTK_TETRA}:
            cells, kind = by_type[_VTK_TETRA], "tetrahedra"
        elif set(by_type) == {_VTK_TRIANGLE}:
            cells, kind = by_type[_VTK_TRIANGLE], "triangles"
        elif not by_type:
            raise MeshFileError(f"{p}: no cells")
        else:
            raise MeshFileError(
                f"{p}: a mesh must hold only tetrahedra or only triangles, found "
                f"{_cell_type_names(by_type)}"
            )
    else:
        raise MeshFileError(
            f"{p}: unsupported mesh format {suffix!r}; use one of "
            f"{_SURFACE_SUFFIXES + _VOLUME_SUFFIXES}"
        )
    if len(cells) == 0:
        raise MeshFileError(f"{p}: no elements (only points?)")
    if kind == "triangles" and v.shape[1] == 3 and np.any(v[:, 2] != 0):
        raise MeshFileError(
            f"{p} holds a triangle surface that is not in the plane z = 0 (max |z| = "
            f"{np.max(np.abs(v[:, 2])):.3g}), not a simulation mesh. For a 3D character read "
            "it with read_surface() and fill it with meshing.tetrahedralize_surface(); for a "
            "2D character put the outline in z = 0."
        )
    try:
        mesh = Mesh.from_arrays(v * scale, cells)
    except MeshError as exc:
        raise MeshError(f"{p}: {exc}") from None
    log.info("read %s: %r", p, mesh)
    return mesh


def read_surface(path, *, unit_scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface (OBJ, PLY, STL, OFF), vertices in file order.

    Nothing is repaired or merged, except that STL corners are merged (see the module notes);
    check the result with ``meshing.check_surface``. OBJ and OFF polygons are fan-triangulated.

    Returns
    -------
    vertices : (n, 3) float64 array [file unit * unit_scale]
    faces : (k, 3) int64 array

    Raises
    ------
    FileNotFoundError, MeshFileError
    """
    p = _existing(path)
    scale = _check_scale(unit_scale)
    if p.suffix.lower() not in _SURFACE_SUFFIXES:
        raise MeshFileError(
            f"{p}: unsupported surface format {p.suffix!r}; use one of {_SURFACE_SUFFIXES}"
        )
    v, f = _read_triangles(p)
    if len(f) == 0:
        raise MeshFileError(f"{p}: no faces; read point sets with read_points()")
    return v * scale, f


def read_points(path, *, dim: int | None = None, unit_scale: float = 1.0) -> np.ndarray:
    """Read vertex positions only, exactly in file order (e.g. a target pose).

    Parameters
    ----------
    path : str or Path
        ``.obj`` (faces optional), ``.ply``, ``.off``, ``.vtu``/``.vtk``/``.vtp``, ``.msh``,
        or ``.stl`` (corners merged by first appearance; avoid for poses).
    dim : {None, 2, 3}
        2 drops z (which must be 0), 3 keeps it; None gives 2 if every z is 0, else 3.
    unit_scale : float, default 1

    Returns
    -------
    (n, dim) float64 array
    """
    p = _existing(path)
    scale = _check_scale(unit_scale)
    if dim not in (None, 2, 3):
        raise ValueError(f"dim must be None, 2 or 3, got {dim!r}")
    suffix = p.suffix.lower()
    if suffix == ".obj":
        v, _ = _read_obj(p, with_faces=False)
    elif suffix == ".stl":
        log.warning(
            "%s: STL has no vertex order; points are numbered by first appearance. Prefer "
            "OBJ or PLY for poses.", p,
        )
        v, _ = _read_stl(p)
    elif suffix == ".off":
        v, _ = _read_off(p)
    elif suffix == ".msh":
        v = _read_msh(p)[0]
    elif suffix == ".ply":
        declared = _ply_vertex_count(p)
        v = np.asarray(_read_vtk_dataset(p).points, dtype=np.float64)
        if declared is not None and len(v) != declared:
            raise MeshFileError(
                f"{p}: the PLY reader returned {len(v)} vertices, the header declares {declared}"
            )
    elif suffix in _VTK_SUFFIXES:
        v = np.asarray(_read_vtk_dataset(p).points, dtype=np.float64)
    else:
        raise MeshFileError(
            f"{p}: unsupported point format {suffix!r}; use one of "
            f"{_SURFACE_SUFFIXES + _VOLUME_SUFFIXES}"
        )
    v = np.array(v, dtype=np.float64).reshape(-1, 3)
    flat = bool(np.all(v[:, 2] == 0))
    if dim == 2 and not flat:
        raise MeshFileError(
            f"{p}: dim=2 needs every z to be 0 (max |z| = {np.max(np.abs(v[:, 2])):.3g})"
        )
    if dim == 2 or (dim is None and flat):
        v = v[:, :2]
    return v * scale


# ====================================================================== writers
def _umask() -> int:
    """The process umask, read without changing it where the OS allows (Linux)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: briefly set and restore it
    os.umask(mask)
    return mask


def _atomic_write(path, write: Callable[[str], None], suffix: str) -> Path:
    """Call ``write(tmp_path)`` on a temporary file beside ``path``, then move it into place."""
    dest = Path(path)
    folder = dest.parent if str(dest.parent) else Path(".")
    if not folder.is_dir():
        raise FileNotFoundError(f"folder does not exist: {folder}")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{dest.name}.", suffix=f".tmp{suffix}")
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        mode = dest.stat().st_mode & 0o7777 if dest.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)
        os.replace(tmp, dest)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return dest



def _atomic_stream(path, write: Callable, suffix: str = "") -> Path:
    """Call ``write(fh)`` with a binary file handle of a temporary file beside ``path``, then
    move it into place (:func:`_atomic_write` for writers that take a handle)."""
    def to_path(tmp):
        with open(tmp, "wb") as fh:
            write(fh)

    return _atomic_write(path, to_path, suffix)


def _atomic_text(path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically (:func:`_atomic_stream`)."""
    data = text.encode()
    return _atomic_stream(path, lambda fh: fh.write(data))


def _data_arrays(data: Mapping | None, n: int, what: str) -> dict[str, np.ndarray]:
    out = {}
    for name, arr in (data or {}).items():
        a = np.asarray(arr)
        if a.ndim == 0 or a.shape[0] != n:
            raise ValueError(f"{what} {name!r} must have {n} rows, got shape {a.shape}")
        out[str(name)] = a
    return out


def write_mesh_vtu(
    path,
    mesh: Mesh,
    *,
    point_data: Mapping[str, np.ndarray] | None = None,
    cell_data: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write a mesh (and optional per-vertex / per-element arrays) as a VTK ``.vtu`` file.

    2D meshes are written with z = 0 and are read back as 2D by :func:`read_mesh`. Coordinates
    are stored as float64 (binary), so a round trip is exact. The write is atomic.

    Parameters
    ----------
    path : str or Path, ending in ``.vtu``
    mesh : Mesh
    point_data : mapping of name -> (n_vertices, ...) array, optional
    cell_data : mapping of name -> (n_cells, ...) array, optional

    Returns
    -------
    Path written.
    """
    import pyvista as pv

    if Path(path).suffix.lower() != ".vtu":
        raise ValueError(f"write_mesh_vtu writes .vtu files, got {str(path)!r}")
    pdata = _data_arrays(point_data, mesh.n_vertices, "point_data")
    cdata = _data_arrays(cell_data, mesh.n_cells, "cell_data")
    pts = mesh.vertices
    if mesh.dim == 2:
        pts = np.column_stack([pts, np.zeros(mesh.n_vertices)])
    ctype = pv.CellType.TRIANGLE if mesh.dim == 2 else pv.CellType.TETRA
    grid = pv.UnstructuredGrid({ctype: np.asarray(mesh.cells)}, np.ascontiguousarray(pts))
    for name, a in pdata.items():
        grid.point_data[name] = a
    for name, a in cdata.items():
        grid.cell_data[name] = a

    def write(tmp: str) -> None:
        grid.save(tmp, binary=True)

    dest = _atomic_write(path, write, ".vtu")
    log.info("wrote %s: %r", dest, mesh)
    return dest


def write_obj(path, vertices, faces=None) -> Path:
    """Write vertices (and triangles) as an OBJ file, exactly and in order; atomic.

    Coordinates are written with 17 significant digits, so :func:`read_points` returns the same
    float64 values. 2D vertices get z = 0.

    Parameters
    ----------
    path : str or Path
    vertices : (n, 2) or (n, 3) array
    faces : (k, 3) integer array (0-based), optional
        Without faces the file is a point set (a pose).

    Returns
    -------
    Path written.
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] not in (2, 3):
        raise ValueError(f"vertices must have shape (n, 2) or (n, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices contain non-finite coordinates")
    if v.shape[1] == 2:
        v = np.column_stack([v, np.zeros(len(v))])
    f = None
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
            raise ValueError(f"faces must be an integer (k, 3) array, got {f.dtype} {f.shape}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"faces refer to vertices outside [0, {len(v) - 1}]")

    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="ascii", newline="\n") as fh:
            fh.write(f"# characterdesign: {len(v)} vertices, {0 if f is None else len(f)} faces\n")
            fh.writelines(f"v {x!r} {y!r} {z!r}\n" for x, y, z in v.tolist())
            if f is not None:
                fh.writelines(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in f.tolist())

    dest = _atomic_write(path, write, ".obj")
    log.info("wrote %s: %d vertices", dest, len(v))
    return dest
