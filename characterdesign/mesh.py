"""Simplicial meshes: 2D triangles and 3D tetrahedra, with validation and derived topology.

Pure numpy/scipy; no casadi, no geometry libraries. A :class:`Mesh` is immutable: its arrays are
read-only copies, and derived quantities (boundary, normals, adjacency) are computed lazily once.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp

log = logging.getLogger(__name__)

__all__ = ["Mesh", "MeshError", "simplex_volumes", "LOCAL_FACETS"]

# Local vertex indices of the facets of a positively oriented simplex, each ordered so that the
# facet normal given by the right-hand rule points out of the element. Facet k is opposite
# local vertex k.
LOCAL_FACETS = {
    2: np.array([[1, 2], [2, 0], [0, 1]], dtype=np.int64),
    3: np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64),
}

# An element whose volume relative to (mean edge length)^dim is below this is degenerate.
DEGENERATE_RELATIVE_VOLUME = 1e-10


class MeshError(ValueError):
    """A mesh is malformed; the message names the offending elements or vertices."""


def _fmt_indices(idx: np.ndarray, limit: int = 10) -> str:
    idx = np.asarray(idx).ravel()
    head = ", ".join(str(int(i)) for i in idx[:limit])
    return head + (f", ... ({idx.size} in total)" if idx.size > limit else "")


def simplex_volumes(vertices: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Signed areas (2D) or volumes (3D) of the simplices ``cells`` over ``vertices``.

    Parameters
    ----------
    vertices : (n, d) array [length unit]
    cells : (m, d + 1) integer array

    Returns
    -------
    (m,) array [length unit^d]; positive for counter-clockwise triangles and for tetrahedra whose
    edge vectors x1-x0, x2-x0, x3-x0 form a right-handed frame.
    """
    d = vertices.shape[1]
    x = vertices[cells]  # (m, d+1, d)
    edges = x[:, 1:, :] - x[:, :1, :]  # (m, d, d)
    factor = 2.0 if d == 2 else 6.0
    return np.linalg.det(edges) / factor


@dataclass(frozen=True, eq=False)
class Mesh:
    """A conforming simplicial mesh in 2D (triangles) or 3D (tetrahedra).

    Parameters
    ----------
    vertices : (n, d) float array, d in {2, 3}
        Rest positions [model length unit]. A 2D mesh given with three coordinates must lie in
        z = 0 (use :meth:`from_arrays`).
    cells : (m, d + 1) integer array
        Vertex indices of each element, positively oriented (counter-clockwise triangles,
        right-handed tetrahedra). Inverted elements are an error, never silently re-oriented.

    Raises
    ------
    MeshError
        For non-finite coordinates, out-of-range or repeated indices, degenerate or inverted
        elements, unreferenced vertices, or a non-manifold facet; the message names the indices.
    """

    vertices: np.ndarray
    cells: np.ndarray

    def __post_init__(self) -> None:
        v = np.array(self.vertices, dtype=np.float64, copy=True)
        c = np.asarray(self.cells)
        if v.ndim != 2 or v.shape[1] not in (2, 3):
            raise MeshError(f"vertices must have shape (n, 2) or (n, 3), got {v.shape}")
        d = v.shape[1]
        if c.ndim != 2 or c.shape[1] != d + 1:
            kind = "triangles (m, 3)" if d == 2 else "tetrahedra (m, 4)"
            raise MeshError(f"a {d}D mesh needs cells of {kind}, got cells of shape {c.shape}")
        if c.shape[0] == 0:
            raise MeshError("mesh has no elements")
        if not np.issubdtype(c.dtype, np.integer):
            if not np.all(np.equal(np.mod(c, 1), 0)):
                raise MeshError("cells must hold integer vertex indices")
        c = np.array(c, dtype=np.int64, copy=True)
        bad = np.flatnonzero(~np.isfinite(v).all(axis=1))
        if bad.size:
            raise MeshError(f"non-finite coordinates at vertices {_fmt_indices(bad)}")
        n = v.shape[0]
        bad = np.flatnonzero(((c < 0) | (c >= n)).any(axis=1))
        if bad.size:
            raise MeshError(
                f"elements {_fmt_indices(bad)} have vertex indices outside [0, {n - 1}]"
            )
        cs = np.sort(c, axis=1)
        bad = np.flatnonzero((cs[:, 1:] == cs[:, :-1]).any(axis=1))
        if bad.size:
            raise MeshError(f"elements {_fmt_indices(bad)} repeat a vertex index")
        unref = np.setdiff1d(np.arange(n), c.ravel())
        if unref.size:
            raise MeshError(f"vertices {_fmt_indices(unref)} are not referenced by any element")
        _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
        orig = first[inverse.ravel()]  # the first vertex with each vertex's coordinates
        dup = np.flatnonzero(orig != np.arange(n))
        if dup.size:
            pairs = list(zip(orig[dup].tolist(), dup.tolist()))
            raise MeshError(
                f"{len(pairs)} vertices repeat the coordinates of another (pairs "
                f"{', '.join(f'{a}-{b}' for a, b in pairs[:8])}{', ...' if len(pairs) > 8 else ''}"
                "): elements on either side are not connected there (a crack); merge them")
        vol = simplex_volumes(v, c)
        x = v[c]
        pairs = [(i, j) for i in range(d + 1) for j in range(i + 1, d + 1)]
        edge_len = np.mean([np.linalg.norm(x[:, i] - x[:, j], axis=1) for i, j in pairs], axis=0)
        rel = np.abs(vol) / np.maximum(edge_len, np.finfo(float).tiny) ** d
        bad = np.flatnonzero(rel < DEGENERATE_RELATIVE_VOLUME)
        if bad.size:
            raise MeshError(f"elements {_fmt_indices(bad)} are degenerate (zero volume)")
        bad = np.flatnonzero(vol < 0)
        if bad.size == c.shape[0] and c.shape[0] > 1:  # the whole mesh, the other way round
            raise MeshError(
                "every triangle is clockwise: reverse each face's vertex order" if d == 2 else
                "every tetrahedron is inverted (left-handed): swap two vertices of each, e.g. "
                "the last two"
            )
        if bad.size:
            raise MeshError(
                f"elements {_fmt_indices(bad)} are inverted (negative "
                f"{'area' if d == 2 else 'volume'}); fix their vertex order at the source"
            )
        v.setflags(write=False)
        c.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "cells", c)
        # Facet manifoldness is part of validity: a facet shared by three elements is an error.
        _ = self._facet_table

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, vertices: np.ndarray, cells: np.ndarray, *, atol: float = 0.0) -> "Mesh":
        """Build a mesh, turning triangles given with (x, y, z) coordinates into a 2D mesh.

        Triangles with three coordinates are a 2D mesh only if every z is 0 (up to ``atol``);
        otherwise this raises, since a triangle surface is not a valid simulation mesh.
        """
        v = np.asarray(vertices, dtype=np.float64)
        c = np.asarray(cells)
        if v.ndim == 2 and v.shape[1] == 3 and c.ndim == 2 and c.shape[1] == 3:
            z = v[:, 2]
            bad = np.flatnonzero(~(np.abs(z) <= atol))
            if bad.size:
                raise MeshError(
                    f"a 2D (triangle) mesh must lie in z = 0; vertices {_fmt_indices(bad)} "
                    f"have z != 0 (max |z| = {np.nanmax(np.abs(z)):.3g})"
                )
            v = v[:, :2]
        return cls(v, c)

    # ------------------------------------------------------------------ sizes
    @property
    def dim(self) -> int:
        """Spatial dimension, 2 or 3."""
        return int(self.vertices.shape[1])

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_cells(self) -> int:
        return int(self.cells.shape[0])

    @cached_property
    def volumes(self) -> np.ndarray:
        """(m,) rest areas (2D) or volumes (3D) of the elements [unit^d], all positive."""
        out = simplex_volumes(self.vertices, self.cells)
        out.setflags(write=False)
        return out

    @cached_property
    def bbox_size(self) -> float:
        """Largest side of the axis-aligned bounding box [unit] (the paper's Table 1 'size')."""
        return float(np.max(self.vertices.max(axis=0) - self.vertices.min(axis=0)))

    # ------------------------------------------------------------------ topology
    @cached_property
    def _facet_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(facets (m*(d+1), d) oriented, owner element, unique-id of the sorted facet)."""
        d = self.dim
        lf = LOCAL_FACETS[d]
        facets = self.cells[:, lf].reshape(-1, d)  # (m*(d+1), d)
        owner = np.repeat(np.arange(self.n_cells), d + 1)
        key = np.sort(facets, axis=1)
        _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        over = np.flatnonzero(counts > 2)
        if over.size:
            elems = np.unique(owner[np.isin(inv, over)])
            raise MeshError(
                f"non-manifold mesh: {over.size} facets are shared by more than two elements "
                f"(elements {_fmt_indices(elems)})"
            )
        # Two positively oriented elements that share a facet list it in opposite orders
        # (they lie on its two sides). The same order means they overlap: a duplicated
        # element, or two elements on the same side of the facet.
        parity = np.zeros(len(facets), dtype=np.int64)
        for i in range(d):
            for j in range(i + 1, d):
                parity += facets[:, i] > facets[:, j]
        parity %= 2
        order = np.argsort(inv, kind="stable")
        shared = counts[inv[order]] == 2
        first = order[shared][0::2]
        second = order[shared][1::2]
        same = parity[first] == parity[second]
        if np.any(same):
            elems = np.unique(np.concatenate([owner[first[same]], owner[second[same]]]))
            raise MeshError(
                f"overlapping elements: {int(same.sum())} facets are shared by two elements on the "
                f"same side of them (elements {_fmt_indices(elems)}; duplicated elements, or a "
                "fold in the mesh)"
            )
        return facets, owner, inv

    @cached_property
    def boundary_facets(self) -> np.ndarray:
        """(k, d) boundary facets (edges in 2D, triangles in 3D), oriented with outward normals."""
        facets, _, inv = self._facet_table
        counts = np.bincount(inv)
        out = facets[counts[inv] == 1].copy()
        out.setflags(write=False)
        return out

    @cached_property
    def boundary_facet_owner(self) -> np.ndarray:
        """(k,) element owning each boundary facet."""
        _, owner, inv = self._facet_table
        counts = np.bincount(inv)
        out = owner[counts[inv] == 1]
        out.setflags(write=False)
        return out

    @cached_property
    def boundary_vertices(self) -> np.ndarray:
        """Sorted indices of the vertices on the boundary."""
        out = np.unique(self.boundary_facets)
        out.setflags(write=False)
        return out

    @cached_property
    def facet_normals(self) -> np.ndarray:
        """(k, d) outward unit normals of :attr:`boundary_facets`."""
        n = self._facet_area_normals
        out = n / np.linalg.norm(n, axis=1, keepdims=True)
        out.setflags(write=False)
        return out

    @cached_property
    def facet_sizes(self) -> np.ndarray:
        """(k,) lengths (2D) or areas (3D) of the boundary facets [unit^(d-1)]."""
        out = np.linalg.norm(self._facet_area_normals, axis=1)
        out.setflags(write=False)
        return out

    @cached_property
    def _facet_area_normals(self) -> np.ndarray:
        x = self.vertices[self.boundary_facets]  # (k, d, d)
        if self.dim == 2:
            t = x[:, 1] - x[:, 0]
            out = np.stack([t[:, 1], -t[:, 0]], axis=1)
        else:
            out = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
        out.setflags(write=False)
        return out

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        """(n, d) outward unit normals at boundary vertices (area-weighted facet normals).

        Rows of interior vertices are zero.
        """
        acc = np.zeros_like(self.vertices)
        an = self._facet_area_normals
        for k in range(self.dim):
            np.add.at(acc, self.boundary_facets[:, k], an)
        norm = np.linalg.norm(acc, axis=1, keepdims=True)
        out = np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)
        out.setflags(write=False)
        return out

    @cached_property
    def boundary_edge_length(self) -> float:
        """Mean length of the edges of the boundary facets [unit] (the surface mesh spacing)."""
        f = self.boundary_facets
        x = self.vertices
        if self.dim == 2:
            return float(np.mean(np.linalg.norm(x[f[:, 1]] - x[f[:, 0]], axis=1)))
        e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        return float(np.mean(np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1)))

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(m, m) symmetric 0/1 matrix: elements that share a facet (eq. 17's T_j)."""
        _, owner, inv = self._facet_table
        order = np.argsort(inv, kind="stable")
        sorted_inv = inv[order]
        shared = np.flatnonzero(sorted_inv[1:] == sorted_inv[:-1])
        a, b = owner[order[shared]], owner[order[shared + 1]]
        m = self.n_cells
        adj = sp.coo_matrix(
            (np.ones(2 * a.size), (np.concatenate([a, b]), np.concatenate([b, a]))), shape=(m, m)
        ).tocsr()
        adj.sum_duplicates()
        adj.data[:] = 1.0
        return adj

    def __repr__(self) -> str:
        kind = "triangles" if self.dim == 2 else "tetrahedra"
        return (
            f"Mesh({self.dim}D, {self.n_vertices} vertices, {self.n_cells} {kind}, "
            f"size {self.bbox_size:.4g})"
        )
