"""Meshing from what users have: 2D outlines -> triangles, closed surfaces -> tetrahedra.

Also checks, repairs and decimates triangle surfaces. Geometry libraries (libigl, pytetwild,
pymeshlab) are imported inside the functions that use them, so ``import characterdesign`` stays
fast.

Repairs never happen behind the user's back: :func:`tetrahedralize_surface` refuses a surface
that :func:`check_surface` finds problems with (pytetwild would silently fill holes of an open
surface), and :func:`repair_surface` changes a surface only in the ways it is asked to, reporting
what it did.

fTetWild (behind :func:`tetrahedralize_surface`) is not deterministic: two runs on the same
input give slightly different meshes. Generate a tet mesh once and keep it as data (for example
with :func:`characterdesign.mesh_io.write_mesh_vtu`) instead of regenerating it.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from characterdesign.mesh import Mesh, simplex_volumes

log = logging.getLogger(__name__)

__all__ = [
    "MAX_ELEMENTS",
    "MeshingError",
    "SurfaceError",
    "SurfaceReport",
    "check_surface",
    "decimate_surface",
    "repair_surface",
    "tetrahedralize_surface",
    "triangulate_outline",
]

# Above this many outline segments the all-pairs self-intersection test is skipped.
_MAX_SEGMENTS_FOR_INTERSECTION_TEST = 5_000
# File that fTetWild leaves in the working directory.
_FTETWILD_DEBRIS = "__tracked_surface.stl"
# A surface face whose area relative to (longest edge)^2 is below this is degenerate.
_DEGENERATE_RELATIVE_AREA = 1e-12
# Default cap on the elements a size parameter may ask for (triangles or tetrahedra): a unit
# slip (edge length 1e-3 on a 10-unit outline: about 2e8 triangles) would fill the memory.
MAX_ELEMENTS = 2_000_000


class SurfaceError(ValueError):
    """A triangle surface is unusable as given; the message lists what is wrong.

    Attributes
    ----------
    report : SurfaceReport or None
        The full check, when the error comes from :func:`check_surface`.
    """

    def __init__(self, message: str, report: "SurfaceReport | None" = None) -> None:
        super().__init__(message)
        self.report = report


class MeshingError(RuntimeError):
    """A meshing library failed or returned a mesh that breaks its own guarantees."""


# ====================================================================== 2D: outlines
def _as_loop(points, what: str) -> np.ndarray:
    """Validate one closed polygon given as (k, 2) points; drop a repeated closing point."""
    try:
        p = np.array(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a (k, 2) array of points: {exc}") from None
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{what} must be a (k, 2) array of points, got shape {p.shape}")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        raise ValueError(f"{what} has non-finite coordinates at points {bad.tolist()[:10]}")
    if p.shape[0] >= 2 and np.array_equal(p[0], p[-1]):
        p = p[:-1]  # the loop was given closed explicitly (last point = first point)
    if p.shape[0] < 3:
        raise ValueError(f"{what} needs at least 3 distinct points, got {p.shape[0]}")
    seg = np.roll(p, -1, axis=0) - p
    zero = np.flatnonzero(~(np.abs(seg) > 0).any(axis=1))
    if zero.size:
        raise ValueError(
            f"{what} repeats consecutive points {zero.tolist()[:10]} (zero-length segments)"
        )
    return p


def _as_loops(loops, what: str) -> list[np.ndarray]:
    """One (k, 2) array, or a sequence of them, -> list of validated loops."""
    try:
        arr = np.asarray(loops, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None  # ragged: loops of different lengths
    if arr is not None:
        if arr.size == 0:
            return []
        if arr.ndim == 2:
            return [_as_loop(arr, what)]
        if arr.ndim != 3:
            raise ValueError(
                f"{what} must be a (k, 2) array or a sequence of them, got shape {arr.shape}"
            )
    return [_as_loop(x, f"{what}[{i}]") for i, x in enumerate(loops)]


def _polygon_area(p: np.ndarray) -> float:
    """Signed area of a closed polygon (positive if counter-clockwise) [unit^2]."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _check_element_cap(cap, name: str) -> int | None:
    """``max_triangles`` / ``max_tets``: a positive integer, or None for no cap."""
    if cap is None:
        return None
    if isinstance(cap, bool) or not isinstance(cap, (int, np.integer)) or cap < 1:
        raise ValueError(f"{name} must be a positive integer or None, got {cap!r}")
    return int(cap)


def _points_in_polygon(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(len(q),) bool: which points of q lie inside polygon p (even-odd ray casting)."""
    a, b = p, np.roll(p, -1, axis=0)  # (k, 2) segment ends
    out = np.zeros(len(q), dtype=bool)
    chunk = max(1, 2_000_000 // max(1, len(p)))
    for i0 in range(0, len(q), chunk):
        qx, qy = q[i0:i0 + chunk, None, 0], q[i0:i0 + chunk, None, 1]  # (c, 1)
        crosses = (a[None, :, 1] > qy) != (b[None, :, 1] > qy)  # (c, k)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qy - a[None, :, 1]) / (b[None, :, 1] - a[None, :, 1])
            xint = a[None, :, 0] + t * (b[None, :, 0] - a[None, :, 0])
        out[i0:i0 + chunk] = np.count_nonzero(crosses & (qx < xint), axis=1) % 2 == 1
    return out


def _orient2d(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
        c[..., 0] - a[..., 0]
    )


def _check_no_intersections(loops: list[np.ndarray], names: list[str]) -> None:
    """Raise if any two segments of the loops touch or cross (adjacent segments excepted)."""
    starts = np.concatenate(loops)
    ends = np.concatenate([np.roll(p, -1, axis=0) for p in loops])
    loop_id = np.concatenate([np.full(len(p), i) for i, p in enumerate(loops)])
    local = np.concatenate([np.arange(len(p)) for p in loops])
    sizes = np.array([len(p) for p in loops])
    n = starts.shape[0]
    # A polygon that doubles back on itself (a zero-angle spike) at a vertex.
    prev_seg = starts - np.concatenate([np.roll(p, 1, axis=0) for p in loops])
    next_seg = ends - starts
    cross = prev_seg[:, 0] * next_seg[:, 1] - prev_seg[:, 1] * next_seg[:, 0]
    dot = np.einsum("ij,ij->i", prev_seg, next_seg)
    spike = np.flatnonzero((cross == 0) & (dot < 0))
    if spike.size:
        i = spike[0]
        raise ValueError(
            f"{names[loop_id[i]]} folds back on itself at point {local[i]} (zero-angle spike)"
        )
    if n > _MAX_SEGMENTS_FOR_INTERSECTION_TEST:
        log.info("outline has %d segments; skipping the self-intersection test", n)
        return
    chunk = max(1, 2_000_000 // n)
    for i0 in range(0, n, chunk):
        i = np.arange(i0, min(n, i0 + chunk))[:, None]  # (c, 1)
        j = np.arange(n)[None, :]  # (1, n)
        a, b = starts[i], ends[i]  # (c, 1, 2)
        c, d = starts[j], ends[j]  # (1, n, 2)
        o1, o2 = _orient2d(a, b, c), _orient2d(a, b, d)  # (c, n)
        o3, o4 = _orient2d(c, d, a), _orient2d(c, d, b)
        hit = (o1 * o2 <= 0) & (o3 * o4 <= 0)
        # Collinear segments pass the sign test even when far apart; require overlapping boxes.
        lo1, hi1 = np.minimum(a, b), np.maximum(a, b)
        lo2, hi2 = np.minimum(c, d), np.maximum(c, d)
        hit &= ((lo1 <= hi2) & (lo2 <= hi1)).all(axis=-1)
        same = loop_id[i] == loop_id[j]
        li, lj, k = local[i], local[j], sizes[loop_id[i]]
        adjacent = same & (((li - lj) % k == 1) | ((lj - li) % k == 1))
        hit &= (j > i) & ~adjacent
        if hit.any():
            r, s = np.argwhere(hit)[0]
            si, sj = i0 + r, s
            where_i = f"{names[loop_id[si]]} segment {local[si]}"
            where_j = f"{names[loop_id[sj]]} segment {local[sj]}"
            raise ValueError(
                f"outline is self-intersecting: {where_i} touches or crosses {where_j}"
            )


def triangulate_outline(
    outer,
    holes=(),
    *,
    max_area: float | None = None,
    edge_length: float | None = None,
    min_angle: float | None = 30.0,
    max_triangles: int | None = MAX_ELEMENTS,
) -> Mesh:
    """Triangulate a 2D region bounded by closed polygons (Shewchuk's Triangle via libigl).

    Parameters
    ----------
    outer : (k, 2) array or sequence of (k_i, 2) arrays
        Outer boundary loop(s) [model length unit], in either orientation. A loop may repeat its
        first point at the end. An outer loop may lie inside a hole (an island).
    holes : sequence of (k_j, 2) arrays, optional
        Hole loops, each inside an outer loop and not touching any other loop.
    max_area : float, optional
        Largest triangle area [unit^2].
    edge_length : float, optional
        Target edge length [unit]; converted to the area of an equilateral triangle with this
        side, ``sqrt(3) / 4 * edge_length**2``. Give at most one of ``max_area`` and
        ``edge_length``; with neither, only the quality constraint adds points.
    min_angle : float or None, default 30
        Smallest triangle angle [degrees], in ``[0, 34]`` (Triangle may not terminate above
        about 34); ``None`` or 0 turns quality refinement off.
    max_triangles : int or None, default 2,000,000 (:data:`MAX_ELEMENTS`)
        Refuse, before meshing, a ``max_area`` / ``edge_length`` that asks for more triangles
        than this (estimated as the region's area over ``max_area``; with the quality
        constraint Triangle makes about 1.6 times as many): a size in the wrong unit would
        otherwise fill the memory. Raise it for a really fine mesh; None turns the check off.

    Returns
    -------
    Mesh
        A 2D mesh with counter-clockwise triangles. Every input point is a mesh vertex;
        boundary segments may be split.

    Raises
    ------
    ValueError
        For a malformed loop (fewer than 3 points, non-finite, zero-length segments,
        self-intersecting or touching loops), a hole outside every outer loop, an outer loop
        inside another outer loop without a hole between, or bad size parameters (also a
        size that asks for more than ``max_triangles`` triangles).
    """
    import igl
    import igl.triangle

    outers = _as_loops(outer, "outer")
    if not outers:
        raise ValueError("outer: at least one outer loop is needed")
    hole_loops = _as_loops(holes, "holes") if holes is not None else []
    loops = outers + hole_loops
    names = [f"outer loop {i}" for i in range(len(outers))] + [
        f"hole {i}" for i in range(len(hole_loops))
    ]
    is_hole = np.array([False] * len(outers) + [True] * len(hole_loops))

    if max_area is not None and edge_length is not None:
        raise ValueError("give max_area or edge_length, not both")
    if edge_length is not None:
        if not (np.isfinite(edge_length) and edge_length > 0):
            raise ValueError(f"edge_length must be positive and finite, got {edge_length!r}")
        max_area = math.sqrt(3.0) / 4.0 * float(edge_length) ** 2
    if max_area is not None and not (np.isfinite(max_area) and max_area > 0):
        raise ValueError(f"max_area must be positive and finite, got {max_area!r}")
    if min_angle is not None and not (0 <= min_angle <= 34):
        raise ValueError(f"min_angle must be in [0, 34] degrees, got {min_angle!r}")
    max_triangles = _check_element_cap(max_triangles, "max_triangles")

    _check_no_intersections(loops, names)
    for p, name in zip(loops, names):
        if _polygon_area(p) == 0.0:
            raise ValueError(f"{name} encloses zero area")

    # Nesting: a loop's depth is the number of loops around it. With no intersections one
    # vertex per loop decides. Outer loops must be at even depth, holes at odd depth.
    rep = np.array([p[0] for p in loops])
    contains = np.array([_points_in_polygon(rep, p) for p in loops])  # (container, loop)
    np.fill_diagonal(contains, False)
    depth = contains.sum(axis=0)
    for k, name in enumerate(names):
        if is_hole[k] and depth[k] % 2 == 0:
            raise ValueError(
                f"{name} is not inside an outer loop (or lies inside another hole); "
                "a hole must be enclosed by material"
            )
        if not is_hole[k] and depth[k] % 2 == 1:
            raise ValueError(
                f"{name} lies inside another outer loop without a hole between them; "
                "merge them into one loop or add the hole"
            )
    if max_area is not None and max_triangles is not None:
        # Before any call of Triangle: the region's area (outer loops at even depth add,
        # holes at odd depth subtract) over the largest triangle's.
        region = sum((-1.0) ** int(k) * abs(_polygon_area(p)) for p, k in zip(loops, depth))
        estimate = region / float(max_area)
        if estimate > max_triangles:
            side = math.sqrt(4.0 / math.sqrt(3.0) * float(max_area))
            allp = np.concatenate(loops)
            w, h = (allp.max(axis=0) - allp.min(axis=0)).tolist()
            fits = math.sqrt(4.0 / math.sqrt(3.0) * region / max_triangles)
            given = (f"edge_length {edge_length:.3g}" if edge_length is not None
                     else f"max_area {max_area:.3g} (edge length {side:.3g})")
            raise ValueError(
                f"{given} would make at least {estimate:.3g} triangles for an outline of "
                f"{w:.4g} x {h:.4g} (area {region:.4g}), more than max_triangles = "
                f"{max_triangles}: is the size in the outline's unit? An edge length of at "
                f"least {fits:.3g} stays below the cap; pass max_triangles=... to allow more"
            )

    vertices = np.concatenate(loops)
    offsets = np.cumsum([0] + [len(p) for p in loops])
    edges = np.concatenate(
        [np.stack([np.arange(len(p)), np.roll(np.arange(len(p)), -1)], axis=1) + o
         for p, o in zip(loops, offsets[:-1])]
    ).astype(np.int64)

    hole_points = np.zeros((0, 2))
    if hole_loops:
        # Seed points inside the holes: the centroids of those triangles of a plain constrained
        # Delaunay triangulation of all loops that lie inside an even number of loops (that is,
        # outside the material). Robust for any hole shape, islands in holes included.
        cv, cf = igl.triangle.triangulate(vertices, edges, flags="pQ")[:2]
        cent = cv[cf].mean(axis=1)  # (t, 2)
        inside = np.zeros(len(cent), dtype=int)
        for p in loops:
            inside += _points_in_polygon(cent, p)
        hole_points = np.ascontiguousarray(cent[inside % 2 == 0])

    flags = "Qp"
    if min_angle:
        flags += f"q{np.format_float_positional(float(min_angle), trim='-')}"
    if max_area is not None:
        flags += f"a{np.format_float_positional(float(max_area), trim='-')}"
    log.debug("triangle flags %r, %d loops, %d hole seeds", flags, len(loops), len(hole_points))
    v, f = igl.triangle.triangulate(vertices, edges, hole_points, flags=flags)[:2]
    if f.shape[0] == 0:
        raise MeshingError(f"Triangle returned no triangles (flags {flags!r})")

    area = simplex_volumes(v, f)
    if np.all(area < 0):
        f = f[:, [0, 2, 1]]  # construction step: Triangle's output orientation, made CCW
    elif np.any(area <= 0):
        raise MeshingError(
            f"Triangle returned {np.count_nonzero(area <= 0)} triangles with non-positive or "
            "mixed orientation"
        )
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():  # Triangle can leave input points of eaten regions unused
        remap = np.cumsum(used) - 1
        v, f = v[used], remap[f]
    mesh = Mesh(v, f)
    log.info("triangulated outline: %d vertices, %d triangles", mesh.n_vertices, mesh.n_cells)
    return mesh


# ====================================================================== 3D: surfaces
def _as_surface(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate array shapes, finiteness and index range of a triangle surface."""
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise SurfaceError(f"surface vertices must have shape (n, 3), got {v.shape}")
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise SurfaceError(f"surface faces must be triangles of shape (k, 3), got {f.shape}")
    if f.shape[0] == 0:
        raise SurfaceError("surface has no faces")
    if not np.issubdtype(f.dtype, np.integer):
        if not (np.isfinite(f).all() and np.all(np.mod(f, 1) == 0)):
            raise SurfaceError("surface faces must hold integer vertex indices")
    f = f.astype(np.int64)
    bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
    if bad.size:
        raise SurfaceError(f"non-finite coordinates at surface vertices {bad.tolist()[:10]}")
    bad = np.flatnonzero(((f < 0) | (f >= v.shape[0])).any(axis=1))
    if bad.size:
        raise SurfaceError(
            f"faces {bad.tolist()[:10]} have vertex indices outside [0, {v.shape[0] - 1}]"
        )
    return v, f


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Volume enclosed by an outward-oriented closed surface (divergence theorem) [unit^3]."""
    x = v[f] - v.mean(axis=0)  # (k, 3, 3); centring reduces cancellation
    return float(np.einsum("ij,ij->i", x[:, 0], np.cross(x[:, 1], x[:, 2])).sum() / 6.0)


def _merge_exact_duplicates(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Merge bitwise-equal vertices, keeping first appearances in order; returns (V, F, n_merged)."""
    _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(first)  # unique rows in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    return v[first[order]], rank[inverse][f], v.shape[0] - first.size


@dataclass(frozen=True)
class SurfaceReport:
    """What :func:`check_surface` found about a triangle surface.

    A surface is fit for tetrahedralization (:attr:`ok`) if it is closed, edge- and
    vertex-manifold, free of self-intersections, degenerate faces and duplicate vertices, and
    consistently oriented with outward normals. Unreferenced vertices and several components are
    reported but are not problems.
    """

    n_vertices: int
    """Number of vertices, referenced or not."""
    n_faces: int
    """Number of triangles."""
    watertight: bool
    """No boundary edges (every edge is shared by at least two faces)."""
    edge_manifold: bool
    """No edge is shared by more than two faces."""
    vertex_manifold: bool
    """The faces around every referenced vertex form one fan."""
    n_boundary_edges: int
    """Edges used by one face only (the rims of holes)."""
    n_non_manifold_edges: int
    """Edges shared by three or more faces."""
    n_non_manifold_vertices: int
    """Referenced vertices whose faces form more than one fan (e.g. two cones tip to tip)."""
    n_self_intersecting_faces: int
    """Faces that intersect another face they share no vertex with (duplicates merged first);
    -1 if not checked."""
    consistently_oriented: bool
    """Every manifold interior edge is traversed in opposite directions by its two faces."""
    outward: bool
    """The signed volume is positive (normals point out), for a closed consistent surface."""
    n_duplicate_vertices: int
    """Vertices with exactly the coordinates of an earlier vertex (e.g. from an STL file)."""
    n_degenerate_faces: int
    """Faces that repeat a vertex index or have (numerically) zero area."""
    n_unreferenced_vertices: int
    """Vertices used by no face."""
    n_components: int
    """Connected components (through shared vertex indices)."""
    volume: float
    """Signed enclosed volume [unit^3]; meaningful for a closed, consistently oriented surface."""

    @property
    def problems(self) -> list[str]:
        """Human-readable list of what makes the surface unfit; empty if :attr:`ok`."""
        out = []
        if self.n_boundary_edges:
            out.append(
                f"surface is open: {self.n_boundary_edges} boundary edges (holes); close them "
                "in a modeller or with repair_surface(close_holes=True)"
            )
        if self.n_non_manifold_edges:
            out.append(
                f"{self.n_non_manifold_edges} non-manifold edges (shared by more than two faces)"
            )
        if self.n_non_manifold_vertices:
            out.append(
                f"{self.n_non_manifold_vertices} non-manifold vertices (faces around them form "
                "several fans)"
            )
        if self.n_self_intersecting_faces > 0:
            out.append(f"{self.n_self_intersecting_faces} self-intersecting faces")
        if self.n_duplicate_vertices:
            out.append(
                f"{self.n_duplicate_vertices} duplicate vertices (same coordinates as another "
                "vertex; typical of STL); merge them with repair_surface(remove_duplicates=True)"
            )
        if self.n_degenerate_faces:
            out.append(f"{self.n_degenerate_faces} degenerate faces (repeated index or zero area)")
        if not self.consistently_oriented:
            out.append(
                "faces are not consistently oriented (neighbours disagree on the normal "
                "direction); fix with repair_surface(reorient=True)"
            )
        elif self.watertight and self.edge_manifold and not self.outward:
            out.append(
                f"faces point inward (signed volume {self.volume:.4g} <= 0); reverse the vertex "
                "order of every face or use repair_surface(reorient=True)"
            )
        return out

    @property
    def ok(self) -> bool:
        """True if the surface has no :attr:`problems`."""
        return not self.problems


def check_surface(vertices, faces, *, self_intersections: bool = True) -> SurfaceReport:
    """Check a triangle surface before tetrahedralizing it; changes nothing.

    Parameters
    ----------
    vertices : (n, 3) array [model length unit]
    faces : (k, 3) integer array
    self_intersections : bool, default True
        Run the (pymeshlab) face-face intersection test; the slowest check.

    Returns
    -------
    SurfaceReport

    Raises
    ------
    SurfaceError
        Only for arrays that are no surface at all (wrong shape, non-finite coordinates, indices
        out of range).
    """
    import igl

    v, f = _as_surface(vertices, faces)
    n, k = v.shape[0], f.shape[0]

    # Edges: directed half-edges and their undirected keys.
    he = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3k, 2)
    und = np.sort(he, axis=1)
    proper = und[:, 0] != und[:, 1]
    und_keys, und_inv, und_cnt = np.unique(
        und[proper], axis=0, return_inverse=True, return_counts=True
    )
    und_inv = und_inv.ravel()
    n_boundary_edges = int(np.count_nonzero(und_cnt == 1))
    n_non_manifold_edges = int(np.count_nonzero(und_cnt > 2))
    # On a manifold edge the two half-edges must run in opposite directions.
    _, dir_inv, dir_cnt = np.unique(
        he[proper], axis=0, return_inverse=True, return_counts=True
    )
    dir_inv = dir_inv.ravel()
    same_dir = (dir_cnt[dir_inv] > 1) & (und_cnt[und_inv] == 2)
    consistently_oriented = not bool(same_dir.any())

    # Degenerate faces.
    x = v[f]  # (k, 3, 3)
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area2 = np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1)
    longest = np.max(np.linalg.norm(x - np.roll(x, 1, axis=1), axis=2), axis=1)
    zero_area = area2 <= _DEGENERATE_RELATIVE_AREA * np.maximum(longest, 1e-300) ** 2
    n_degenerate = int(np.count_nonzero(repeated | zero_area))

    referenced = np.zeros(n, dtype=bool)
    referenced[f.ravel()] = True
    good = f[~repeated]
    if good.shape[0]:
        vm = np.asarray(igl.is_vertex_manifold(good), dtype=bool)
        vm = np.concatenate([vm, np.zeros(max(0, n - vm.size), dtype=bool)])[:n]
        ref_good = np.zeros(n, dtype=bool)
        ref_good[good.ravel()] = True
        n_non_manifold_vertices = int(np.count_nonzero(ref_good & ~vm))
        comp = np.asarray(igl.vertex_components(f))
        n_components = int(np.unique(comp[referenced[: comp.size]]).size)
    else:
        n_non_manifold_vertices = 0
        n_components = 0

    _, first = np.unique(v, axis=0, return_index=True)
    n_duplicates = n - first.size

    n_self = -1
    if self_intersections:
        n_self = _count_self_intersections(v, f[~repeated])

    volume = _signed_volume(v, f)
    report = SurfaceReport(
        n_vertices=n,
        n_faces=k,
        watertight=n_boundary_edges == 0,
        edge_manifold=n_non_manifold_edges == 0,
        vertex_manifold=n_non_manifold_vertices == 0,
        n_boundary_edges=n_boundary_edges,
        n_non_manifold_edges=n_non_manifold_edges,
        n_non_manifold_vertices=n_non_manifold_vertices,
        n_self_intersecting_faces=n_self,
        consistently_oriented=consistently_oriented,
        outward=volume > 0,
        n_duplicate_vertices=int(n_duplicates),
        n_degenerate_faces=n_degenerate,
        n_unreferenced_vertices=int(n - np.count_nonzero(referenced)),
        n_components=n_components,
        volume=volume,
    )
    log.debug("surface check: %s", report)
    return report


def _count_self_intersections(v: np.ndarray, f: np.ndarray) -> int:
    """Faces intersecting a non-adjacent face; exact duplicates are merged first, since pymeshlab
    counts faces that merely touch along a duplicated edge (an STL triangle soup) as crossing."""
    import pymeshlab

    if f.shape[0] == 0:
        return 0
    mv, mf, _ = _merge_exact_duplicates(v, f)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mv, face_matrix=mf.astype(np.int32)))
    ms.compute_selection_by_self_intersections_per_face()
    return int(ms.current_mesh().selected_face_number())


def tetrahedralize_surface(
    vertices,
    faces,
    *,
    edge_length_fac: float = 0.05,
    edge_length: float | None = None,
    epsilon: float = 1e-3,
    coarsen: bool = False,
    check: bool = True,
    max_volume_error: float = 0.03,
    max_tets: int | None = MAX_ELEMENTS,
) -> Mesh:
    """Fill a closed triangle surface with tetrahedra (fTetWild via pytetwild).

    The output is not deterministic: runs on the same input differ in vertex and tet counts.
    Generate the mesh once and store it (:func:`characterdesign.mesh_io.write_mesh_vtu`);
    compare meshes by invariants (volume, closed boundary), never exactly.

    fTetWild writes ``__tracked_surface.stl`` into the working directory; it is deleted again
    unless a file of that name was there before the call.

    Parameters
    ----------
    vertices : (n, 3) array [model length unit]
    faces : (k, 3) integer array, outward oriented
    edge_length_fac : float, default 0.05
        Target tet edge length as a fraction of the bounding-box diagonal. Thin parts force
        finer meshes whatever this is; decimate the surface first (:func:`decimate_surface`).
    edge_length : float, optional
        Absolute target edge length [unit]; overrides ``edge_length_fac``.
    epsilon : float, default 1e-3
        Envelope: how far the tet boundary may stray from the input surface, relative to the
        bounding-box diagonal.
    coarsen : bool, default False
        Coarsen the output as far as quality allows.
    check : bool, default True
        Run :func:`check_surface` first and refuse a surface with problems. (fTetWild would
        silently fill holes of an open surface and mesh through other defects.)
    max_volume_error : float, default 0.03
        With ``check``: refuse a result whose volume differs from the surface's enclosed
        volume by more than this fraction. fTetWild fills what the surface's winding number
        calls inside, so a part whose faces point inward, or a surface nested in another
        one, is lost or filled without a word (the bundled coarse models are 0.02-1.6 % off).
    max_tets : int or None, default 2,000,000 (:data:`MAX_ELEMENTS`)
        Refuse, before meshing, a target edge length that asks for more tetrahedra than this
        (estimated as the enclosed volume over a regular tetrahedron's of that edge,
        ``e**3 / (6 sqrt 2)``; fTetWild made 0.9-1.4 times that on the bundled models). Raise
        it for a really fine mesh; None turns the check off.

    Returns
    -------
    Mesh
        A 3D mesh with positively oriented tetrahedra.

    Raises
    ------
    SurfaceError
        If ``check`` and the surface has problems; the message lists them.
    ValueError
        For bad parameters, also an edge length that asks for more than ``max_tets``.
    MeshingError
        If fTetWild fails, returns inverted tetrahedra, or (with ``check``) a mesh whose
        volume is off the surface's by more than ``max_volume_error``.
    MeshError
        If it returns degenerate tetrahedra.
    """
    v, f = _as_surface(vertices, faces)
    if not (np.isfinite(edge_length_fac) and 0 < edge_length_fac <= 1):
        raise ValueError(f"edge_length_fac must be in (0, 1], got {edge_length_fac!r}")
    if edge_length is not None and not (np.isfinite(edge_length) and edge_length > 0):
        raise ValueError(f"edge_length must be positive and finite, got {edge_length!r}")
    if not (np.isfinite(epsilon) and epsilon > 0):
        raise ValueError(f"epsilon must be positive, got {epsilon!r}")
    max_tets = _check_element_cap(max_tets, "max_tets")
    surface_volume = None
    if check:
        report = check_surface(v, f)
        if not report.ok:
            raise SurfaceError(
                "surface cannot be tetrahedralized:\n  - " + "\n  - ".join(report.problems),
                report,
            )
        surface_volume = report.volume
    if max_tets is not None:
        size = v.max(axis=0) - v.min(axis=0)
        diag = float(np.linalg.norm(size))
        e = float(edge_length) if edge_length is not None else float(edge_length_fac) * diag
        volume = surface_volume if surface_volume is not None else abs(_signed_volume(v, f))
        if not volume > 0:  # an unchecked surface that encloses nothing: its box
            volume = float(np.prod(size))
        estimate = volume / (e ** 3 / (6.0 * math.sqrt(2.0)))
        if estimate > max_tets:
            fits = (6.0 * math.sqrt(2.0) * volume / max_tets) ** (1.0 / 3.0)
            given = (f"edge_length {e:.3g}" if edge_length is not None
                     else f"edge_length_fac {edge_length_fac:g} (edge length {e:.3g})")
            raise ValueError(
                f"{given} would make about {estimate:.3g} tetrahedra for a surface of "
                f"{' x '.join(f'{x:.4g}' for x in size.tolist())} (diagonal {diag:.4g}, "
                f"volume {volume:.4g}), more than max_tets = {max_tets}: is the size in the "
                f"surface's unit? An edge length of at least {fits:.3g} (edge_length_fac "
                f"{fits / diag:.3g}) stays below the cap; pass max_tets=... (a model's "
                "[meshing] max_tets) to allow more"
            )

    import pytetwild

    # fTetWild writes "__tracked_surface.stl" into the working directory on every run; remove
    # it afterwards unless it was there before (then it has been overwritten: say so).
    tracked = Path.cwd() / _FTETWILD_DEBRIS
    had_tracked = tracked.exists()
    try:
        tv, tt = pytetwild.tetrahedralize(
            v,
            f.astype(np.int32),
            edge_length_fac=float(edge_length_fac),
            edge_length_abs=None if edge_length is None else float(edge_length),
            epsilon=float(epsilon),
            coarsen=bool(coarsen),
            vtk_ordering=True,  # positive volumes; the default ordering gives all negative
            quiet=True,
        )
    except Exception as exc:  # the C++ side raises assorted RuntimeErrors
        raise MeshingError(f"fTetWild failed: {exc}") from exc
    finally:
        if had_tracked:
            log.warning("fTetWild overwrote %s", tracked)
        else:
            tracked.unlink(missing_ok=True)
    tv = np.asarray(tv, dtype=np.float64)
    tt = np.asarray(tt, dtype=np.int64)
    if tt.ndim != 2 or tt.shape[0] == 0:
        raise MeshingError("fTetWild returned no tetrahedra")
    vol = simplex_volumes(tv, tt)
    if np.any(vol <= 0):
        raise MeshingError(
            f"fTetWild returned {np.count_nonzero(vol <= 0)} of {vol.size} tetrahedra with "
            "non-positive volume (expected all positive with vtk_ordering=True); check the "
            "pytetwild version"
        )
    used = np.zeros(len(tv), dtype=bool)
    used[tt.ravel()] = True
    if not used.all():
        remap = np.cumsum(used) - 1
        tv, tt = tv[used], remap[tt]
    mesh = Mesh(tv, tt)
    total = float(mesh.volumes.sum())
    if surface_volume is not None and surface_volume > 0:
        rel = abs(total - surface_volume) / surface_volume
        log.info(
            "tetrahedralized: %d vertices, %d tets, volume %.6g (surface %.6g, %.2f%% off)",
            mesh.n_vertices, mesh.n_cells, total, surface_volume, 100 * rel,
        )
        if rel > max_volume_error:
            raise MeshingError(
                f"the tetrahedra's volume {total:.6g} is {100 * rel:.1f}% off the surface's "
                f"{surface_volume:.6g} (more than {100 * max_volume_error:g}%): a part of the "
                "surface may face inward, or one surface lies inside another (fTetWild fills "
                "what the winding number calls inside); fix the surface, or use a finer "
                "edge_length_fac / epsilon if the mesh is just coarse"
            )
    else:
        log.info("tetrahedralized: %d vertices, %d tets, volume %.6g",
                 mesh.n_vertices, mesh.n_cells, total)
    return mesh


# ====================================================================== repair, decimation
def _meshset(v: np.ndarray, f: np.ndarray):
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    return ms


def _arrays(ms) -> tuple[np.ndarray, np.ndarray]:
    m = ms.current_mesh()
    return (np.array(m.vertex_matrix(), dtype=np.float64),
            np.array(m.face_matrix(), dtype=np.int64))


def repair_surface(
    vertices,
    faces,
    *,
    remove_duplicates: bool = True,
    repair_non_manifold: bool = True,
    close_holes: bool = False,
    reorient: bool = True,
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Repair a triangle surface in the ways asked for (pymeshlab), reporting what changed.

    Vertex indices change when vertices are merged or removed: do not repair a surface whose
    vertex order matters (a target pose) without repairing its rest pose identically.

    Parameters
    ----------
    vertices : (n, 3) array
    faces : (k, 3) integer array
    remove_duplicates : bool, default True
        Merge vertices with equal coordinates, then drop duplicate and zero-area faces.
    repair_non_manifold : bool, default True
        Remove faces at non-manifold edges and split non-manifold vertices.
    close_holes : bool, default False
        Fill holes (of any size) with new faces. Off by default: a hole is often a modelling
        error better fixed at the source.
    reorient : bool, default True
        Orient faces coherently, then reverse all of them if the enclosed volume is negative.

    Returns
    -------
    vertices : (n', 3) array
    faces : (k', 3) int64 array
    actions : list of str
        What was changed, in order; empty if nothing was.
    """
    import pymeshlab

    v, f = _as_surface(vertices, faces)
    ms = _meshset(v, f)
    actions: list[str] = []

    def counts() -> tuple[int, int]:
        m = ms.current_mesh()
        return m.vertex_number(), m.face_number()

    def run(filter_name: str, describe, **kwargs) -> None:
        before = counts()
        try:
            out = getattr(ms, filter_name)(**kwargs)
        except pymeshlab.PyMeshLabException as exc:
            raise SurfaceError(f"pymeshlab {filter_name} failed: {exc}") from exc
        after = counts()
        msg = describe(before, after, out)
        if msg:
            actions.append(msg)
            log.info("repair_surface: %s", msg)

    if remove_duplicates:
        run("meshing_remove_duplicate_vertices",
            lambda b, a, _: f"merged {b[0] - a[0]} duplicate vertices" if b[0] > a[0] else None)
        run("meshing_remove_duplicate_faces",
            lambda b, a, _: f"removed {b[1] - a[1]} duplicate faces" if b[1] > a[1] else None)
        run("meshing_remove_null_faces",
            lambda b, a, _: f"removed {b[1] - a[1]} zero-area faces" if b[1] > a[1] else None)
    if repair_non_manifold:
        run("meshing_repair_non_manifold_edges",
            lambda b, a, _: (f"removed {b[1] - a[1]} faces at non-manifold edges"
                             if b[1] != a[1] else None),
            method="Remove Faces")
        run("meshing_repair_non_manifold_vertices",
            lambda b, a, _: (f"split non-manifold vertices ({a[0] - b[0]} vertices added)"
                             if b[0] != a[0] else None))
    if close_holes:
        m = ms.current_mesh()
        run("meshing_close_holes",
            lambda b, a, out: (
                f"closed {out.get('closed_holes', '?')} holes with {a[1] - b[1]} new faces"
                if a[1] > b[1] else None),
            maxholesize=max(3, 3 * m.face_number()))
    if reorient:
        before = _arrays(ms)[1]
        run("meshing_re_orient_faces_coherently", lambda b, a, _: None)
        v2, f2 = _arrays(ms)
        vol = _signed_volume(v2, f2)
        if vol < 0:  # coherent but inward: reverse every face
            f2 = f2[:, [0, 2, 1]]
            ms = _meshset(v2, f2)
        if f2.shape == before.shape and np.array_equal(
            np.sort(f2, axis=1), np.sort(before, axis=1)
        ):
            n_flipped = int(np.count_nonzero(~_same_orientation(before, f2)))
            if n_flipped:
                actions.append(
                    f"reversed {n_flipped} of {f2.shape[0]} faces so that all are coherently "
                    "oriented and point outward"
                )
        elif not np.array_equal(f2, before):
            actions.append("re-oriented faces coherently and outward")
        if actions and "orient" in actions[-1]:
            log.info("repair_surface: %s", actions[-1])

    v_out, f_out = _arrays(ms)
    return v_out, f_out, actions


def _same_orientation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(k,) bool: face b[i] is a cyclic rotation of a[i] (same vertices, same orientation)."""
    rot = [b, b[:, [1, 2, 0]], b[:, [2, 0, 1]]]
    return np.any([np.all(a == r, axis=1) for r in rot], axis=0)


def decimate_surface(vertices, faces, target_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a closed surface to about ``target_faces`` triangles (quadric edge collapse).

    Thin parts of a detailed surface force fTetWild into very fine tet meshes whatever the
    target edge length; decimating first keeps the tet count manageable. Topology, normals and
    planar regions are preserved as far as possible. Vertex order is not preserved.

    Parameters
    ----------
    vertices : (n, 3) array
    faces : (k, 3) integer array
    target_faces : int
        Wanted number of faces (>= 4); a surface with fewer faces is returned unchanged.

    Returns
    -------
    vertices : (n', 3) array
    faces : (k', 3) int64 array
    """
    v, f = _as_surface(vertices, faces)
    if int(target_faces) != target_faces or target_faces < 4:
        raise ValueError(f"target_faces must be an integer >= 4, got {target_faces!r}")
    if f.shape[0] <= target_faces:
        log.info("decimate_surface: %d faces <= target %d, unchanged", f.shape[0], target_faces)
        return v.copy(), f.copy()
    ms = _meshset(v, f)
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces),
        qualitythr=0.3,
        preservenormal=True,
        preservetopology=True,
        planarquadric=True,
        autoclean=True,
    )
    ms.meshing_remove_unreferenced_vertices()
    v2, f2 = _arrays(ms)
    log.info("decimate_surface: %d -> %d faces", f.shape[0], f2.shape[0])
    return v2, f2
