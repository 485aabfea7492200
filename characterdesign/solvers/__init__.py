"""Solvers of the design problem: IPOPT (exact or Gauss-Newton Hessian) and the paper's
augmented Lagrangian method, all returning a :class:`~.result.SolveResult`."""

from .result import SolveResult

__all__ = ["SOLVERS", "SolveResult", "solve"]

SOLVERS = ("ipopt", "ipopt-gn", "alm")


def solve(problem, solver: str = "ipopt", **kwargs) -> SolveResult:
    """Solve with ``"ipopt"`` (exact Hessian), ``"ipopt-gn"`` (Gauss-Newton) or ``"alm"``."""
    if solver == "ipopt":
        from .ipopt import solve_ipopt
        return solve_ipopt(problem, hessian="exact", **kwargs)
    if solver == "ipopt-gn":
        from .ipopt import solve_ipopt
        return solve_ipopt(problem, hessian="gauss-newton", **kwargs)
    if solver == "alm":
        from .alm import solve_alm
        return solve_alm(problem, **kwargs)
    raise ValueError(f"unknown solver {solver!r}; use one of {', '.join(SOLVERS)}")
