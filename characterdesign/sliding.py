"""Stage 2's actuator models (paper section 4.4): actuators that slide along the surface.

* The IMLS distance field of eq. 8 (Oztireli et al. 2009 kernels
  phi_k(x) = (1 - ||x - X_k||^2 / h^2)^4 on the support ||x - X_k|| < h) from the rest
  boundary vertices X_k and their normals n_k. In 2D the "surface" is the boundary curve.
* Eq. 10: the force q of an actuator at rest location l is spread over the vertices S(l) of
  the supports containing l with weights w_k(l) = phi_k(l) / sum phi; the same weights give
  its deformed attachment point x_w = sum_k w_k x_k.
* Eq. 9 keeps l on the zero level set, eq. 11 (C2 repulsion) keeps actuators apart.

The support radius is h = ``H_FACTOR`` x the mean boundary edge length (2.5: a point of the
surface is covered by about 5 kernels in 2D, enough for a smooth field, few enough to keep the
force local). Each actuator owns a fixed neighbourhood of candidate vertices (those within
h + sqrt(d) x its move radius of the location the problem was built at) and its location is
bounded to a box of that move radius, so the kernels it uses are always in its neighbourhood
(with h + move alone, a grampolo3d pin that moved diagonally lost kernel vertices, and its
re-simulation, with the full kernel, landed 1.1 um away); the stage driver
re-centres the neighbourhoods between solves as actuators travel.
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from .problem import Block, BuildContext, Contribution, ProblemError, Term

log = logging.getLogger(__name__)

__all__ = ["H_FACTOR", "support_radius", "imls_field", "kernel_weights", "SlidingPins",
           "SlidingStrings", "CandidateStrings", "project_to_surface"]

H_FACTOR = 2.5


def support_radius(mesh) -> float:
    """Kernel support radius h [unit] for a mesh: H_FACTOR x mean boundary edge length."""
    return H_FACTOR * mesh.boundary_edge_length


def _phi(x, Xk, h):
    """Kernel values (casadi): fmax(0, 1 - r^2/h^2)^4, one per column of Xk (d, s)."""
    d2 = ca.sum1((Xk - ca.repmat(x, 1, Xk.shape[1])) ** 2)
    return ca.fmax(0, 1 - d2 / h**2) ** 4  # (1, s)


def imls_expr(x, Xk: np.ndarray, Nk: np.ndarray, h: float):
    """Eq. 8 as a casadi expression of x (d,) over the points Xk (s, d) with normals Nk."""
    X = ca.DM(Xk.T)
    N = ca.DM(Nk.T)
    phi = _phi(x, X, h)
    proj = ca.sum1(N * (ca.repmat(x, 1, Xk.shape[0]) - X))  # n_k . (x - X_k), (1, s)
    return ca.sum2(proj * phi) / ca.sum2(phi)


def imls_field(mesh, points: np.ndarray, h: float | None = None) -> np.ndarray:
    """Eq. 8 evaluated numerically at (p, d) points [unit]; NaN outside every support."""
    h = support_radius(mesh) if h is None else h
    B = mesh.boundary_vertices
    Xk, Nk = mesh.vertices[B], mesh.vertex_normals[B]
    P = np.atleast_2d(points)
    d2 = ((P[:, None, :] - Xk[None, :, :]) ** 2).sum(axis=2)
    phi = np.clip(1 - d2 / h**2, 0, None) ** 4
    proj = np.einsum("kd,pkd->pk", Nk, P[:, None, :] - Xk[None, :, :])
    with np.errstate(invalid="ignore", divide="ignore"):
        return (proj * phi).sum(axis=1) / phi.sum(axis=1)


def kernel_weights(mesh, point: np.ndarray, h: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 10's weights at a rest point: (boundary vertex indices, weights summing to 1)."""
    h = support_radius(mesh) if h is None else h
    B = mesh.boundary_vertices
    d2 = ((mesh.vertices[B] - np.asarray(point)) ** 2).sum(axis=1)
    phi = np.clip(1 - d2 / h**2, 0, None) ** 4
    on = phi > 0
    if not np.any(on):
        raise ValueError(f"point {point} is farther than h = {h:.3g} from every boundary vertex")
    return B[on], phi[on] / phi[on].sum()


def project_to_surface(mesh, point: np.ndarray, h: float | None = None, iters: int = 20):
    """Move a rest point onto the IMLS zero level set along the field's normal direction."""
    h = support_radius(mesh) if h is None else h
    p = np.asarray(point, dtype=float).copy()
    for _ in range(iters):
        idx, w = kernel_weights(mesh, p, h)
        n = w @ mesh.vertex_normals[idx]
        n /= np.linalg.norm(n)
        f = float(imls_field(mesh, p[None], h)[0])
        p = p - f * n
        if abs(f) < 1e-12 * mesh.bbox_size:
            break
    return p


class SlidingPins(Term):
    """Pin actuators whose rest locations l_j slide along the surface (eq. 8-11).

    Variables: ``pin_locations`` (n_a, d) [unit] and ``pin_forces`` (n_poses, n_a, d) [N].
    Per pose, actuator j adds the force q_j^i spread by eq. 10 over its neighbourhood; the
    objective gets k_imls sum_j Phi(l_j)^2 (eq. 9) and the repulsion eq. 11,
    k_rep L^2 sum_{j<k} max(0, eps_rep - ||l_j - l_k||)^3 / eps_rep^3.

    Parameters
    ----------
    locations : (n_a, d) initial rest locations [unit] (on or near the surface).
    forces : (n_poses, n_a, d) initial forces [N].
    h : kernel support radius (default :func:`support_radius`).
    move : how far a location may move in this problem [unit] (default h / 2).
    k_imls, k_rep : penalty weights; eps_rep : repulsion distance (default 2 h).
    """

    name = "sliding_pins"

    def __init__(self, locations, forces, *, h=None, move=None, k_imls: float = 1e2,
                 k_rep: float = 1.0, eps_rep=None):
        self.locations = np.asarray(locations, dtype=float)
        self.forces = np.asarray(forces, dtype=float)
        if self.locations.ndim != 2:
            raise ProblemError("locations must have shape (n_a, d)")
        self.h, self.move, self.eps_rep = h, move, eps_rep
        self.k_imls, self.k_rep = float(k_imls), float(k_rep)
        if self.k_imls < 0 or self.k_rep < 0:
            raise ProblemError("k_imls and k_rep must be >= 0")

    # -------------------------------------------------------------- geometry
    def _params(self, mesh):
        h = support_radius(mesh) if self.h is None else float(self.h)
        move = 0.5 * h if self.move is None else float(self.move)
        eps = 2.0 * h if self.eps_rep is None else float(self.eps_rep)
        return h, move, eps

    def neighbourhoods(self, mesh) -> list[np.ndarray]:
        """Boundary vertices each actuator may touch in this problem: those within h of any
        point of its location's bounds, the box l0 +- move (corners move sqrt(d) away)."""
        h, move, _ = self._params(mesh)
        B = mesh.boundary_vertices
        out = []
        for j, l0 in enumerate(self.locations):
            dist = np.linalg.norm(mesh.vertices[B] - l0, axis=1)
            nb = B[dist < h + move * np.sqrt(mesh.dim)]
            if nb.size == 0 or dist.min() >= h:
                raise ProblemError(f"sliding pin {j} at {l0} is not within h = {h:.3g} of the "
                                   "surface")
            out.append(nb)
        return out

    @property
    def n_pins(self) -> int:
        return self.locations.shape[0]

    def blocks(self, ctx: BuildContext) -> list[Block]:
        na, d = self.locations.shape
        if d != ctx.dim:
            raise ProblemError(f"locations must be {ctx.dim}D")
        if self.forces.shape != (ctx.n_poses, na, d):
            raise ProblemError(f"forces must have shape {(ctx.n_poses, na, d)}")
        _, move, _ = self._params(ctx.mesh)
        lb = (self.locations - move).ravel()
        ub = (self.locations + move).ravel()
        return [Block("pin_locations", na * d, init=self.locations.ravel(), lb=lb, ub=ub,
                      scale=ctx.mesh.bbox_size),
                Block("pin_forces", ctx.n_poses * na * d, init=self.forces.ravel(),
                      scale=ctx.fem.force_scale)]

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        mesh, d = ctx.mesh, ctx.dim
        h, move, eps = self._params(mesh)
        # A location moves up to move sqrt(d) (its box's corners): eq. 9's field there needs
        # the boundary points within h of it, and two pins can close in by twice that.
        far = max(2.0 * h, move * np.sqrt(d))
        reach = h + far
        na = self.n_pins
        nbs = self.neighbourhoods(mesh)
        B = mesh.boundary_vertices
        out = []
        for j, nb in enumerate(nbs):
            Xk = mesh.vertices[nb]
            lidx = ctx.block_index("pin_locations", j * d + np.arange(d))
            rows = (nb[:, None] * d + np.arange(d)).ravel()
            v = ca.SX.sym("v", 2 * d)
            lj, q = v[:d], v[d:]
            phi = _phi(lj, ca.DM(Xk.T), h)
            w = phi / ca.sum2(phi)  # (1, s)
            F = ca.mtimes(q, w)  # (d, s) eq. 10
            f_slide = ca.Function("slide", [v], [ca.vec(F)])  # the same in every pose
            for i in range(ctx.n_poses):
                qidx = ctx.block_index("pin_forces", (i * na + j) * d + np.arange(d))
                out.append(Contribution(
                    kind="force", variables=np.concatenate([lidx, qidx]), function=f_slide,
                    pose=i, rows=rows, label=f"sliding pin {j}[pose {i}]"))
            # Eq. 9 over all boundary vertices near the neighbourhood (the field needs them).
            near = B[np.linalg.norm(mesh.vertices[B] - self.locations[j], axis=1) < reach]
            lv = ca.SX.sym("l", d)
            phi_val = imls_expr(lv, mesh.vertices[near], mesh.vertex_normals[near], h)
            out.append(Contribution(kind="objective", variables=lidx,
                                    function=ca.Function("imls", [lv], [self.k_imls * phi_val**2]),
                                    label=f"E_IMLS[{j}]"))
        if self.k_rep > 0 and na > 1:
            f_rep = self._repulsion(mesh.bbox_size ** 2, eps, d)
            for j in range(na):
                for k in range(j + 1, na):
                    if np.linalg.norm(self.locations[j] - self.locations[k]) > eps + 2 * far:
                        continue  # cannot come within eps in this problem
                    idx = np.concatenate([ctx.block_index("pin_locations", j * d + np.arange(d)),
                                          ctx.block_index("pin_locations", k * d + np.arange(d))])
                    out.append(Contribution(kind="objective", variables=idx, function=f_rep,
                                            label=f"E_rep[{j},{k}]"))
        return out

    def _repulsion(self, L2: float, eps: float, d: int) -> ca.Function:
        """Eq. 11's repulsion of one pair, a function of their (2 d) locations."""
        v = ca.SX.sym("v", 2 * d)
        dist = ca.sqrt(ca.sumsqr(v[:d] - v[d:]) + (1e-9 * eps) ** 2)
        e = self.k_rep * L2 * ca.fmax(0, eps - dist) ** 3 / eps**3
        return ca.Function("rep", [v], [e])

    def describe(self) -> dict:
        return {"term": "SlidingPins", "k_imls": self.k_imls, "k_rep": self.k_rep}


def _facet_area_normals_sx(Xf, dim):
    """Area-weighted normals of boundary facets from their deformed vertex columns."""
    if dim == 2:
        a, b = Xf[0], Xf[1]
        t = b - a
        return ca.vertcat(t[1], -t[0])
    a, b, c = Xf
    return 0.5 * ca.cross(b - a, c - a)


class _RingStrings:
    """What string terms share: anchors, tensions, the support ring and eq. 13."""

    def _init_ring(self, anchors, tensions, centre, radius, plane_normal, k_ring, k_dir):
        self.anchors = np.asarray(anchors, dtype=float)
        self.tensions = np.asarray(tensions, dtype=float)
        self.centre = np.asarray(centre, dtype=float)
        if not radius > 0:
            raise ProblemError(f"ring radius must be > 0, got {radius!r}")
        self.radius = float(radius)
        self.plane_normal = None if plane_normal is None else \
            np.asarray(plane_normal, float) / np.linalg.norm(plane_normal)
        self.k_ring, self.k_dir = float(k_ring), float(k_dir)

    def _ring_energy(self, A):
        """eq. 13 summed over the anchors, the columns of A (d, n) [unit^2]."""
        d = A.shape[0]
        rel = A - ca.repmat(ca.DM(self.centre), 1, A.shape[1])
        if d == 2:
            return ca.sum2((ca.sqrt(ca.sum1(rel**2)) - self.radius) ** 2)
        m = ca.DM(self.plane_normal)
        off_plane = ca.mtimes(m.T, rel)  # (1, n)
        inplane = rel - ca.mtimes(m, off_plane)
        return ca.sum2((ca.sqrt(ca.sum1(inplane**2)) - self.radius) ** 2 + off_plane**2)


class SlidingStrings(_RingStrings, Term):
    """String actuators (eq. 12-14) attached at sliding rest locations l_j.

    String j pulls its deformed attachment point x_w = sum_k w_k(l_j) x_k toward an anchor a_j
    with tension k_j^i >= 0 (bounds): q = k (a - x_w) / ||a - x_w||, spread by eq. 10. The
    direction depends on the deformed positions, so its derivatives enter the constraint
    Jacobian exactly. Anchors are variables kept on the support ring by eq. 13,
    k_ring ((||a - c|| - r)^2 [+ (m . (a - c))^2 in 3D, m the ring plane's normal]); eq. 14,
    k_dir L^2 sum_i (1 - u . n_i(l))^2, prefers strings along the deformed boundary normal
    n_i(l) = normalized sum_k w_k n_k^i (n_k^i: area-weighted normals of the deformed boundary
    facets at vertex k). Eq. 9 and eq. 11 keep locations on the surface and apart, as for pins.

    Variables: ``string_locations`` (n_a, d), ``string_anchors`` (n_a, d),
    ``string_tensions`` (n_poses, n_a) [N].
    """

    name = "sliding_strings"

    def __init__(self, locations, anchors, tensions, *, centre, radius, plane_normal=None,
                 h=None, move=None, k_imls: float = 1e2, k_rep: float = 1.0, eps_rep=None,
                 k_ring: float = 1e4, k_dir: float = 1e-3, fixed_locations: bool = False):
        self.pins = SlidingPins(locations, np.zeros((1,) + np.shape(locations)), h=h, move=move,
                                k_imls=k_imls, k_rep=k_rep, eps_rep=eps_rep)
        self.locations = self.pins.locations
        self._init_ring(anchors, tensions, centre, radius, plane_normal, k_ring, k_dir)
        self.fixed_locations = bool(fixed_locations)

    @property
    def n_strings(self) -> int:
        return self.locations.shape[0]

    def blocks(self, ctx: BuildContext) -> list[Block]:
        na, d = self.locations.shape
        if self.anchors.shape != (na, d) or self.tensions.shape != (ctx.n_poses, na):
            raise ProblemError(f"anchors must be ({na}, {d}) and tensions ({ctx.n_poses}, {na})")
        if d == 3 and self.plane_normal is None:
            raise ProblemError("a 3D string ring needs its plane normal")
        if np.any(self.tensions < 0):
            raise ProblemError("initial string tensions must be >= 0")
        h, move, _ = self.pins._params(ctx.mesh)
        if self.fixed_locations:
            move = 0.0
        L = ctx.mesh.bbox_size
        return [Block("string_locations", na * d, init=self.locations.ravel(),
                      lb=(self.locations - move).ravel(), ub=(self.locations + move).ravel(),
                      scale=L),
                Block("string_anchors", na * d, init=self.anchors.ravel(), scale=L),
                Block("string_tensions", ctx.n_poses * na, init=self.tensions.ravel(),
                      lb=np.zeros(ctx.n_poses * na), scale=ctx.fem.force_scale)]

    def _facets_around(self, mesh, nb):
        F = mesh.boundary_facets
        touch = np.flatnonzero(np.isin(F, nb).any(axis=1))
        return F[touch]

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        mesh, d = ctx.mesh, ctx.dim
        h, move, eps = self.pins._params(mesh)
        far = max(2.0 * h, move * np.sqrt(d))  # as for SlidingPins
        na = self.n_strings
        L2 = mesh.bbox_size ** 2
        nbs = self.pins.neighbourhoods(mesh)
        out = []
        B = mesh.boundary_vertices
        av = ca.SX.sym("a", d)
        f_ring = ca.Function("ring", [av], [self.k_ring * self._ring_energy(av)])
        for j, nb in enumerate(nbs):
            Xk = ca.DM(mesh.vertices[nb].T)
            lidx = ctx.block_index("string_locations", j * d + np.arange(d))
            aidx = ctx.block_index("string_anchors", j * d + np.arange(d))
            facets = self._facets_around(mesh, nb)
            fv = np.unique(np.concatenate([nb, facets.ravel()]))  # vertices x is needed at
            pos = {v: k for k, v in enumerate(fv)}
            nb_local = [pos[v] for v in nb]
            rows = (nb[:, None] * d + np.arange(d)).ravel()
            # The string's force and eq. 14's direction term: the same functions in every pose.
            v = ca.SX.sym("v", 2 * d + 1 + fv.size * d)
            lj, aj, kj = v[:d], v[d:2 * d], v[2 * d]
            Xd = ca.reshape(v[2 * d + 1:], d, fv.size)  # deformed positions of fv
            phi = _phi(lj, Xk, h)
            w = phi / ca.sum2(phi)  # (1, s)
            xnb = Xd[:, nb_local]
            p = ca.mtimes(xnb, w.T)  # deformed attachment point
            r = aj - p
            u = r / ca.norm_2(r)
            F = ca.mtimes(kj * u, w)  # (d, s)
            f_string = ca.Function("string", [v], [ca.vec(F)])
            if self.k_dir > 0:
                # Deformed vertex normals of nb from the facets around them (eq. 14).
                acc = [ca.DM.zeros(d, 1) for _ in nb]
                for f in facets:
                    an = _facet_area_normals_sx([Xd[:, pos[q]] for q in f], d)
                    for q in f:
                        if q in pos and pos[q] in nb_local:
                            acc[nb_local.index(pos[q])] = acc[nb_local.index(pos[q])] + an
                nk = ca.horzcat(*[a / ca.norm_2(a) for a in acc])  # (d, s)
                n_l = ca.mtimes(nk, w.T)
                n_l = n_l / ca.norm_2(n_l)
                e = self.k_dir * L2 * (1 - ca.dot(u, n_l)) ** 2
                # The same expression as a function of (l, a, x) only (it has no k).
                vv = ca.SX.sym("vv", v.numel() - 1)
                e2 = ca.substitute(e, v, ca.vertcat(vv[:2 * d], ca.SX(0), vv[2 * d:]))
                f_dir = ca.Function("E_dir", [vv], [e2])
            for i in range(ctx.n_poses):
                kidx = ctx.block_index("string_tensions", np.array([i * na + j]))
                xidx = ctx.vertex_x_index(i, fv).ravel()
                out.append(Contribution(kind="force",
                                        variables=np.concatenate([lidx, aidx, kidx, xidx]),
                                        function=f_string, pose=i, rows=rows,
                                        label=f"string {j}[pose {i}]"))
                if self.k_dir > 0:
                    out.append(Contribution(
                        kind="objective", variables=np.concatenate([lidx, aidx, xidx]),
                        function=f_dir, label=f"E_dir[{j},{i}]"))
            # eq. 13: anchor on the ring
            out.append(Contribution(kind="objective", variables=aidx, function=f_ring,
                                    label=f"E_string[{j}]"))
            # eq. 9
            near = B[np.linalg.norm(mesh.vertices[B] - self.locations[j], axis=1) < h + far]
            lv = ca.SX.sym("l", d)
            phi_val = imls_expr(lv, mesh.vertices[near], mesh.vertex_normals[near], h)
            out.append(Contribution(kind="objective", variables=lidx,
                                    function=ca.Function("imls", [lv],
                                                         [self.pins.k_imls * phi_val**2]),
                                    label=f"E_IMLS[s{j}]"))
        if self.pins.k_rep > 0 and na > 1:
            f_rep = self.pins._repulsion(L2, eps, d)
            for j in range(na):
                for k in range(j + 1, na):
                    idx = np.concatenate([
                        ctx.block_index("string_locations", j * d + np.arange(d)),
                        ctx.block_index("string_locations", k * d + np.arange(d))])
                    out.append(Contribution(kind="objective", variables=idx, function=f_rep,
                                            label=f"E_rep[s{j},{k}]"))
        return out

    def values_of(self, values: dict, n_poses: int, dim: int):
        """(locations (n_a, d), anchors (n_a, d), tensions (n_poses, n_a)) from a solution."""
        na = self.n_strings
        return (values["string_locations"].reshape(na, dim),
                values["string_anchors"].reshape(na, dim),
                values["string_tensions"].reshape(n_poses, na))

    def with_values(self, values: dict, n_poses: int, dim: int) -> "SlidingStrings":
        """The same strings at a solution's locations (held fixed), anchors and tensions."""
        loc, anc, ten = self.values_of(values, n_poses, dim)
        return SlidingStrings(loc, anc, np.maximum(ten, 0.0), centre=self.centre,
                              radius=self.radius, plane_normal=self.plane_normal, h=self.pins.h,
                              k_imls=self.pins.k_imls, k_rep=self.pins.k_rep,
                              eps_rep=self.pins.eps_rep, k_ring=self.k_ring, k_dir=self.k_dir,
                              fixed_locations=True)

    def string_loads(self, values: dict, pose: int, n_poses: int, mesh) -> list:
        """Forward-solver StringLoads of one pose (kernel weights at the locations)."""
        from .forward import StringLoad

        loc, anc, ten = self.values_of(values, n_poses, mesh.dim)
        out = []
        for j in range(self.n_strings):
            idx, w = kernel_weights(mesh, loc[j], self.pins.h)
            out.append(StringLoad(idx, w, anc[j], float(max(ten[pose, j], 0.0))))
        return out

    def summary(self, values: dict, n_poses: int, mesh, x: np.ndarray) -> dict:
        """Locations, anchors, tensions and string lengths ||a - x_w|| per pose [unit].

        ``locations`` are the optimizer's points l (eq. 9-11); a string acts at eq. 10's
        kernel point x_w = W(l) x, whose rest value is ``rest_attachment`` (where the string
        is tied to the character; ``rest_length`` = ||a - W(l) X||) and whose pose values are
        each pose's ``attachment``."""
        loc, anc, ten = self.values_of(values, n_poses, mesh.dim)
        att0 = self.rest_attachments(mesh, loc)
        rest = np.linalg.norm(anc - att0, axis=1).tolist()
        poses = [{"name": None, "length": [], "tension_N": [], "attachment": []}
                 for _ in range(n_poses)]
        for j in range(self.n_strings):
            idx, w = kernel_weights(mesh, loc[j], self.pins.h)
            for i in range(n_poses):
                p = w @ x[i][idx]
                poses[i]["length"].append(float(np.linalg.norm(anc[j] - p)))
                poses[i]["tension_N"].append(float(ten[i, j]))
                poses[i]["attachment"].append(p.tolist())
        return {"locations": loc.tolist(), "rest_attachment": att0.tolist(),
                "anchors": anc.tolist(),
                "rest_length": rest,
                "ring": {"centre": self.centre.tolist(), "radius": self.radius,
                         "normal": None if self.plane_normal is None
                         else self.plane_normal.tolist()},
                "poses": poses}

    def rest_attachments(self, mesh, locations=None) -> np.ndarray:
        """(n_strings, d) rest points where the strings are tied: W(l) X (eq. 10), at
        ``locations`` (default: this term's own)."""
        loc = np.asarray(self.locations if locations is None else locations,
                         dtype=float).reshape(-1, mesh.dim)
        out = []
        for j in range(self.n_strings):
            idx, w = kernel_weights(mesh, loc[j], self.pins.h)
            out.append(w @ mesh.vertices[idx])
        return np.asarray(out, dtype=float).reshape(-1, mesh.dim)

    def describe(self) -> dict:
        return {"term": "SlidingStrings", "k_ring": self.k_ring, "k_dir": self.k_dir,
                "centre": self.centre.tolist(), "radius": self.radius}


class CandidateStrings(_RingStrings, Term):
    """Stage 1's string candidates: one string per candidate vertex (eq. 12-14 at a vertex).

    Candidate j pulls its deformed vertex x_j toward an anchor a_j with tension k_j^i >= 0
    (bounds): q = k (a - x) / ||a - x||. Anchors are variables kept on the support ring by
    eq. 13 and, by eq. 14, near the deformed outward vertex normal's ray (k_dir L^2 sum_i
    (1 - u . n_i)^2); eq. 14 also fixes the anchors of candidates without tension, whose
    string direction is otherwise free. Like :class:`~characterdesign.actuators.PinActuators`
    for stage 1, one contribution per pose covers every candidate, and ``off`` candidates
    have their tensions held at zero by bounds. :class:`~characterdesign.regularizers.
    SparseForces` groups the tensions of a candidate over the poses (``components`` = 1).

    Variables: ``candidate_anchors`` (n_c, d), ``candidate_tensions`` (n_poses, n_c) [N].
    """

    name = "candidate_strings"
    components = 1
    block = "candidate_tensions"

    def __init__(self, vertices, anchors, tensions, *, centre, radius, plane_normal=None,
                 k_ring: float = 1e4, k_dir: float = 1e-3, off=None):
        self.vertices = np.asarray(vertices, np.int64).ravel()
        self._init_ring(anchors, tensions, centre, radius, plane_normal, k_ring, k_dir)
        self.off = np.zeros(0, np.int64) if off is None else np.asarray(off, np.int64).ravel()

    def n_pins(self, n_vertices: int) -> int:
        return self.vertices.size

    def force_index(self, ctx: BuildContext, pose: int) -> np.ndarray:
        nc = self.vertices.size
        return ctx.block_index(self.block, pose * nc + np.arange(nc))

    def blocks(self, ctx: BuildContext) -> list[Block]:
        nc, d, npz = self.vertices.size, ctx.dim, ctx.n_poses
        if nc == 0:
            raise ProblemError("no string candidates given")
        if self.vertices.min() < 0 or self.vertices.max() >= ctx.mesh.n_vertices:
            raise ProblemError("string candidate vertices out of range")
        if np.unique(self.vertices).size != nc:
            raise ProblemError("string candidate vertices repeat")
        inner = self.vertices[~np.isin(self.vertices, ctx.mesh.boundary_vertices)]
        if inner.size:
            raise ProblemError(f"string candidates must be boundary vertices; "
                               f"{inner[:10].tolist()} are not")
        if self.anchors.shape != (nc, d) or self.tensions.shape != (npz, nc):
            raise ProblemError(f"anchors must be ({nc}, {d}) and tensions ({npz}, {nc})")
        if d == 3 and self.plane_normal is None:
            raise ProblemError("a 3D string ring needs its plane normal")
        if np.any(self.tensions < 0) or not np.all(np.isfinite(self.tensions)):
            raise ProblemError("initial string tensions must be finite and >= 0")
        ub = np.full((npz, nc), np.inf)
        if self.off.size:
            if self.off.min() < 0 or self.off.max() >= nc:
                raise ProblemError(f"'off' candidate indices must lie in [0, {nc - 1}]")
            ub[:, self.off] = 0.0
        init = self.tensions.copy()
        init[:, self.off] = 0.0
        return [Block("candidate_anchors", nc * d, init=self.anchors.ravel(),
                      scale=ctx.mesh.bbox_size),
                Block(self.block, npz * nc, init=init.ravel(), lb=np.zeros(npz * nc),
                      ub=ub.ravel(), scale=ctx.fem.force_scale)]

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        mesh, d = ctx.mesh, ctx.dim
        V = self.vertices
        nc = V.size
        L2 = mesh.bbox_size ** 2
        aidx = ctx.block_index("candidate_anchors")
        rows = (V[:, None] * d + np.arange(d)).ravel()
        out = []
        # Boundary facets at each candidate, for its deformed vertex normal (eq. 14).
        F = mesh.boundary_facets
        fv = np.unique(np.concatenate([V, F[np.isin(F, V).any(axis=1)].ravel()]))
        pos = {v: k for k, v in enumerate(fv)}
        cand_facets = [F[(F == v).any(axis=1)] for v in V]
        # The same functions serve every pose (only the position indices differ).
        v = ca.SX.sym("v", 2 * nc * d + nc)
        A = ca.reshape(v[:nc * d], d, nc)
        k = v[nc * d:nc * d + nc].T  # (1, nc)
        R = A - ca.reshape(v[nc * d + nc:], d, nc)
        U = R / ca.repmat(ca.sqrt(ca.sum1(R**2)), d, 1)
        f_pull = ca.Function("cand_strings", [v], [ca.vec(U * ca.repmat(k, d, 1))])
        if self.k_dir > 0:
            w = ca.SX.sym("w", nc * d + fv.size * d)
            A = ca.reshape(w[:nc * d], d, nc)
            Xf = ca.reshape(w[nc * d:], d, fv.size)
            e = 0
            for j, vj in enumerate(V):
                acc = 0
                for f in cand_facets[j]:
                    acc = acc + _facet_area_normals_sx([Xf[:, pos[q]] for q in f], d)
                n_j = acc / ca.norm_2(acc)
                r = A[:, j] - Xf[:, pos[vj]]
                e = e + (1 - ca.dot(r / ca.norm_2(r), n_j)) ** 2
            f_dir = ca.Function("E_dir_cand", [w], [self.k_dir * L2 * e])
        for i in range(ctx.n_poses):
            xidx = ctx.vertex_x_index(i, V).ravel()
            out.append(Contribution(
                kind="force", variables=np.concatenate([aidx, self.force_index(ctx, i), xidx]),
                function=f_pull, pose=i, rows=rows, label=f"candidate strings[pose {i}]"))
            if self.k_dir > 0:
                out.append(Contribution(
                    kind="objective",
                    variables=np.concatenate([aidx, ctx.vertex_x_index(i, fv).ravel()]),
                    function=f_dir, label=f"E_dir[candidates, pose {i}]"))
        av = ca.SX.sym("a", nc * d)
        out.append(Contribution(
            kind="objective", variables=aidx,
            function=ca.Function("ring", [av],
                                 [self.k_ring * self._ring_energy(ca.reshape(av, d, nc))]),
            label="E_string[candidates]"))
        return out

    def group_norms(self, values: dict, n_poses: int) -> np.ndarray:
        """(n_c,) sqrt(sum_i k_j^i^2) [N]."""
        k = values[self.block].reshape(n_poses, self.vertices.size)
        return np.sqrt(np.sum(k**2, axis=0))

    def values_of(self, values: dict, n_poses: int, dim: int):
        """(anchors (n_c, d), tensions (n_poses, n_c)) from a solution."""
        nc = self.vertices.size
        return (values["candidate_anchors"].reshape(nc, dim),
                values[self.block].reshape(n_poses, nc))

    def describe(self) -> dict:
        return {"term": "CandidateStrings", "candidates": int(self.vertices.size),
                "k_ring": self.k_ring, "k_dir": self.k_dir}
