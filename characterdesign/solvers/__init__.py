"""Solvers of the design problem: IPOPT (exact or Gauss-Newton Hessian), the paper's
augmented Lagrangian method and a reduced-space L-BFGS-B baseline, all returning a
:class:`~.result.SolveResult`."""

from .result import SolveResult

__all__ = ["SOLVERS", "PIPELINE_SOLVERS", "SolveResult", "solve"]

SOLVERS = ("ipopt", "ipopt-gn", "ipopt-gn-exact", "alm", "lbfgsb")
# The solvers a model's [solver].name / [stageN].solver and the CLI's --solver may name
# (lbfgsb is a baseline for the solver comparison).
PIPELINE_SOLVERS = ("ipopt", "ipopt-gn", "ipopt-gn-exact", "alm")


def solve(problem, solver: str = "ipopt", **kwargs) -> SolveResult:
    """Solve with ``"ipopt"`` (exact Hessian), ``"ipopt-gn"`` (Gauss-Newton),
    ``"ipopt-gn-exact"`` (Gauss-Newton until near equilibrium, then exact), ``"alm"`` or
    ``"lbfgsb"`` (reduced space: forward solves, adjoint gradients, L-BFGS-B)."""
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
    raise ValueError(f"unknown solver {solver!r}; use one of {', '.join(SOLVERS)}")
