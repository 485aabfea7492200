"""The design NLP of eq. 4, built once as an immutable object.

    min_{x^i, p}  sum_i E_d^i(x^i) + R(p)   s.t.  grad W(x^i, rho) - f_ext^i(x^i, p) = 0  for all i

(with gravity, f_ext includes the FemModel's nodal weights, :meth:`FemModel.body_force`)

Variables are the deformed positions of every pose, followed by design blocks contributed by
:class:`Term` objects (pin forces, clamp motions, later actuator locations, string tensions and
material weights). Every term contributes through one mechanism, :class:`Contribution`: a small
SX casadi Function over the few variables it touches, which adds to the objective, adds an
external force to the equilibrium rows of a pose, or replaces equilibrium rows by kinematic rows
(clamps). Its gradient, Jacobian and Hessian come from casadi AD of that small function; the
elastic part uses the mapped element kernels of :class:`~characterdesign.fem.FemModel`. Nothing
is differentiated globally.

The NLP is scaled: positions by the model size L, forces by ``fem.force_scale``, equilibrium rows
by 1 / force_scale, the objective by 1 / L^2; scale factors enter the constant scatter matrices,
so they cost nothing at evaluation time. :meth:`DesignProblem.unpack` returns physical values.
"""

from __future__ import annotations

import dataclasses
import logging
import numbers
import time
import weakref
from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .fem import FemModel, TripletAssembler, dof_indices, sparse_dm

log = logging.getLogger(__name__)

__all__ = [
    "Block",
    "Contribution",
    "Term",
    "BuildContext",
    "DesignProblem",
    "EigenRow",
    "build_problem",
    "ProblemError",
]


class ProblemError(ValueError):
    """The problem specification is inconsistent (wrong shapes, indices, bounds)."""


@dataclass(frozen=True)
class Block:
    """A block of design variables, in physical units.

    Attributes
    ----------
    name : unique name, e.g. ``"pin_forces"``.
    size : number of scalars.
    init, lb, ub : (size,) arrays (bounds may be +-inf).
    scale : (size,) or scalar typical magnitude; the NLP variable is value / scale.
    """

    name: str
    size: int
    init: np.ndarray
    lb: np.ndarray | None = None
    ub: np.ndarray | None = None
    scale: np.ndarray | float = 1.0


@dataclass(frozen=True)
class Contribution:
    """One differentiable piece of the NLP over a few variables.

    Attributes
    ----------
    kind : ``"objective"`` (adds a scalar to the objective), ``"force"`` (adds an external
        force f_ext to the equilibrium rows ``rows`` of pose ``pose``; the constraint gets
        ``-value``), or ``"rows"`` (replaces the equilibrium rows ``rows`` of pose ``pose``
        by ``value = 0``, e.g. a clamp's kinematic condition).
    variables : (k,) global variable indices (see :meth:`BuildContext.x_index`,
        :meth:`BuildContext.block_index`).
    function : SX casadi Function of one (k,) input returning a scalar (objective) or a
        (len(rows),) vector, in physical units (objective in model unit^2, force in N, rows in
        model units).
    pose, rows : for ``"force"`` and ``"rows"``: the pose and its local dof indices.
    label : for logs and term evaluation reports.
    parameter : for ``"objective"``: the name of a scalar problem parameter (declared by the
        term's :meth:`Term.parameters`) that multiplies the value, so that
        :meth:`DesignProblem.with_parameters` changes the weight without a new build.
    distance : for an ``"objective"``: part of eq. 3's E_d (TargetDistance's), which the
        problem also reports alone (:meth:`DesignProblem.distance_objective`, every result's
        ``distance``); penalties and regularizers are not.
    hessian : for an ``"objective"`` whose value is quadratic in its variables: its constant
        Hessian, a symmetric (k, k) scipy sparse matrix in the function's units. The build
        uses it instead of differentiating the function twice (casadi's SX Hessian of
        R_smooth over questionmark3d's 4,836 elements took ~0.5 s, and its whole
        differentiation 1.0 s). The term vouches for it; ``tests/test_stage3.py`` compares
        R_smooth's with casadi's.
    """

    kind: str
    variables: np.ndarray
    function: ca.Function
    pose: int | None = None
    rows: np.ndarray | None = None
    label: str = ""
    parameter: str | None = None
    hessian: object | None = None
    distance: bool = False


@dataclass(frozen=True)
class EigenRow:
    """A lowest-eigenvalue row: ``lambda_min(x^pose, rho) - s = 0``, with ``s`` a variable of
    the term's (its lower bound, a margin, makes the row an inequality). ``provider`` computes
    the eigenpair at numbers: ``provider(x (n_dof,), rho (m,)) -> (lambda, v (n_dof,))``
    (lambda NaN where it is not known), and ``provider.elastic_gradient(x, rho, v) ->
    (n_dof + m,)``, v^T dK/d(x, rho) v. The row's Jacobian is v^T dK v at the current
    eigenvector (exact for a simple eigenvalue of the elastic stiffness; a held point's
    penalty, which scales with the mean stiffness diagonal, is taken as constant); its
    Hessian is v^T d^2K v, without the eigenvector's own derivative (an approximation: the
    dropped part is negative semidefinite, -2 sum_j (v^T dK w_j)^2 / (lambda_j - lambda)
    over the other eigenpairs). The problem's functions call the row's casadi Callbacks,
    which live as long as the :class:`DesignProblem` (its ``callbacks``): keep the problem
    while its functions are used.

    Attributes
    ----------
    pose, provider, slack (global variable index of s), scale [N/unit] (the row is scaled
    by 1 / scale), label.
    """

    pose: int
    provider: object
    slack: int
    scale: float
    label: str = ""


class _EigenCallback(ca.Callback):
    """casadi Callback of an EigenRow's provider: output ``"value"`` (lambda) or
    ``"vector"`` (v); the value's Jacobian is a callback too (v^T dK v)."""

    def __init__(self, name: str, provider, n_dof: int, m: int, what: str):
        ca.Callback.__init__(self)
        self.provider, self.n_dof, self.m, self.what = provider, n_dof, m, what
        self._jacobians = []  # every Jacobian casadi asked for stays referenced
        self.construct(name, {"enable_fd": False})

    def get_n_in(self):
        return 3 if self.what == "jacobian" else 2

    def get_n_out(self):
        return 2 if self.what == "jacobian" else 1

    def get_sparsity_in(self, i):
        if i == 2:  # the jacobian's nominal output
            return ca.Sparsity.dense(1, 1)
        return ca.Sparsity.dense(self.n_dof if i == 0 else self.m, 1)

    def get_sparsity_out(self, i):
        if self.what == "jacobian":
            return ca.Sparsity.dense(1, self.n_dof if i == 0 else self.m)
        return ca.Sparsity.dense(1 if self.what == "value" else self.n_dof, 1)

    def eval(self, args):
        x = np.asarray(args[0], dtype=float).ravel()
        rho = np.asarray(args[1], dtype=float).ravel()
        lam, v = self.provider(x, rho)
        if self.what == "value":
            return [lam]
        if v is None:
            v = np.full(self.n_dof, np.nan)
        if self.what == "vector":
            return [v]
        g = self.provider.elastic_gradient(x, rho, v)
        return [g[:self.n_dof][None, :], g[self.n_dof:][None, :]]

    def has_jacobian(self):
        return self.what == "value"

    def get_jacobian(self, name, inames, onames, opts):
        jac = _EigenCallback(name, self.provider, self.n_dof, self.m, "jacobian")
        self._jacobians.append(jac)
        return jac


class Term:
    """Base class of everything that plugs into the design problem.

    Subclasses override :meth:`blocks` (variables they own) and :meth:`contributions`
    (and :meth:`eigen_rows` for lowest-eigenvalue rows).
    """

    name = "term"

    def blocks(self, ctx: "BuildContext") -> list[Block]:
        return []

    def contributions(self, ctx: "BuildContext") -> list[Contribution]:
        return []

    def eigen_rows(self, ctx: "BuildContext") -> list[EigenRow]:
        """Lowest-eigenvalue rows (:class:`EigenRow`), appended after the equilibrium rows in
        the order of the terms."""
        return []

    def describe(self) -> dict:
        """JSON-friendly description (type and settings) for results files."""
        return {"term": type(self).__name__}

    def parameters(self) -> dict[str, float]:
        """Scalar problem parameters this term's contributions are multiplied by (name ->
        value at build time); see :attr:`Contribution.parameter`."""
        return {}

    def with_parameters(self, values: dict[str, float]) -> "Term":
        """This term with its parameters set from ``values`` (names it does not declare are
        ignored; a bad value raises ProblemError): what :meth:`DesignProblem.with_parameters`
        reports as the problem's terms. A term that declares parameters must override it."""
        if self.parameters():
            raise NotImplementedError(f"{type(self).__name__} declares parameters "
                                      f"{sorted(self.parameters())} but no with_parameters")
        return self


class BuildContext:
    """What terms may read while the problem is built: mesh, FEM, poses, variable layout."""

    def __init__(self, fem: FemModel, n_poses: int, x_init: np.ndarray,
                 fixed_rho: np.ndarray | None = None):
        self.fem = fem
        # The fixed material layout (None: soft, or the problem's own rho block).
        self.fixed_rho = fixed_rho
        self.mesh = fem.mesh
        self.n_poses = n_poses
        self.dim = fem.dim
        self.n_dof = fem.n_dof
        self.x_init = x_init  # (n_poses, n, d)
        self._blocks: dict[str, tuple[int, Block]] = {}
        self._next = n_poses * fem.n_dof

    def _add_block(self, block: Block) -> None:
        if block.name in self._blocks:
            raise ProblemError(f"two terms declare a variable block named {block.name!r}")
        self._blocks[block.name] = (self._next, block)
        self._next += block.size

    @property
    def n_variables(self) -> int:
        return self._next

    def x_index(self, pose: int, dofs: np.ndarray | None = None) -> np.ndarray:
        """Global indices of pose ``pose``'s position dofs (all, or the given local dofs)."""
        base = pose * self.n_dof
        local = np.arange(self.n_dof) if dofs is None else np.asarray(dofs, dtype=np.int64)
        return base + local

    def vertex_x_index(self, pose: int, vertices: np.ndarray) -> np.ndarray:
        """(k, d) global indices of the positions of ``vertices`` in pose ``pose``."""
        return self.x_index(pose, dof_indices(vertices, self.dim))

    def block_index(self, name: str, local: np.ndarray | None = None) -> np.ndarray:
        off, blk = self._blocks[name]
        local = np.arange(blk.size) if local is None else np.asarray(local, dtype=np.int64)
        return off + local

    def has_block(self, name: str) -> bool:
        return name in self._blocks

    @property
    def blocks(self) -> dict[str, tuple[int, Block]]:
        return dict(self._blocks)


@dataclass(frozen=True, eq=False)
class _Compiled:
    kind: str
    vidx: np.ndarray
    grows: np.ndarray | None  # global constraint rows (force/rows)
    fn: ca.Function
    jac_rows: np.ndarray  # local (output) index of each Jacobian nonzero
    jac_cols: np.ndarray  # local (variable) index
    jac_fn: ca.Function  # v -> nonzeros
    hess_rows: np.ndarray
    hess_cols: np.ndarray
    hess_fn: ca.Function  # (v, w) -> nonzeros of the Hessian of w . value (full symmetric)
    label: str
    parameter: str | None = None  # Contribution.parameter
    distance: bool = False  # Contribution.distance


def _nonzeros(M: ca.SX) -> ca.SX:
    """Column of the structural nonzeros of M in CSC order (matches get_triplet)."""
    return ca.vertcat(*M.nonzeros()) if M.nnz() else ca.SX(0, 1)


# Contributions are differentiated once per process and reused (keyed by a digest of their
# serialized function): R_smooth over questionmark3d's 4,836 elements took 1.19 s of a 2.1 s
# build (casadi's SX Hessian of ||M rho||^2; it now gives its Hessian, Contribution.hessian:
# the build took 0.84-1.00 s against 1.58-1.78 s), serializing it 0.11 s, and stage 3 builds the
# same R_smooth for its continuous solve, its k_mat steps (one build, k_mat a parameter) and
# its snapped layouts. Small contributions repeat across the builds of a stage too:
# toureiffel2d's 10 builds differentiated 104 distinct functions instead of 217 (builds
# 4.44 -> 4.05 s, the same design). Contributions over at least
# _COMPILE_CACHE_MIN_VARIABLES variables are kept in a short list (their SX graphs are large).
_COMPILE_CACHE_MIN_VARIABLES = 1000
_COMPILE_CACHE_SIZE = 16
_COMPILE_CACHE: dict[str, "_Compiled"] = {}
_SMALL_CACHE_SIZE = 1024
_SMALL_CACHE: dict[str, "_Compiled"] = {}
# Contributions of one build that share a casadi Function are differentiated once (False: each
# on its own; the tests compare the two).
_SHARE_FUNCTIONS = True


def _compile(c: Contribution, grows: np.ndarray | None) -> _Compiled:
    """The contribution's value, Jacobian and Hessian functions (cached per process)."""
    import hashlib

    large = np.size(c.variables) >= _COMPILE_CACHE_MIN_VARIABLES
    cache, size = ((_COMPILE_CACHE, _COMPILE_CACHE_SIZE) if large
                   else (_SMALL_CACHE, _SMALL_CACHE_SIZE))
    digest = hashlib.blake2b(f"{c.kind}\0{c.label}\0{np.size(c.rows)}\0".encode()
                             + c.function.serialize().encode(), digest_size=16)
    if c.hessian is not None:  # a given Hessian is part of what is compiled
        H = sp.csc_matrix(c.hessian)
        for a in (H.indptr, H.indices, H.data):
            digest.update(np.ascontiguousarray(a).tobytes())
    key = digest.hexdigest()
    hit = cache.pop(key, None)
    if hit is None:
        hit = _differentiate(c, grows)
    cache[key] = hit  # most recent last
    while len(cache) > size:
        cache.pop(next(iter(cache)))
    return _bound(hit, c, grows)


def _bound(compiled: "_Compiled", c: Contribution, grows: np.ndarray | None) -> "_Compiled":
    """The compiled functions of an equal contribution, at ``c``'s variables and rows."""
    return dataclasses.replace(compiled, vidx=np.asarray(c.variables, dtype=np.int64).ravel(),
                               grows=grows, label=c.label, parameter=c.parameter,
                               distance=c.distance)


def _differentiate(c: Contribution, grows: np.ndarray | None) -> _Compiled:
    k = int(np.size(c.variables))
    f = c.function
    if f.n_in() != 1 or f.size1_in(0) * f.size2_in(0) != k:
        raise ProblemError(
            f"contribution {c.label!r}: function must take one input of size {k}")
    v = ca.SX.sym("v", k)
    out = ca.vec(f(v))
    n_out = out.numel()
    if c.kind == "objective" and n_out != 1:
        raise ProblemError(f"objective contribution {c.label!r} must return a scalar")
    if c.kind in ("force", "rows") and n_out != np.size(c.rows):
        raise ProblemError(
            f"contribution {c.label!r} returns {n_out} values for {np.size(c.rows)} rows")
    w = ca.SX.sym("w", n_out)
    fname = "c_" + "_".join(filter(None, "".join(ch if ch.isalnum() else " " for ch in c.label).split()))
    J = ca.jacobian(out, v)
    jr, jc = J.sparsity().get_triplet()
    if c.hessian is not None:
        hr, hc, hnz = _given_hessian(c, k)
        hess_fn = ca.Function(f"{fname}_hes", [v, w], [w[0] * ca.DM(hnz)])
    else:
        H = ca.hessian(ca.dot(w, out), v)[0]
        hr, hc = H.sparsity().get_triplet()
        hess_fn = ca.Function(f"{fname}_hes", [v, w], [_nonzeros(H)])
    return _Compiled(
        kind=c.kind, vidx=np.asarray(c.variables, dtype=np.int64).ravel(), grows=grows,
        fn=ca.Function(f"{fname}_val", [v], [out]),
        jac_rows=np.asarray(jr, dtype=np.int64), jac_cols=np.asarray(jc, dtype=np.int64),
        jac_fn=ca.Function(f"{fname}_jac", [v], [_nonzeros(J)]),
        hess_rows=np.asarray(hr, dtype=np.int64), hess_cols=np.asarray(hc, dtype=np.int64),
        hess_fn=hess_fn,
        label=c.label, parameter=c.parameter, distance=c.distance,
    )


def _given_hessian(c: Contribution, k: int):
    """A contribution's constant Hessian (``Contribution.hessian``) as CSC triplets."""
    if c.kind != "objective":
        raise ProblemError(f"contribution {c.label!r}: only an objective can give its Hessian")
    H = sp.csc_matrix(c.hessian, dtype=float)
    if H.shape != (k, k):
        raise ProblemError(f"contribution {c.label!r}: its Hessian is {H.shape[0]} x "
                           f"{H.shape[1]}, expected {k} x {k}")
    H.sum_duplicates()
    H.sort_indices()
    if not np.all(np.isfinite(H.data)):
        raise ProblemError(f"contribution {c.label!r}: its Hessian has non-finite entries")
    asym = abs(H - H.T).max() if H.nnz else 0.0
    if asym > 1e-12 * (abs(H).max() if H.nnz else 0.0):
        raise ProblemError(f"contribution {c.label!r}: its Hessian is not symmetric "
                           f"(max |H - H^T| {asym:.3g})")
    cols = np.repeat(np.arange(k), np.diff(H.indptr))
    return H.indices.astype(np.int64), cols.astype(np.int64), H.data.tolist()


@dataclass(frozen=True, eq=False)
class DesignProblem:
    """The scaled design NLP and everything needed to interpret its variables.

    Attributes
    ----------
    fem : FemModel
    n_poses : int
    terms : tuple of Term
    n_variables, n_constraints : sizes of the NLP: the equilibrium rows (n_poses x n_dof,
        pose-major) come first, then ``n_mode_rows`` lowest-eigenvalue rows (:class:`EigenRow`).
    var_scale : (n_variables,) physical value per NLP unit.
    row_scale : (n_constraints,) NLP row per physical unit.
    obj_scale : NLP objective per physical objective unit (1 / L^2).
    lbz, ubz, z0 : scaled bounds and initial guess.
    blocks : name -> (offset, Block).
    functions : casadi Functions of the scaled NLP: ``f(z)``, ``grad_f(z) -> (f, g)``,
        ``g(z)``, ``jac_g(z) -> (g, J)``, ``hess_lag(z, sigma, lam)`` (upper triangle),
        ``hess_lag_gn`` (objective curvature only), each with a second empty input ``p`` in
        the ``ipopt_*`` variants.
    fixed_rho : (m,) material weights used when no term owns ``rho``.
    build_seconds : wall time of :func:`build_problem`.
    parameters : name -> value of the scalar parameters the terms declare
        (:meth:`Term.parameters`), in the order of the parameter vector, at which
        ``functions`` are evaluated; :meth:`with_parameters` gives the problem at other
        values without a new build. With parameters, ``functions`` are calls of
        ``parametric_functions`` (the same functions with the parameter vector as a last
        input) with the values bound, and ``functions["symbols"]`` is ``(z, f(z), g(z))``
        for nlpsol.
    """

    fem: FemModel
    n_poses: int
    terms: tuple
    n_variables: int
    n_constraints: int
    var_scale: np.ndarray
    row_scale: np.ndarray
    obj_scale: float
    lbz: np.ndarray
    ubz: np.ndarray
    z0: np.ndarray
    blocks: dict
    functions: dict
    fixed_rho: np.ndarray
    replaced_rows: np.ndarray
    build_seconds: float
    labels: tuple = field(default_factory=tuple)
    parameters: dict = field(default_factory=dict)
    # the functions with the parameter vector as their last input (None: no parameters)
    parametric_functions: dict | None = field(default=None, repr=False)
    n_mode_rows: int = 0  # lowest-eigenvalue rows after the equilibrium rows (EigenRow)
    # casadi Callbacks the functions call (EigenRow): they live as long as the problem
    callbacks: tuple = field(default=(), repr=False)

    def __repr__(self) -> str:  # the dataclass repr printed every array and casadi Function
        blocks = ", ".join(f"{name}[{b.size}]" for name, (_, b) in self.blocks.items())
        params = (", parameters " + ", ".join(f"{k}={v:.4g}" for k, v in self.parameters.items())
                  if self.parameters else "")
        return (f"DesignProblem({self.fem.mesh.dim}D, {self.fem.mesh.n_cells} elements, "
                f"{self.n_poses} poses, {self.n_variables} variables, {self.n_constraints} "
                f"constraints, blocks {blocks}{params})")

    def with_parameters(self, **values: float) -> "DesignProblem":
        """The same problem with some parameters set to other values (the others keep theirs):
        the functions are the built ones with the new values bound, so no term is rebuilt or
        differentiated again. The terms are reported with the new values
        (:meth:`Term.with_parameters`). ``functions`` are bound anew from
        ``parametric_functions``: wrappers put in place of ``functions`` (e.g.
        :mod:`characterdesign.bench`'s deadline) are not carried over. Asked for the values
        it has (or none), it returns itself.

        Raises ProblemError for a name the problem does not have, a value that is not a
        finite real number, or one its term refuses (a negative regularizer weight).
        """
        unknown = sorted(set(values) - set(self.parameters))
        if unknown:
            known = ", ".join(sorted(self.parameters)) or "none"
            raise ProblemError(f"unknown problem parameter(s) {', '.join(unknown)} "
                               f"(this problem has: {known})")
        checked = {}
        for name, v in values.items():
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
                raise ProblemError(f"parameter {name!r} must be a real number, got {v!r}")
            if not np.isfinite(v):
                raise ProblemError(f"parameter {name!r} must be finite, got {v!r}")
            checked[name] = float(v)
        # in the build's order (the parameter vector's)
        new = {name: checked.get(name, old) for name, old in self.parameters.items()}
        if new == self.parameters:  # the values it is bound to already
            return self
        terms = tuple(t.with_parameters(new) for t in self.terms)  # the terms check values
        return dataclasses.replace(
            self, parameters=new, terms=terms,
            functions=_bind(self.parametric_functions, new, self.n_variables))

    # ------------------------------------------------------------------ packing
    def unpack(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """Physical values from a scaled NLP vector: ``"x"`` (n_poses, n, d) and each block
        as a flat (size,) array, in the order its term declared it; the terms' docstrings
        give that order (pin and clamp blocks are pose-major: ``values["pin_forces"]
        .reshape(n_poses, n_pins, d)``, ``values["clamp_motion"].reshape(n_poses,
        n_clamps, -1)``; ``ClampActuators.motions`` and the string terms' ``values_of``
        shape theirs)."""
        zp = np.asarray(z, dtype=float).ravel() * self.var_scale
        n, d = self.fem.mesh.n_vertices, self.fem.dim
        out = {"x": zp[: self.n_poses * n * d].reshape(self.n_poses, n, d)}
        for name, (off, blk) in self.blocks.items():
            out[name] = zp[off: off + blk.size].copy()
        return out

    def pack(self, x: np.ndarray | None = None, **blocks: np.ndarray) -> np.ndarray:
        """Scaled NLP vector from physical values; missing parts are taken from ``z0``."""
        zp = self.z0 * self.var_scale
        if x is not None:
            nx = self.n_poses * self.fem.n_dof
            zp[:nx] = np.asarray(x, dtype=float).ravel()
        for name, val in blocks.items():
            off, blk = self.blocks[name]
            zp[off: off + blk.size] = np.asarray(val, dtype=float).ravel()
        return zp / self.var_scale

    def rho(self, z: np.ndarray) -> np.ndarray:
        """Material weights at ``z`` (the ``rho`` block, or the fixed layout)."""
        if "rho" in self.blocks:
            return self.unpack(z)["rho"]
        return self.fixed_rho

    # ------------------------------------------------------------------ evaluation
    def objective(self, z) -> float:
        return float(self.functions["f"](z))

    def constraints(self, z) -> np.ndarray:
        return np.asarray(self.functions["g"](z)).ravel()

    def physical_residual(self, z) -> np.ndarray:
        """Constraint residuals in physical units (N for equilibrium rows) per pose row."""
        return self.constraints(z) / self.row_scale

    def max_residual(self, z) -> float:
        """Largest scaled constraint residual (dimensionless): equilibrium rows relative to the
        force scale, kinematic (clamp) rows relative to the model size."""
        r = self.constraints(z)
        return float(np.max(np.abs(r))) if r.size else 0.0

    def distance_objective(self, z) -> float:
        """Eq. 3's E_d alone [model unit^2] (without regularizers)."""
        return float(self.functions["E_d"](z))


def _bind(parametric: dict, values: dict, n_variables: int) -> dict:
    """The problem's functions with the parameter vector (their last input, in the order of
    ``values``) bound to ``values``: each a call of the parametric function, so binding costs
    no differentiation."""
    P = ca.DM([values[k] for k in values])
    out = {}
    for key, F in parametric.items():
        args = F.mx_in()[:-1]
        out[key] = ca.Function(F.name(), args, F.call(args + [P]), F.name_in()[:-1],
                               F.name_out())
    zs = ca.MX.sym("z", n_variables)
    out["symbols"] = (zs, out["f"](zs), out["g"](zs))
    return out


_ASSEMBLER_CACHE_SIZE = 4  # per mesh
# Mesh -> {digest: TripletAssembler}. Per mesh, not per FEM model: stage 3's model is another
# FemModel of the same mesh (FemModel.with_interpolation), and the digest holds everything an
# assembler depends on.
_ASSEMBLERS = weakref.WeakKeyDictionary()


def _cached_assembler(fem: FemModel, rows, cols, shape, upper: bool, weights):
    """A TripletAssembler for these triplets, reused from the mesh's cache when the same
    pattern and weights were assembled before (keyed by a digest of them)."""
    import hashlib

    h = hashlib.blake2b(digest_size=16)
    for a in (np.asarray(shape, np.int64), np.asarray([upper], np.int64), rows, cols,
              np.asarray(weights, float)):
        h.update(np.ascontiguousarray(a).view(np.uint8).data)
    key = h.hexdigest()
    cache = _ASSEMBLERS.setdefault(fem.mesh, {})
    asm = cache.pop(key, None)
    if asm is None:
        asm = TripletAssembler(rows, cols, shape, upper=upper, weights=weights)
    cache[key] = asm  # most recent last
    while len(cache) > _ASSEMBLER_CACHE_SIZE:
        cache.pop(next(iter(cache)))
    return asm


def build_problem(fem: FemModel, terms: Sequence[Term], *, n_poses: int,
                  x_init: np.ndarray | None = None, fixed_rho: np.ndarray | None = None,
                  block_init: dict | None = None) -> DesignProblem:
    """Assemble the design NLP from the FEM model and terms.

    Parameters
    ----------
    fem : FemModel
    terms : the objective (a :class:`~characterdesign.actuators.TargetDistance` or other),
        actuators and regularizers.
    n_poses : number of target poses.
    x_init : (n_poses, n, d) initial positions [model unit] (default: the rest shape).
    fixed_rho : (m,) material layout used when no term declares a ``rho`` block (default soft).
    block_init : optional {block name: physical values} overriding the terms' initial values
        (e.g. the forces of a previous solve, ``SolveResult.values``); names this problem has
        no block of are ignored (so the values of a problem with other terms can be passed),
        and so is ``"x"``: the positions' start is ``x_init``.
    """
    t0 = time.perf_counter()
    mesh = fem.mesh
    n, d, m = mesh.n_vertices, fem.dim, mesh.n_cells
    if n_poses < 1:
        raise ProblemError("the design problem needs at least one pose")
    if x_init is None:
        x_init = np.broadcast_to(mesh.vertices, (n_poses, n, d)).copy()
    x_init = np.asarray(x_init, dtype=float)
    if x_init.shape != (n_poses, n, d):
        raise ProblemError(f"x_init must have shape {(n_poses, n, d)}, got {x_init.shape}")
    ctx = BuildContext(fem, n_poses, x_init, fixed_rho)
    for term in terms:
        for blk in term.blocks(ctx):
            ctx._add_block(blk)
    nz = ctx.n_variables
    n_dof = fem.n_dof
    nx = n_poses * n_dof
    L = mesh.bbox_size
    F0 = fem.force_scale

    var_scale = np.full(nz, L)
    lb = np.full(nz, -np.inf)
    ub = np.full(nz, np.inf)
    init = np.empty(nz)
    init[:nx] = x_init.ravel()
    block_init = block_init or {}
    for name, (off, blk) in ctx.blocks.items():
        sl = slice(off, off + blk.size)
        start = block_init.get(name, blk.init)
        if np.size(start) != blk.size:
            raise ProblemError(f"block {name!r}: initial values of size {np.size(start)}, "
                               f"expected {blk.size}")
        for arr, val, what in ((init, start, "init"), (lb, blk.lb, "lb"), (ub, blk.ub, "ub")):
            if val is None:
                continue
            val = np.broadcast_to(np.asarray(val, dtype=float), (blk.size,))
            if what == "init" and not np.all(np.isfinite(val)):
                raise ProblemError(f"block {name!r}: non-finite initial values")
            arr[sl] = val
        var_scale[sl] = np.broadcast_to(np.asarray(blk.scale, dtype=float), (blk.size,))
        if np.any(lb[sl] > ub[sl]):
            raise ProblemError(f"block {name!r}: lower bound above upper bound")
    if np.any(~(var_scale > 0)):
        raise ProblemError("variable scales must be positive")
    init = np.clip(init, lb, ub)

    contribs: list[Contribution] = []
    params: dict[str, float] = {}
    for term in terms:
        contribs.extend(term.contributions(ctx))
        for name, value in term.parameters().items():
            value = float(value)
            if not np.isfinite(value):
                raise ProblemError(f"{type(term).__name__}: parameter {name!r} is {value!r}")
            if name in params:
                raise ProblemError(f"parameter {name!r} is declared by two terms")
            params[name] = value
    for c in contribs:
        if c.parameter is not None and (c.kind != "objective" or c.parameter not in params):
            raise ProblemError(f"{c.label}: parameter {c.parameter!r} "
                               + ("is for objective contributions only" if c.kind != "objective"
                                  else "is declared by no term"))
    eigen_rows = [r for term in terms for r in term.eigen_rows(ctx)]
    for r in eigen_rows:
        what = r.label or "eigenvalue row"
        if not (isinstance(r.pose, (int, np.integer)) and 0 <= r.pose < n_poses):
            raise ProblemError(f"{what}: pose {r.pose!r} is not in [0, {n_poses - 1}]")
        if not (np.isfinite(r.scale) and r.scale > 0):
            raise ProblemError(f"{what}: scale must be > 0, got {r.scale!r}")
        if not (isinstance(r.slack, (int, np.integer)) and n_poses * n * d <= r.slack < nz):
            raise ProblemError(f"{what}: slack {r.slack!r} is not a design variable's index")
        if not (callable(r.provider) and hasattr(r.provider, "elastic_gradient")):
            raise ProblemError(f"{what}: the provider must be callable and have "
                               "elastic_gradient")
    unused = sorted(set(params) - {c.parameter for c in contribs})
    if unused:
        raise ProblemError(f"parameter(s) {', '.join(unused)} declared but used by no "
                           "contribution")
    # Scalar parameters multiply their objective contributions; the functions are built with
    # them as one last input, and bound (see DesignProblem.with_parameters).
    P = ca.MX.sym("params", len(params))
    p_index = {name: i for i, name in enumerate(params)}
    replaced = np.zeros(n_poses * n_dof, dtype=bool)
    row_scale = np.full(n_poses * n_dof, 1.0 / F0)
    for c in contribs:
        if c.kind == "rows":
            g = c.pose * n_dof + np.asarray(c.rows, dtype=np.int64)
            if np.any(replaced[g]):
                raise ProblemError(f"{c.label}: equilibrium rows replaced twice")
            replaced[g] = True
            row_scale[g] = 1.0 / L
        elif c.kind not in ("objective", "force"):
            raise ProblemError(f"unknown contribution kind {c.kind!r}")
    compiled = []
    # Terms hand the same casadi Function to every contribution that differs only in its
    # variable indices (one per pose, per string pair, ...); it is differentiated once per
    # build. toureiffel2d's stage-2 problem has 80 contributions over 17 distinct functions.
    by_function: dict[tuple, _Compiled] = {}
    for c in contribs:
        grows = None
        if c.kind != "objective":
            grows = c.pose * n_dof + np.asarray(c.rows, dtype=np.int64)
            if c.kind == "force" and np.any(replaced[grows]):
                # Forces on kinematically prescribed dofs would be absorbed by the reaction.
                keep = ~replaced[grows]
                if not np.any(keep):
                    continue
        key = (id(c.function), c.kind, int(np.size(c.variables)), int(np.size(c.rows)))
        hit = by_function.get(key) if _SHARE_FUNCTIONS else None
        if hit is None:
            hit = by_function[key] = _compile(c, grows)
        else:
            hit = _bound(hit, c, grows)
        compiled.append(hit)
    objective_scale = 1.0 / L**2
    has_rho = ctx.has_block("rho")
    rho_fixed = fem.rho_or_soft(fixed_rho)

    # ---------------------------------------------------------------- symbolic assembly
    zs = ca.MX.sym("z", nz)
    zphys = zs * ca.DM(var_scale)
    sigma = ca.MX.sym("sigma")
    n_eq = n_poses * n_dof
    lam = ca.MX.sym("lam", n_eq + len(eigen_rows))
    rho_mx = zphys[ctx.block_index("rho").tolist()] if has_rho else ca.DM(rho_fixed)
    rho_off = int(ctx.block_index("rho")[0]) if has_rho else None
    eq_mask = (~replaced).astype(float)

    # Equilibrium part: grad W per pose on non-replaced rows.
    g_parts = []
    jr, jc, jv, jw = [], [], [], []  # Jacobian triplets (rows, cols, values MX, weights)
    hr, hc, hv, hw = [], [], [], []
    hr_gn, hc_gn, hv_gn, hw_gn = [], [], [], []
    lam_phys = lam[:n_eq] * ca.DM(row_scale * eq_mask)  # multipliers of physical equilibrium rows
    weight = fem.body_force_expr(rho_mx)  # gravity (FemModel's), None without
    weight_rho = fem.body_force_rho_values() if has_rho else None
    for i in range(n_poses):
        xi = zphys[i * n_dof:(i + 1) * n_dof]
        g_parts.append(fem.grad_expr(xi, rho_mx) if weight is None
                       else fem.grad_expr(xi, rho_mx) - weight)
        jr.append(fem.k_rows + i * n_dof)
        jc.append(fem.k_cols + i * n_dof)
        jv.append(fem.stiffness_values(xi, rho_mx))
        if has_rho:
            e_rows = fem.elem_dofs.ravel() + i * n_dof
            e_cols = np.repeat(np.arange(m), fem.nloc) + rho_off
            jr.append(e_rows)
            jc.append(e_cols)
            jv.append(fem.grad_rho_values(xi, rho_mx) if weight_rho is None
                      else fem.grad_rho_values(xi, rho_mx) - ca.DM(weight_rho))
        rows, cols, keep = fem.hess_lag_index(i * n_dof, rho_off)
        vals = fem.hess_lag_values(xi, rho_mx, lam_phys[i * n_dof:(i + 1) * n_dof])
        hr.append(rows[keep])
        hc.append(cols[keep])
        hv.append(vals[np.flatnonzero(keep).tolist()] if not np.all(keep) else vals)
    g_eq = ca.vertcat(*g_parts) * ca.DM(eq_mask)
    n_fem_j, n_fem_h = len(jr), len(hr)  # the elastic triplets come first

    # Row weights for the equilibrium triplets: replaced rows get weight 0.
    def row_w(rows):
        return row_scale[rows] * eq_mask[rows]

    for k in range(len(jr)):
        jw.append(row_w(jr[k]) * var_scale[jc[k]])
    for k in range(len(hr)):
        hw.append(var_scale[hr[k]] * var_scale[hc[k]])

    f_terms = []
    g_extra_rows, g_extra_vals, g_extra_w = [], [], []
    for cc in compiled:
        v = zphys[cc.vidx.tolist()]
        val = cc.fn(v)
        jnz = cc.jac_fn(v)
        if cc.kind == "objective":
            if cc.parameter is None:
                f_terms.append(val)
                hnz = cc.hess_fn(v, sigma * objective_scale)
            else:
                weight = P[p_index[cc.parameter]]
                f_terms.append(val * weight)
                hnz = cc.hess_fn(v, sigma * objective_scale * weight)
            rr, cl = cc.vidx[cc.hess_rows], cc.vidx[cc.hess_cols]
            for lst, item in ((hr, rr), (hc, cl), (hv, hnz), (hw, var_scale[rr] * var_scale[cl])):
                lst.append(item)
            for lst, item in ((hr_gn, rr), (hc_gn, cl), (hv_gn, hnz),
                              (hw_gn, var_scale[rr] * var_scale[cl])):
                lst.append(item)
            continue
        sign = -1.0 if cc.kind == "force" else 1.0
        grow = cc.grows
        if cc.kind == "force":
            wrow = row_scale[grow] * eq_mask[grow]
        else:
            wrow = row_scale[grow]
        g_extra_rows.append(grow)
        g_extra_vals.append(val)
        g_extra_w.append(sign * wrow)
        r_loc, c_loc = cc.jac_rows, cc.jac_cols
        jr.append(grow[r_loc])
        jc.append(cc.vidx[c_loc])
        jv.append(jnz)
        jw.append(sign * wrow[r_loc] * var_scale[cc.vidx[c_loc]])
        if cc.hess_rows.size:
            wl = lam[grow.tolist()] * ca.DM(sign * wrow)
            hnz = cc.hess_fn(v, wl)
            rr, cl = cc.vidx[cc.hess_rows], cc.vidx[cc.hess_cols]
            hr.append(rr)
            hc.append(cl)
            hv.append(hnz)
            hw.append(var_scale[rr] * var_scale[cl])

    # Lowest-eigenvalue rows (EigenRow): (lambda_min - s) / scale, lambda_min and its
    # eigenvector v from casadi Callbacks; the Jacobian v^T dK v and the Hessian part (the
    # row's multiplier times v^T d^2K v, on the elastic Hessian's pattern) from the kernels.
    m_g, m_jr, m_jc, m_jv, m_jw = [], [], [], [], []
    z_elem_rho = (np.arange(m) + rho_off) if has_rho else np.full(m, -1)
    callbacks = []  # the eigen rows' casadi Callbacks, kept alive with the problem
    for j, r in enumerate(eigen_rows):
        i, w = int(r.pose), 1.0 / float(r.scale)
        xi = zphys[i * n_dof:(i + 1) * n_dof]
        cb_val = _EigenCallback(f"eig_value_{j}", r.provider, n_dof, m, "value")
        cb_vec = _EigenCallback(f"eig_vector_{j}", r.provider, n_dof, m, "vector")
        callbacks += [cb_val, cb_vec]
        v = cb_vec(xi, rho_mx)
        m_g.append((cb_val(xi, rho_mx) - zphys[int(r.slack)]) * w)
        zc = np.hstack([fem.elem_dofs + i * n_dof, z_elem_rho[:, None]])
        cols = zc.ravel()
        vals = fem.mode_gradient_values(xi, rho_mx, v)
        if not has_rho:
            keep = np.flatnonzero(cols >= 0)
            cols, vals = cols[keep], vals[keep.tolist()]
        row = j
        m_jr += [np.full(cols.size, row), np.array([row])]
        m_jc += [cols, np.array([int(r.slack)])]
        m_jv += [vals, ca.DM([-1.0])]
        m_jw += [w * var_scale[cols], np.array([w * var_scale[int(r.slack)]])]
        hrows, hcols, keep = fem.hess_lag_index(i * n_dof, rho_off)
        hvals = fem.mode_hessian_values(xi, rho_mx, v, lam[n_eq + row] * w)
        hr.append(hrows[keep])
        hc.append(hcols[keep])
        hv.append(hvals[np.flatnonzero(keep).tolist()] if not np.all(keep) else hvals)
        hw.append(var_scale[hrows[keep]] * var_scale[hcols[keep]])

    ncon = n_eq
    # Extra constraint values: sum into rows with a constant weighted scatter.
    if g_extra_rows:
        er = np.concatenate(g_extra_rows)
        ew = np.concatenate(g_extra_w)
        S = sp.csc_matrix((ew, (er, np.arange(er.size))), shape=(ncon, er.size))
        g_extra = ca.mtimes(sparse_dm(S), ca.vertcat(*g_extra_vals))
    else:
        g_extra = ca.DM.zeros(ncon)
    g_all = g_eq * ca.DM(row_scale) + g_extra
    if eigen_rows:
        g_all = ca.vertcat(g_all, *m_g)
        row_scale = np.concatenate([row_scale, [1.0 / float(r.scale) for r in eigen_rows]])
    f_phys = ca.sum1(ca.vertcat(*f_terms)) if f_terms else ca.MX(0)
    f_all = objective_scale * f_phys

    def assemble(rows, cols, vals, weights, shape, upper, cached=False):
        rows = np.concatenate(rows) if rows else np.zeros(0, np.int64)
        cols = np.concatenate(cols) if cols else np.zeros(0, np.int64)
        w = np.concatenate(weights) if weights else np.zeros(0)
        v = ca.vertcat(*vals) if vals else ca.MX(0, 1)
        if not cached:
            asm = TripletAssembler(rows, cols, shape, upper=upper, weights=w)
            return asm(v), asm
        # The cached (elastic) triplets touch the positions (and rho) only: their assembler is
        # made for the columns up to the last one used and padded with empty columns, so
        # problems that differ in later blocks (stage 1's candidates, stage 2's locations,
        # stage 3's snaps) share it (grampolo3d stage 2's first build: 4.13 -> 3.29 s).
        k = int(max(rows.max(), cols.max())) + 1 if cols.size else 0
        k = min(max(k, 1), shape[1])
        small = (k, k) if upper else (shape[0], k)
        asm = _cached_assembler(fem, rows, cols, small, upper, w)
        M = asm(v)
        if k < shape[1]:
            pad = shape[1] - k
            M = ca.diagcat(M, ca.MX(pad, pad)) if upper else ca.horzcat(M, ca.MX(shape[0], pad))
        return M, asm

    # The elastic parts (most of the triplets) have the same pattern and weights in every
    # problem of a stage's rounds or continuation steps: their assemblers are cached on the
    # mesh; the terms' parts are assembled anew and added.
    J_el, _ = assemble(jr[:n_fem_j], jc[:n_fem_j], jv[:n_fem_j], jw[:n_fem_j], (ncon, nz),
                       upper=False, cached=True)
    J_t, _ = assemble(jr[n_fem_j:], jc[n_fem_j:], jv[n_fem_j:], jw[n_fem_j:], (ncon, nz),
                      upper=False)
    J = J_el + J_t
    if eigen_rows:
        J_m, _ = assemble(m_jr, m_jc, m_jv, m_jw, (len(eigen_rows), nz), upper=False)
        J = ca.vertcat(J, J_m)
        ncon = n_eq + len(eigen_rows)
    H_el, _ = assemble(hr[:n_fem_h], hc[:n_fem_h], hv[:n_fem_h], hw[:n_fem_h], (nz, nz),
                       upper=True, cached=True)
    H_t, _ = assemble(hr[n_fem_h:], hc[n_fem_h:], hv[n_fem_h:], hw[n_fem_h:], (nz, nz),
                      upper=True)
    H = H_el + H_t
    Hgn, _ = assemble(hr_gn, hc_gn, hv_gn, hw_gn, (nz, nz), upper=True)
    grad_f = ca.gradient(f_all, zs)  # objective terms are small SX pieces: cheap

    # The distance objective alone, for reporting.
    ed_terms = []
    for cc in compiled:
        if cc.kind == "objective" and cc.distance:  # eq. 3's terms, not the penalties
            e = cc.fn(zphys[cc.vidx.tolist()])
            ed_terms.append(e * P[p_index[cc.parameter]] if cc.parameter is not None else e)
    E_d = ca.sum1(ca.vertcat(*ed_terms)) if ed_terms else ca.MX(0)
    p = ca.MX.sym("p", 0)
    extra = [P] if params else []  # the parameters: a last input, bound below
    functions = {
        "f": ca.Function("f", [zs, *extra], [f_all]),
        "E_d": ca.Function("E_d", [zs, *extra], [E_d]),
        "grad_f": ca.Function("grad_f", [zs, *extra], [f_all, grad_f]),
        "g": ca.Function("g", [zs, *extra], [g_all]),
        "jac_g": ca.Function("jac_g", [zs, *extra], [g_all, J]),
        "hess_lag": ca.Function("hess_lag", [zs, sigma, lam, *extra], [H]),
        "hess_lag_gn": ca.Function("hess_lag_gn", [zs, sigma, lam, *extra], [Hgn]),
        "ipopt_grad_f": ca.Function("nlp_grad_f", [zs, p, *extra], [f_all, grad_f]),
        "ipopt_jac_g": ca.Function("nlp_jac_g", [zs, p, *extra], [g_all, J]),
        "ipopt_hess_lag": ca.Function("nlp_hess_l", [zs, p, sigma, lam, *extra], [H]),
        "ipopt_hess_lag_gn": ca.Function("nlp_hess_l", [zs, p, sigma, lam, *extra], [Hgn]),
    }
    parametric = None
    if params:
        parametric = functions
        functions = _bind(parametric, params, nz)
    else:
        functions["symbols"] = (zs, f_all, g_all)
    z0 = init / var_scale
    secs = time.perf_counter() - t0
    log.info("design problem built: %d variables, %d constraints, %d Jacobian nonzeros, "
             "%.3f s", nz, ncon, J.nnz(), secs)
    return DesignProblem(
        fem=fem, n_poses=n_poses, terms=tuple(terms), n_variables=nz, n_constraints=ncon,
        var_scale=var_scale, row_scale=row_scale, obj_scale=objective_scale,
        lbz=lb / var_scale, ubz=ub / var_scale, z0=z0, blocks=ctx.blocks,
        functions=functions, fixed_rho=rho_fixed, replaced_rows=replaced,
        build_seconds=secs, labels=tuple(c.label for c in contribs),
        parameters=dict(params), parametric_functions=parametric,
        n_mode_rows=ncon - n_eq, callbacks=tuple(callbacks),
    )
