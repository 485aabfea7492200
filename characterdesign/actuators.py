"""Terms of the design problem: the target distance (eq. 3), pin and clamp actuators.

Each term declares the variable blocks it owns and contributes small SX functions through
:class:`~characterdesign.problem.Contribution`; see :mod:`characterdesign.problem`.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .fem import sparse_dm
from .problem import Block, BuildContext, Contribution, ProblemError, Term

__all__ = [
    "TargetDistance",
    "PinActuators",
    "ClampActuators",
    "rotation_matrix",
    "fit_rigid",
    "unwrapped_element_angles",
]


class TargetDistance(Term):
    """Eq. 3: E_d = 1/2 sum_i w_i sum_j ||(A x^i)_j - t^i_j||^2.

    Parameters
    ----------
    targets : (n_poses, k, d) target positions [model unit] of k tracked points.
    points : (k,) vertex indices of the tracked points, or a (k, n) sparse matrix of
        barycentric weights (points embedded in elements, e.g. an input surface's vertices).
    pose_weights : (n_poses,) optional weights w_i (default 1).
    """

    name = "target_distance"

    def __init__(self, targets: np.ndarray, points, pose_weights=None):
        self.targets = np.asarray(targets, dtype=float)
        if self.targets.ndim != 3:
            raise ProblemError("targets must have shape (n_poses, k, d)")
        if not np.all(np.isfinite(self.targets)):
            raise ProblemError("targets contain non-finite values")
        self.points = points
        if pose_weights is not None:
            w = np.asarray(pose_weights, dtype=float)
            if w.shape != (self.targets.shape[0],) or not np.all(np.isfinite(w)) \
                    or np.any(w < 0):
                raise ProblemError(f"pose_weights must be {self.targets.shape[0]} finite "
                                   f"numbers >= 0 (one per pose), got {pose_weights!r}")
        self.pose_weights = pose_weights

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        n_poses, k, d = self.targets.shape
        if n_poses != ctx.n_poses or d != ctx.dim:
            raise ProblemError(
                f"targets have shape {self.targets.shape}, expected ({ctx.n_poses}, k, {ctx.dim})")
        A = self.matrix(ctx.mesh.n_vertices)
        used = np.unique(A.nonzero()[1])
        A_loc = A[:, used].tocsc()
        w = np.ones(n_poses) if self.pose_weights is None else np.asarray(self.pose_weights, float)
        out = []
        for i in range(n_poses):
            v = ca.SX.sym("v", used.size * d)
            X = ca.reshape(v, d, used.size)  # (d, nu)
            P = ca.mtimes(X, sparse_dm(A_loc.T))  # (d, k)
            T = ca.DM(self.targets[i].T)
            e = 0.5 * w[i] * ca.sumsqr(P - T)
            out.append(Contribution(
                kind="objective", variables=ctx.vertex_x_index(i, used).ravel(),
                function=ca.Function("E_d", [v], [e]), label=f"E_d[pose {i}]",
                distance=True))
        return out

    def matrix(self, n_vertices: int) -> sp.csr_matrix:
        """(k, n) sparse matrix of the tracked points (rows: barycentric weights or a 1)."""
        k = self.targets.shape[1]
        if sp.issparse(self.points):
            A = sp.csr_matrix(self.points)
        else:
            idx = np.asarray(self.points, dtype=np.int64).ravel()
            if idx.size and (idx.min() < 0 or idx.max() >= n_vertices):
                raise ProblemError("tracked point indices out of range")
            A = sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), idx)),
                              shape=(idx.size, n_vertices))
        if A.shape != (k, n_vertices):
            raise ProblemError(f"points matrix must be ({k}, {n_vertices})")
        return A

    def pose_errors(self, x: np.ndarray) -> np.ndarray:
        """(n_poses, 2) max and mean distance [unit] of the tracked points of x to the
        targets (Table 1's metric)."""
        A = self.matrix(x.shape[1])
        d = [np.linalg.norm(A @ x[i] - self.targets[i], axis=1) for i in range(x.shape[0])]
        return np.array([[e.max(), e.mean()] for e in d])

    def describe(self) -> dict:
        return {"term": "TargetDistance", "points": int(self.targets.shape[1])}


class PinActuators(Term):
    """Pin actuators: a free force vector per pin and pose, applied at fixed locations.

    Parameters
    ----------
    vertices : (n_a,) vertex indices, or None when ``weights`` is given.
    weights : (n_a, n) sparse matrix distributing pin j's force to vertices (rows sum to 1),
        e.g. the kernel weights of eq. 10 at fixed locations.
    init : (n_poses, n_a, d) initial forces [N], or ``"lsq"`` (default): least-squares forces
        balancing the internal forces at the initial positions (with the problem's
        ``fixed_rho`` layout; soft when the layout is a variable).
    block : name of the variable block.
    off : indices (into the pins) whose forces are fixed to zero by bounds.
    locations : (n_a, d) rest locations of weighted pins (reported, not used).
    """

    name = "pins"

    def __init__(self, vertices=None, *, weights=None, init="lsq", block: str = "pin_forces",
                 off=None, locations=None):
        if (vertices is None) == (weights is None):
            raise ProblemError("give pin vertices or a weights matrix, not both")
        self.vertices = None if vertices is None else np.asarray(vertices, np.int64).ravel()
        self.weights = None if weights is None else sp.csr_matrix(weights)
        self.init = init
        self.block = block
        # Rest locations of weighted pins (stage 2), for reports.
        self.locations = None if locations is None else np.asarray(locations, dtype=float)
        # Pins whose forces are held at zero by their bounds (stage 1's pruned candidates).
        self.off = np.zeros(0, np.int64) if off is None else np.asarray(off, np.int64).ravel()

    def weight_matrix(self, n_vertices: int) -> sp.csr_matrix:
        if self.weights is not None:
            if self.weights.shape[1] != n_vertices:
                raise ProblemError(f"pin weights must have {n_vertices} columns")
            return self.weights
        v = self.vertices
        if v.size == 0:
            raise ProblemError("no pin actuators given")
        if v.min() < 0 or v.max() >= n_vertices:
            bad = v[(v < 0) | (v >= n_vertices)]
            raise ProblemError(f"pin vertices {bad.tolist()} outside [0, {n_vertices - 1}]")
        if np.unique(v).size != v.size:
            raise ProblemError("pin vertices repeat")
        return sp.csr_matrix((np.ones(v.size), (np.arange(v.size), v)),
                             shape=(v.size, n_vertices))

    def balancing_forces(self, fem, x: np.ndarray, rho=None) -> np.ndarray:
        """(n_a, d) forces q minimizing ||W^T q - grad W(x)|| per coordinate: the forces that
        hold the body at ``x`` (layout ``rho``, default soft) through the pins (for pins at
        vertices, the internal force there). Over 2,000 pins: W grad W(x) (no solve)."""
        W = self.weight_matrix(fem.mesh.n_vertices)
        rhs = W @ (fem.grad(x, rho) - fem.body_force(rho)).reshape(-1, fem.dim)
        if W.shape[0] > 2000:
            return rhs
        return np.linalg.lstsq((W @ W.T).toarray(), rhs, rcond=None)[0]

    def n_pins(self, n_vertices: int) -> int:
        return self.weight_matrix(n_vertices).shape[0]

    def blocks(self, ctx: BuildContext) -> list[Block]:
        W = self.weight_matrix(ctx.mesh.n_vertices)
        na, d, npz = W.shape[0], ctx.dim, ctx.n_poses
        if isinstance(self.init, str):
            if self.init != "lsq":
                raise ProblemError(f"unknown pin force initialization {self.init!r}")
            q = np.stack([self.balancing_forces(ctx.fem, ctx.x_init[i], ctx.fixed_rho)
                          for i in range(npz)])
        else:
            q = np.asarray(self.init, dtype=float)
            if q.shape != (npz, na, d):
                raise ProblemError(f"initial pin forces must have shape {(npz, na, d)}")
        lb = np.full((npz, na, d), -np.inf)
        ub = np.full((npz, na, d), np.inf)
        if self.off.size:
            if self.off.min() < 0 or self.off.max() >= na:
                raise ProblemError(f"'off' pin indices must lie in [0, {na - 1}]")
            lb[:, self.off] = ub[:, self.off] = 0.0
        return [Block(self.block, npz * na * d, init=q.ravel(), lb=lb.ravel(), ub=ub.ravel(),
                      scale=ctx.fem.force_scale)]

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        W = self.weight_matrix(ctx.mesh.n_vertices).tocsc()
        na, d = W.shape[0], ctx.dim
        used = np.unique(W.nonzero()[1])
        Wl = W[:, used]  # (na, nu)
        rows = (used[:, None] * d + np.arange(d)).ravel()
        v = ca.SX.sym("q", na * d)
        Q = ca.reshape(v, d, na)
        F = ca.mtimes(Q, sparse_dm(Wl))  # (d, nu) forces on used vertices
        fn = ca.Function("pin", [v], [ca.vec(F)])  # the same in every pose
        return [Contribution(kind="force", variables=self.force_index(ctx, i), function=fn,
                             pose=i, rows=rows, label=f"pins[pose {i}]")
                for i in range(ctx.n_poses)]

    def force_index(self, ctx: BuildContext, pose: int) -> np.ndarray:
        na, d = self.n_pins(ctx.mesh.n_vertices), ctx.dim
        return ctx.block_index(self.block, pose * na * d + np.arange(na * d))

    def rest_positions(self, rest_vertices: np.ndarray) -> np.ndarray:
        """(n_a, d) rest positions: the vertices, the given locations (sliding pins: the
        points on the outline that stage 2 moves, eq. 9-11, which later stages start from),
        or W X. For where a pin acts see :meth:`attachment_points`."""
        if self.vertices is not None:
            return rest_vertices[self.vertices]
        if self.locations is not None:
            return self.locations
        return self.weights @ rest_vertices

    def attachment_points(self, rest_vertices: np.ndarray) -> np.ndarray:
        """(n_a, d) rest points where the pins act: W X, the rest value of the points W x
        whose motion the design reports per pose (the vertices for vertex pins). For a
        sliding pin this is eq. 10's kernel average of the vertices near its location, which
        lies off the location by up to a fraction of the kernel radius (palmy2d: 0.53 mm)."""
        return np.asarray(self.weight_matrix(rest_vertices.shape[0]) @ rest_vertices)

    def nodal_forces(self, values: dict, pose: int, n_vertices: int, dim: int) -> np.ndarray:
        """(n, d) nodal loads [N] of pose ``pose``: W^T q."""
        W = self.weight_matrix(n_vertices)
        q = values[self.block].reshape(-1, W.shape[0], dim)[pose]
        return W.T @ q

    def forces(self, values: dict, n_vertices: int, n_poses: int, dim: int) -> np.ndarray:
        """(n_poses, n_a, d) forces [N] from unpacked problem values."""
        return values[self.block].reshape(n_poses, self.n_pins(n_vertices), dim)

    def describe(self) -> dict:
        out = {"term": "PinActuators", "block": self.block}
        if self.vertices is not None:
            out["vertices"] = self.vertices.tolist()
        return out


def rotation_matrix(r, dim: int):
    """Rotation from parameters (casadi or numpy): 2D an angle [rad], 3D a rotation vector
    (Rodrigues; exact Taylor branch near zero so derivatives stay finite)."""
    if isinstance(r, np.ndarray) or np.isscalar(r):
        r = np.atleast_1d(np.asarray(r, dtype=float))
        if dim == 2:
            c, s = np.cos(r[0]), np.sin(r[0])
            return np.array([[c, -s], [s, c]])
        th = np.linalg.norm(r)
        K = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        if th < 1e-8:
            return np.eye(3) + K + 0.5 * K @ K
        return np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
    if dim == 2:
        c, s = ca.cos(r[0]), ca.sin(r[0])
        return ca.vertcat(ca.horzcat(c, -s), ca.horzcat(s, c))
    th2 = ca.dot(r, r)
    small = th2 < 1e-10
    th = ca.sqrt(ca.if_else(small, 1.0, th2))
    th2s = ca.if_else(small, 1.0, th2)
    a = ca.if_else(small, 1 - th2 / 6 + th2**2 / 120, ca.sin(th) / th)
    b = ca.if_else(small, 0.5 - th2 / 24 + th2**2 / 720, (1 - ca.cos(th)) / th2s)
    K = ca.skew(r)
    return ca.DM.eye(3) + a * K + b * ca.mtimes(K, K)


def fit_rigid(X: np.ndarray, Y: np.ndarray, center: np.ndarray | None = None):
    """Best rigid motion Y ~ R (X - c) + c + t (Kabsch). Returns (rotation params, t)."""
    X, Y = np.asarray(X, float), np.asarray(Y, float)
    d = X.shape[1]
    c = X.mean(axis=0) if center is None else center
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    H = (X - mx).T @ (Y - my)
    U, _, Vt = np.linalg.svd(H)
    D = np.eye(d)
    D[-1, -1] = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ D @ U.T
    t = my - c - R @ (mx - c)
    if d == 2:
        return np.array([np.arctan2(R[1, 0], R[0, 0])]), t
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_rotvec(), t


def unwrapped_element_angles(mesh, x: np.ndarray) -> np.ndarray:
    """(m,) rotation angle of each 2D element's deformation (polar decomposition), unwrapped
    across shared facets starting from element 0, so a bar curled by more than 180 degrees
    gets angles beyond pi instead of jumps [rad]."""
    from collections import deque

    X = mesh.vertices[mesh.cells]
    Dm = np.transpose(X[:, 1:] - X[:, :1], (0, 2, 1))
    xe = np.asarray(x)[mesh.cells]
    Ds = np.transpose(xe[:, 1:] - xe[:, :1], (0, 2, 1))
    F = Ds @ np.linalg.inv(Dm)
    raw = np.arctan2(F[:, 1, 0] - F[:, 0, 1], F[:, 0, 0] + F[:, 1, 1])
    A = mesh.adjacency.tocsr()
    out = np.full(raw.size, np.nan)
    for seed in range(raw.size):
        if not np.isnan(out[seed]):
            continue
        out[seed] = raw[seed]
        queue = deque([seed])
        while queue:
            e = queue.popleft()
            for nb in A.indices[A.indptr[e]:A.indptr[e + 1]]:
                if np.isnan(out[nb]):
                    out[nb] = raw[nb] + 2 * np.pi * np.round((out[e] - raw[nb]) / (2 * np.pi))
                    queue.append(nb)
    return out


class ClampActuators(Term):
    """Clamps: groups of vertices moved rigidly per pose (a rotation and a translation each).

    The equilibrium rows of clamped vertices are replaced by x_c = R (X_c - c) + c + t, so the
    reaction forces are free (the clamp applies whatever force holding the vertices needs).

    Parameters
    ----------
    groups : list of (k_c,) vertex index arrays (disjoint).
    init : optional (n_poses, n_clamps, r + d) initial motions (r = 1 in 2D, 3 in 3D),
        otherwise fitted to the initial positions of each group.
    fixed : hold the groups at rest (zero motion): a base fixed to the ground.
    """

    name = "clamps"

    def __init__(self, groups, *, init=None, block: str = "clamp_motion", fixed: bool = False):
        self.groups = [np.asarray(g, dtype=np.int64).ravel() for g in groups]
        if not self.groups:
            raise ProblemError("no clamp groups given")
        self.init = init
        self.block = block
        self.fixed = bool(fixed)

    def _nr(self, dim):
        return 1 if dim == 2 else 3

    def _check(self, n: int) -> None:
        allv = np.concatenate(self.groups)
        if allv.size and (allv.min() < 0 or allv.max() >= n):
            raise ProblemError(f"clamp vertices outside [0, {n - 1}]")
        if np.unique(allv).size != allv.size:
            raise ProblemError("clamp groups overlap or repeat vertices")
        for k, g in enumerate(self.groups):
            if g.size == 0:
                raise ProblemError(f"clamp group {k} is empty")

    def blocks(self, ctx: BuildContext) -> list[Block]:
        self._check(ctx.mesh.n_vertices)
        d, nr, nc = ctx.dim, self._nr(ctx.dim), len(self.groups)
        X = ctx.mesh.vertices
        L = ctx.mesh.bbox_size
        scale = np.tile(np.r_[np.ones(nr), np.full(d, L)], ctx.n_poses * nc)
        shape = (ctx.n_poses, nc, nr + d)
        if self.init is not None and np.shape(self.init) != shape:
            raise ProblemError(f"clamp init must have shape {shape}")
        if self.fixed:  # held at rest (a fixed base): the motion is zero, by bounds
            # (nothing to fit: the 2D angle unwrapping alone took 40 ms of each of
            # toureiffel2d's builds)
            z = np.zeros(int(np.prod(shape)))
            return [Block(self.block, z.size, init=z, lb=z, ub=z, scale=scale)]
        if self.init is None:
            init = self.fitted_motions(ctx.mesh, ctx.x_init)
        else:
            init = np.asarray(self.init, dtype=float)
        return [Block(self.block, init.size, init=init.ravel(), scale=scale)]

    def fitted_motions(self, mesh, x: np.ndarray) -> np.ndarray:
        """(n_poses, n_clamps, r + d) rigid motions fitted (least squares) to each group's
        positions in ``x`` (n_poses, n, d), the block's default initialization. In 2D the
        angle is the turn the material around the clamp made (angle + 2 pi k), so a rigid
        path t -> R(t r) follows the pose, not its mirror."""
        d = mesh.dim
        X = mesh.vertices
        out = np.zeros((x.shape[0], len(self.groups), self._nr(d) + d))
        for i in range(x.shape[0]):
            theta = unwrapped_element_angles(mesh, x[i]) if d == 2 else None
            for k, g in enumerate(self.groups):
                r, t = fit_rigid(X[g], x[i][g], X[g].mean(axis=0))
                if theta is not None:
                    near = np.flatnonzero(np.isin(mesh.cells, g).any(axis=1))
                    ref = float(np.mean(theta[near]))
                    r = r + 2 * np.pi * np.round((ref - r) / (2 * np.pi))
                out[i, k] = np.concatenate([r, t])
        return out

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        d, nr = ctx.dim, self._nr(ctx.dim)
        X = ctx.mesh.vertices
        out = []
        fns = []  # one per group, the same in every pose
        for g in self.groups:
            c = X[g].mean(axis=0)
            v = ca.SX.sym("v", g.size * d + nr + d)
            xg = ca.reshape(v[: g.size * d], d, g.size)
            r = v[g.size * d: g.size * d + nr]
            t = v[g.size * d + nr:]
            R = rotation_matrix(r, d)
            target = ca.mtimes(R, ca.DM((X[g] - c).T)) + ca.repmat(ca.DM(c) + t, 1, g.size)
            fns.append(ca.Function("clamp", [v], [ca.vec(xg - target)]))
        for i in range(ctx.n_poses):
            for k, g in enumerate(self.groups):
                off = (i * len(self.groups) + k) * (nr + d)
                idx = np.concatenate([ctx.vertex_x_index(i, g).ravel(),
                                      ctx.block_index(self.block, off + np.arange(nr + d))])
                out.append(Contribution(
                    kind="rows", variables=idx, function=fns[k], pose=i,
                    rows=(g[:, None] * d + np.arange(d)).ravel(), label=f"clamp {k}[pose {i}]"))
        return out

    def path(self, motions: np.ndarray, X: np.ndarray, dim: int):
        """``t -> (k, d)`` positions of all clamp vertices (concatenated groups) along the rigid
        path R(t r) (X - c) + c + t t_vec from the rest shape to ``motions`` (n_clamps, r + d)."""
        nr = self._nr(dim)

        def at(t: float) -> np.ndarray:
            parts = []
            for k, g in enumerate(self.groups):
                c = X[g].mean(axis=0)
                R = rotation_matrix(t * motions[k, :nr], dim)
                parts.append((X[g] - c) @ R.T + c + t * motions[k, nr:])
            return np.concatenate(parts)

        return at

    def motions(self, values: dict, n_poses: int, dim: int) -> np.ndarray:
        """(n_poses, n_clamps, r + d) clamp motions from unpacked problem values."""
        return values[self.block].reshape(n_poses, len(self.groups), self._nr(dim) + dim)

    def describe(self) -> dict:
        return {"term": "ClampActuators", "groups": [g.tolist() for g in self.groups],
                "fixed": self.fixed}
