"""Solvers of the design problem: IPOPT (exact or Gauss-Newton Hessian), the paper's
augmented Lagrangian method and a reduced-space L-BFGS-B baseline, all returning a
:class:`~.result.SolveResult`."""

import math
import numbers

import numpy as np

from .result import SolveResult, check_time_limit

__all__ = ["SOLVERS", "PIPELINE_SOLVERS", "SolveResult", "solve"]

SOLVERS = ("ipopt", "ipopt-gn", "ipopt-gn-exact", "alm", "lbfgsb")
# The solvers a model's [solver].name / [stageN].solver and the CLI's --solver may name
# (lbfgsb is a baseline for the solver comparison).
PIPELINE_SOLVERS = ("ipopt", "ipopt-gn", "ipopt-gn-exact", "alm")


def solve(problem, solver: str = "ipopt", **kwargs) -> SolveResult:
    """Solve with ``"ipopt"`` (exact Hessian), ``"ipopt-gn"`` (Gauss-Newton),
    ``"ipopt-gn-exact"`` (Gauss-Newton until near equilibrium, then exact), ``"alm"`` or
    ``"lbfgsb"`` (reduced space: forward solves, adjoint gradients, L-BFGS-B).

    Every solver takes ``tol`` (stationarity; constraints too unless ``constr_tol``),
    ``constr_tol`` (max scaled |g|), ``max_iter`` (iterations in total), ``time_limit``
    (wall-clock seconds: IPOPT's ``max_wall_time``, ALM's and L-BFGS-B's ``time_limit``; a
    solve it ends is not a success; ``inf``: this argument sets none), ``z0`` and
    ``warm_start``; ``None`` means the solver's default (no time limit). A start point ``z0`` or a
    ``warm_start`` result (not both) must have the problem's number of variables, the
    tolerances must be positive numbers and ``max_iter`` an integer >= 0 (ValueError
    otherwise, before the solver starts). The IPOPT variants raise ValueError for options
    IPOPT refuses or that contradict ``tol``, ``constr_tol`` or ``max_iter``
    (:func:`~.ipopt.solve_ipopt`), ALM and L-BFGS-B for their own settings out of range.
    What ``iterations`` counts differs per solver (see :class:`~.result.SolveResult`)."""
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; use one of {', '.join(SOLVERS)}")
    for key in ("tol", "max_iter", "constr_tol", "time_limit"):
        if key in kwargs and kwargs[key] is None:
            del kwargs[key]
    if "time_limit" in kwargs:
        tl = kwargs["time_limit"]
        check_time_limit(tl)
        if math.isinf(tl):
            del kwargs["time_limit"]  # no limit
        elif solver.startswith("ipopt"):
            del kwargs["time_limit"]
            opts = dict(kwargs.get("options") or {})
            if "max_wall_time" in opts and float(opts["max_wall_time"]) != float(tl):
                raise ValueError(f"time_limit={tl!r} and options['max_wall_time']="
                                 f"{opts['max_wall_time']!r} give IPOPT's wall time two "
                                 "values; give it once")
            opts["max_wall_time"] = float(tl)
            kwargs["options"] = opts
    for key in ("tol", "constr_tol"):
        v = kwargs.get(key)
        if v is not None and not (isinstance(v, numbers.Real) and not isinstance(v, bool)
                                  and math.isfinite(float(v)) and v > 0):
            raise ValueError(f"{key} must be a positive number, got {v!r}")
    it = kwargs.get("max_iter")
    if it is not None and (isinstance(it, bool) or not isinstance(it, numbers.Integral)
                           or it < 0):
        raise ValueError(f"max_iter must be an integer >= 0, got {it!r}")
    n = problem.n_variables
    z0 = kwargs.get("z0")
    if z0 is not None and kwargs.get("warm_start") is not None:
        raise ValueError("give z0 or warm_start, not both (a warm start starts at its own "
                         "point)")
    if z0 is not None and np.asarray(z0).size != n:
        raise ValueError(f"z0 has {np.asarray(z0).size} values; this problem has {n} "
                         "variables")
    if z0 is not None:
        bad = np.flatnonzero(~np.isfinite(np.asarray(z0, dtype=float).ravel()))
        if bad.size:
            raise ValueError(f"z0 has {bad.size} non-finite values (first at indices "
                             f"{bad[:5].tolist()})")
    warm = kwargs.get("warm_start")
    if warm is not None and getattr(warm, "z", None) is not None and warm.z.size != n:
        raise ValueError(f"warm_start is a solution of a problem with {warm.z.size} variables; "
                         f"this problem has {n}")
    if solver == "ipopt":
        from .ipopt import solve_ipopt
        return solve_ipopt(problem, hessian="exact", **kwargs)
    if solver == "ipopt-gn":
        from .ipopt import solve_ipopt
        return solve_ipopt(problem, hessian="gauss-newton", **kwargs)
    if solver == "ipopt-gn-exact":
        from .ipopt import solve_ipopt_gn_exact
        return solve_ipopt_gn_exact(problem, **kwargs)
    if solver == "alm":
        from .alm import solve_alm
        return solve_alm(problem, **kwargs)
    if solver == "lbfgsb":
        from .lbfgsb import solve_lbfgsb
        return solve_lbfgsb(problem, **kwargs)
    raise AssertionError(solver)  # pragma: no cover
