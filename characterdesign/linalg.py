"""Sparse symmetric factorization with a positive-definiteness check (used by the Newton
solvers).

Two backends:

- ``"cholmod"`` (the default): CHOLMOD's supernodal Cholesky factorization, through cvxopt.
  It fails exactly when the matrix is not positive definite. The fill-reducing ordering and
  symbolic analysis are made once per sparsity pattern and reused (a Newton loop factors
  matrices of one pattern over and over). On grampolo3d's 14.6k-dof stiffness a
  factorization took 0.05 s, against 0.27 s with SuperLU.
- ``"superlu"``: SuperLU in symmetric mode with diagonal pivoting factors a symmetric matrix
  as P A P^T = L U with U = D L^T, so the signs of U's diagonal are the inertia of A (when the
  row and column permutations agree, which is checked). Used if cvxopt is not installed.

A matrix that is not positive definite is shifted by tau I, tau growing tenfold, as in the
Hessian modification of Nocedal & Wright (alg. 3.3).
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

log = logging.getLogger(__name__)

__all__ = ["factor_positive_definite", "BACKENDS", "default_backend", "clear_factor_cache"]

BACKENDS = ("cholmod", "superlu")

try:
    import cvxopt
    import cvxopt.cholmod as _cholmod
except ImportError:  # pragma: no cover - cvxopt is a dependency
    cvxopt = _cholmod = None


def default_backend() -> str:
    """``"cholmod"`` if cvxopt is installed, else ``"superlu"``."""
    return "cholmod" if _cholmod is not None else "superlu"


class _CholmodFactors:
    """CHOLMOD factors, one per sparsity pattern (the most recent few): the symbolic analysis
    is made when a pattern is first seen, and every later matrix of that pattern only gets a
    numeric factorization. A factor is overwritten by the next matrix of its pattern, so a
    ``solve`` returned earlier refuses to run once that has happened."""

    def __init__(self, max_patterns: int = 4):
        self.max_patterns = max_patterns
        # key -> [factor, generation, indptr, indices] (the lower triangle's pattern)
        self._factors: OrderedDict = OrderedDict()

    def factor(self, A: sp.csc_matrix):
        """``solve`` for A (symmetric, both triangles stored), or None if A is not positive
        definite."""
        n = A.shape[0]
        L = sp.tril(A, format="csc")
        L.sort_indices()
        rows = L.indices.astype(np.int64)
        cols = np.repeat(np.arange(n, dtype=np.int64), np.diff(L.indptr))
        M = cvxopt.spmatrix(cvxopt.matrix(np.ascontiguousarray(L.data, dtype=float)),
                            cvxopt.matrix(rows), cvxopt.matrix(cols), (n, n))
        key = (n, hash(L.indptr.tobytes()), hash(L.indices.tobytes()))
        entry = self._factors.get(key)
        # CHOLMOD does not check that a matrix has its symbolic factor's pattern (a wrong one
        # gives a wrong solve, silently), so a hit is checked exactly, not only by its hash.
        if entry is not None and not (np.array_equal(entry[2], L.indptr)
                                      and np.array_equal(entry[3], L.indices)):
            entry = None
        if entry is None:
            entry = [_cholmod.symbolic(M, uplo="L"), 0, L.indptr.copy(), L.indices.copy()]
            self._factors[key] = entry
            while len(self._factors) > self.max_patterns:
                self._factors.popitem(last=False)
        else:
            self._factors.move_to_end(key)
        entry[1] += 1
        generation = entry[1]
        try:
            _cholmod.numeric(M, entry[0])
        except ArithmeticError:  # not positive definite
            return None
        F = entry[0]

        def solve(b: np.ndarray) -> np.ndarray:
            if entry[1] != generation:
                raise RuntimeError("this factorization was replaced by a later one of the "
                                   "same sparsity pattern")
            b = np.asarray(b, dtype=float)
            if b.ndim not in (1, 2) or b.shape[0] != n:
                raise ValueError(f"right-hand side of shape {b.shape} for a {n} x {n} matrix")
            B = cvxopt.matrix(np.array(b.reshape(n, -1), dtype=float, order="F"))
            _cholmod.solve(F, B)
            return np.array(B).reshape(b.shape)

        return solve

    def clear(self) -> None:
        """Drop every kept factor (their memory; a later matrix is analysed anew)."""
        self._factors.clear()


# One cache per thread: a factor is overwritten in place by the next matrix of its pattern,
# which another thread's solve must not see (a sweep's workers may run threads).
_LOCAL = threading.local()


def _cholmod_factors() -> _CholmodFactors:
    cache = getattr(_LOCAL, "factors", None)
    if cache is None:
        cache = _LOCAL.factors = _CholmodFactors()
    return cache


def clear_factor_cache() -> None:
    """Free the CHOLMOD factors this thread keeps for reuse (up to 4 sparsity patterns)."""
    _cholmod_factors().clear()


def _splu(A: sp.csc_matrix):
    return spla.splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True},
                     diag_pivot_thresh=0.0)


def _superlu_factor(A: sp.csc_matrix):
    """``solve`` for A, or None if A is not positive definite (the signs of U's diagonal)."""
    try:
        lu = _splu(A)
    except RuntimeError:  # exactly singular
        return None
    diag = lu.U.diagonal()
    if (np.array_equal(lu.perm_r, lu.perm_c) and np.all(diag > 0)
            and np.all(np.isfinite(diag))):
        return lu.solve
    return None


def factor_positive_definite(A: sp.spmatrix, *, max_tries: int = 30,
                             initial_shift: float = 1e-8, start_shift: float = 0.0,
                             backend: str | None = None):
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
    backend : ``"cholmod"`` or ``"superlu"`` (None: :func:`default_backend`). The returned
        ``solve`` of the CHOLMOD backend is valid until the next factorization of a matrix
        with the same sparsity pattern.

    Returns
    -------
    (solve, tau, n_factorizations): ``solve(b)`` solves (A + tau I) x = b.

    Raises
    ------
    np.linalg.LinAlgError if no shift up to ``max_tries`` made the matrix positive definite,
        or A has non-finite entries.
    ValueError for a negative ``start_shift``, an unknown ``backend``, or ``"cholmod"``
        without cvxopt.
    """
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "cholmod" and _cholmod is None:
        raise ValueError("backend 'cholmod' needs cvxopt (pip install cvxopt)")
    A = sp.csc_matrix(A)
    n = A.shape[0]
    scale = float(np.mean(np.abs(A.diagonal()))) if n else 1.0
    scale = scale if np.isfinite(scale) and scale > 0 else 1.0
    if not (np.isfinite(start_shift) and start_shift >= 0):
        raise ValueError(f"start_shift must be finite and >= 0, got {start_shift!r}")
    tau = float(start_shift)
    if not np.all(np.isfinite(A.data)):
        raise np.linalg.LinAlgError("matrix has non-finite entries")
    if n == 0:
        return (lambda b: np.zeros_like(np.asarray(b, dtype=float))), tau, 0
    eye = sp.identity(n, format="csc")
    factor = _cholmod_factors().factor if backend == "cholmod" else _superlu_factor
    tried = tau
    for k in range(max_tries):
        M = A if tau == 0.0 else (A + tau * eye).tocsc()
        solve = factor(M)
        if solve is not None:
            return solve, tau, k + 1
        tried = tau
        tau = initial_shift * scale if tau == 0.0 else 10.0 * tau
    raise np.linalg.LinAlgError(
        f"matrix could not be made positive definite (last shift tried {tried:.3g}, "
        f"{max_tries} tries)")
