"""Regularizer terms of the design objective.

Regularizers are objective contributions. The problem multiplies every objective contribution
by 1 / L^2 (L the model size), so a regularizer returns its value times L^2: its weight then
acts on the dimensionless scale of E_d / L^2, whatever the model's unit.
"""

from __future__ import annotations

import copy

import casadi as ca
import numpy as np

from .problem import BuildContext, Contribution, ProblemError, Term

__all__ = ["SparseForces", "MaterialWeights", "BinaryPenalty", "SmoothMaterial", "SoftMaterial"]


class SparseForces(Term):
    """Group sparsity of candidate forces over all poses (eq. 7), smoothed at zero.

        R = k_sparse sum_j [ (sum_i ||q_j^i / F0||^2 + eps^2)^(1/alpha) - eps^(2/alpha) ]

    F0 is ``force_scale`` (default: the problem's force scale), so the forces enter
    dimensionless; one group per
    candidate collects its forces of every pose, so a candidate is off only if it is zero in
    all poses. eq. 7's derivative is unbounded at zero; the epsilon inside the power makes R
    twice differentiable with R(0) = 0, and the stage driver solves with decreasing eps
    (warm-started) so the final solution is that of the unsmoothed regularizer up to eps.

    Parameters
    ----------
    pins : the term holding the candidate forces (PinActuators, or CandidateStrings, whose
        ``components`` = 1 value per candidate and pose is its tension).
    weight : k_sparse (>= 0).
    alpha : exponent, > 2 (the paper's alpha; 1/alpha < 1/2 makes R concave in ||q||).
    eps : smoothing, relative to F0.
    force_scale : F0 [N]; None = the FEM model's force scale (what stage 1 uses).
    """

    name = "sparse_forces"

    def __init__(self, pins, weight: float, *, alpha: float = 4.0, eps: float = 1e-3,
                 force_scale: float | None = None):
        if not np.isfinite(weight) or weight < 0:
            raise ProblemError(f"k_sparse must be finite and >= 0, got {weight!r}")
        if not alpha > 2:
            raise ProblemError(f"alpha must be > 2 (eq. 6-7), got {alpha!r}")
        if not eps > 0:
            raise ProblemError(f"eps must be > 0, got {eps!r}")
        if force_scale is not None and not (np.isfinite(force_scale) and force_scale > 0):
            raise ProblemError(f"force_scale must be finite and > 0, got {force_scale!r}")
        self.force_scale = None if force_scale is None else float(force_scale)
        self.pins = pins
        self.weight = float(weight)
        self.alpha = float(alpha)
        self.eps = float(eps)

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        na = self.pins.n_pins(ctx.mesh.n_vertices)
        # Values per candidate and pose: a force vector (pins) or a tension (strings).
        d, npz = getattr(self.pins, "components", ctx.dim), ctx.n_poses
        F0 = ctx.fem.force_scale if self.force_scale is None else self.force_scale
        L2 = ctx.mesh.bbox_size ** 2
        idx = np.concatenate([self.pins.force_index(ctx, i) for i in range(npz)])
        v = ca.SX.sym("q", idx.size)
        Q = ca.reshape(v, d * na, npz)  # column i: pose i, pin-major
        sq = ca.sum2(Q**2)  # (d * na, 1)
        group = ca.sum1(ca.reshape(sq, d, na)) / F0**2  # (1, na)
        e2 = self.eps**2
        r = ca.sum2((group + e2) ** (1.0 / self.alpha) - e2 ** (1.0 / self.alpha))
        return [Contribution(kind="objective", variables=idx,
                             function=ca.Function("R_sparse", [v], [L2 * self.weight * r]),
                             label="R_sparse")]

    def describe(self) -> dict:
        return {"term": "SparseForces", "k_sparse": self.weight, "alpha": self.alpha,
                "eps": self.eps, "force_scale": self.force_scale}


class MaterialWeights(Term):
    """Per-element material weights rho in [0, 1] as variables (eq. 15; 1 = stiff).

    The bounds are enforced by the solver (never by clipping afterwards).

    Parameters
    ----------
    init : (m,) or scalar initial rho.
    """

    name = "material_weights"

    def __init__(self, init=0.05):
        self.init = init

    def blocks(self, ctx):
        from .problem import Block

        m = ctx.mesh.n_cells
        init = np.broadcast_to(np.asarray(self.init, dtype=float), (m,)).copy()
        if np.any(init < 0) or np.any(init > 1) or not np.all(np.isfinite(init)):
            raise ProblemError("initial material weights must lie in [0, 1]")
        return [Block("rho", m, init=init, lb=np.zeros(m), ub=np.ones(m), scale=1.0)]

    def describe(self) -> dict:
        return {"term": "MaterialWeights"}


class _RhoRegularizer(Term):
    """Base of the material regularizers: weight / m x sum over elements, times L^2."""

    label = "R"

    def __init__(self, weight: float, *, parameter: str | None = None):
        """``parameter``: make the weight a problem parameter of this name (its value at build
        time is ``weight``), so :meth:`~characterdesign.problem.DesignProblem.with_parameters`
        changes it without a new build (stage 3's k_mat continuation)."""
        if not np.isfinite(weight) or weight < 0:
            raise ProblemError(f"{self.label} weight must be finite and >= 0, got {weight!r}")
        if parameter is not None and (not isinstance(parameter, str) or not parameter):
            raise ProblemError(f"{self.label}: parameter must be a non-empty name, "
                               f"got {parameter!r}")
        self.weight = float(weight)
        self.parameter = parameter

    def parameters(self) -> dict[str, float]:
        return {self.parameter: self.weight} if self.parameter is not None else {}

    def with_parameters(self, values: dict[str, float]) -> "_RhoRegularizer":
        if self.parameter is None or self.parameter not in values:
            return self
        value = float(values[self.parameter])
        if not (np.isfinite(value) and value >= 0):
            raise ProblemError(f"{self.label} weight must be finite and >= 0, got {value!r}")
        out = copy.copy(self)
        out.weight = value
        return out

    def expression(self, rho: ca.SX, ctx: BuildContext) -> ca.SX:  # pragma: no cover
        """The regularizer's sum over elements (subclasses define it)."""
        raise TypeError(f"{type(self).__name__} does not define its expression")

    def hessian(self, ctx: BuildContext):
        """The constant Hessian of :meth:`expression` (a scipy sparse matrix) if it is
        quadratic and cheap to write down, else None (the build differentiates it)."""
        return None

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        if not ctx.has_block("rho"):
            raise ProblemError(f"{self.label} needs the material weights (MaterialWeights term)")
        m = ctx.mesh.n_cells
        v = ca.SX.sym("rho", m)
        L2 = ctx.mesh.bbox_size ** 2
        # with a parameter, the weight multiplies the contribution in the build
        weight = 1.0 if self.parameter is not None else self.weight
        scale = L2 * weight / m
        e = scale * self.expression(v, ctx)
        # A given Hessian at weight 0 would keep its pattern (structural zeros that casadi's
        # differentiation of 0 drops): only for a nonzero weight.
        H = self.hessian(ctx) if scale != 0 else None
        return [Contribution(kind="objective", variables=ctx.block_index("rho"),
                             function=ca.Function(self.label, [v], [e]), label=self.label,
                             parameter=self.parameter,
                             hessian=None if H is None else scale * H)]

    def describe(self) -> dict:
        out = {"term": type(self).__name__, "weight": self.weight}
        if self.parameter is not None:
            out["parameter"] = self.parameter
        return out


class BinaryPenalty(_RhoRegularizer):
    """Eq. 16: R_mat = k_mat / m sum_e rho_e (1 - rho_e) (drives rho to 0 or 1)."""

    label = "R_mat"

    def expression(self, rho, ctx):
        return ca.sum1(rho * (1 - rho))


class SmoothMaterial(_RhoRegularizer):
    """Eq. 17: R_smooth = k_smooth / m sum_j (rho_j - mean_{k in T_j} rho_k)^2 over the
    elements T_j sharing a facet with j (discourages small islands)."""

    label = "R_smooth"

    @staticmethod
    def _operator(ctx):
        """M: (M rho)_j = rho_j - the mean of rho over j's facet neighbours."""
        import scipy.sparse as sp

        A = ctx.mesh.adjacency
        deg = np.asarray(A.sum(axis=1)).ravel()
        return sp.identity(A.shape[0], format="csr") - sp.diags(1.0 / np.maximum(deg, 1)) @ A

    def expression(self, rho, ctx):
        from .fem import sparse_dm

        r = ca.mtimes(sparse_dm(self._operator(ctx)), rho)
        return ca.sumsqr(r)

    def hessian(self, ctx):
        # 2 M^T M, written down: casadi's SX Hessian of ||M rho||^2 took ~0.5 s on
        # questionmark3d (4,836 elements), the contribution's differentiation 1.0 s.
        M = self._operator(ctx)
        return 2.0 * (M.T @ M).tocsc()


class SoftMaterial(_RhoRegularizer):
    """Eq. 18: R_soft = k_soft / m sum_e rho_e^2 (prefers the soft material, rho = 0)."""

    label = "R_soft"

    def expression(self, rho, ctx):
        return ca.sumsqr(rho)
