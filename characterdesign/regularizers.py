"""Regularizer terms of the design objective.

Regularizers are objective contributions. The problem multiplies every objective contribution
by 1 / L^2 (L the model size), so a regularizer returns its value times L^2: its weight then
acts on the dimensionless scale of E_d / L^2, whatever the model's unit.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .problem import BuildContext, Contribution, ProblemError, Term

__all__ = ["SparseForces"]


class SparseForces(Term):
    """Group sparsity of candidate forces over all poses (eq. 7), smoothed at zero.

        R = k_sparse sum_j [ (sum_i ||q_j^i / F0||^2 + eps^2)^(1/alpha) - eps^(2/alpha) ]

    F0 is the problem's force scale, so the forces enter dimensionless; one group per
    candidate collects its forces of every pose, so a candidate is off only if it is zero in
    all poses. eq. 7's derivative is unbounded at zero; the epsilon inside the power makes R
    twice differentiable with R(0) = 0, and the stage driver solves with decreasing eps
    (warm-started) so the final solution is that of the unsmoothed regularizer up to eps.

    Parameters
    ----------
    pins : the PinActuators term holding the candidate forces.
    weight : k_sparse (>= 0).
    alpha : exponent, > 2 (the paper's alpha; 1/alpha < 1/2 makes R concave in ||q||).
    eps : smoothing, relative to F0.
    """

    name = "sparse_forces"

    def __init__(self, pins, weight: float, *, alpha: float = 4.0, eps: float = 1e-3):
        if not np.isfinite(weight) or weight < 0:
            raise ProblemError(f"k_sparse must be finite and >= 0, got {weight!r}")
        if not alpha > 2:
            raise ProblemError(f"alpha must be > 2 (eq. 6-7), got {alpha!r}")
        if not eps > 0:
            raise ProblemError(f"eps must be > 0, got {eps!r}")
        self.pins = pins
        self.weight = float(weight)
        self.alpha = float(alpha)
        self.eps = float(eps)

    def contributions(self, ctx: BuildContext) -> list[Contribution]:
        na = self.pins.n_pins(ctx.mesh.n_vertices)
        d, npz = ctx.dim, ctx.n_poses
        F0 = ctx.fem.force_scale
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
                "eps": self.eps}
