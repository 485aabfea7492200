"""Sparse symmetric factorization with an inertia check (used by the Newton solvers).

SuperLU in symmetric mode with diagonal pivoting factors a symmetric matrix as P A P^T = L U
with U = D L^T, so the signs of U's diagonal are the inertia of A (when the row and column
permutations agree, which is checked). A matrix that is not positive definite is shifted by
tau I, tau growing tenfold, as in the Hessian modification of Nocedal & Wright (alg. 3.3).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

log = logging.getLogger(__name__)

__all__ = ["factor_positive_definite"]


def _splu(A: sp.csc_matrix):
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True},
                     diag_pivot_thresh=0.0)


def factor_positive_definite(A: sp.spmatrix, *, max_tries: int = 30,
                             initial_shift: float = 1e-8, start_shift: float = 0.0):
    """Factor A + tau I with the smallest tau in {0, t0, 10 t0, ...} that is positive definite
    (or in {s, 10 s, ...} with ``start_shift`` s > 0).

    Parameters
    ----------
    A : symmetric sparse matrix.
    initial_shift : first nonzero shift relative to the mean |diagonal|.
    start_shift : absolute shift to try first (0: the unshifted matrix). A Newton loop passes
        a tenth of its last shift: the stiffness of consecutive iterates tends to stay
        indefinite, and every shift that fails costs a factorization (grampolo3d's 20.7k-tet
        re-simulation: 133 factorizations in 30 Newton iterations from 0 each time).

    Returns
    -------
    (solve, tau, n_factorizations): ``solve(b)`` solves (A + tau I) x = b.

    Raises
    ------
    np.linalg.LinAlgError if no shift up to ``max_tries`` made the matrix positive definite.
    """
    A = sp.csc_matrix(A)
    n = A.shape[0]
    scale = float(np.mean(np.abs(A.diagonal()))) if n else 1.0
    scale = scale if np.isfinite(scale) and scale > 0 else 1.0
    if not (np.isfinite(start_shift) and start_shift >= 0):
        raise ValueError(f"start_shift must be finite and >= 0, got {start_shift!r}")
    tau = float(start_shift)
    eye = sp.identity(n, format="csc")
    for k in range(max_tries):
        M = A if tau == 0.0 else (A + tau * eye).tocsc()
        try:
            lu = _splu(M)
        except RuntimeError:  # exactly singular
            lu = None
        if lu is not None:
            diag = lu.U.diagonal()
            same_perm = np.array_equal(lu.perm_r, lu.perm_c)
            if same_perm and np.all(diag > 0) and np.all(np.isfinite(diag)):
                return lu.solve, tau, k + 1
        tau = initial_shift * scale if tau == 0.0 else 10.0 * tau
    raise np.linalg.LinAlgError(
        f"matrix could not be made positive definite (last shift {tau:.3g})")
