"""IPOPT (through casadi ``nlpsol``) on a design problem, with the problem's exact sparse
Jacobian and either its exact Lagrangian Hessian or a Gauss-Newton Hessian."""

from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from .result import SolveResult

log = logging.getLogger(__name__)

__all__ = ["solve_ipopt", "IPOPT_DEFAULTS"]


# A solve that runs longer than this logs its iteration, objective and residual every
# PROGRESS_SECONDS (INFO), so the CLI's progress does not freeze during a long sub-solve.
PROGRESS_SECONDS = 10.0


class _IterationClock(ca.Callback):
    """IPOPT iteration callback: notes the wall time of every iteration (for the per-iteration
    history; IPOPT's own statistics have no per-iteration times) and logs progress every
    ``PROGRESS_SECONDS``."""

    def __init__(self, nx: int, ng: int, t0: float):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.t0 = nx, ng, t0
        self.times: list[float] = []
        self.last_note = 0.0
        self.construct("iteration_clock", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        now = time.perf_counter() - self.t0
        self.times.append(now)
        if now - self.last_note >= PROGRESS_SECONDS:  # a long solve shows that it moves
            self.last_note = now
            names = ca.nlpsol_out()
            f = float(arg[names.index("f")])
            g = np.asarray(arg[names.index("g")]).ravel()
            log.info("ipopt iteration %d: objective %.6g, max residual %.2e, %.0f s",
                     len(self.times) - 1, f, float(np.max(np.abs(g))) if g.size else 0.0, now)
        return [0]

IPOPT_DEFAULTS = {
    "tol": 1e-9,
    "constr_viol_tol": 1e-9,
    "dual_inf_tol": 1e-9,
    "acceptable_iter": 0,
    "max_iter": 500,
    "mu_strategy": "adaptive",
    "linear_solver": "mumps",
    "mumps_pivot_order": 5,
    "nlp_scaling_method": "none",
    "bound_relax_factor": 0.0,  # bounds hold exactly (tensions >= 0, 0 <= rho <= 1)
    "print_level": 0,
    "sb": "yes",
}


def solve_ipopt(problem, *, hessian: str = "exact", z0: np.ndarray | None = None,
                warm_start=None, tol: float | None = None, max_iter: int | None = None,
                options: dict | None = None) -> SolveResult:
    """Solve ``problem`` with IPOPT.

    Parameters
    ----------
    problem : DesignProblem
    hessian : ``"exact"`` (Lagrangian Hessian with constraint curvature) or
        ``"gauss-newton"`` (objective and regularizer curvature only).
    z0 : scaled initial point (default ``problem.z0``).
    warm_start : a previous SolveResult of a problem with the same variables: its point and
        multipliers are used with IPOPT's warm-start options.
    tol : overall tolerance on the scaled NLP (stationarity and constraint violation).
    max_iter : iteration limit.
    options : further IPOPT options (override the defaults).
    """
    if hessian not in ("exact", "gauss-newton"):
        raise ValueError(f"hessian must be 'exact' or 'gauss-newton', got {hessian!r}")
    fns = problem.functions
    zs, f, g = fns["symbols"]
    ipopt = dict(IPOPT_DEFAULTS)
    if tol is not None:
        ipopt.update(tol=tol, constr_viol_tol=tol, dual_inf_tol=tol)
    if max_iter is not None:
        ipopt["max_iter"] = int(max_iter)
    args = {"lbx": problem.lbz, "ubx": problem.ubz, "lbg": 0.0, "ubg": 0.0}
    if warm_start is not None:
        args["x0"] = warm_start.z
        if warm_start.multipliers is not None:
            args["lam_g0"] = warm_start.multipliers
        if warm_start.bound_multipliers is not None:
            args["lam_x0"] = warm_start.bound_multipliers
        ipopt.update(warm_start_init_point="yes", warm_start_bound_push=1e-9,
                     warm_start_mult_bound_push=1e-9, mu_init=1e-6)
    else:
        args["x0"] = problem.z0 if z0 is None else z0
    if options:
        ipopt.update(options)
    hess = fns["ipopt_hess_lag"] if hessian == "exact" else fns["ipopt_hess_lag_gn"]
    opts = {
        "ipopt": ipopt,
        "print_time": False,
        "grad_f": fns["ipopt_grad_f"],
        "jac_g": fns["ipopt_jac_g"],
        "hess_lag": hess,
        "error_on_fail": False,
        "show_eval_warnings": False,
    }
    t0 = time.perf_counter()
    clock = _IterationClock(problem.n_variables, problem.n_constraints, t0)
    opts["iteration_callback"] = clock
    solver = ca.nlpsol("design", "ipopt", {"x": zs, "f": f, "g": g}, opts)
    sol = solver(**args)
    secs = time.perf_counter() - t0
    stats = solver.stats()
    z = np.asarray(sol["x"]).ravel()
    it = stats.get("iterations", {})
    history = []
    for k in range(len(it.get("obj", []))):
        # time: wall seconds since the start (nlpsol creation included) at the end of the
        # iteration; stationarity: IPOPT's dual infeasibility of the scaled NLP.
        history.append({"iteration": k,
                        "time": clock.times[k] if k < len(clock.times) else secs,
                        "objective": float(it["obj"][k]),
                        "residual": float(it["inf_pr"][k]),
                        "stationarity": float(it["inf_du"][k])})
    name = "ipopt" if hessian == "exact" else "ipopt-gn"
    res = SolveResult(
        solver=name, z=z, values=problem.unpack(z), objective=float(sol["f"]),
        distance=problem.distance_objective(z), max_residual=problem.max_residual(z),
        success=bool(stats.get("success", False)), status=str(stats.get("return_status")),
        iterations=int(stats.get("iter_count", len(history))), seconds=secs,
        factorizations=None, history=history,
        multipliers=np.asarray(sol["lam_g"]).ravel(),
        bound_multipliers=np.asarray(sol["lam_x"]).ravel())
    (log.info if res.success else log.warning)(res.summary())
    return res
