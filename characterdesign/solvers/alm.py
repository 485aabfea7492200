"""The paper's own solver (section 4.2): an augmented Lagrangian method.

For fixed multipliers lambda and penalty mu, the augmented objective (eq. 5)

    Lambda(z) = f(z) - lambda . g(z) + mu / 2 ||g(z)||^2

is minimized over the box lbz <= z <= ubz by projected Newton-Raphson with an Armijo line
search: variables at a bound whose gradient pushes outward are held fixed (the gradient
projection idea of Nocedal & Wright, ch. 16.7), the Newton matrix

    H = hess f + sum_k (mu g_k - lambda_k) hess g_k + mu J^T J

is shifted by tau I until the Newton step is a descent direction, and the step is projected
onto the box. After each inner minimization, lambda <- lambda - mu g if max |g| fell below
``decrease`` times its value at the previous update (the paper's "sufficient decrease"),
otherwise mu grows by ``mu_factor``. The
method stops when the projected gradient of Lambda and the constraints are below their
tolerances, the same tolerances IPOPT gets, on the same scaled problem.
"""

from __future__ import annotations

import logging
import math
import numbers
import time

import numpy as np
import scipy.sparse as sp

from ..linalg import factor_positive_definite
from .result import SolveResult, check_time_limit

log = logging.getLogger(__name__)

__all__ = ["solve_alm"]

G_ROUNDOFF = 1e-14  # absolute round-off of the scaled constraint values


def _sym_from_upper(H: sp.spmatrix) -> sp.csc_matrix:
    H = sp.csc_matrix(H)
    return (H + H.T - sp.diags(H.diagonal())).tocsc()


def _projected_gradient(z, grad, lb, ub) -> float:
    return float(np.max(np.abs(np.clip(z - grad, lb, ub) - z))) if z.size else 0.0


def _least_squares_multipliers(gf, J, z, lb, ub):
    """The multipliers that best fit grad f = J^T lambda on the variables off their bounds
    (normal equations J_F J_F^T lambda = J_F grad_F; None if that matrix cannot be
    factorized)."""
    free = np.flatnonzero((z > lb + 1e-12) & (z < ub - 1e-12))
    A = sp.csr_matrix(J)[:, free]
    try:
        solve, _, _ = factor_positive_definite((A @ A.T).tocsc(), max_tries=3,
                                               initial_shift=1e-12)
    except np.linalg.LinAlgError:
        return None
    lam = solve(A @ gf[free])
    return lam if np.all(np.isfinite(lam)) else None


def _check_settings(*, mu0, mu_factor, mu_max, decrease) -> None:
    """ValueError naming the first penalty setting out of its range."""
    def real(v):
        return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)

    if not (real(mu0) and mu0 > 0):
        raise ValueError(f"mu0 must be a finite number > 0, got {mu0!r}")
    if not (real(mu_factor) and mu_factor >= 1):
        raise ValueError(f"mu_factor must be a finite number >= 1, got {mu_factor!r}")
    if not (real(mu_max) and mu_max >= mu0):
        raise ValueError(f"mu_max must be a finite number >= mu0 ({mu0!r}), got {mu_max!r}")
    if not (real(decrease) and 0 < decrease < 1):
        raise ValueError(f"decrease must be a number in (0, 1), got {decrease!r}")


def solve_alm(problem, *, z0: np.ndarray | None = None, warm_start=None, tol: float = 1e-9,
              constr_tol: float | None = None, mu0: float = 10.0, mu_factor: float = 10.0,
              mu_max: float = 1e6, decrease: float = 0.25, max_outer: int = 60,
              max_inner: int = 200,
              max_iter: int = 2000, hessian: str = "exact",
              history: list | None = None, time_limit: float | None = None) -> SolveResult:
    """Solve ``problem`` with the augmented Lagrangian method of section 4.2.

    Parameters
    ----------
    problem : DesignProblem
    z0, warm_start : initial point (scaled) or a previous result (point and multipliers).
    tol : tolerance on the projected gradient of the Lagrangian (scaled NLP), met with the
        multiplier estimate lambda - mu g or, at a feasible point, with the least-squares
        multipliers of the variables off their bounds (which carry no mu-amplified
        round-off; the status then names them and gives the first estimate's value and its
        round-off floor mu ||J||_1 1e-14). Success means this test and ``constr_tol`` were
        met, as for IPOPT.
    constr_tol : tolerance on max |g| (scaled); default ``tol``.
    mu0, mu_factor, mu_max : penalty weight schedule (0 < mu0 <= mu_max, finite;
        mu_factor >= 1).
    decrease : the multipliers are updated when max |g| fell below ``decrease`` times its
        value at the last update ("sufficient decrease"); otherwise mu grows by mu_factor.
        In (0, 1).
    max_outer, max_inner, max_iter : iteration limits (outer updates, Newton steps per inner
        minimization, Newton steps in total).
    hessian : ``"exact"`` or ``"gauss-newton"`` (drops sum_k (mu g_k - lambda_k) hess g_k).
    time_limit : wall-clock seconds (None: no limit); checked before each Newton step, so a
        solve ends at most one step after it (status "time limit reached", not a success
        unless that point meets the tolerances).
    history : optional list that receives the per-iteration records as they are made (the
        same records as ``SolveResult.history``), so a caller that interrupts the solve keeps
        them. Each record: iteration, outer, time [s since start], objective, residual
        (max |g|), stationarity (projected gradient of Lambda, i.e. of the Lagrangian with the
        multiplier estimate lambda - mu g; in the last record of a solve that converged with
        the least-squares multipliers, with those), mu.

    Returns
    -------
    SolveResult
        Named ``"alm"`` (``"alm-gn"`` with ``hessian="gauss-newton"``); ``iterations`` counts
        the projected Newton steps of all inner minimizations together.

    Raises
    ------
    ValueError
        If a setting is out of its range (see above), before anything is evaluated, or if
        the start has non-finite objective or constraints.
    """
    if hessian not in ("exact", "gauss-newton"):
        raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    _check_settings(mu0=mu0, mu_factor=mu_factor, mu_max=mu_max, decrease=decrease)
    check_time_limit(time_limit)
    timed_out = False
    ctol = tol if constr_tol is None else constr_tol
    fns = problem.functions
    lb, ub = problem.lbz, problem.ubz
    z = np.array(problem.z0 if z0 is None else z0, dtype=float)
    lam = np.zeros(problem.n_constraints)
    if warm_start is not None:
        z = np.array(warm_start.z, dtype=float)
        if warm_start.multipliers is not None:
            lam = -np.asarray(warm_start.multipliers, dtype=float)  # IPOPT sign convention
    z = np.clip(z, lb, ub)
    mu = mu0
    t0 = time.perf_counter()
    history = [] if history is None else history
    total_it = 0
    n_fact = 0
    hess_fn = fns["hess_lag"] if hessian == "exact" else fns["hess_lag_gn"]

    def evaluate(zz):
        f, gf = fns["grad_f"](zz)
        g, J = fns["jac_g"](zz)
        return float(f), np.asarray(gf).ravel(), np.asarray(g).ravel(), J.sparse()

    def merit(zz, lam_, mu_):
        f = float(fns["f"](zz))
        g = np.asarray(fns["g"](zz)).ravel()
        if not (np.isfinite(f) and np.all(np.isfinite(g))):
            return np.inf
        return f - lam_ @ g + 0.5 * mu_ * (g @ g)

    f, gf, g, J = evaluate(z)
    if not (np.isfinite(f) and np.all(np.isfinite(g))):
        raise ValueError("the initial point has non-finite objective or constraints "
                         "(inverted elements?)")
    omega = 1e-2  # inner tolerance on the projected gradient, tightened to tol
    # The first outer step always updates the multipliers: measured against the start's
    # residual, a feasible start (an equilibrium: the pipeline's default) made every step
    # miss "sufficient decrease", so mu grew to mu_max, whose round-off floor is above the
    # tolerance (bar2d: not converged after 116 iterations at the optimum).
    c_prev = np.inf
    status = "maximum outer iterations reached"
    success = False
    z_recorded = None
    outer = 0
    for outer in range(max_outer):
        # ---------------- inner: minimize Lambda(z; lam, mu) over the box
        for inner in range(max_inner):
            grad = gf - J.T @ lam + mu * (J.T @ g)
            pg = np.clip(z - grad, lb, ub) - z
            pg_norm = float(np.max(np.abs(pg))) if pg.size else 0.0
            cviol = float(np.max(np.abs(g))) if g.size else 0.0
            if z is not z_recorded:  # an outer update starts at the last inner point: once
                history.append({"iteration": total_it, "outer": outer, "objective": f,
                                "residual": cviol, "stationarity": pg_norm, "mu": mu,
                                "time": time.perf_counter() - t0})
                z_recorded = z
            if pg_norm <= max(omega, tol) or total_it >= max_iter:
                break
            if time_limit is not None and time.perf_counter() - t0 >= time_limit:
                timed_out = True
                break
            total_it += 1
            at_lb = (z <= lb + 1e-12) & (grad > 0)
            at_ub = (z >= ub - 1e-12) & (grad < 0)
            free = np.flatnonzero(~(at_lb | at_ub))
            H = _sym_from_upper(hess_fn(z, 1.0, mu * g - lam).sparse()) + mu * (J.T @ J)
            Hff = H[free][:, free].tocsc()
            gfree = grad[free]
            try:
                solve, tau, nf = factor_positive_definite(Hff)
            except np.linalg.LinAlgError:
                status = "Newton matrix could not be made positive definite"
                break
            n_fact += nf
            step = -solve(gfree)
            dz = np.zeros_like(z)
            dz[free] = step
            m0 = f - lam @ g + 0.5 * mu * (g @ g)
            alpha = 1.0
            accepted = False
            while alpha > 1e-14:
                zt = np.clip(z + alpha * dz, lb, ub)
                mt = merit(zt, lam, mu)
                # Near the solution merit differences fall below round-off: accept a full
                # Newton step whose merit change is within that noise.
                noise = 1e-14 * max(1.0, abs(m0)) if alpha == 1.0 else 0.0
                if mt <= m0 + 1e-4 * grad @ (zt - z) + noise:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                status = "line search failed"
                break
            stalled = (np.max(np.abs(zt - z)) <= 1e-15 * max(1.0, float(np.max(np.abs(z))))
                       or (m0 - mt <= 1e-15 * max(1.0, abs(m0)) and pg_norm <= 100 * tol))
            z = zt
            f, gf, g, J = evaluate(z)
            if stalled:
                break
        cviol = float(np.max(np.abs(g))) if g.size else 0.0
        grad_L = gf - J.T @ (lam - mu * g)
        pgL = _projected_gradient(z, grad_L, lb, ub)
        log.debug("ALM outer %d: mu %.3g, |g| %.3e, |pg| %.3e, f %.6g", outer, mu, cviol, pgL, f)
        # Round-off floor of the projected gradient: mu J^T g with g known to ~1e-14 (a sum of
        # O(1) scaled element forces). A tolerance below it cannot be met by any iteration.
        jnorm = float(abs(J).sum(axis=0).max()) if J.nnz else 0.0
        floor = mu * jnorm * G_ROUNDOFF
        if cviol <= ctol and pgL <= tol:
            lam = lam - mu * g
            status, success = f"stationarity {pgL:.2e}", True
            break
        if cviol <= ctol:
            # Feasible, but lambda - mu g carries g's round-off times mu (floor: mu ||J||_1
            # 1e-14). The least-squares multipliers of the free variables do not:
            # questionmark2d's clamps ended at mu 1e5 with |pg| 1.2-2.4e-7 (floor 1.5e-7) for
            # 47 outer steps.
            lam_ls = _least_squares_multipliers(gf, J, z, lb, ub)
            if lam_ls is not None:
                pg_ls = _projected_gradient(z, gf - J.T @ lam_ls, lb, ub)
                if pg_ls <= tol:
                    lam = lam_ls
                    status, success = (f"stationarity {pg_ls:.2e} with least-squares "
                                       f"multipliers; {pgL:.2e} with lambda - mu g, floor "
                                       f"{floor:.2e}"), True
                    pgL = pg_ls
                    break
        if total_it >= max_iter:
            status = "maximum Newton iterations reached"
            break
        if timed_out:
            status = f"time limit reached ({time_limit:g} s)"
            break
        if status in ("line search failed", "Newton matrix could not be made positive definite"):
            if mu >= mu_max:
                break
            mu = min(mu * mu_factor, mu_max)
            status = "maximum outer iterations reached"
            continue
        if cviol <= decrease * c_prev or cviol <= ctol or mu >= mu_max:
            # Sufficient decrease of the constraints (or mu at its cap, where only the
            # multipliers can make progress): first-order multiplier update.
            lam = lam - mu * g
            c_prev = cviol
        else:
            mu = min(mu * mu_factor, mu_max)
        omega = max(0.1 * omega, tol)
    if z is not z_recorded:  # the final point (the last Newton step ended the inner loop)
        lam_est = lam if success else lam - mu * g
        grad_L = gf - J.T @ lam_est
        pg_end = _projected_gradient(z, grad_L, lb, ub)
        history.append({"iteration": total_it, "outer": outer, "objective": f,
                        "residual": float(np.max(np.abs(g))) if g.size else 0.0,
                        "stationarity": pg_end, "mu": mu, "time": time.perf_counter() - t0})
    elif success and history:  # converged at the recorded point: its stationarity is the met one
        history[-1]["stationarity"] = pgL
    secs = time.perf_counter() - t0
    res = SolveResult(
        solver="alm" if hessian == "exact" else "alm-gn", z=z, values=problem.unpack(z),
        objective=f, distance=problem.distance_objective(z),
        max_residual=problem.max_residual(z), success=success, status=status,
        iterations=total_it, seconds=secs, factorizations=n_fact, history=history,
        multipliers=-lam)
    (log.info if success else log.warning)(res.summary())
    return res
