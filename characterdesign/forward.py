"""Forward simulation: static equilibrium under given actuation, by Newton's method.

Every actuator the package models has a potential, so equilibrium minimizes

    Pi(x) = W(x) - sum_pins q . x_w - f_g . x + sum_strings k ||a - x_w||,   x_w = sum_k w_k x_k,

over the free vertices, with clamped vertices prescribed (f_g: the FemModel's nodal weights
under gravity, zero without; applied along the load path with the other loads). The solver
is Newton's method on Pi with a diagonal shift whenever the Newton step is not a descent
direction, a backtracking (Armijo) line search that rejects inverted elements, and adaptive
load stepping: if a full step fails, the load (and the prescribed motion) is applied in
smaller increments. A solve that does not converge raises :class:`ForwardSolveError` with its
iteration count and residual; a wrong state is never returned silently.

:func:`stability` tells whether a state is a stable equilibrium (Pi's Hessian on the free
dofs positive definite): the design problem asks for equilibrium only, and an optimum can be
an unstable one.
"""

from __future__ import annotations

import logging
import numbers
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.sparse as sp

from .fem import FemModel, dof_indices
from .linalg import factor_positive_definite

log = logging.getLogger(__name__)

__all__ = ["StringLoad", "Loading", "ForwardResult", "ForwardSolveError", "simulate",
           "rigid_mode_matrix", "Stability", "stability"]


class ForwardSolveError(RuntimeError):
    """The forward solver did not reach equilibrium; attributes say how far it got."""

    def __init__(self, message: str, *, iterations: int, residual: float, load_fraction: float):
        super().__init__(message)
        self.iterations = iterations
        self.residual = residual
        self.load_fraction = load_fraction


@dataclass(frozen=True)
class StringLoad:
    """A string of constant tension pulling the point x_w = sum_k w_k x_k toward an anchor.

    Attributes
    ----------
    vertices : (s,) int array; weights : (s,) float array summing to 1.
    anchor : (d,) anchor position [model unit].
    tension : float, >= 0 [N].
    """

    vertices: np.ndarray
    weights: np.ndarray
    anchor: np.ndarray
    tension: float


@dataclass(frozen=True)
class Loading:
    """The actuation of one pose.

    Attributes
    ----------
    forces : (n, d) array or None
        Dead nodal loads [N] (pin actuators, already distributed to vertices).
    prescribed_vertices : (k,) int array
        Vertices whose positions are prescribed (clamps).
    prescribed_positions : (k, d) array or callable
        Their target positions [model unit], or a callable ``t -> (k, d)`` giving the path for a
        load fraction ``t`` in [0, 1] (a clamp's rigid motion, so load steps do not cut through
        a collapsed state). Without a path, positions move linearly from the start.
    strings : sequence of StringLoad
    rigid_reference : (n, d) array or None
        For a body held by forces alone (no prescribed vertices): the rigid-body modes
        (translation and linearized rotation about the centroid) of x - rigid_reference are
        penalized. At an equilibrium x* of self-balanced loads, x* with the same rigid
        components as the reference is still a stationary point, so the penalty selects one
        equilibrium among its rigid motions without changing it.
    held_points : (W, P) or None
        Points x_w = W x (W a (k, n) sparse weight matrix, rows summing to 1) held at P (k, d)
        [unit]: pins between vertices (stage 2), as pins in a plate hold them. Enforced
        exactly by an augmented Lagrangian around the Newton solver (to 1e-10 of the model
        size); their reaction forces are in ``ForwardResult.reactions``.
    held_reactions : (k, d) array or None
        A guess of the held points' reaction forces [N] (the forces they apply to the body),
        the augmented Lagrangian's first multipliers; None: zero. Without a guess the first
        Newton solve holds the points by the penalty alone, so a start at an equilibrium
        leaves it: on a 4.3k-tet grampolo3d, pins at an optimized pose, it moved 6.2 mm to
        another equilibrium (E_d 63 -> 1,906). With the equilibrium's reactions the solve
        stays there.
    """

    forces: np.ndarray | None = None
    prescribed_vertices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    prescribed_positions: np.ndarray | Callable[[float], np.ndarray] | None = None
    strings: Sequence[StringLoad] = ()
    rigid_reference: np.ndarray | None = None
    held_points: tuple | None = None
    held_reactions: np.ndarray | None = None


def rigid_mode_matrix(x_ref: np.ndarray) -> sp.csr_matrix:
    """(r, n d) rows measuring the translation (mean) and the linearized rotation about the
    centroid of a displacement from x_ref (r = 3 in 2D, 6 in 3D)."""
    n, d = x_ref.shape
    c = x_ref - x_ref.mean(axis=0)
    rows = []
    for k in range(d):
        r = np.zeros((n, d))
        r[:, k] = 1.0 / n
        rows.append(r.ravel())
    if d == 2:
        r = np.stack([-c[:, 1], c[:, 0]], axis=1) / n
        rows.append(r.ravel())
    else:
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1.0
            rows.append((np.cross(e, c) / n).ravel())
    return sp.csr_matrix(np.array(rows))


@dataclass(frozen=True)
class ForwardResult:
    """An equilibrium state.

    Attributes
    ----------
    x : (n, d) equilibrium positions [model unit].
    iterations : total Newton iterations over all load steps.
    load_steps : number of accepted load increments.
    residual : max-norm of the free-dof force residual [N].
    tolerance : the residual tolerance that was met [N].
    seconds : wall time.
    reactions : (k, d) forces [N] the held points apply to the body (None without them).
    """

    x: np.ndarray
    iterations: int
    load_steps: int
    residual: float
    tolerance: float
    seconds: float
    reactions: np.ndarray | None = None


class _Potential:
    def __init__(self, fem: FemModel, loading: Loading, rho: np.ndarray):
        self.fem = fem
        self.rho = rho
        n, d = fem.mesh.n_vertices, fem.dim
        f = np.zeros((n, d)) if loading.forces is None else np.asarray(loading.forces, float)
        if f.shape != (n, d):
            raise ValueError(f"forces must have shape {(n, d)}, got {f.shape}")
        if not np.all(np.isfinite(f)):
            raise ValueError("forces contain non-finite values")
        self.f = f.ravel() + fem.body_force(rho)  # gravity (if the FemModel has it) is a load
        self.strings = list(loading.strings)
        self.anchor = None
        if loading.rigid_reference is not None:
            xr = np.asarray(loading.rigid_reference, dtype=float)
            if xr.shape != (n, d):
                raise ValueError(f"rigid_reference must have shape {(n, d)}")
            C = rigid_mode_matrix(xr)
            K0 = fem.stiffness(fem.mesh.vertices, rho)
            w = float(np.mean(np.abs(K0.diagonal()))) * n  # rows are means: scale up by n
            self.anchor = (C, C @ xr.ravel(), w)
        self.lin = None
        if loading.held_points is not None:
            W, P = loading.held_points
            W = sp.csr_matrix(W)
            P = np.asarray(P, dtype=float)
            if W.shape[1] != n or P.shape != (W.shape[0], d):
                raise ValueError(f"held_points: W must have {n} columns and P shape "
                                 f"({W.shape[0]}, {d})")
            if not np.all(np.isfinite(P)) or not np.all(np.isfinite(W.data)):
                raise ValueError("held_points: W and P must be finite")
            rows = np.asarray(W.sum(axis=1)).ravel()
            off = np.flatnonzero(np.abs(rows - 1.0) > 1e-9)
            if off.size:
                raise ValueError(f"held_points: the rows of W must sum to 1 (points are "
                                 f"weighted means of vertices); rows {off[:10].tolist()} sum to "
                                 f"{rows[off[:10]].round(6).tolist()}")
            A = sp.kron(W, sp.identity(d), format="csr")  # rows: point-major coordinates
            K0 = fem.stiffness(fem.mesh.vertices, rho)
            mult = np.zeros(A.shape[0])
            if loading.held_reactions is not None:
                R = np.asarray(loading.held_reactions, dtype=float)
                if R.shape != P.shape:
                    raise ValueError(f"held_reactions must have shape {P.shape} (one force "
                                     f"per held point), got {R.shape}")
                if not np.all(np.isfinite(R)):
                    raise ValueError("held_reactions contain non-finite values")
                mult = -R.ravel()  # reactions = -multipliers (see simulate)
            self.lin = {"A": A, "target": P.ravel(), "rho": 1e3 * float(np.mean(np.abs(
                K0.diagonal()))), "mult": mult, "start": None}
        elif loading.held_reactions is not None:
            raise ValueError("held_reactions given without held_points")
        for k, s in enumerate(self.strings):
            if not np.isfinite(s.tension) or s.tension < 0:
                raise ValueError(f"string tension must be finite and >= 0, got {s.tension}")
            sv = np.asarray(s.vertices)
            sw = np.asarray(s.weights, dtype=float)
            a = np.asarray(s.anchor, dtype=float)
            if (sv.ndim != 1 or sv.size == 0 or not np.issubdtype(sv.dtype, np.integer)
                    or sv.min() < 0 or sv.max() >= n):
                raise ValueError(f"string {k}: vertices must be indices in [0, {n - 1}], got "
                                 f"{sv.tolist()}")
            if sw.shape != sv.shape or not np.all(np.isfinite(sw)) or np.any(sw < 0) \
                    or abs(sw.sum() - 1.0) > 1e-9:
                raise ValueError(f"string {k}: weights must be {sv.size} finite values >= 0 "
                                 f"summing to 1, got {sw.tolist()}")
            if a.shape != (d,) or not np.all(np.isfinite(a)):
                raise ValueError(f"string {k}: anchor must be {d} finite coordinates, got "
                                 f"{a.tolist()}")
            if np.linalg.norm(a - sw @ fem.mesh.vertices[sv]) == 0:
                raise ValueError(f"string {k}: the anchor is at the attachment point (a string "
                                 "of length 0 has no direction)")

    def lin_residual(self, x: np.ndarray, t: float) -> np.ndarray:
        """Held-point violation A x - b(t), the targets moving linearly from the start."""
        lin = self.lin
        if lin["start"] is None:
            lin["start"] = lin["A"] @ x
        return lin["A"] @ x - (lin["start"] + t * (lin["target"] - lin["start"]))

    def value(self, x: np.ndarray, t: float) -> float:
        e = self.fem.energy(x, self.rho) / self.fem.energy_to_joule  # [N * unit]
        v = e - t * self.f @ x
        if self.anchor is not None:
            C, c0, w = self.anchor
            r = C @ x - c0
            v += 0.5 * w * float(r @ r)
        if self.lin is not None:
            r = self.lin_residual(x, t)
            v += float(self.lin["mult"] @ r) + 0.5 * self.lin["rho"] * float(r @ r)
        xv = x.reshape(-1, self.fem.dim)
        for s in self.strings:
            p = s.weights @ xv[s.vertices]
            v += t * s.tension * np.linalg.norm(s.anchor - p)
        return float(v)

    def grad_hess(self, x: np.ndarray, t: float, need_hess: bool = True):
        g = self.fem.grad(x, self.rho) - t * self.f
        K = self.fem.stiffness(x, self.rho) if need_hess else None
        if self.anchor is not None:
            C, c0, w = self.anchor
            g = g + w * (C.T @ (C @ x - c0))
            if need_hess:
                K = K + w * (C.T @ C)
        if self.lin is not None:
            A, rl = self.lin["A"], self.lin["rho"]
            g = g + A.T @ (self.lin["mult"] + rl * self.lin_residual(x, t))
            if need_hess:
                K = K + rl * (A.T @ A)
        d = self.fem.dim
        xv = x.reshape(-1, d)
        extra = []
        for s in self.strings:
            p = s.weights @ xv[s.vertices]
            r = s.anchor - p
            L = np.linalg.norm(r)
            u = r / L
            dofs = dof_indices(s.vertices, d)  # (k, d)
            gv = -t * s.tension * np.outer(s.weights, u)
            np.add.at(g, dofs.ravel(), gv.ravel())
            if need_hess:
                blk = t * s.tension / L * (np.eye(d) - np.outer(u, u))
                H = np.kron(np.outer(s.weights, s.weights), blk)
                rr, cc = np.meshgrid(dofs.ravel(), dofs.ravel(), indexing="ij")
                extra.append((rr.ravel(), cc.ravel(), H.ravel()))
        if need_hess and extra:
            r = np.concatenate([e[0] for e in extra])
            c = np.concatenate([e[1] for e in extra])
            v = np.concatenate([e[2] for e in extra])
            K = K + sp.csc_matrix((v, (r, c)), shape=K.shape)
        return g, K


def _newton(pot: _Potential, x: np.ndarray, free: np.ndarray, t: float, tol: float,
            max_iter: int) -> tuple[np.ndarray, int, float, bool]:
    fem = pot.fem
    it = 0
    g, K = pot.grad_hess(x, t)
    res = float(np.max(np.abs(g[free]))) if free.size else 0.0
    val = pot.value(x, t)
    tau = 0.0  # the last shift that made the stiffness positive definite
    while it < max_iter:
        if res <= tol:
            return x, it, res, True
        it += 1
        Kff = K[free][:, free].tocsc()
        gf = g[free]
        try:
            solve, tau, _ = factor_positive_definite(Kff, start_shift=0.1 * tau)
        except np.linalg.LinAlgError:
            return x, it, res, False
        dx = -solve(gf)
        alpha = 1.0
        slope = gf @ dx
        accepted = False
        while alpha > 1e-12:
            xt = x.copy()
            xt[free] += alpha * dx
            if np.min(fem.jdet(xt)) > 0:
                vt = pot.value(xt, t)
                if np.isfinite(vt) and vt <= val + 1e-4 * alpha * slope + 1e-14 * abs(val):
                    accepted = True
                    break
            alpha *= 0.5
        if not accepted:
            return x, it, res, False
        x, val = xt, vt
        g, K = pot.grad_hess(x, t)
        res = float(np.max(np.abs(g[free])))
    return x, it, res, res <= tol


def _predict(pot: _Potential, x: np.ndarray, xt: np.ndarray, free: np.ndarray,
             pdofs: np.ndarray, t: float) -> np.ndarray:
    """Tangent predictor: move the free dofs with the prescribed ones, K_ff dx_f = -K_fp dx_p.

    Falls back to moving only the prescribed dofs if the predicted state inverts an element.
    """
    dxp = xt[pdofs] - x[pdofs]
    if not np.any(dxp):
        return xt
    _, K = pot.grad_hess(x, t)
    K = K.tocsr()
    try:
        solve, _, _ = factor_positive_definite(K[free][:, free].tocsc())
    except np.linalg.LinAlgError:
        return xt
    pred = xt.copy()
    pred[free] -= solve(K[free][:, pdofs] @ dxp)
    if np.all(np.isfinite(pred)) and np.min(pot.fem.jdet(pred)) > 0:
        return pred
    return xt


def _prescribed_vertices(loading: Loading, n: int) -> np.ndarray:
    """The loading's prescribed vertices as distinct int64 indices in [0, n) (ValueError
    naming the problem otherwise)."""
    pv_in = np.asarray(loading.prescribed_vertices).ravel()
    if pv_in.size and not np.issubdtype(pv_in.dtype, np.integer):
        if not np.all(np.isfinite(pv_in)) or not np.all(np.mod(pv_in, 1) == 0):
            raise ValueError(f"prescribed vertices must be integer indices, got "
                             f"{pv_in[:10].tolist()}")
    pv = pv_in.astype(np.int64)
    if pv.size and (pv.min() < 0 or pv.max() >= n):
        raise ValueError(f"prescribed vertex indices must lie in [0, {n - 1}]")
    if np.unique(pv).size != pv.size:
        u, c = np.unique(pv, return_counts=True)
        raise ValueError(f"prescribed vertices repeat: {u[c > 1][:10].tolist()}")
    return pv


def simulate(fem: FemModel, loading: Loading, rho: np.ndarray | None = None, *,
             x0: np.ndarray | None = None, rtol: float = 1e-9, max_iter: int = 60,
             max_load_steps: int = 200) -> ForwardResult:
    """Static equilibrium of ``fem`` under ``loading``.

    Parameters
    ----------
    fem : FemModel
    loading : Loading
    rho : (m,) material weights (default: all soft).
    x0 : (n, d) start positions [model unit]; default the rest shape. The load is applied from
        this state (prescribed positions move from their values in ``x0``).
    rtol : residual tolerance relative to ``fem.force_scale`` times the stiffness ratio of the
        stiffest material present (mu(rho) / mu_soft): converged when the max-norm of the
        free-dof force residual is below that [N].
    max_iter : Newton iterations per load step.
    max_load_steps : total load-step attempts before giving up.

    Raises
    ------
    ForwardSolveError
        No equilibrium was found; the exception carries iterations, residual and the load
        fraction reached.
    """
    t0 = time.perf_counter()
    mesh = fem.mesh
    n, d = mesh.n_vertices, fem.dim
    rho = fem.rho_or_soft(rho)
    pot = _Potential(fem, loading, rho)
    x0a = mesh.vertices if x0 is None else np.asarray(x0, dtype=float)
    if x0a.shape != (n, d) or not np.all(np.isfinite(x0a)):
        raise ValueError(f"x0 must be a finite ({n}, {d}) array, got shape {x0a.shape}")
    x = x0a.reshape(-1).copy()
    if np.min(fem.jdet(x)) <= 0:
        raise ValueError("x0 has inverted elements")
    pv = _prescribed_vertices(loading, n)
    pdofs = dof_indices(pv, d).ravel()
    free = np.setdiff1d(np.arange(n * d), pdofs)
    start = x[pdofs].copy()
    target = loading.prescribed_positions
    if pv.size and target is None:
        raise ValueError("prescribed_vertices given without prescribed_positions")
    if not pv.size and target is not None:
        raise ValueError("prescribed_positions given without prescribed_vertices")

    def prescribed_at(t: float) -> np.ndarray:
        p = np.asarray(target(t) if callable(target) else target, dtype=float)
        if p.shape != (pv.size, d):  # (d, k) would reshape silently into wrong points
            raise ValueError(f"prescribed positions must have shape ({pv.size}, {d}), got "
                             f"{p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("prescribed positions contain non-finite values")
        p = p.reshape(-1)
        return p if callable(target) else start + t * (p - start)

    # Force scale of the stiffest material present: round-off grows with the stiffness.
    from .fem import interpolation_weight

    w_max = float(np.max(interpolation_weight(rho, fem.soft, fem.stiff, fem.interpolation)))
    stiff_ratio = max(1.0, 1.0 + w_max * (fem.stiff.mu / fem.soft.mu - 1.0))
    tol = rtol * fem.force_scale * stiff_ratio
    # A loading that does not change along the load path: every load step would be the same
    # Newton solve from the same state (no forces, no strings, clamps and held points where
    # x0 has them: stage 3's equilibrium_start). Smaller steps cannot help; the first failed
    # step is final (palmy2d: 20 identical failures of 60 Newton iterations, 12 s, before).
    static = (not np.any(pot.f) and not any(s.tension > 0 for s in pot.strings)
              and not callable(target)
              and (not pdofs.size or np.array_equal(
                  np.asarray(target, dtype=float).reshape(-1), start))
              and (pot.lin is None or float(np.max(np.abs(
                  pot.lin["A"] @ x - pot.lin["target"]), initial=0.0))
                   <= 1e-10 * mesh.bbox_size))
    t_done, dt = 0.0, 1.0
    total_it, steps, attempts = 0, 0, 0
    res = res_t = np.inf
    t, last_ok = 0.0, None  # the last attempt's load fraction and whether it was accepted
    while t_done < 1.0:
        if attempts and static:
            raise ForwardSolveError(
                f"forward simulation failed: {total_it} Newton iterations from the start "
                f"positions left residual {res_t:.3g} N (tolerance {tol:.3g} N); the loading "
                "does not change along the load path, so smaller load steps cannot help",
                iterations=total_it, residual=res_t, load_fraction=0.0)
        if attempts >= max_load_steps or dt < 1e-6:
            # Why it stopped and how the last attempt ended (the last accepted step's residual
            # is below the tolerance by definition: not what failed).
            why = (f"the load-step limit ({max_load_steps} attempts) was reached"
                   if attempts >= max_load_steps else
                   f"the load increment, halved to {dt:.3g}, fell below its minimum 1e-06")
            if last_ok is None:
                last = "no load step was attempted"
            elif last_ok:
                last = (f"the last attempt, to load fraction {t:.4g}, was accepted (residual "
                        f"{res_t:.3g} N, tolerance {tol:.3g} N)")
            elif not np.isfinite(res_t):
                last = (f"the last attempt, to load fraction {t:.4g}, failed: its predicted "
                        "state inverted an element")
            else:
                last = (f"the last attempt, to load fraction {t:.4g}, failed at residual "
                        f"{res_t:.3g} N (tolerance {tol:.3g} N)")
            raise ForwardSolveError(
                f"forward simulation failed at load fraction {t_done:.4g} after {total_it} Newton "
                f"iterations: {why}; {last}", iterations=total_it, residual=res_t,
                load_fraction=t_done)
        attempts += 1
        t = min(1.0, t_done + dt)
        xt = x.copy()
        if pdofs.size:
            xt[pdofs] = prescribed_at(t)
            xt = _predict(pot, x, xt, free, pdofs, t)
        ok = np.min(fem.jdet(xt)) > 0
        res_t = np.inf
        if ok:
            xt, it, res_t, ok = _newton(pot, xt, free, t, tol, max_iter)
            total_it += it
        last_ok = bool(ok)
        if ok:
            x, t_done, res = xt, t, res_t
            steps += 1
            dt = min(1.0, 2.0 * dt)
            log.debug("load step to t=%.4g accepted (%d Newton iterations)", t, it)
        else:
            dt *= 0.5
            log.debug("load step to t=%.4g failed; halving increment to %.3g", t, dt)
    reactions = None
    if pot.lin is not None:
        ptol = 1e-10 * mesh.bbox_size
        for _ in range(50):
            viol = float(np.max(np.abs(pot.lin_residual(x, 1.0))))
            if viol <= ptol:
                break
            pot.lin["mult"] = pot.lin["mult"] + pot.lin["rho"] * pot.lin_residual(x, 1.0)
            x, it, res, ok = _newton(pot, x, free, 1.0, tol, max_iter)
            total_it += it
            if not ok:
                break
        viol = float(np.max(np.abs(pot.lin_residual(x, 1.0))))
        if viol > ptol:
            raise ForwardSolveError(
                f"held points off their targets by {viol:.3g} (tolerance {ptol:.3g})",
                iterations=total_it, residual=res, load_fraction=1.0)
        lam = pot.lin["mult"] + pot.lin["rho"] * pot.lin_residual(x, 1.0)
        reactions = -lam.reshape(-1, d)
    g, _ = pot.grad_hess(x, 1.0, need_hess=False)
    if pot.anchor is not None:  # report the physical residual, without the rigid-mode penalty
        C, c0, w = pot.anchor
        g = g - w * (C.T @ (C @ x - c0))
    res = float(np.max(np.abs(g[free]))) if free.size else 0.0
    jmin = float(np.min(fem.jdet(x)))
    if jmin <= 0 or not res <= tol:
        raise ForwardSolveError(
            f"forward simulation ended with residual {res:.3g} N (tolerance {tol:.3g} N), "
            f"min det F {jmin:.3g}", iterations=total_it, residual=res, load_fraction=1.0)
    secs = time.perf_counter() - t0
    log.info("forward solve: %d Newton iterations, %d load steps, residual %.2e N, %.3f s",
             total_it, steps, res, secs)
    return ForwardResult(x=x.reshape(n, d), iterations=total_it, load_steps=steps,
                         residual=res, tolerance=tol, seconds=secs, reactions=reactions)


@dataclass(frozen=True)
class Stability:
    """Whether a state is a stable equilibrium: the stiffness (energy Hessian, with the
    strings' load stiffness, the held points' penalty and a ``rigid_reference`` anchor's
    penalty) on the free dofs is positive definite.

    Attributes
    ----------
    stable : the Cholesky factorization of that matrix succeeded unshifted and its lowest
        eigenvalue is above 1e-10 of its mean |diagonal| (a free rigid motion or a mechanism,
        eigenvalue ~0, is not stable).
    lowest_eigenvalue : its lowest eigenvalue [N / unit] (NaN if ARPACK did not converge;
        inf without free dofs).
    scale : the mean |diagonal| of that matrix [N / unit], for ``lowest_eigenvalue / scale``.
    seconds : wall time.
    modes : (n, d, k) the eigenvectors of the k lowest eigenvalues (``n_modes``), lowest
        first, unit norm, zero on prescribed vertices (the directions a fabricated character
        would leave an unstable equilibrium in); None where the eigenvalues are not known or
        there are no free dofs.
    eigenvalues : (k,) those eigenvalues [N / unit] (empty where not known).
    """

    stable: bool
    lowest_eigenvalue: float
    scale: float
    seconds: float
    modes: np.ndarray | None = field(default=None, repr=False, compare=False)
    eigenvalues: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False,
                                    compare=False)

    @property
    def mode(self) -> np.ndarray | None:
        """(n, d) the eigenvector of ``lowest_eigenvalue`` (None if not known)."""
        return None if self.modes is None else self.modes[..., 0]


# A lowest eigenvalue at or below this share of the mean |diagonal| is a zero mode (a free
# rigid motion, a mechanism), not stiffness: round-off of the factorization is ~1e-16 of it.
_ZERO_MODE = 1e-10


def stability(fem: FemModel, loading: Loading, x: np.ndarray,
              rho: np.ndarray | None = None, *, n_modes: int = 1) -> Stability:
    """Stability of the state ``x`` (n, d) under ``loading``: prescribed vertices fixed,
    strings with their load stiffness, held points by the forward solver's penalty (1e3 x
    the mean stiffness diagonal; a finite penalty can only lower the eigenvalue, so it errs
    towards "unstable"), a ``rigid_reference`` anchor's penalty on the rigid modes. An
    equilibrium is stable when that stiffness on the free dofs is positive definite, so that
    a fabricated character held by its actuators stays there; at an unstable one it snaps
    to another state. The design problem (eq. 4) asks for equilibrium only: its optimum can
    be an unstable equilibrium (on a 4.3k-tet grampolo3d, stage 3's steps from the third on
    had lowest eigenvalues -0.05 to -1.0 N/mm against +0.2 for the next ones), which the
    forward re-simulation then misses.

    The lowest eigenvalue comes from ARPACK in shift-invert mode: about 0 with the unshifted
    factor when positive definite, else about -tau with the factor of the smallest positive
    definite shift K + tau I (:func:`~characterdesign.linalg.factor_positive_definite`);
    every eigenvalue is above -tau, so the nearest is the lowest. ``x`` is not checked for
    equilibrium. ``n_modes``: how many of the lowest eigenpairs to return (``modes``,
    ``eigenvalues``; at most the free dofs less one).

    Raises
    ------
    ValueError for ``x`` of the wrong shape or not finite, ``x`` with an inverted element,
        prescribed vertices that are not distinct integer indices of the mesh (as
        :func:`simulate`), or a ``rho`` of the wrong length.
    np.linalg.LinAlgError if no shift made the stiffness positive definite.
    """
    from scipy.sparse.linalg import ArpackError, LinearOperator, eigsh

    if isinstance(n_modes, bool) or not isinstance(n_modes, numbers.Integral) or n_modes < 1:
        raise ValueError(f"n_modes must be an integer >= 1, got {n_modes!r}")
    t0 = time.perf_counter()
    n, d = fem.mesh.n_vertices, fem.dim
    xa = np.asarray(x, dtype=float)
    if xa.shape != (n, d) or not np.all(np.isfinite(xa)):
        raise ValueError(f"x must be a finite ({n}, {d}) array, got shape {xa.shape}")
    if np.min(fem.jdet(xa.ravel())) <= 0:
        raise ValueError("x has inverted elements: its stiffness is not defined")
    pv = _prescribed_vertices(loading, n)
    rho = fem.rho_or_soft(rho)
    pot = _Potential(fem, loading, rho)
    free = np.setdiff1d(np.arange(n * d), dof_indices(pv, d).ravel())
    _, K = pot.grad_hess(xa.ravel(), 1.0)
    K = sp.csc_matrix(K[free][:, free])
    scale = float(np.mean(np.abs(K.diagonal()))) if free.size else 1.0
    if not free.size:
        return Stability(True, float("inf"), scale, time.perf_counter() - t0)
    try:
        solve, tau, _ = factor_positive_definite(K, max_tries=1)
    except np.linalg.LinAlgError:  # indefinite: the smallest shift that is not, from 1e-8
        solve, tau, _ = factor_positive_definite(K, start_shift=1e-8 * scale)
    op = LinearOperator(K.shape, matvec=lambda b: solve(np.asarray(b, dtype=float)),
                        dtype=float)
    k = int(min(n_modes, max(free.size - 1, 1)))
    modes, w = None, np.zeros(0)
    try:
        # ARPACK's start vector fixed: its default is random, and the eigenvectors of a
        # (near-)repeated eigenvalue, which stability rows are built from, would vary by run
        v0 = np.random.default_rng(0).standard_normal(free.size)
        w, V = eigsh(K, k=k, sigma=-tau, which="LM", OPinv=op, tol=1e-8, v0=v0)
        order = np.argsort(w)
        w, V = w[order], V[:, order]
        lowest = float(w[0])
        full = np.zeros((n * d, k))
        full[free] = V / np.linalg.norm(V, axis=0)
        modes = full.reshape(n, d, k)
    except ArpackError:  # no convergence (or ARPACK's other failures): not known
        lowest = float("nan")
    stable = tau == 0.0 and not lowest <= _ZERO_MODE * scale
    return Stability(bool(stable), lowest, scale, time.perf_counter() - t0, modes, w)
