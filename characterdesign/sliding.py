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
h + its move radius of the location the problem was built at) and its location is bounded to
that move radius, so the kernels it uses are always in its neighbourhood; the stage driver
re-centres the neighbourhoods between solves as actuators travel.
"""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np

from .problem import Block, BuildContext, Contribution, ProblemError, Term

log = logging.getLogger(__name__)

__all__ = ["H_FACTOR", "support_radius", "imls_field", "kernel_weights", "SlidingPins"]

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
        """Boundary vertices each actuator may touch in this problem."""
        h, move, _ = self._params(mesh)
        B = mesh.boundary_vertices
        out = []
        for j, l0 in enumerate(self.locations):
            dist = np.linalg.norm(mesh.vertices[B] - l0, axis=1)
            nb = B[dist < h + move]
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
        h, _, eps = self._params(mesh)
        na = self.n_pins
        nbs = self.neighbourhoods(mesh)
        B = mesh.boundary_vertices
        out = []
        for j, nb in enumerate(nbs):
            Xk = mesh.vertices[nb]
            lidx = ctx.block_index("pin_locations", j * d + np.arange(d))
            rows = (nb[:, None] * d + np.arange(d)).ravel()
            for i in range(ctx.n_poses):
                v = ca.SX.sym("v", 2 * d)
                lj, q = v[:d], v[d:]
                phi = _phi(lj, ca.DM(Xk.T), h)
                w = phi / ca.sum2(phi)  # (1, s)
                F = ca.mtimes(q, w)  # (d, s) eq. 10
                qidx = ctx.block_index("pin_forces", (i * na + j) * d + np.arange(d))
                out.append(Contribution(
                    kind="force", variables=np.concatenate([lidx, qidx]),
                    function=ca.Function("slide", [v], [ca.vec(F)]), pose=i, rows=rows,
                    label=f"sliding pin {j}[pose {i}]"))
            # Eq. 9 over all boundary vertices near the neighbourhood (the field needs them).
            near = B[np.linalg.norm(mesh.vertices[B] - self.locations[j], axis=1) < 2 * h + h]
            lv = ca.SX.sym("l", d)
            phi_val = imls_expr(lv, mesh.vertices[near], mesh.vertex_normals[near], h)
            out.append(Contribution(kind="objective", variables=lidx,
                                    function=ca.Function("imls", [lv], [self.k_imls * phi_val**2]),
                                    label=f"E_IMLS[{j}]"))
        if self.k_rep > 0 and na > 1:
            L2 = mesh.bbox_size ** 2
            for j in range(na):
                for k in range(j + 1, na):
                    if np.linalg.norm(self.locations[j] - self.locations[k]) > eps + 4 * h:
                        continue  # cannot come within eps in this problem
                    v = ca.SX.sym("v", 2 * d)
                    dist = ca.sqrt(ca.sumsqr(v[:d] - v[d:]) + (1e-9 * eps) ** 2)
                    e = self.k_rep * L2 * ca.fmax(0, eps - dist) ** 3 / eps**3
                    idx = np.concatenate([ctx.block_index("pin_locations", j * d + np.arange(d)),
                                          ctx.block_index("pin_locations", k * d + np.arange(d))])
                    out.append(Contribution(kind="objective", variables=idx,
                                            function=ca.Function("rep", [v], [e]),
                                            label=f"E_rep[{j},{k}]"))
        return out

    def describe(self) -> dict:
        return {"term": "SlidingPins", "k_imls": self.k_imls, "k_rep": self.k_rep}
