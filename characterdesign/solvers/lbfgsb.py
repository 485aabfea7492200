"""Reduced-space baseline: eliminate the poses by forward solves, adjoint gradients, L-BFGS-B.

The design NLP ``min f(z) s.t. g(z) = 0`` (see :mod:`characterdesign.problem`) is turned into an
unconstrained-but-bounded problem over the design variables alone,

    min_y  F(y) = f(z(y)),   lb <= y <= ub,

where z(y) holds the state u that solves the state system G(u; y) = 0 for the given design y.
The state is every pose's positions x; its equations are *all* constraint rows g (equilibrium
rows and the kinematic rows that replace them, e.g. clamps), so clamps are part of the state
system and the state Jacobian dG/du is square.

A pose held by forces alone (no kinematic rows, e.g. bar2d's four pins) has no unique
equilibrium for a general design: the external forces must balance (net force and moment) and
the body's placement is free. Such a pose is reparametrized exactly, not penalized: r = d +
(1 in 2D, 3 in 3D) of its unbounded design variables that best control the net force and moment
(chosen by a column-pivoted QR) become state, and r *gauge* rows C (x - x_ref) = theta (mean
translation and rotation angle of a few well-spread vertices of the pose) join the state
system, with theta a new design variable. The design space keeps its dimension and every y is
a point of the NLP's feasible manifold.

Forward solve: Newton's method on G(u; y) = 0 (sparse LU of the state Jacobian, non-monotone
Armijo backtracking on ||G||^2 that rejects non-finite values, i.e. inverted elements), started from
a tangent prediction off the previous state. If Newton fails, the design is moved from the
last converged one in continuation steps (halved on failure). The very first solve tries
Newton from the start positions, then :func:`~characterdesign.forward.simulate` (pins and
clamps: load stepping on the potential from the rest shape), then the Newton homotopy
G(u; y) - (1 - t) G(u_0; y) from the start positions, then load stepping in the design from
the rest shape. Gradient: one transposed solve with the same LU,
dG/du^T lambda = df/du, dF/dy = df/dy - dG/dy^T lambda. The stopping test is the one the other
solvers get: max |g| (the state residual) and the projected gradient of the NLP's Lagrangian
with the adjoint multipliers lambda, both on the scaled NLP.

A forward solve that fails at a trial point returns twice the largest objective seen (and a
zero gradient) to L-BFGS-B, so its line search backtracks (an infinite value breaks scipy's
line search); the count is in the status. If the start itself has no equilibrium that Newton
and continuation can reach, the result says so (``success=False``).
"""

from __future__ import annotations

import logging
import math
import numbers
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .result import SolveResult, check_time_limit

log = logging.getLogger(__name__)

__all__ = ["solve_lbfgsb", "ReducedSpace", "ForwardFailure", "TimeLimitReached",
           "adjoint_stationarity"]


class ForwardFailure(RuntimeError):
    """The state system G(u; y) = 0 could not be solved for this design."""


class TimeLimitReached(RuntimeError):
    """The wall-time budget ran out (raised inside forward solves)."""


def _rigid_modes(xs: np.ndarray, dim: int, n_gauge_vertices: int = 6):
    """Rigid modes of one pose at scaled positions ``xs`` (n_dof,).

    Returns (modes (n_dof, r): translations and infinitesimal rotations omega x about the
    centroid; gauge (r, n_dof) sparse: rows measuring the mean translation and the rotation
    angle [rad] of a displacement at a few well-spread vertices, farthest-point sampled, so
    the rows stay sparse and do not fill the LU factors).
    """
    X = xs.reshape(-1, dim)
    n = X.shape[0]
    c = X - X.mean(axis=0)
    modes = []
    for k in range(dim):
        t = np.zeros((n, dim))
        t[:, k] = 1.0
        modes.append(t.ravel())
    axes = [np.array([0.0, 0.0, 1.0])] if dim == 2 else list(np.eye(3))
    for e in axes:
        w = np.cross(e, np.c_[c, np.zeros(n)] if dim == 2 else c)[:, :dim]
        modes.append(w.ravel())
    # Gauge vertices: farthest-point sample starting next to the centroid.
    chosen = [int(np.argmin(np.sum(c * c, axis=1)))]
    dist = np.linalg.norm(X - X[chosen[0]], axis=1)
    for _ in range(min(n, n_gauge_vertices) - 1):
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(X - X[k], axis=1))
    S = np.array(sorted(set(chosen)))
    cs = X[S] - X[S].mean(axis=0)
    c2 = float(np.sum(cs * cs)) or 1.0
    dofs = (S[:, None] * dim + np.arange(dim)).ravel()
    rows, vals = [], []
    for k in range(dim):
        t = np.zeros((S.size, dim))
        t[:, k] = 1.0 / S.size
        rows.append(t.ravel())
    for e in axes:
        w = np.cross(e, np.c_[cs, np.zeros(S.size)] if dim == 2 else cs)[:, :dim]
        rows.append(w.ravel() / c2)
    R = np.array(rows)  # (r, |S| d)
    r = R.shape[0]
    gauge = sp.csr_matrix((R.ravel(), (np.repeat(np.arange(r), dofs.size),
                                       np.tile(dofs, r))), shape=(r, n * dim))
    return np.array(modes).T, gauge


@dataclass
class _Eval:
    """One solved design: full scaled z, objective, reduced gradient, residual, stationarity,
    adjoint multipliers of the NLP rows (convention L = f - lam . g)."""

    y: np.ndarray
    u: np.ndarray
    z: np.ndarray
    f: float
    grad: np.ndarray
    residual: float
    stationarity: float
    lam: np.ndarray
    newton: int


class ReducedSpace:
    """The state / design split of a DesignProblem and its forward and adjoint solves.

    Parameters
    ----------
    problem : DesignProblem
    z_start : (n_variables,) scaled start; its design part is the start design, its positions
        the first guess of the state (and the gauge reference of force-held poses).
    forward_tol : max |G| at which a forward solve counts as converged (scaled rows).
    accept_tol : a Newton solve that stalls (round-off) below this also counts as converged
        (default 100 forward_tol).
    newton_iter : Newton iterations per continuation step.
    max_steps : continuation step attempts per forward solve.

    Attributes
    ----------
    state_idx, design_idx : z indices of the state (positions, then balancing design variables)
        and of the free design variables in y (before the gauge variables).
    n_gauge : number of gauge variables theta (the last entries of y).
    free_poses : poses held by forces alone (reparametrized with a gauge).
    """

    def __init__(self, problem, z_start: np.ndarray, *, forward_tol: float = 1e-10,
                 accept_tol: float | None = None, newton_iter: int = 25, max_steps: int = 16):
        P = problem
        self.problem = P
        self.fns = P.functions
        nz, ncon = P.n_variables, P.n_constraints
        n_dof, d = P.fem.n_dof, P.fem.dim
        nx = P.n_poses * n_dof
        if P.n_mode_rows:
            raise ValueError(f"the reduced space cannot hold the problem's {P.n_mode_rows} "
                             "eigenvalue rows (it eliminates the positions by forward "
                             "solves); use ipopt")
        if ncon != nx:
            raise ValueError(f"reduced space needs one constraint row per position dof; the "
                             f"problem has {ncon} rows for {nx} positions")
        self.nx = nx
        self.forward_tol = float(forward_tol)
        self.accept_tol = 100.0 * self.forward_tol if accept_tol is None else float(accept_tol)
        self.newton_iter = int(newton_iter)
        self.max_steps = int(max_steps)
        z_start = np.clip(np.asarray(z_start, dtype=float).ravel(), P.lbz, P.ubz)
        self.z_base = z_start.copy()
        lb, ub = P.lbz, P.ubz
        design = np.arange(nx, nz)
        fixed = design[lb[design] == ub[design]]
        movable = design[lb[design] < ub[design]]
        g0, J0 = self.fns["jac_g"](z_start)
        g0 = np.asarray(g0).ravel()
        if not np.all(np.isfinite(g0)):
            raise ValueError("the start point has non-finite constraints (inverted elements?)")
        J0 = J0.sparse().tocsr()
        # ---- poses held by forces alone: translations are in the null space of dg/dx
        balance, gauge_rows, gauge_cols, gauge_vals = [], [], [], []
        self.free_poses = []
        chosen: set[int] = set()
        r_off = 0
        unbounded = movable[np.isinf(lb[movable]) & np.isinf(ub[movable])]
        for i in range(P.n_poses):
            rows = np.arange(i * n_dof, (i + 1) * n_dof)
            Ji = J0[rows]
            Jxx = Ji[:, rows]
            modes, gauge = _rigid_modes(z_start[rows], d)
            scale = float(abs(Jxx).max()) or 1.0
            trans = Jxx @ modes[:, :d]
            if float(np.max(np.abs(trans))) > 1e-8 * scale:
                continue  # held kinematically (clamp rows) or by position-dependent forces
            self.free_poses.append(i)
            cand = np.array([c for c in unbounded if c not in chosen], dtype=np.int64)
            Jc = Ji[:, cand].tocsc()
            keep = np.flatnonzero(np.diff(Jc.indptr) > 0)  # candidates acting on this pose
            cand, Jc = cand[keep], Jc[:, keep]
            r = modes.shape[1]
            if cand.size < r:
                raise ValueError(
                    f"pose {i} is held by forces alone (no kinematic rows), and only "
                    f"{cand.size} unbounded design variables act on it; the reduced space needs "
                    f"{r} to balance net force and moment")
            M = np.asarray((Jc.T @ modes).T)  # (r, k) net force and moment per candidate
            M = M / np.maximum(np.max(np.abs(M), axis=1, keepdims=True), 1e-300)
            _, R, piv = sla.qr(M, pivoting=True, mode="economic")
            sv = np.abs(np.diag(R))
            if sv[r - 1] < 1e-8 * sv[0]:
                raise ValueError(
                    f"pose {i} is held by forces alone and its unbounded design variables cannot "
                    "balance every net force and moment component; the reduced space needs them "
                    "to eliminate the positions")
            sel = cand[piv[:r]]
            balance.extend(sel.tolist())
            chosen.update(sel.tolist())
            gauge = gauge.tocoo()
            gauge_rows.append(gauge.row + r_off)
            gauge_cols.append(rows[gauge.col])
            gauge_vals.append(gauge.data)
            r_off += r
        self.n_gauge = r_off
        self.balance_idx = np.array(balance, dtype=np.int64)
        self.state_idx = np.concatenate([np.arange(nx), self.balance_idx])
        self.design_idx = np.setdiff1d(movable, self.balance_idx)
        self.fixed_idx = fixed
        if r_off:
            self.C = sp.csr_matrix((np.concatenate(gauge_vals),
                                    (np.concatenate(gauge_rows), np.concatenate(gauge_cols))),
                                   shape=(r_off, nx))
        else:
            self.C = sp.csr_matrix((0, nx))
        self.x_ref = z_start[:nx].copy()
        self.n_state = self.state_idx.size
        self.n_design = self.design_idx.size + self.n_gauge
        self.lb = np.r_[lb[self.design_idx], np.full(self.n_gauge, -np.inf)]
        self.ub = np.r_[ub[self.design_idx], np.full(self.n_gauge, np.inf)]
        self.y0 = np.r_[z_start[self.design_idx], np.zeros(self.n_gauge)]
        self.u0 = z_start[self.state_idx].copy()
        self.factorizations = 0
        self.newton_total = 0
        self.deadline: float | None = None  # perf_counter time at which solves give up
        self._setup_evaluation()
        log.info("reduced space: %d state unknowns, %d design variables (%d gauge), "
                 "force-held poses %s", self.n_state, self.n_design, self.n_gauge,
                 self.free_poses or "none")

    # ------------------------------------------------------------------ pieces
    def full_z(self, u: np.ndarray, y: np.ndarray) -> np.ndarray:
        z = self.z_base.copy()
        z[self.state_idx] = u
        z[self.design_idx] = y[: self.design_idx.size]
        return z

    def _setup_evaluation(self):
        """Buffered casadi evaluation of g and jac_g (no per-call conversions) and a constant
        map from jac_g's nonzeros (and the gauge rows) to the state Jacobian's nonzeros."""
        from ..fem import BufferedCall

        self._eval = {key: BufferedCall(self.fns[key]) for key in ("g", "jac_g")}
        P = self.problem
        indptr, indices = self.fns["jac_g"].sparsity_out(1).get_ccs()
        self._jac_ccs = (np.asarray(indices, dtype=np.int64), np.asarray(indptr, dtype=np.int64))
        nnz = self._jac_ccs[0].size
        # Template matrices whose values are +(position + 1) in jac_g's nonzeros and
        # -(position + 1) in C's, stacked as the state Jacobian is.
        Jt = sp.csc_matrix((np.arange(1, nnz + 1, dtype=float), *self._jac_ccs),
                           shape=(P.n_constraints, P.n_variables))[:, self.state_idx]
        if self.n_gauge:
            C = self.C.tocoo()
            Ct = sp.csr_matrix((-np.arange(1, C.nnz + 1, dtype=float), (C.row, C.col)),
                               shape=C.shape)
            self._c_data = C.data
            Jt = sp.bmat([[Jt], [sp.hstack([Ct, sp.csr_matrix(
                (self.n_gauge, self.balance_idx.size))])]], format="csc")
        else:
            self._c_data = np.zeros(0)
        Jt.sort_indices()
        pos = Jt.data.astype(np.int64)
        self._ju_pattern = (Jt.indices.copy(), Jt.indptr.copy(), Jt.shape)
        self._ju_from_j = pos > 0
        self._ju_src = np.where(pos > 0, pos - 1, -pos - 1)

    def _evaluate(self, key, z):
        return self._eval[key](z)

    def _system(self, u, y, need_jac=True):
        """(z, G, g, J, dG/du) at (u, y); G, g None if non-finite."""
        z = self.full_z(u, y)
        theta = y[self.design_idx.size:]
        J = Ju = None
        if need_jac:
            g, jnz = self._evaluate("jac_g", z)
        else:
            (g,) = self._evaluate("g", z)
        G = np.r_[g, self.C @ (u[: self.nx] - self.x_ref) - theta]
        if not np.all(np.isfinite(G)):
            return z, None, None, None, None
        if need_jac:
            P = self.problem
            J = sp.csc_matrix((jnz, *self._jac_ccs), shape=(P.n_constraints, P.n_variables))
            vals = np.where(self._ju_from_j, jnz[np.where(self._ju_from_j, self._ju_src, 0)],
                            self._c_data[np.where(self._ju_from_j, 0, self._ju_src)]
                            if self._c_data.size else 0.0)
            idx, ptr, shape = self._ju_pattern
            Ju = sp.csc_matrix((vals, idx, ptr), shape=shape)
        return z, G, g, J, Ju

    def _factor(self, Ju):
        self.factorizations += 1
        try:
            # Fill-reducing order of A + A^T: the state Jacobian is structurally symmetric
            # but for the few gauge rows and balancing columns.
            return spla.splu(Ju.tocsc(), permc_spec="MMD_AT_PLUS_A")
        except RuntimeError as exc:  # exactly singular
            raise ForwardFailure(f"state Jacobian is singular ({exc})") from None

    def _newton(self, u, y, shift, want_lu):
        """Newton on G(u; y) - shift = 0. Returns (u, z, g, J, lu or None, iterations); raises
        ForwardFailure."""
        z, G, g, J, Ju = self._system(u, y)
        if G is None:
            raise ForwardFailure("non-finite residual at the Newton start (inverted elements)")
        R = G - shift
        it = 0
        recent = []  # merit values of the last iterates (non-monotone acceptance)
        residuals = []
        while True:
            if self.deadline is not None and time.perf_counter() > self.deadline:
                raise TimeLimitReached("time limit reached during a forward solve")
            res = float(np.max(np.abs(R))) if R.size else 0.0
            residuals.append(res)
            # Converged, or stuck at the round-off floor below the acceptable tolerance.
            stalled = len(residuals) > 3 and res > 0.5 * residuals[-4]
            if res <= self.forward_tol or (res <= self.accept_tol and
                                           (stalled or it == self.newton_iter)):
                return u, z, g, J, (self._factor(Ju) if want_lu else None), it
            if it == self.newton_iter:
                raise ForwardFailure(f"Newton did not converge in {self.newton_iter} "
                                     f"iterations (residual {res:.3g})")
            du = -self._factor(Ju).solve(R)
            if not np.all(np.isfinite(du)):
                raise ForwardFailure("Newton step is not finite (singular state Jacobian)")
            phi0 = 0.5 * float(R @ R)
            recent = (recent + [phi0])[-4:]
            phi_ref = max(recent)
            alpha = 1.0
            while True:  # backtracking on ||G||^2 with residuals only; J at the accepted point
                ut = u + alpha * du
                _, Gt, _, _, _ = self._system(ut, y, need_jac=False)
                if Gt is not None:
                    Rt = Gt - shift
                    # Non-monotone Armijo test (against the largest of the last 4 merit
                    # values): full Newton steps on a strongly nonlinear, floppy body raise
                    # ||G|| now and then on the way to quadratic convergence.
                    if (0.5 * float(Rt @ Rt) <= phi_ref - 1e-4 * alpha * 2.0 * phi0
                            or float(np.max(np.abs(Rt))) <= self.forward_tol):
                        break
                alpha *= 0.5
                if alpha < 1e-8:
                    if res <= self.accept_tol:  # no decrease left: round-off floor
                        return u, z, g, J, (self._factor(Ju) if want_lu else None), it
                    raise ForwardFailure(f"Newton line search failed at residual {res:.3g}")
            u = ut
            z, G, g, J, Ju = self._system(u, y)
            R = G - shift
            it += 1
            self.newton_total += 1

    def solve_state(self, y, u_start, *, y_from=None, r_start=None, u_guess=None):
        """Solve G(u; y) = 0 by Newton from ``u_start``, with continuation if that fails.

        Either ``y_from`` (the design at which ``u_start`` is converged: the design moves from
        it to y) or ``r_start`` (the residual G(u_start; y): the Newton homotopy
        G(u; y) - (1 - t) r_start) defines the path; the first step tries t = 1 directly
        (from ``u_guess``, e.g. a tangent prediction, when given).
        Returns (u, z, g, J, lu, newton iterations).
        """
        y = np.asarray(y, dtype=float)
        u, t_done, dt, attempts, last, total = u_start, 0.0, 1.0, 0, "", 0
        if u_guess is not None:
            try:
                return self._newton(u_guess, y, 0.0, want_lu=True)
            except ForwardFailure as exc:
                last, dt, attempts = str(exc), 0.5, 1
        while True:
            t = min(1.0, t_done + dt)
            if r_start is not None:
                yt, shift = y, (1.0 - t) * r_start
            else:
                yt, shift = (y if y_from is None else y_from + t * (y - y_from)), 0.0
            try:
                u, z, g, J, lu, it = self._newton(u, yt, shift, want_lu=t >= 1.0)
                total += it
                t_done = t
                if t_done >= 1.0:
                    return u, z, g, J, lu, total
                dt = min(1.0 - t_done, 2.0 * dt)
            except ForwardFailure as exc:
                last = str(exc)
                if y_from is None and r_start is None:
                    raise
                dt *= 0.5
            attempts += 1
            if attempts >= self.max_steps or dt < 1e-6:
                raise ForwardFailure(f"continuation stalled at t = {t_done:.4g} after "
                                     f"{attempts} steps ({last})")

    def solve_start(self, y):
        """The first forward solve, at the start design: Newton from the start positions;
        if that fails, the package's forward solver (pins and clamps only: load stepping on
        the potential from the rest shape); then the Newton homotopy
        G(u; y) - (1 - t) G(u_0; y) from the start positions (its path stays near them, e.g.
        near the targets); last, load stepping in the design from the rest shape, when the
        rest shape with a zero design is an equilibrium (unloaded pins, clamps at rest)."""
        y = np.asarray(y, dtype=float)
        errors = []
        try:
            return self._newton(self.u0, y, 0.0, want_lu=True)
        except ForwardFailure as exc:
            errors.append(f"Newton from the start positions: {exc}")
        try:
            sim = self._simulated_state(y)
        except ForwardFailure as exc:
            errors.append(f"forward.simulate: {exc}")
        else:
            if sim is not None:
                return sim
        _, G, _, _, _ = self._system(self.u0, y, need_jac=False)
        if G is not None:
            try:
                return self.solve_state(y, self.u0, r_start=G)
            except ForwardFailure as exc:
                errors.append(f"Newton homotopy from the start positions: {exc}")
        rest = self._rest_pair()
        if rest is None:
            errors.append("the rest shape is no equilibrium of the zero design")
            raise ForwardFailure("; ".join(errors))
        try:
            return self.solve_state(y, rest[0], y_from=rest[1])
        except ForwardFailure as exc:
            errors.append(f"load stepping from the rest shape: {exc}")
        raise ForwardFailure("; ".join(errors))

    def _simulated_state(self, y):
        """The state at design y from :func:`characterdesign.forward.simulate` (load stepping
        from the rest shape, Newton on the potential with a positive-definite shift), polished
        by Newton on G; for problems whose poses are loaded only by pins and clamps (the
        potential is known), else None."""
        from ..actuators import ClampActuators, PinActuators, TargetDistance
        from ..forward import ForwardSolveError, Loading, simulate

        P = self.problem
        if self.n_gauge:
            return None
        pins, clamps = [], []
        for t in P.terms:
            if isinstance(t, PinActuators):
                pins.append(t)
            elif isinstance(t, ClampActuators):
                clamps.append(t)
            elif not (isinstance(t, TargetDistance)
                      or type(t).__module__.endswith(".regularizers")):
                return None  # a term with its own forces (strings, sliding pins)
        fem, n, d = P.fem, P.fem.mesh.n_vertices, P.fem.dim
        z = self.full_z(self.u0, y)
        values = P.unpack(z)
        X = fem.mesh.vertices
        x = np.empty((P.n_poses, n, d))
        for i in range(P.n_poses):
            f = sum((t.nodal_forces(values, i, n, d) for t in pins), np.zeros((n, d)))
            verts = [np.concatenate(t.groups) for t in clamps]
            paths = [t.path(t.motions(values, P.n_poses, d)[i], X, d) for t in clamps]
            loading = Loading(
                forces=f, prescribed_vertices=np.concatenate(verts) if verts
                else np.zeros(0, np.int64),
                prescribed_positions=(lambda s, p=paths: np.concatenate([q(s) for q in p]))
                if paths else None)
            try:
                x[i] = simulate(fem, loading, P.rho(z)).x
            except ForwardSolveError as exc:
                raise ForwardFailure(f"pose {i}: {exc}") from None
        u = self.u0.copy()
        u[: self.nx] = x.ravel() / P.var_scale[: self.nx]
        return self._newton(u, y, 0.0, want_lu=True)

    def _rest_pair(self):
        """(u, y) of the rest shape with every movable design variable at 0 (clipped to its
        bounds) and the gauge at the rest placement, if that is an equilibrium, else None."""
        P = self.problem
        z = self.z_base.copy()
        z[: self.nx] = np.tile(P.fem.mesh.vertices.ravel(), P.n_poses) / P.var_scale[: self.nx]
        mov = np.r_[self.design_idx, self.balance_idx]
        z[mov] = np.clip(0.0, P.lbz[mov], P.ubz[mov])
        u = z[self.state_idx]
        y = np.r_[z[self.design_idx], self.C @ (z[: self.nx] - self.x_ref)]
        _, G, _, _, _ = self._system(u, y, need_jac=False)
        if G is None or float(np.max(np.abs(G), initial=0.0)) > max(self.forward_tol, 1e-12):
            return None
        return u, y

    def predict(self, u, y_from, y, J, lu):
        """Tangent prediction of the state at y from the solved pair (u, y_from):
        u - dG/du^-1 dG/dy (y - y_from), with the factors ``lu`` of dG/du there."""
        dy = np.asarray(y, dtype=float) - y_from
        nd = self.design_idx.size
        b = np.r_[J[:, self.design_idx] @ dy[:nd], -dy[nd:]]
        du = lu.solve(b)
        return u - du if np.all(np.isfinite(du)) else u

    def adjoint(self, z, g, J, lu):
        """Objective, reduced gradient, adjoint multipliers, projected Lagrangian gradient."""
        f, gf = self.fns["grad_f"](z)
        f, gf = float(f), np.asarray(gf).ravel()
        rhs = gf[self.state_idx]
        lam_all = lu.solve(rhs, trans="T")
        lam = lam_all[: self.nx]
        lam_gauge = lam_all[self.nx:]
        JT_lam = J.T @ lam
        grad_y = np.r_[gf[self.design_idx] - JT_lam[self.design_idx], lam_gauge]
        grad_L = gf - JT_lam
        P = self.problem
        pg = np.clip(z - grad_L, P.lbz, P.ubz) - z
        pg[self.fixed_idx] = 0.0
        return f, grad_y, lam, float(np.max(np.abs(pg))) if pg.size else 0.0


def _check_settings(*, tol, constr_tol, forward_tol, max_iter, time_limit, memory) -> None:
    """ValueError naming the first setting of :func:`solve_lbfgsb` out of its range."""
    def real(v):
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and not math.isnan(v)

    for name, v in (("tol", tol), ("constr_tol", constr_tol), ("forward_tol", forward_tol)):
        if v is not None and not (real(v) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 0:
        raise ValueError(f"max_iter must be an integer >= 0, got {max_iter!r}")
    check_time_limit(time_limit)
    if isinstance(memory, bool) or not isinstance(memory, numbers.Integral) or memory < 1:
        raise ValueError(f"memory must be an integer >= 1 (L-BFGS-B's stored pairs), got "
                         f"{memory!r}")


def solve_lbfgsb(problem, *, z0: np.ndarray | None = None, warm_start=None,
                 tol: float = 1e-9, constr_tol: float | None = None,
                 forward_tol: float | None = None, max_iter: int = 5000,
                 time_limit: float | None = None, memory: int = 20) -> SolveResult:
    """Solve ``problem`` in the reduced space with scipy's L-BFGS-B.

    Parameters
    ----------
    problem : DesignProblem
    z0, warm_start : start point (scaled) or a previous result (only its point is used).
    tol : tolerance on the projected Lagrangian gradient (scaled NLP, adjoint multipliers).
    constr_tol : tolerance on max |g| (scaled); default ``tol``.
    forward_tol : forward-solve tolerance on max |G|; default ``1e-3 * constr_tol`` (at least
        1e-13, above round-off).
    max_iter : L-BFGS-B iterations (function evaluations are capped at 4 x that); 0: the
        forward-solved start is returned (L-BFGS-B does not run).
    time_limit : wall-time budget [s] (> 0; None or inf: none); the best iterate so far is
        returned when it runs out.
    memory : L-BFGS-B's number of stored correction pairs (``maxcor``, an integer >= 1).

    Returns
    -------
    SolveResult
        ``iterations`` counts L-BFGS-B's iterations (scipy's ``nit``; each takes one or more
        forward solves of the state, in its line search); ``history`` has the start and
        each iteration's design.

    Raises
    ------
    ValueError
        If a setting is out of its range (before anything is solved), or if the problem
        cannot be put in reduced form (a force-held pose whose design variables cannot balance
        it, or a row count that differs from the position count).
    """
    from scipy.optimize import minimize

    _check_settings(tol=tol, constr_tol=constr_tol, forward_tol=forward_tol,
                    max_iter=max_iter, time_limit=time_limit, memory=memory)
    ctol = tol if constr_tol is None else constr_tol
    # Forward solves well below the common tolerance: the adjoint gradient's error grows with
    # the state residual, and L-BFGS-B stalls on inexact gradients.
    ftol_fwd = max(1e-3 * ctol, 1e-13) if forward_tol is None else forward_tol
    t0 = time.perf_counter()
    z_start = np.array(problem.z0 if z0 is None else z0, dtype=float)
    if warm_start is not None:
        z_start = np.array(warm_start.z, dtype=float)
    rs = ReducedSpace(problem, z_start, forward_tol=ftol_fwd,
                      accept_tol=max(ftol_fwd, 0.1 * ctol))
    if time_limit is not None:
        rs.deadline = t0 + float(time_limit)
    history: list[dict] = []
    cache: dict[bytes, _Eval] = {}
    state = {"last": None, "failures": 0, "last_error": "", "evals": 0, "f_max": 0.0}

    def evaluate(y):
        key = y.tobytes()
        if key in cache:
            return cache[key]
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            raise TimeLimitReached
        state["evals"] += 1
        last = state["last"]
        n0 = rs.newton_total
        if last is None:
            u, z, g, J, lu, _ = rs.solve_start(y)
        else:
            guess = rs.predict(last.u, last.y, y, state["last_J"], state["last_lu"])
            u, z, g, J, lu, _ = rs.solve_state(y, last.u, y_from=last.y, u_guess=guess)
        state["last_J"], state["last_lu"] = J, lu
        f, grad, lam, pg = rs.adjoint(z, g, J, lu)
        ev = _Eval(y=y.copy(), u=u, z=z, f=f, grad=grad,
                   residual=float(np.max(np.abs(g))) if g.size else 0.0, stationarity=pg,
                   lam=lam, newton=rs.newton_total - n0)
        if len(cache) > 64:
            cache.clear()
        cache[key] = ev
        state["last"] = ev
        state["f_max"] = max(state["f_max"], abs(f))
        return ev

    def fun(y):
        try:
            ev = evaluate(np.asarray(y, dtype=float))
        except ForwardFailure as exc:
            state["failures"] += 1
            state["last_error"] = str(exc)
            log.debug("forward solve failed at a trial design: %s", exc)
            # A finite value above every objective seen (inf breaks scipy's line search):
            # the line search backtracks toward the last solved design.
            return 2.0 * state["f_max"] + 1e-12, np.zeros_like(y)
        return ev.f, ev.grad

    best = {"ev": None}

    def record(ev, it):
        history.append({"iteration": it, "time": time.perf_counter() - t0, "objective": ev.f,
                        "residual": ev.residual, "stationarity": ev.stationarity,
                        "evaluations": state["evals"], "newton": rs.newton_total,
                        "forward_failures": state["failures"]})
        best["ev"] = ev

    stop = {"reason": None}
    done = {"nit": 0}  # L-BFGS-B iterations (scipy's nit) if minimize does not return

    def callback(intermediate_result):
        done["nit"] += 1
        y = np.asarray(intermediate_result.x, dtype=float)
        try:
            ev = evaluate(y)
        except ForwardFailure:  # an accepted iterate is always solved; defensive
            stop["reason"] = "forward solve failed at an accepted iterate"
            raise StopIteration
        except TimeLimitReached:
            stop["reason"] = "time limit reached"
            raise StopIteration
        record(ev, len(history))
        if ev.stationarity <= tol and ev.residual <= ctol:
            stop["reason"] = "converged"
            raise StopIteration
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            stop["reason"] = "time limit reached"
            raise StopIteration

    try:
        ev0 = evaluate(rs.y0)
    except (ForwardFailure, TimeLimitReached) as exc:
        secs = time.perf_counter() - t0
        z = rs.z_base
        status = (f"forward solve failed at the start design: {exc}"
                  if isinstance(exc, ForwardFailure) else
                  f"time limit {time_limit:g} s reached in the first forward solve")
        log.warning("lbfgsb: %s", status)
        return SolveResult(solver="lbfgsb", z=z, values=problem.unpack(z),
                           objective=problem.objective(z), distance=problem.distance_objective(z),
                           max_residual=problem.max_residual(z), success=False, status=status,
                           iterations=0, seconds=secs, factorizations=rs.factorizations,
                           history=history)
    record(ev0, 0)
    msg = ""
    if ev0.stationarity <= tol and ev0.residual <= ctol:
        stop["reason"] = "converged"
    elif max_iter == 0:  # scipy's maxiter=0 still takes a step
        stop["reason"] = "max_iter 0"
    else:
        try:
            res = minimize(fun, rs.y0, jac=True, method="L-BFGS-B",
                           bounds=list(zip(rs.lb, rs.ub)), callback=callback,
                           options={"maxiter": int(max_iter), "maxfun": 4 * int(max_iter),
                                    "maxcor": int(memory), "ftol": 0.0, "gtol": 0.1 * tol,
                                    "maxls": 30})
            msg = str(res.message)
            done["nit"] = int(res.nit)
            if stop["reason"] is None:
                try:
                    ev = evaluate(np.asarray(res.x, dtype=float))
                    if ev is not best["ev"]:
                        record(ev, len(history))
                except (ForwardFailure, TimeLimitReached):
                    pass
        except TimeLimitReached:
            stop["reason"] = "time limit reached"
    ev = best["ev"]
    secs = time.perf_counter() - t0
    success = ev.stationarity <= tol and ev.residual <= ctol
    if success:
        status = f"stationarity {ev.stationarity:.2e}, residual {ev.residual:.2e}"
    elif stop["reason"] == "max_iter 0":
        status = f"max_iter is 0: the start design (stationarity {ev.stationarity:.2e})"
    elif stop["reason"] == "time limit reached":
        status = f"time limit {time_limit:g} s reached (stationarity {ev.stationarity:.2e})"
    else:
        status = f"L-BFGS-B stopped: {msg} (stationarity {ev.stationarity:.2e})"
    if state["failures"]:
        status += (f"; {state['failures']} forward solves failed at trial designs "
                   f"(last: {state['last_error']})")
    result = SolveResult(
        solver="lbfgsb", z=ev.z, values=problem.unpack(ev.z), objective=ev.f,
        distance=problem.distance_objective(ev.z), max_residual=problem.max_residual(ev.z),
        success=success, status=status, iterations=done["nit"], seconds=secs,
        factorizations=rs.factorizations, history=history, multipliers=-ev.lam)
    (log.info if success else log.warning)(result.summary())
    return result


def adjoint_stationarity(problem, z: np.ndarray) -> float:
    """Max-norm of the projected Lagrangian gradient of ``problem`` at ``z`` with the adjoint
    multipliers: those that make the Lagrangian stationary in the state (positions and, for
    force-held poses, the balancing design variables and the gauge). A multiplier estimate
    that does not depend on the solver, for comparing final points of different solvers
    (at a feasible point it is the projected reduced gradient L-BFGS-B sees).

    Raises
    ------
    ValueError if the problem has no reduced form (see :class:`ReducedSpace`);
    ForwardFailure if the state Jacobian at ``z`` is singular.
    """
    z = np.asarray(z, dtype=float).ravel()
    rs = ReducedSpace(problem, z)
    u = rs.z_base[rs.state_idx]
    y = np.r_[rs.z_base[rs.design_idx], np.zeros(rs.n_gauge)]
    zz, G, g, J, Ju = rs._system(u, y)
    if G is None:
        return float("nan")
    return rs.adjoint(zz, g, J, rs._factor(Ju))[3]
