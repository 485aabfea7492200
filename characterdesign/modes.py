"""Stability bounds: keep a design problem's equilibria stable.

Eq. 4 asks for equilibrium only, and its optimum can be an unstable equilibrium: on a 4.3k-tet
grampolo3d, stage 3's k_mat steps from the third on were saddles (lowest stiffness eigenvalues
-0.05 to -1.0 N/mm), which a fabricated figure would snap off
(:func:`characterdesign.forward.stability`). An equilibrium is stable when its stiffness K on
the free dofs (actuator points held) is positive definite. :class:`EigenvalueBound` adds

    lambda_min(K(x^i, rho)) >= margin        per pose i it names

as an equality row with a bounded slack (``lambda_min - s = 0, s >= margin``,
:class:`~characterdesign.problem.EigenRow`). The eigenpair is computed at every evaluation
(:class:`LowestEigenvalue`: CHOLMOD and ARPACK, 0.03-0.35 s on the bundled meshes); the row's
Jacobian v^T dK v is exact for a simple eigenvalue, its Hessian v^T d^2K v drops the
eigenvector's own derivative. K's derivatives along v are the energy's third and fourth
derivatives, from element kernels (:meth:`~characterdesign.fem.FemModel.mode_gradient_values`).

Conditions on fixed vectors instead (u^T K u >= margin for the unstable eigenvectors found, or
U^T K U >= margin I on their span) were tried first and did not hold: on that grampolo3d each
re-solve found a new unstable vector just outside the span (-0.195, -0.147, -0.099, -0.098,
-0.101 with 1-5 vectors, at E_d 24.4-24.5 throughout). A gray layout stiffens any few given
directions at almost no cost, and an out-of-span part of 1e-3 couples to stiffnesses of 1e4.
(Those conditions were removed.)
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from .problem import Block, ProblemError, Term

log = logging.getLogger(__name__)

__all__ = ["EigenvalueBound", "LowestEigenvalue", "extend_warm_start", "start_eigen_slacks"]


class LowestEigenvalue:
    """The lowest eigenpair of the stiffness on the free dofs at numbers, for an
    :class:`~characterdesign.problem.EigenRow`: ``prescribed`` vertices fixed, points
    ``W x`` held by the forward solver's penalty (as :func:`~characterdesign.forward.stability`
    holds them; pins between vertices). The last few results are cached (a solver evaluates
    the value, the Jacobian and the Hessian at one point)."""

    def __init__(self, fem, prescribed=None, held=None):
        self.fem = fem
        n = fem.mesh.n_vertices
        pv = np.asarray([] if prescribed is None else prescribed)
        if pv.size and (not np.issubdtype(pv.dtype, np.integer) or pv.ndim != 1
                        or pv.min() < 0 or pv.max() >= n or np.unique(pv).size != pv.size):
            raise ValueError(f"prescribed vertices must be distinct integer indices in "
                             f"[0, {n - 1}]")
        self.prescribed = pv.astype(np.int64)
        if held is not None and np.shape(held)[1] != n:
            raise ValueError(f"held-point weights must have {n} columns, got "
                             f"{np.shape(held)}")
        self.held = held  # (k, n) sparse weights of the held points, or None
        self._cache: dict = {}
        self.evaluations = 0
        self.failures = 0

    def _loading(self, X):
        from .forward import Loading

        pv = self.prescribed
        held = None if self.held is None else (self.held, self.held @ X)
        return Loading(prescribed_vertices=pv, prescribed_positions=X[pv] if pv.size else None,
                       held_points=held)

    def __call__(self, x, rho):
        from .forward import stability

        key = (np.asarray(x, dtype=float).tobytes(), np.asarray(rho, dtype=float).tobytes())
        hit = self._cache.get(key)
        if hit is None:
            n, d = self.fem.mesh.n_vertices, self.fem.dim
            X = np.asarray(x, dtype=float).reshape(n, d)
            try:
                st = stability(self.fem, self._loading(X), X, rho)
                hit = (float(st.lowest_eigenvalue),
                       None if st.mode is None else st.mode.ravel().copy())
            except (ValueError, np.linalg.LinAlgError) as exc:
                # a trial point with an inverted element or NaN, no definite shift: the
                # solver sees NaN and steps back (the inputs were checked when made)
                if not self.failures:
                    log.info("lowest eigenvalue not known at a trial point (%s)", exc)
                self.failures += 1
                hit = (float("nan"), None)
            self.evaluations += 1
            self._cache[key] = hit
            while len(self._cache) > 8:
                self._cache.pop(next(iter(self._cache)))
        return hit

    def elastic_gradient(self, x, rho, v) -> np.ndarray:
        """(n_dof + m,) v^T dK/d(x, rho) v at numbers (NaN where v is not known)."""
        v = np.asarray(v, dtype=float).ravel()
        if not np.all(np.isfinite(v)):
            return np.full(self.fem.n_dof + self.fem.mesh.n_cells, np.nan)
        return self.fem.mode_gradient(x, v, rho)


class EigenvalueBound(Term):
    """lambda_min(K(x^i, rho)) >= margin for the given poses (:class:`LowestEigenvalue`,
    one :class:`~characterdesign.problem.EigenRow` each), with the slacks as the block
    ``eigen_slack`` (s_i >= margin_i, started at the margin; :func:`start_eigen_slacks`)."""

    name = "eigenvalue_bound"

    def __init__(self, providers: dict, margins: dict, scales: dict):
        bad = [i for i in providers
               if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0]
        if bad:
            raise ProblemError(f"EigenvalueBound: poses are 0-based integers, got {bad!r}")
        self.providers = dict(providers)
        self.margins = {i: float(v) for i, v in margins.items()}
        self.scales = {i: float(v) for i, v in scales.items()}
        if not self.providers:
            raise ProblemError("EigenvalueBound needs at least one pose")
        for i in self.providers:
            if not (self.margins.get(i, 0) > 0 and self.scales.get(i, 0) > 0):
                raise ProblemError(f"EigenvalueBound: pose {i + 1} needs a margin and a scale "
                                   "> 0")

    @property
    def poses(self) -> list:
        return sorted(self.providers)

    def blocks(self, ctx) -> list[Block]:
        for i in self.poses:
            if not 0 <= i < ctx.n_poses:
                raise ProblemError(f"EigenvalueBound: pose {i + 1} of {ctx.n_poses}")
        mg = np.array([self.margins[i] for i in self.poses])
        return [Block("eigen_slack", len(mg), init=mg, lb=mg, ub=np.full(len(mg), np.inf),
                      scale=np.array([self.scales[i] for i in self.poses]))]

    def eigen_rows(self, ctx):
        from .problem import EigenRow

        idx = ctx.block_index("eigen_slack")
        return [EigenRow(pose=i, provider=self.providers[i], slack=int(idx[k]),
                         scale=self.scales[i], label=f"lowest eigenvalue of pose {i + 1}")
                for k, i in enumerate(self.poses)]

    def describe(self) -> dict:
        return {"term": "EigenvalueBound", "poses": self.poses,
                "margins": [self.margins[i] for i in self.poses]}


def start_eigen_slacks(prob, z: np.ndarray) -> np.ndarray:
    """``z`` with the eigen slacks at their rows' values (the lowest eigenvalues there,
    clipped to the margins). The eigen_slack block must be the problem's last variables."""
    if "eigen_slack" not in prob.blocks:
        raise ValueError("the problem has no eigen_slack block (no EigenvalueBound term)")
    off, blk = prob.blocks["eigen_slack"]
    if off + blk.size != prob.n_variables or prob.n_mode_rows != blk.size:
        raise ValueError("the eigen_slack block must be the problem's last variables and its "
                         "rows its last constraints (EigenvalueBound as the last term)")
    if not np.allclose(prob.var_scale[off:] * prob.row_scale[-blk.size:], 1.0):
        raise ValueError("the eigen rows' scales must be their slacks' scales")
    z = np.array(z, dtype=float, copy=True)
    z[off:] = 0.0
    g = prob.constraints(z)[-blk.size:]  # (lambda - 0) / scale: the slack's scaled value
    z[off:] = np.maximum(np.nan_to_num(g, nan=-np.inf), prob.lbz[off:])
    return z


def extend_warm_start(res, prob):
    """A SolveResult of a problem like ``prob`` without (or with fewer) eigenvalue rows, made
    a warm start of ``prob``: its point with the eigen slacks at their rows' values
    (:func:`start_eigen_slacks`), its multipliers with zeros for the eigenvalue rows, its bound
    multipliers with zeros for the slacks. ``res`` itself if the sizes match already."""
    if res.z.size == prob.n_variables and (res.multipliers is None
                                          or res.multipliers.size == prob.n_constraints):
        return res
    if "eigen_slack" not in prob.blocks:
        raise ValueError("the problem has no eigen_slack block (no EigenvalueBound term)")
    off, _ = prob.blocks["eigen_slack"]
    n_eq = prob.n_constraints - prob.n_mode_rows
    if res.z.size < off:
        raise ValueError(f"the warm start has {res.z.size} variables; the problem has {off} "
                         "before its eigen slacks")
    z = start_eigen_slacks(prob, np.concatenate([res.z[:off], np.zeros(prob.n_variables - off)]))
    mult = None
    if res.multipliers is not None:
        mult = np.zeros(prob.n_constraints)
        mult[:n_eq] = res.multipliers[:n_eq]
    bmult = None
    if res.bound_multipliers is not None:
        bmult = np.zeros(prob.n_variables)
        bmult[:off] = res.bound_multipliers[:off]
    return dataclasses.replace(res, z=z, multipliers=mult, bound_multipliers=bmult,
                               values=prob.unpack(z))
