"""Fabrication files for a two-material layout (paper sections 4.5 and 5).

:func:`export_fabrication` takes the rest mesh and a binary per-element layout (1 = stiff) and
writes what a printer or a cutter needs:

3D (tetrahedra)
    ``<soft>.stl`` and ``<stiff>.stl``: one closed, edge-manifold, outward-oriented surface per
    material in a common frame (the interface between the materials is in both, with opposite
    orientation), as ASCII STL with 17 significant digits, so coordinates survive exactly
    (binary STL is float32; exactly the model's for a model in mm), in millimetres whatever
    the model unit (STL has no unit and
    slicers read millimetres); ``design.3mf``: one object "design" whose triangles are both
    shells', each carrying one of two named base materials, with the 3MF unit set to the
    model unit, and a ``Metadata/Slic3r_PE_model.config`` that makes the shells two parts of
    that object for PrusaSlicer (extruder 1: soft, 2: stiff; with one object per material it
    arranged the two apart and printed them with one extruder); ``actuators.csv``.
2D (triangles)
    ``outline.svg`` and ``outline.dxf``: the outline of the whole character and pin holes at
    the actuator points (a mould's shape); ``<stiff>_regions.svg`` and ``<stiff>_regions.dxf``
    (if any element is stiff): the stiff regions as closed polygons, with the outline and
    the pin holes; polygons have outer loops counter-clockwise, holes clockwise, in model
    coordinates (the SVG stores y as -model y so that it draws y up); ``actuators.csv``.
``actuators.csv`` has the columns ``index``, ``x_<unit>``, ``y_<unit>`` (and ``z_<unit>``),
in the model unit, e.g. ``x_mm``.
With a fixed base (``fixed_vertices``: rest vertices held at rest, to be glued or clamped)
    ``fixed_base.csv``: its vertices, columns ``vertex``, ``x_<unit>``, ... (rest positions);
    the 2D drawings' descriptions say "fixed base: N vertices" (nothing is drawn: a cutter
    would cut it).
Always
    ``layout.vtu``: the rest mesh with cell data ``material`` (0 soft, 1 stiff) as fabricated.

Manifold shells
    Labelling elements can make two elements of one material touch only along an edge or at a
    vertex, or make a pocket of one material meet the outer surface at a single vertex; a
    shell is then not a manifold surface (and a 2D region pinches to a point). This module
    fixes the labels, never the surface: with ``fix_labels=True`` :func:`manifold_layout`
    flips, round after round, small facet-connected groups of elements around each such edge
    or vertex (three strategies; the one with the fewest flips wins), and the report lists
    the elements it relabelled. With ``fix_labels=False`` a 3D export refuses and names the
    edges and vertices; a 2D export keeps the layout, splits the polygon loops at the pinch
    vertices (a loop takes the tightest left turn there, so loops touch but never cross) and
    warns.

Every file is computed and checked before the first one is written, so a refused export
writes nothing. The files are written into a hidden staging folder inside the output folder
first and moved into place (:func:`os.replace`) only when every one was written: a write that
fails (a full disk) leaves the folder as it was, with neither a partial, a temporary nor a
mix of this and an earlier export's files.
"""

from __future__ import annotations

import csv
import io
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from .materials import MATERIAL_COLOURS
from .units import UNIT_TO_METRE
from .mesh import LOCAL_FACETS, Mesh
from .mesh_io import _atomic_write, write_mesh_vtu

log = logging.getLogger(__name__)

__all__ = [
    "ExportError",
    "check_material_names",
    "ExportReport",
    "export_fabrication",
    "manifold_layout",
    "material_shells",
    "read_3mf_materials",
    "read_3mf_objects",
    "read_3mf_parts",
    "read_dxf_polylines",
    "region_polygons",
]

# unit -> (lib3mf ModelUnit name, 3MF scale, DXF $INSUNITS code, SVG length unit, SVG scale).
# The scales convert a model coordinate into the file's unit (3MF has no decimetre: centimetres
# are written instead). Keys match characterdesign.fem.UNIT_TO_METRE, plus "ft".
_UNITS: dict[str, tuple[str, float, int, str, float]] = {
    "um": ("MicroMeter", 1.0, 13, "mm", 1e-3),
    "mm": ("MilliMeter", 1.0, 4, "mm", 1.0),
    "cm": ("CentiMeter", 1.0, 5, "cm", 1.0),
    "dm": ("CentiMeter", 10.0, 14, "cm", 10.0),
    "m": ("Meter", 1.0, 6, "cm", 100.0),
    "in": ("Inch", 1.0, 1, "in", 1.0),
    "ft": ("Foot", 1.0, 2, "in", 12.0),
}

# Millimetres per model unit: STL files are written in millimetres (STL has no unit field).
_MM_PER_UNIT = {**{u: round(1000.0 * m, 12) for u, m in UNIT_TO_METRE.items()}, "ft": 304.8}

# Relative tolerance of the volume bookkeeping (shell volumes against tet volumes).
VOLUME_RTOL = 1e-9

# soft, stiff (RGB): the renders' colours (materials.MATERIAL_COLOURS)
_COLORS = tuple(tuple(int(c[k:k + 2], 16) for k in (1, 3, 5)) for c in MATERIAL_COLOURS)


class ExportError(ValueError):
    """A layout cannot be exported as asked; the message names elements, edges or vertices."""


@dataclass(frozen=True, eq=False)
class ExportReport:
    """What :func:`export_fabrication` wrote and found.

    Attributes
    ----------
    files : dict of file name -> Path
        Every file written, e.g. ``{"soft.stl": Path(...), "design.3mf": ..., ...}``.
    dim : int
        2 or 3.
    unit : str
        Length unit of every coordinate written (the model unit), except the STL files'
        (millimetres, as slicers read STL).
    material_names : (str, str)
        Names of material 0 (soft) and material 1 (stiff).
    material : (m,) int8 array, read-only
        The layout as fabricated (after relabelling), 0 or 1 per element.
    element_counts : dict of material name -> int
        Elements of each material (after relabelling).
    volumes : dict of material name -> float
        Volume [unit^3] (3D) or area [unit^2] (2D) of each material (after relabelling).
    relabelled : (r,) int64 array, read-only
        Elements whose material differs from the input layout, to make the shells manifold.
    warnings : tuple of str
        Everything a user should know but that did not stop the export (an empty material, pins
        outside the character, pinch vertices kept in 2D, a unit 3MF lacks, ...).
    fixed_vertices : (f,) int64 array, read-only
        The fixed base's rest-mesh vertices (``fixed_base.csv``), sorted; empty without one.
    """

    files: dict[str, Path]
    dim: int
    unit: str
    material_names: tuple[str, str]
    material: np.ndarray = field(repr=False)
    element_counts: dict[str, int]
    volumes: dict[str, float]
    relabelled: np.ndarray
    warnings: tuple[str, ...] = field(default=())
    fixed_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


# ====================================================================== input checks
def _fmt(idx, limit: int = 10) -> str:
    idx = [int(i) for i in np.asarray(idx).ravel()]
    head = ", ".join(str(i) for i in idx[:limit])
    return head + (f", ... ({len(idx)} in total)" if len(idx) > limit else "")


def _binary_layout(mesh: Mesh, rho) -> np.ndarray:
    """(m,) int8 labels from a layout that must hold exactly 0 or 1 per element."""
    r = np.asarray(rho)
    if r.dtype == bool:
        r = r.astype(np.int8)
    if not (np.issubdtype(r.dtype, np.integer) or np.issubdtype(r.dtype, np.floating)):
        raise ExportError(f"rho must be a numeric array of 0/1 per element, got dtype {r.dtype}")
    r = r.reshape(-1) if r.ndim == 2 and 1 in r.shape else r
    if r.ndim != 1 or r.shape[0] != mesh.n_cells:
        raise ExportError(
            f"rho must hold one value per element ({mesh.n_cells}), got shape {np.shape(rho)}"
        )
    bad = np.flatnonzero(~((r == 0) | (r == 1)))  # NaN compares unequal to both
    if bad.size:
        nan = int(np.count_nonzero(np.isnan(r[bad]))) if r.dtype.kind == "f" else 0
        raise ExportError(
            f"the layout is not binary: {bad.size} of {mesh.n_cells} elements have a value other "
            f"than 0 or 1 ({nan} NaN; elements {_fmt(bad)}; values "
            f"{', '.join(repr(float(v)) for v in r[bad[:5]])}). Snap the layout "
            "(stage 3's snap and re-optimize) before exporting; export does not round."
        )
    return r.astype(np.int8)


def check_material_names(names) -> tuple[str, str]:
    """The two base-material names (soft, stiff), checked for use as file names and as the
    3MF materials' names: printable, not blank, no path or shell-special characters, and
    distinct also without regard to case (``Soft.stl`` and ``soft.stl`` are one file on a
    case-insensitive file system). Raises ExportError naming the problem."""
    if isinstance(names, str) or len(tuple(names)) != 2:
        raise ExportError(f"material_names must be two names (soft, stiff), got {names!r}")
    out = tuple(str(n) for n in names)
    for n in out:
        if (not n.strip() or n in (".", "..") or any(c in n for c in '/\\\0:*?"<>|')
                or n != n.strip() or not n.isprintable()):
            raise ExportError(
                f"material name {n!r} cannot be used as a file name; use letters, digits, '-', "
                "'_' or '.'"
            )
    if out[0].casefold() == out[1].casefold():
        raise ExportError(f"the two material names must differ (ignoring case), got {out!r}")
    return out  # type: ignore[return-value]


def _check_points(mesh: Mesh, points) -> np.ndarray | None:
    if points is None:
        return None
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1 and p.size == mesh.dim:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != mesh.dim:
        raise ExportError(
            f"actuator_points must have shape (k, {mesh.dim}) [unit], got {np.shape(points)}"
        )
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        raise ExportError(f"actuator_points {_fmt(bad)} are not finite")
    return p


def _points_outside(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """Indices of points lying in no element (barycentric test with a small tolerance)."""
    x = mesh.vertices[mesh.cells]  # (m, d+1, d)
    a = np.linalg.inv(np.transpose(x[:, 1:] - x[:, :1], (0, 2, 1)))  # (m, d, d)
    tol = 1e-9
    out = []
    for i, q in enumerate(points):
        lam = np.einsum("mij,mj->mi", a, q - x[:, 0])  # (m, d)
        lam = np.column_stack([1.0 - lam.sum(axis=1), lam])
        if not np.any(np.all(lam >= -tol, axis=1)):
            out.append(i)
    return np.asarray(out, dtype=np.int64)


def _distance_to_boundary(mesh: Mesh, points: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest boundary facet (edges in 2D, triangles in 3D)."""
    if mesh.dim == 3:
        import igl

        d2, _, _ = igl.point_mesh_squared_distance(
            np.ascontiguousarray(points), np.ascontiguousarray(mesh.vertices),
            np.ascontiguousarray(mesh.boundary_facets))
        return np.sqrt(np.asarray(d2, dtype=float))
    a, b = (mesh.vertices[mesh.boundary_facets[:, k]] for k in (0, 1))  # (k, 2) each
    ab = b - a
    t = np.einsum("pkd,kd->pk", points[:, None] - a[None], ab) / np.sum(ab * ab, axis=1)
    foot = a[None] + np.clip(t, 0, 1)[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - foot, axis=2).min(axis=1)


# ====================================================================== pinches
def _sub_simplices(d: int, r: int) -> np.ndarray:
    """Local vertex index sets of the r-vertex faces of a d-simplex, (s, r)."""
    return np.array(list(combinations(range(d + 1), r)), dtype=np.int64)


def _codes(keys: np.ndarray, n: int) -> np.ndarray:
    """Scalar int64 codes of sorted vertex tuples (r = 1 or 2)."""
    return keys[:, 0] if keys.shape[1] == 1 else keys[:, 0] * n + keys[:, 1]


def _star_graphs(cells: np.ndarray, n: int, r: int):
    """Incidences of r-vertex faces (vertices r=1, edges r=2) in elements, and their links.

    Returns
    -------
    site : (m*s,) int64, the face of each incidence, numbered 0.. in the order of ``faces``;
        incidence ``t*s + j`` is face ``j`` of element ``t``.
    owner : (m*s,) int64, the element of each incidence.
    touch : (m*s,) bool, the element has a facet on the mesh boundary that contains the face.
    ia, ib : int64 arrays, pairs of incidences of one face in two elements that share a facet
        containing that face (the facet-adjacency of the face's star).
    faces : int64 array, the code (vertex, or a * n + b for an edge a < b) of each face.
    """
    m, k = cells.shape
    d = k - 1
    sub = _sub_simplices(d, r)
    s = sub.shape[0]
    faces, site = np.unique(_codes(np.sort(cells[:, sub], axis=2).reshape(-1, r), n),
                            return_inverse=True)
    site = site.ravel()  # (m*s,), compact ids keep site * m + owner far from int64 overflow
    owner = np.repeat(np.arange(m, dtype=np.int64), s)
    code = site * m + owner
    order = np.argsort(code)
    code_sorted = code[order]

    fac = np.sort(cells[:, LOCAL_FACETS[d]], axis=2).reshape(-1, d)  # (m*(d+1), d)
    fowner = np.repeat(np.arange(m, dtype=np.int64), d + 1)
    _, finv, fcount = np.unique(fac, axis=0, return_inverse=True, return_counts=True)
    finv = finv.ravel()
    fsub = _sub_simplices(d - 1, r)  # the r-vertex faces of a facet
    q = fsub.shape[0]
    bnd = np.flatnonzero(fcount[finv] == 1)
    bsite = np.searchsorted(faces, _codes(fac[bnd][:, fsub].reshape(-1, r), n))
    bcode = bsite * m + np.repeat(fowner[bnd], q)
    touch = np.isin(code, bcode)
    o = np.argsort(finv, kind="stable")
    shared = np.flatnonzero(finv[o][1:] == finv[o][:-1])
    t1, t2 = fowner[o[shared]], fowner[o[shared + 1]]
    fsite = np.searchsorted(faces, _codes(fac[o[shared]][:, fsub].reshape(-1, r), n))
    a, b = np.repeat(t1, q), np.repeat(t2, q)
    ia = order[np.searchsorted(code_sorted, fsite * m + a)]
    ib = order[np.searchsorted(code_sorted, fsite * m + b)]
    return site, owner, touch, ia, ib, faces


def _components(nnodes: int, ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
    g = sp.coo_matrix((np.ones(ia.size, dtype=np.int8), (ia, ib)), shape=(nnodes, nnodes))
    return connected_components(g, directed=False)[1]


@dataclass(frozen=True, eq=False)
class _Pinch:
    """A vertex or edge where a material shell would not be a manifold surface.

    Its star (one sheet of it, if the mesh itself is pinched there) is split into groups of
    facet-connected elements of one material. The shell of a material is a manifold there iff,
    on the link sphere completed by the outside of the mesh, the material's region and its
    complement are both connected: every material has at most one group, and, at the outer
    surface, every group reaches the surface (else it is a pocket that meets the surface only
    at this vertex or edge, and the other shell gets a second fan).
    """

    kind: str  # "vertex" or "edge"
    face: tuple[int, ...]  # global vertex indices
    groups: tuple[tuple[int, np.ndarray], ...]  # (material, sorted elements) per group
    split: tuple[int, ...]  # indices of groups of a material with >= 2 groups
    pockets: tuple[int, ...]  # indices of groups that do not reach the outer surface
    star: np.ndarray  # every element of this sheet


def _pinches(graph, n: int, labels: np.ndarray, r: int) -> list[_Pinch]:
    """The pinches at every r-vertex face (see :class:`_Pinch`); ``graph`` from _star_graphs."""
    site, owner, touch, ia, ib, faces = graph
    nn = site.size
    full = _components(nn, ia, ib)  # sheets
    same = labels[owner[ia]] == labels[owner[ib]]
    comp = _components(nn, ia[same], ib[same])  # groups
    lab = labels[owner].astype(np.int64)
    ngroups = int(comp.max()) + 1
    first = np.unique(comp, return_index=True)[1]  # one incidence per group
    gsheet, gmat = full[first], lab[first]
    gtouch = np.bincount(comp, weights=touch, minlength=ngroups) > 0
    nsheet = int(full.max()) + 1
    count = np.zeros((nsheet, 2), dtype=np.int64)
    np.add.at(count, (gsheet, gmat), 1)
    boundary = np.bincount(gsheet, weights=gtouch, minlength=nsheet) > 0
    split = count[gsheet, gmat] >= 2
    pocket = boundary[gsheet] & ~gtouch & (count[gsheet, 1 - gmat] > 0)
    bad_sheets = np.unique(gsheet[split | pocket])
    if bad_sheets.size == 0:
        return []
    sel = np.flatnonzero(np.isin(full, bad_sheets))
    sel = sel[np.lexsort((comp[sel], full[sel]))]
    out = []
    for chunk in np.split(sel, np.flatnonzero(np.diff(full[sel])) + 1):
        groups, gsplit, gpocket = [], [], []
        for j, g in enumerate(np.split(chunk, np.flatnonzero(np.diff(comp[chunk])) + 1)):
            c = comp[g[0]]  # group labels are 0..ngroups-1, so c indexes the group arrays
            groups.append((int(lab[g[0]]), np.sort(owner[g])))
            if split[c]:
                gsplit.append(j)
            if pocket[c]:
                gpocket.append(j)
        code = int(faces[site[chunk[0]]])
        face = (code,) if r == 1 else (code // n, code % n)
        out.append(_Pinch("vertex" if r == 1 else "edge", face, tuple(groups), tuple(gsplit),
                          tuple(gpocket), np.sort(owner[chunk])))
    return out


def _graphs(mesh: Mesh) -> dict[int, tuple]:
    """The star graphs of the edges (3D) and vertices; they do not depend on the labels."""
    cells, n = np.asarray(mesh.cells), mesh.n_vertices
    return {r: _star_graphs(cells, n, r) for r in ((2, 1) if mesh.dim == 3 else (1,))}


def _all_pinches(mesh: Mesh, labels: np.ndarray, graphs: dict | None = None) -> list[_Pinch]:
    graphs = _graphs(mesh) if graphs is None else graphs
    out: list[_Pinch] = []
    for r, g in graphs.items():  # edges first
        out += _pinches(g, mesh.n_vertices, labels, r)
    return out


def _describe_pinches(mesh: Mesh, pinches: list[_Pinch], names: tuple[str, str],
                      limit: int = 5) -> str:
    parts = []
    for kind in ("edge", "vertex"):
        ps = [p for p in pinches if p.kind == kind]
        if not ps:
            continue
        shown = []
        for p in ps[:limit]:
            at = mesh.vertices[list(p.face)].mean(axis=0)
            what = []
            for k in (0, 1):
                gs = [p.groups[j][1] for j in p.split if p.groups[j][0] == k]
                if gs:
                    what.append(f"joins {names[k]} elements " + " | ".join(_fmt(g, 4) for g in gs))
            what += [f"{names[p.groups[j][0]]} elements {_fmt(p.groups[j][1], 4)} reach the "
                     f"outer surface only here" for j in p.pockets if j not in p.split]
            label = str(p.face) if kind == "edge" else str(p.face[0])
            shown.append(f"{kind} {label} at ({', '.join(f'{c:.4g}' for c in at)}) "
                         + " and ".join(what))
        more = f"; ... ({len(ps)} in total)" if len(ps) > limit else ""
        plural = {"edge": "edges", "vertex": "vertices"}[kind] if len(ps) > 1 else kind
        parts.append(f"{len(ps)} non-manifold {plural}: " + "; ".join(shown) + more)
    return "; ".join(parts)


def _relabel(mesh: Mesh, lab0: np.ndarray, toward: int | None, max_rounds: int,
             graphs: dict) -> np.ndarray | None:
    """One relabelling strategy; None if it does not converge within ``max_rounds``.

    ``toward=None`` flips the smallest offending group of either material, preferring elements
    not flipped before (it can still oscillate); ``toward=k`` only ever flips groups of the
    other material to k, so it ends within m rounds.
    """
    lab = lab0.copy()
    vol = np.asarray(mesh.volumes)
    for _ in range(max_rounds):
        pinches = _all_pinches(mesh, lab, graphs)
        if not pinches:
            return lab
        flipped = lab != lab0
        cands = []
        for p in pinches:
            counts = [sum(g.size for mm, g in p.groups if mm == k) for k in (0, 1)]
            if toward is None:
                idx = set(p.split) | set(p.pockets)
            else:
                idx = {j for j, (mm, _) in enumerate(p.groups) if mm != toward}
            for j in idx:
                mm, g = p.groups[j]
                key = (bool(flipped[g].any()), g.size, counts[mm], float(vol[g].sum()), int(g[0]))
                cands.append((key, g, p))
        cands.sort(key=lambda c: c[0])
        touched = np.zeros(mesh.n_cells, dtype=bool)
        for _, g, p in cands:
            if touched[p.star].any():  # its star changed this round: look again next round
                continue
            lab[g] = 1 - lab[g]
            touched[p.star] = True
    return None


def manifold_layout(mesh: Mesh, labels, *, max_rounds: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Relabel elements until every material shell is a manifold surface.

    A pinch (:class:`_Pinch`) is an edge (3D) or vertex where two elements of one material
    touch only along that edge or at that vertex, or where a pocket of one material meets the
    outer surface only there. Three strategies run, each round by round (pinches whose stars
    overlap wait for the next round), and the one that relabels the fewest elements wins
    (ties: the first):

    1. flip the smallest offending group (fewest elements, then the material that is the
       minority in the star, then the smaller volume), avoiding elements flipped before;
    2. flip only soft elements to stiff, smallest group first;
    3. flip only stiff elements to soft. Strategies 2 and 3 always end (each round changes at
       least one element, never back); 1 may oscillate and is then dropped.

    Parameters
    ----------
    mesh : Mesh
    labels : (m,) array of 0/1
    max_rounds : int
        Rounds allowed for strategy 1 (2 and 3 get up to one round per element).

    Returns
    -------
    labels : (m,) int8 array, the manifold layout
    relabelled : (r,) int64 array, sorted indices of elements whose label changed
    """
    lab0 = _binary_layout(mesh, labels)
    graphs = _graphs(mesh)
    if not _all_pinches(mesh, lab0, graphs):
        return lab0, np.zeros(0, dtype=np.int64)
    best = None
    for toward, rounds in ((None, max_rounds), (1, mesh.n_cells + 1), (0, mesh.n_cells + 1)):
        lab = _relabel(mesh, lab0, toward, rounds, graphs)
        if lab is None:
            log.debug("relabelling strategy toward=%s did not converge", toward)
            continue
        flips = np.flatnonzero(lab != lab0)
        log.debug("relabelling strategy toward=%s flips %d elements", toward, flips.size)
        if best is None or flips.size < best[1].size:
            best = (lab, flips)
    if best is None:  # unreachable: the monotone strategies always end
        raise ExportError(
            "could not remove the non-manifold edges/vertices of the layout by relabelling: "
            f"{_describe_pinches(mesh, _all_pinches(mesh, lab0, graphs), ('0', '1'))}"
        )
    log.info("relabelled %d elements to make the material shells manifold", best[1].size)
    return best


# ====================================================================== 3D shells
def material_shells(mesh: Mesh, labels) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """The boundary surface of each material, ``[(V, F) or None] * 2`` (None: no elements).

    ``igl.boundary_facets`` of the material's tetrahedra (outward for positively oriented
    tets), then ``igl.remove_unreferenced``. Not validated: see :func:`export_fabrication`.
    """
    import igl

    if mesh.dim != 3:
        raise ExportError("material_shells needs a tetrahedral (3D) mesh")
    lab = _binary_layout(mesh, labels)
    out: list[tuple[np.ndarray, np.ndarray] | None] = []
    T = np.asarray(mesh.cells)
    for k in (0, 1):
        sel = T[lab == k]
        if sel.shape[0] == 0:
            out.append(None)
            continue
        F = np.asarray(igl.boundary_facets(np.ascontiguousarray(sel))[0], dtype=np.int64)
        V, F = igl.remove_unreferenced(np.asarray(mesh.vertices), F)[:2]
        out.append((np.asarray(V, dtype=np.float64), np.asarray(F, dtype=np.int64)))
    return out


def _signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    x = V - V.mean(axis=0)
    a, b, c = x[F[:, 0]], x[F[:, 1]], x[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _shell_problems(V: np.ndarray, F: np.ndarray) -> list[str]:
    """Why a triangle surface is not closed, edge- and vertex-manifold and oriented; [] if it is."""
    n = V.shape[0]
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])  # (3k, 2) directed
    und = np.sort(e, axis=1)
    ucode, ucount = np.unique(und[:, 0] * n + und[:, 1], return_counts=True)
    problems = []
    bad = ucode[ucount != 2]
    if bad.size:
        pairs = [(int(c // n), int(c % n)) for c in bad[:5]]
        open_ = int(np.count_nonzero(ucount == 1))
        problems.append(
            f"{bad.size} edges are not used by exactly two triangles ({open_} open, "
            f"{bad.size - open_} shared by more; e.g. {pairs})"
        )
        return problems
    dcode = e[:, 0] * n + e[:, 1]
    dsorted, dcount = np.unique(dcode, return_counts=True)
    if np.any(dcount != 1):
        bad = dsorted[dcount != 1]
        problems.append(
            f"{bad.size} edges are used twice in the same direction (inconsistent orientation; "
            f"e.g. {[(int(c // n), int(c % n)) for c in bad[:5]]})"
        )
        return problems
    # Vertex fans: corner (f, i) at v links to the corner at v of the face holding edge (a -> v).
    k = F.shape[0]
    corner_next = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])  # a for corner (f, i) ~ edge e
    corner_v = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    corner_id = np.arange(3 * k)  # corner of edge row j: (face j % k, local j // k)
    order = np.argsort(dcode)
    rev = order[np.searchsorted(dcode[order], corner_next * n + corner_v)]  # edge a -> v
    # the edge a -> v is edge row `rev` = (a, v) at local position p of face g; v is at p + 1
    g, p = rev % k, rev // k
    partner = ((p + 1) % 3) * k + g
    comp = _components(3 * k, corner_id, partner)
    fans = np.unique(corner_v * (3 * k) + comp)
    nfans = np.bincount(fans // (3 * k), minlength=n)
    bad = np.flatnonzero(nfans > 1)
    if bad.size:
        problems.append(f"{bad.size} vertices are non-manifold (several fans; e.g. {_fmt(bad, 5)})")
    return problems


# ====================================================================== 2D polygons
def _chain_loops(V: np.ndarray, E: np.ndarray) -> list[np.ndarray]:
    """Chain directed boundary edges (region on the left) into closed loops of edge indices.

    Where several edges leave a vertex (a pinch), the loop takes the outgoing edge reached first
    turning clockwise from the incoming edge's reverse: the tightest left turn, so loops touch
    at the pinch but never cross.
    """
    ne = E.shape[0]
    order = np.argsort(E[:, 0], kind="stable")
    starts = E[order, 0]
    lo = np.searchsorted(starts, E[:, 1], side="left")
    hi = np.searchsorted(starts, E[:, 1], side="right")
    nxt = np.full(ne, -1, dtype=np.int64)
    single = hi - lo == 1
    nxt[single] = order[lo[single]]
    for i in np.flatnonzero(hi - lo > 1):
        v = V[E[i, 1]]
        back = V[E[i, 0]] - v
        outs = order[lo[i]:hi[i]]
        fwd = V[E[outs, 1]] - v
        cw = (np.arctan2(back[1], back[0]) - np.arctan2(fwd[:, 1], fwd[:, 0])) % (2 * np.pi)
        cw[cw == 0] = 2 * np.pi
        nxt[i] = outs[np.argmin(cw)]
    if np.any(nxt < 0):
        raise ExportError("open boundary while chaining polygon loops (mesh boundary broken)")
    seen = np.zeros(ne, dtype=bool)
    loops = []
    for s in range(ne):
        if seen[s]:
            continue
        loop = []
        e = s
        while not seen[e]:
            seen[e] = True
            loop.append(e)
            e = nxt[e]
        if e != s:
            raise ExportError("boundary edges do not chain into closed loops")
        loops.append(np.asarray(loop, dtype=np.int64))
    return loops


def _shoelace(p: np.ndarray) -> float:
    q = p - p.mean(axis=0)
    x, y = q[:, 0], q[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def region_polygons(mesh: Mesh, mask) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """Polygons of the union of the triangles in ``mask``: ``[(outer, [holes...]), ...]``.

    One polygon per facet-connected group of selected triangles. ``outer`` is a (p, 2) array of
    vertices in counter-clockwise order, each hole clockwise; loops are not repeated at the end
    (they are closed implicitly). Loops are split at pinch vertices (see :func:`_chain_loops`).
    """
    if mesh.dim != 2:
        raise ExportError("region_polygons needs a triangle (2D) mesh")
    sel = np.flatnonzero(np.asarray(mask, dtype=bool))
    if sel.size == 0:
        return []
    T = np.asarray(mesh.cells)[sel]
    V = np.asarray(mesh.vertices)
    edges = T[:, LOCAL_FACETS[2]].reshape(-1, 2)  # (3t, 2), region on the left
    owner = np.repeat(np.arange(sel.size), 3)
    key = np.sort(edges, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    bnd = counts[inv] == 1
    # facet-connected groups of the selected triangles
    o = np.argsort(inv, kind="stable")
    shared = np.flatnonzero(inv[o][1:] == inv[o][:-1])
    group = _components(sel.size, owner[o[shared]], owner[o[shared + 1]])
    E, E_owner = edges[bnd], owner[bnd]
    polys: dict[int, list[tuple[float, np.ndarray]]] = {}
    for loop in _chain_loops(V, E):
        pts = V[E[loop, 0]]
        polys.setdefault(int(group[E_owner[loop[0]]]), []).append((_shoelace(pts), pts))
    out = []
    for g in sorted(polys):
        loops = polys[g]
        outer = [p for a, p in loops if a > 0]
        if len(outer) != 1:
            raise ExportError(
                f"region {g} has {len(outer)} counter-clockwise loops instead of one (mesh "
                "boundary inconsistent)"
            )
        out.append((outer[0], [p for a, p in loops if a <= 0]))
    return out


def _polygon_area(poly: tuple[np.ndarray, list[np.ndarray]]) -> float:
    return _shoelace(poly[0]) + sum(_shoelace(h) for h in poly[1])


# ====================================================================== writers
def _num(x: float) -> str:
    """Shortest round-tripping decimal for a float64 (no numpy repr)."""
    return repr(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0


def _write_text(path: Path, text: str, suffix: str) -> Path:
    def write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)

    return _atomic_write(path, write, suffix)


def _stl_text(name: str, V: np.ndarray, F: np.ndarray) -> str:
    x = V[F]  # (k, 3, 3)
    nrm = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)
    buf = io.StringIO()
    buf.write(f"solid {name}\n")
    for nr, tri in zip(nrm.tolist(), x.tolist()):
        buf.write("  facet normal %.17g %.17g %.17g\n    outer loop\n" % tuple(nr))
        for v in tri:
            buf.write("      vertex %.17g %.17g %.17g\n" % tuple(v))
        buf.write("    endloop\n  endfacet\n")
    buf.write(f"endsolid {name}\n")
    return buf.getvalue()


# PrusaSlicer (and the slicers derived from it) ignore 3MF base materials and make one object
# per 3MF object: two objects, one per material, were arranged apart and printed with one
# extruder. Its own config file names the parts of one object (triangle ranges) and their
# extruders: with it, PrusaSlicer 2.5 loads one object whose parts it prints with extruders 1
# (soft) and 2 (stiff).
_PRUSA_CONFIG = "/Metadata/Slic3r_PE_model.config"
_PRUSA_REL = "http://schemas.slic3r.org/3mf/2017/06/config"


def _prusa_config(object_id: int, name: str, parts) -> str:
    """Slic3r_PE_model.config: ``parts`` = [(material name, first, last triangle, extruder)]."""
    from xml.sax.saxutils import quoteattr

    vols = "".join(
        f'  <volume firstid="{a}" lastid="{b}">\n'
        f'   <metadata type="volume" key="name" value={quoteattr(nm)}/>\n'
        '   <metadata type="volume" key="volume_type" value="ModelPart"/>\n'
        f'   <metadata type="volume" key="extruder" value="{ex}"/>\n'
        "  </volume>\n" for nm, a, b, ex in parts)
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<config>\n'
            f' <object id="{object_id}" instances_count="1">\n'
            f'  <metadata type="object" key="name" value={quoteattr(name)}/>\n'
            f"{vols} </object>\n</config>\n")


def _build_3mf(shells, names, unit: str, size: float, object_name: str = "design"):
    """A lib3mf writer holding one object with a part per material, and a unit note or None.

    The object's triangles are the shells' (each shell with its own vertices, so the object is
    manifold; the shared interface is in it twice, opposite), each with its material from one
    base-material group; ``Metadata/Slic3r_PE_model.config`` names the parts for PrusaSlicer
    (extruder 1 = ``names[0]``, 2 = ``names[1]``)."""
    import lib3mf

    unit3mf, scale, *_ = _UNITS[unit]
    wrapper = lib3mf.get_wrapper()
    model = wrapper.CreateModel()
    model.SetUnit(getattr(lib3mf.ModelUnit, unit3mf))
    group = model.AddBaseMaterialGroup()
    pids = [group.AddMaterial(nm, wrapper.RGBAToColor(*c, 255)) for nm, c in zip(names, _COLORS)]
    meta = model.GetMetaDataGroup()
    meta.AddMetaData("", "Application", "characterdesign", "string", True)
    meta.AddMetaData("", "Description",
                     f"two-material layout: one object, one part per material ({names[0]}: "
                     f"extruder 1, {names[1]}: extruder 2)", "string", True)
    pos, tris, props, parts = [], [], [], []
    for k, shell in enumerate(shells):
        if shell is None:
            continue
        V, F = shell
        off, first = len(pos), len(tris)
        for v in (V * scale).tolist():
            p = lib3mf.Position()
            p.Coordinates = tuple(v)
            pos.append(p)
        for f in (F + off).tolist():
            t = lib3mf.Triangle()
            t.Indices = tuple(f)
            tris.append(t)
            tp = lib3mf.TriangleProperties()
            tp.ResourceID = group.GetResourceID()
            tp.PropertyIDs = (pids[k],) * 3
            props.append(tp)
        parts.append((names[k], first, len(tris) - 1, k + 1))
    obj = model.AddMeshObject()
    obj.SetName(object_name)
    obj.SetGeometry(pos, tris)
    obj.SetAllTriangleProperties(props)
    obj.SetObjectLevelProperty(group.GetResourceID(), pids[parts[0][3] - 1])
    if not obj.IsManifoldAndOriented():
        raise ExportError("lib3mf finds the design's object not manifold and oriented")
    model.AddBuildItem(obj, wrapper.GetIdentityTransform())
    att = model.AddAttachment(_PRUSA_CONFIG, _PRUSA_REL)
    att.ReadFromBuffer(bytearray(_prusa_config(obj.GetModelResourceID(), object_name,
                                               parts).encode()))
    writer = model.QueryWriter("3mf")
    # lib3mf stores float32 and writes 6 decimals by default (1e-7 becomes 0): ask for enough
    # decimals to keep float32 resolution at the model's size.
    writer.SetDecimalPrecision(int(min(16, max(6, math.ceil(8 - math.log10(size * scale))))))

    note = None
    if scale != 1.0:
        note = (f"3MF has no unit {unit!r}: design.3mf is in {unit3mf.lower()}s "
                f"(coordinates x {scale:g})")
    return writer, note


def _svg_path(poly: tuple[np.ndarray, list[np.ndarray]]) -> str:
    parts = []
    for loop in [poly[0], *poly[1]]:
        xy = [f"{_num(x)} {_num(-y)}" for x, y in loop.tolist()]
        parts.append("M " + xy[0] + " L " + " ".join(xy[1:]) + " Z")
    return " ".join(parts)


def _svg_text(mesh: Mesh, stiff, outline, pins, radius, unit, names, thickness=None,
              n_fixed: int = 0) -> str:
    _, _, _, svg_unit, svg_scale = _UNITS[unit]
    lo, hi = mesh.vertices.min(axis=0), mesh.vertices.max(axis=0)
    if pins is not None and len(pins):
        lo = np.minimum(lo, pins.min(axis=0) - radius)
        hi = np.maximum(hi, pins.max(axis=0) + radius)
    pad = 0.02 * mesh.bbox_size
    x0, y0 = lo[0] - pad, -hi[1] - pad
    w, h = hi[0] - lo[0] + 2 * pad, hi[1] - lo[1] + 2 * pad
    sw = _num(0.002 * mesh.bbox_size)
    out = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        f'<svg xmlns="http://www.w3.org/2000/svg" version="1.1" '
        f'width="{w * svg_scale:.6g}{svg_unit}" height="{h * svg_scale:.6g}{svg_unit}" '
        f'viewBox="{_num(x0)} {_num(y0)} {_num(w)} {_num(h)}">',
        f"  <desc>characterdesign layout: "
        f"{escape(names[1]) + ' regions, ' if stiff is not None else ''}outline and pin holes. "
        f"1 user unit = 1 {unit}; SVG y = -model y (drawn y-up)"
        + (f"; plate thickness {float(thickness):.12g} {unit}" if thickness is not None else "")
        + (f"; fixed base: {n_fixed} vertices held at rest (fixed_base.csv): glue or clamp "
           "the character there" if n_fixed else "")
        + ".</desc>",
    ]
    if stiff is not None:
        # Filled for the eye, stroked with a hairline for cutters (which cut strokes).
        out += [f'  <g id="stiff" data-material={quoteattr(names[1])} '
                f'fill="{MATERIAL_COLOURS[1]}" stroke="{MATERIAL_COLOURS[1]}" '
                f'stroke-width="{sw}">']
        out += [f'    <path id="stiff-{i}" fill-rule="evenodd" d="{_svg_path(p)}"/>'
                for i, p in enumerate(stiff)]
        out += ["  </g>"]
    out += [f'  <g id="outline" fill="none" stroke="#000000" stroke-width="{sw}">']
    out += [f'    <path id="outline-{i}" fill-rule="evenodd" d="{_svg_path(p)}"/>'
            for i, p in enumerate(outline)]
    out += ["  </g>", f'  <g id="pins" fill="none" stroke="#d55e00" stroke-width="{sw}">']
    if pins is not None:
        out += [f'    <circle id="pin-{i}" cx="{_num(x)}" cy="{_num(-y)}" r="{_num(radius)}"/>'
                for i, (x, y) in enumerate(pins.tolist())]
    out += ["  </g>", "</svg>", ""]
    return "\n".join(out)


def _write_dxf(path: Path, stiff, outline, pins, radius, unit) -> Path:
    import ezdxf

    doc = ezdxf.new("R2010", units=_UNITS[unit][2])  # sets $INSUNITS and $MEASUREMENT
    if stiff is not None:
        doc.layers.add("STIFF", color=5)
    doc.layers.add("OUTLINE", color=7)
    doc.layers.add("PINS", color=1)
    msp = doc.modelspace()
    for layer, polys in (("OUTLINE", outline), ("STIFF", stiff or [])):
        for outer, holes in polys:
            for loop in [outer, *holes]:
                msp.add_lwpolyline(loop.tolist(), format="xy", close=True,
                                   dxfattribs={"layer": layer})
    if pins is not None:
        for x, y in pins.tolist():
            msp.add_circle((x, y), radius, dxfattribs={"layer": "PINS"})

    def write(tmp: str) -> None:
        doc.saveas(tmp)

    return _atomic_write(path, write, ".dxf")


def _csv_text(points: np.ndarray, unit: str, index=None, first: str = "index") -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([first, *(f"{c}_{unit}" for c in "xyz"[: points.shape[1]])])
    for i, p in zip(range(len(points)) if index is None else index, points.tolist()):
        w.writerow([int(i), *(_num(c) for c in p)])
    return buf.getvalue()


def _check_fixed(mesh: Mesh, fixed) -> np.ndarray:
    """Sorted unique vertex indices of a fixed base (empty for None)."""
    if fixed is None:
        return np.zeros(0, dtype=np.int64)
    f = np.asarray(fixed)
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise ExportError(f"fixed_vertices must be vertex indices, got dtype {f.dtype}")
    f = np.unique(f.astype(np.int64).ravel())
    bad = f[(f < 0) | (f >= mesh.n_vertices)]
    if bad.size:
        raise ExportError(f"fixed_vertices {_fmt(bad)} are outside [0, {mesh.n_vertices - 1}]")
    return f


# ====================================================================== export
def export_fabrication(mesh: Mesh, rho: np.ndarray, out_dir, *, unit: str = "mm",
                       actuator_points: np.ndarray | None = None,
                       material_names: tuple[str, str] = ("soft", "stiff"),
                       pin_hole_diameter: float | None = None,
                       fix_labels: bool = True, single_material: bool = False,
                       thickness: float | None = None,
                       fixed_vertices=None) -> ExportReport:
    """Write the files to fabricate a two-material layout (see the module docstring).

    Parameters
    ----------
    mesh : Mesh
        Rest mesh [unit]; triangles (2D) or tetrahedra (3D).
    rho : (m,) array
        Material per element, exactly 0 (soft) or 1 (stiff). Anything else is refused.
    out_dir : str or Path
        Folder for the files; created if missing.
    unit : str
        Length unit of the mesh and of every file but the STL files (millimetres): one of
        ``um, mm, cm, dm, m, in, ft``.
    actuator_points : (k, d) array, optional
        Rest positions of the actuators [unit]: ``actuators.csv``, and pin holes in 2D.
    material_names : (str, str)
        Names of the soft and the stiff material: STL solid names, 3MF base materials and part
        names (in PrusaSlicer's config), file names (``<soft>.stl``, ``<stiff>.stl``,
        ``<stiff>_regions.svg|dxf``).
    pin_hole_diameter : float, optional
        Pin hole diameter [unit] in 2D; default 0.02 x ``mesh.bbox_size``. Ignored in 3D.
    fix_labels : bool
        Relabel elements that make a shell non-manifold (see the module docstring). If False, a
        3D export with such elements raises and a 2D export splits its loops at pinch vertices.
    single_material : bool
        The layout is one material by design (a design without a material stage): that the
        other material has no elements is not a warning.
    thickness : float, optional
        2D: the plate thickness [unit], stated in the SVG drawings' description.
    fixed_vertices : (f,) int array, optional
        Rest-mesh vertices of a fixed base (held at rest: glued or clamped when built):
        ``fixed_base.csv``, and "fixed base: N vertices" in the SVG drawings' description.

    Returns
    -------
    ExportReport

    Raises
    ------
    ExportError
        For a non-binary layout (naming how many elements are not 0/1), bad arguments, or, with
        ``fix_labels=False`` in 3D, non-manifold edges/vertices (named). Nothing is written.
    """
    if not isinstance(mesh, Mesh):
        raise ExportError(f"mesh must be a characterdesign Mesh, got {type(mesh).__name__}")
    labels_in = _binary_layout(mesh, rho)
    if unit not in _UNITS:
        raise ExportError(f"unknown length unit {unit!r}; use one of {sorted(_UNITS)}")
    names = check_material_names(material_names)
    points = _check_points(mesh, actuator_points)
    fixed = _check_fixed(mesh, fixed_vertices)
    if pin_hole_diameter is not None:
        dia = float(pin_hole_diameter)
        if not (math.isfinite(dia) and dia > 0):
            raise ExportError(
                f"pin_hole_diameter must be positive and finite [unit], got {pin_hole_diameter!r}"
            )
    else:
        dia = 0.02 * mesh.bbox_size
    if thickness is not None and not (math.isfinite(float(thickness)) and float(thickness) > 0):
        raise ExportError(f"thickness must be positive and finite [unit], got {thickness!r}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ExportError(f"out_dir {out} exists and is not a folder")

    warnings: list[str] = []
    if np.all(labels_in == labels_in[0]):  # one material: no interface to pinch
        labels, relabelled = labels_in, np.zeros(0, dtype=np.int64)
    elif fix_labels:
        labels, relabelled = manifold_layout(mesh, labels_in)
        if relabelled.size:
            warnings.append(
                f"relabelled {relabelled.size} elements to make the shells manifold "
                f"(elements {_fmt(relabelled)})"
            )
    else:
        labels, relabelled = labels_in, np.zeros(0, dtype=np.int64)
        pinches = _all_pinches(mesh, labels)
        if pinches and mesh.dim == 3:
            raise ExportError(
                "the layout makes non-manifold material shells (elements of one material touch "
                f"only along an edge or at a vertex): {_describe_pinches(mesh, pinches, names)}. "
                "Pass fix_labels=True to relabel them."
            )
        if pinches:
            warnings.append(
                f"fix_labels=False: kept {len(pinches)} pinch "
                f"{'vertex' if len(pinches) == 1 else 'vertices'} (regions touching at a point); "
                f"polygon loops are split there: {_describe_pinches(mesh, pinches, names)}"
            )

    vols = np.asarray(mesh.volumes)
    counts = {names[k]: int(np.count_nonzero(labels == k)) for k in (0, 1)}
    measures = {names[k]: float(vols[labels == k].sum()) for k in (0, 1)}
    for k in (0, 1):
        if counts[names[k]] == 0 and not single_material:
            warnings.append(f"material {names[k]!r} has no elements: it has no "
                            f"{'shell' if mesh.dim == 3 else 'regions'}")
    if points is not None:
        outside = _points_outside(mesh, points)
        if outside.size:
            gap = _distance_to_boundary(mesh, np.asarray(points, dtype=float)[outside])
            msg = (f"actuator points {_fmt(outside)} lie outside the character, by up to "
                   f"{gap.max():.3g} {unit} ({100 * gap.max() / mesh.boundary_edge_length:.2g} "
                   "% of the mean boundary edge length: a kernel average W X of boundary "
                   "vertices lies past the facets where the outline is concave)")
            if mesh.dim == 2 and gap.max() <= 0.25 * dia:
                # Within half a pin hole's radius: the hole still sits on the outline.
                log.info("%s; within half the pin hole radius (%.3g %s)", msg, 0.25 * dia, unit)
            else:
                warnings.append(msg)
    if mesh.dim == 3 and pin_hole_diameter is not None:
        warnings.append("pin_hole_diameter is ignored in 3D")

    # ---- compute every file's content first: a failure writes nothing
    jobs: list[tuple[str, Callable[[Path], Path]]] = []
    if mesh.dim == 3:
        shells = material_shells(mesh, labels)
        total = float(vols.sum())
        shell_vol = []
        for k, shell in enumerate(shells):
            if shell is None:
                shell_vol.append(0.0)
                continue
            problems = _shell_problems(*shell)
            if problems:
                raise ExportError(  # the layout has no pinches now: the mesh itself has
                    f"the {names[k]} shell is not a closed oriented manifold: "
                    f"{'; '.join(problems)}. The rest mesh itself is pinched there (parts "
                    "touching only along an edge or at a vertex); relabelling cannot fix that"
                )
            v = _signed_volume(*shell)
            if not v > 0:
                raise ExportError(f"the {names[k]} shell has non-positive volume {v:.6g}")
            if abs(v - measures[names[k]]) > VOLUME_RTOL * total:
                raise ExportError(
                    f"the {names[k]} shell encloses {v:.12g} {unit}^3 but its tetrahedra "
                    f"fill {measures[names[k]]:.12g}"
                )
            shell_vol.append(v)
        if abs(sum(shell_vol) - total) > VOLUME_RTOL * total:
            raise ExportError(f"shell volumes {shell_vol} do not add up to the mesh volume {total}")
        mm = _MM_PER_UNIT[unit]
        if mm != 1.0:  # as documented: a note, not a warning
            log.info("the STL files are in millimetres (STL has no unit; slicers read mm): "
                     "the model's %s coordinates x %g", unit, mm)
        for k, shell in enumerate(shells):
            if shell is None:
                continue
            text = _stl_text(names[k], shell[0] * mm, shell[1])
            jobs.append((f"{names[k]}.stl",
                         lambda p, t=text: _write_text(p, t, ".stl")))
        writer, note = _build_3mf(shells, names, unit, mesh.bbox_size)
        if note:
            warnings.append(note)
        jobs.append(("design.3mf",
                     lambda p: _atomic_write(p, lambda tmp: writer.WriteToFile(tmp), ".3mf")))
    else:
        stiff = region_polygons(mesh, labels == 1)
        outline = region_polygons(mesh, np.ones(mesh.n_cells, dtype=bool))
        area = sum(_polygon_area(p) for p in stiff)
        if abs(area - measures[names[1]]) > VOLUME_RTOL * float(vols.sum()):
            raise ExportError(
                f"the {names[1]} polygons enclose {area:.12g} {unit}^2 but the triangles "
                f"cover {measures[names[1]]:.12g}"
            )
        radius = 0.5 * dia
        svg_outline = _svg_text(mesh, None, outline, points, radius, unit, names, thickness,
                                fixed.size)
        jobs.append(("outline.svg", lambda p: _write_text(p, svg_outline, ".svg")))
        jobs.append(("outline.dxf", lambda p: _write_dxf(p, None, outline, points, radius,
                                                         unit)))
        if stiff:
            svg = _svg_text(mesh, stiff, outline, points, radius, unit, names, thickness,
                            fixed.size)
            jobs.append((f"{names[1]}_regions.svg", lambda p: _write_text(p, svg, ".svg")))
            jobs.append((f"{names[1]}_regions.dxf",
                         lambda p: _write_dxf(p, stiff, outline, points, radius, unit)))
    if points is not None:
        text_csv = _csv_text(points, unit)
        jobs.append(("actuators.csv", lambda p: _write_text(p, text_csv, ".csv")))
    if fixed.size:
        fixed_csv = _csv_text(mesh.vertices[fixed], unit, fixed, "vertex")
        jobs.append(("fixed_base.csv", lambda p: _write_text(p, fixed_csv, ".csv")))
    material = labels.astype(np.int32)
    flipped = np.zeros(mesh.n_cells, dtype=np.int8)
    flipped[relabelled] = 1
    jobs.append(("layout.vtu", lambda p: write_mesh_vtu(
        p, mesh, cell_data={"material": material, "relabelled": flipped})))

    # Files of an earlier export into this folder that this one does not write (a material
    # now empty, other material names, no actuator points): named, not removed.
    if out.is_dir():
        ours = {name for name, _ in jobs}
        for stale in sorted(out.iterdir()):
            if (stale.is_file() and stale.name not in ours
                    and (stale.suffix in (".stl", ".3mf") or stale.name in (
                        "actuators.csv", "fixed_base.csv", "layout.vtu", "outline.svg",
                        "outline.dxf")
                        or stale.name.endswith(
                        ("_regions.svg", "_regions.dxf")))):
                warnings.append(f"{stale} is left from an earlier export and does not belong "
                                "to this layout")

    # ---- write: all into a staging folder, then moved into place together
    out.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(dir=out, prefix=".export-"))
    files: dict[str, Path] = {}
    try:
        for name, job in jobs:
            job(staging / name)
        for name, _ in jobs:
            dest = out / name
            if dest.exists():  # keep the mode of the file replaced, as _atomic_write does
                os.chmod(staging / name, dest.stat().st_mode & 0o7777)
            os.replace(staging / name, dest)
            files[name] = dest
            log.info("wrote %s", dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    for w in warnings:
        log.warning("%s", w)
    lab_ro = labels.copy()
    lab_ro.setflags(write=False)
    rel_ro = relabelled.astype(np.int64)
    rel_ro.setflags(write=False)
    fixed.setflags(write=False)
    return ExportReport(files=files, dim=mesh.dim, unit=unit, material_names=names,
                        material=lab_ro, element_counts=counts, volumes=measures,
                        relabelled=rel_ro, warnings=tuple(warnings), fixed_vertices=fixed)


# ====================================================================== readers
def read_3mf_materials(path) -> list[str]:
    """Names of the base materials in a 3MF file, group by group, in file order."""
    return [m for m in _read_3mf(path)[0]]


def read_3mf_objects(path) -> list[tuple[str, str | None, np.ndarray, np.ndarray]]:
    """Mesh objects of a 3MF file: ``[(name, material name or None, V (n, 3), F (k, 3))]``.

    The material is the object-level one: the default of triangles that carry none
    (:func:`read_3mf_parts` splits an object by its triangles' materials, as in
    ``design.3mf``). Coordinates are in the file's unit (3MF stores float32).
    """
    return _read_3mf(path)[1]


def read_3mf_parts(path) -> list[tuple[str, str | None, np.ndarray, np.ndarray]]:
    """The parts of a 3MF file's mesh objects by triangle material: ``[(object name,
    material name or None, V (n, 3), F (k, 3))]``, one entry per object and material (the
    object's vertices that its triangles use, renumbered), in triangle order."""
    parts = []
    for name, _, V, F, mats in _read_3mf(path, triangles=True)[1]:
        mats = np.array(mats, dtype=object)
        for mat in dict.fromkeys(mats.tolist()):
            sel = F[mats == mat]
            used, inv = np.unique(sel, return_inverse=True)
            parts.append((name, mat, V[used], inv.reshape(-1, 3)))
    return parts


def _read_3mf(path, triangles: bool = False):
    import lib3mf

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"3MF file not found: {p}")
    wrapper = lib3mf.get_wrapper()
    model = wrapper.CreateModel()
    try:
        model.QueryReader("3mf").ReadFromFile(str(p))
    except Exception as exc:
        raise ExportError(f"cannot read {p} as 3MF: {exc}") from exc
    names: list[str] = []
    lookup: dict[tuple[int, int], str] = {}
    groups = model.GetBaseMaterialGroups()
    while groups.MoveNext():
        g = groups.GetCurrentBaseMaterialGroup()
        for pid in g.GetAllPropertyIDs():
            names.append(g.GetName(pid))
            lookup[(g.GetResourceID(), pid)] = g.GetName(pid)
    objects = []
    it = model.GetMeshObjects()
    while it.MoveNext():
        obj = it.GetCurrentMeshObject()
        rid, pid, has = obj.GetObjectLevelProperty()
        V = np.array([list(v.Coordinates) for v in obj.GetVertices()], dtype=np.float64)
        F = np.array([list(t.Indices) for t in obj.GetTriangleIndices()], dtype=np.int64)
        item = (obj.GetName(), lookup.get((rid, pid)) if has else None, V.reshape(-1, 3),
                F.reshape(-1, 3))
        if triangles:  # each triangle's material (its first corner's), else the object's
            mats = [lookup.get((t.ResourceID, t.PropertyIDs[0]), item[1])
                    if t.ResourceID else item[1] for t in obj.GetAllTriangleProperties()]
            item = (*item, mats)
        objects.append(item)
    return names, objects


def read_dxf_polylines(path, layer: str) -> list[np.ndarray]:
    """(p, 2) vertex arrays of the LWPOLYLINEs on ``layer`` (case-insensitive) of a DXF file."""
    import ezdxf

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"DXF file not found: {p}")
    try:
        doc = ezdxf.readfile(str(p))
    except Exception as exc:
        raise ExportError(f"cannot read {p} as DXF: {exc}") from exc
    q = doc.modelspace().query(f'LWPOLYLINE[layer=="{layer}"]i')
    return [np.array(e.get_points("xy"), dtype=np.float64).reshape(-1, 2) for e in q]
