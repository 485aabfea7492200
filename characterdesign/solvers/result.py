"""The result type shared by every solver (same problem in, same result out)."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SolveResult", "check_time_limit"]


def check_time_limit(time_limit) -> None:
    """ValueError unless ``time_limit`` is None or a number of seconds > 0 (inf: no limit);
    the one check of every solver's ``time_limit``."""
    if time_limit is not None and (isinstance(time_limit, bool)
                                   or not isinstance(time_limit, numbers.Real)
                                   or math.isnan(time_limit) or time_limit <= 0):
        raise ValueError(f"time_limit must be a number of seconds > 0 (or None: no limit), "
                         f"got {time_limit!r}")


@dataclass(frozen=True, eq=False)
class SolveResult:
    """Outcome of solving a :class:`~characterdesign.problem.DesignProblem`.

    Attributes
    ----------
    solver : the result's name: ``"ipopt"``, ``"ipopt-gn"``, ``"ipopt-gn-exact"``,
        ``"alm"``, ``"alm-gn"`` or ``"lbfgsb"``. ``"alm-gn"`` is not a name
        :func:`~characterdesign.solvers.solve` takes: it is the result of
        ``solve(problem, "alm", hessian="gauss-newton")``.
    z : (n_variables,) scaled NLP solution; ``values`` holds it unpacked in physical units
        (``"x"`` (n_poses, n, d) [model unit] and every variable block).
    objective : scaled NLP objective at ``z`` (E_d / L^2 plus regularizers).
    distance : eq. 3's E_d alone [model unit^2].
    max_residual : largest scaled constraint residual at ``z`` (equilibrium rows relative to
        the force scale, clamp rows relative to the model size); NaN where the constraints
        have no finite value (an inverted element).
    success : True if the solver met its tolerances.
    status : the solver's own status text.
    iterations : what each solver counts as an iteration: IPOPT's iterations (ipopt-gn-exact:
        of its solves together); ALM's projected Newton steps of all inner minimizations
        together (the outer multiplier updates are not counted); L-BFGS-B's iterations
        (scipy's ``nit``), each with one or more forward solves of the state in its line
        search. 0 if the solver stopped at the start.
    factorizations : KKT / Newton-matrix factorizations where known, else None.
    seconds : wall time of the solve.
    history : one record per iterate (the start included), every solver's with ``iteration``,
        ``time`` [s since the solve started], ``objective``, ``residual`` (max scaled |g|)
        and ``stationarity`` (scaled); IPOPT's also ``regularization``, ALM's ``outer`` and
        ``mu``, L-BFGS-B's ``evaluations``, ``newton`` and ``forward_failures``. Empty if
        IPOPT stopped before its first iterate (e.g. Invalid_Number_Detected at a start
        with an inverted element) or L-BFGS-B's first forward solve failed.
    multipliers : (n_constraints,) constraint multipliers in IPOPT's convention
        (L = f + lam . g), for warm starts.
    bound_multipliers : (n_variables,) multipliers of the bounds lbz <= z <= ubz in IPOPT's
        convention (its lam_x: grad f + J^T multipliers + bound_multipliers = 0 at a
        solution; negative at an active lower bound, positive at an active upper one, 0 off
        the bounds), for IPOPT's warm starts. IPOPT's results only (None for the others).
    """

    solver: str
    z: np.ndarray
    values: dict
    objective: float
    distance: float
    max_residual: float
    success: bool
    status: str
    iterations: int
    seconds: float
    factorizations: int | None = None
    history: list = field(default_factory=list)
    multipliers: np.ndarray | None = None
    bound_multipliers: np.ndarray | None = None

    @property
    def x(self) -> np.ndarray:
        """(n_poses, n, d) equilibrium positions [model unit]."""
        return self.values["x"]

    def to_dict(self, *, history: bool = False) -> dict:
        """The scalar fields as JSON-ready Python values (``name`` for ``solver``; a
        non-finite number is None), with ``history`` on request; the arrays (z, values,
        multipliers) are left out."""
        def num(v):  # JSON has no NaN or infinity: null
            return float(v) if np.isfinite(v) else None

        d = {"name": self.solver, "status": self.status, "success": bool(self.success),
             "iterations": int(self.iterations),
             "factorizations": None if self.factorizations is None else int(self.factorizations),
             "seconds": float(self.seconds), "objective": num(self.objective),
             "distance": num(self.distance), "max_residual": num(self.max_residual)}
        if history:
            d["history"] = [{k: (num(v) if isinstance(v, (float, np.floating)) else
                                 int(v) if isinstance(v, (int, np.integer)) else v)
                             for k, v in h.items()} for h in self.history]
        return d

    def summary(self) -> str:
        ok = "converged" if self.success else "NOT CONVERGED"
        return (f"{self.solver}: {ok} ({self.status}), {self.iterations} iterations, "
                f"objective {self.objective:.6g}, max residual {self.max_residual:.2e}, "
                f"{self.seconds:.2f} s")
