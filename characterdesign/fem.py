"""Linear simplicial finite elements with a Neo-Hookean material, assembled in casadi.

The energy density is written once (:mod:`characterdesign.materials`); casadi's AD gives the
element gradient, Hessian and the multiplier-weighted third derivatives. Each derivative is a
small SX :class:`casadi.Function` per element, ``map``-ped over all elements; nodal values are
gathered by constant index vectors and summed into global vectors and sparse matrices by
constant 0/1 scatter matrices. Nothing is differentiated globally, so building the functions
costs milliseconds per thousand elements (see ``studies/bench_fem.py``).

Conventions
-----------
* Positions are in the model's length unit; degrees of freedom are vertex-major:
  dof ``d * v + k`` is coordinate ``k`` of vertex ``v``.
* ``grad(x, rho)`` is dW/dx in newtons, i.e. ``-f_int`` of eq. 2; equilibrium is
  ``grad(x, rho) = f_ext``. Stiffness is d grad / dx [N per model unit].
* ``rho`` is the material weight per element, 1 = stiff, 0 = soft; the energy is eq. 15,
  ``w W_stiff + (1 - w) W_soft`` with the interpolation weight ``w = rho`` (``"linear"``, the
  paper's) or ``w = (c^rho - 1) / (c - 1)``, c = mu_stiff / mu_soft (``"geometric"``: mu
  grows log-uniformly with rho, mu(rho) = mu_soft c^rho; the bulk modulus is blended with the
  same weight, so it is log-uniform only if kappa has the same contrast). Both agree at rho = 0
  and 1.
* Elements with det F <= 0 (inverted) give an infinite energy and NaN forces and stiffness:
  never a finite, misleading value.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import threading
from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
import scipy.sparse as sp

from .materials import Material, neohookean_2d, neohookean_3d
from .mesh import Mesh
from .units import UNIT_TO_METRE  # noqa: F401  (also fem.UNIT_TO_METRE)

log = logging.getLogger(__name__)

__all__ = ["ElementKernels", "FemModel", "TripletAssembler", "dof_indices", "sparse_dm",
           "interpolation_weight", "INTERPOLATIONS"]

def sparse_dm(A) -> ca.DM:
    """A scipy sparse matrix as a casadi DM, built from its CSC arrays.

    ``ca.DM(scipy_matrix)`` goes through a slow generic path (seconds for 1e6 nonzeros)."""
    A = sp.csc_matrix(A)
    A.sum_duplicates()
    A.sort_indices()
    spars = ca.Sparsity(A.shape[0], A.shape[1], A.indptr.astype(np.int64).tolist(),
                        A.indices.astype(np.int64).tolist())
    return ca.DM(spars, A.data.astype(float))


def dof_indices(vertices: np.ndarray, dim: int) -> np.ndarray:
    """Vertex-major dof indices of ``vertices``: shape ``vertices.shape + (dim,)``."""
    v = np.asarray(vertices, dtype=np.int64)
    return v[..., None] * dim + np.arange(dim)


INTERPOLATIONS = ("linear", "geometric")


def interpolation_weight(rho, soft: Material, stiff: Material, interpolation: str):
    """Eq. 15's interpolation weight w(rho) (casadi or numpy): rho, or (c^rho - 1)/(c - 1)."""
    if interpolation == "linear":
        return rho
    if interpolation == "geometric":
        c = stiff.mu / soft.mu
        if abs(c - 1.0) < 1e-12:
            return rho
        return (c**rho - 1.0) / (c - 1.0)
    raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {interpolation!r}")


def _element_symbols(d: int):
    """The SX inputs of an element kernel: nodal positions ``xe`` (d (d + 1)), geometry
    ``geo`` (vec(Dm^-1) and the volume coefficient) and the material weight ``rho``."""
    return (ca.SX.sym("xe", d * (d + 1)), ca.SX.sym("geo", d * d + 1), ca.SX.sym("rho"))


def _element_energy(d: int, soft: Material, stiff: Material, interpolation: str, xe, geo, rho):
    """One element's energy (eq. 1, interpolated per eq. 15) and det F, as SX expressions of
    its nodal positions ``xe``, geometry ``geo`` (vec(Dm^-1) and volume coefficient) and
    material weight ``rho``."""
    Dminv = ca.reshape(geo[: d * d], d, d)
    coef = geo[d * d]
    X = ca.reshape(xe, d, d + 1)  # columns are nodal positions
    Ds = X[:, 1:] - ca.repmat(X[:, 0], 1, d)
    F = ca.mtimes(Ds, Dminv)
    J = ca.det(F)

    def psi(mat: Material):
        return neohookean_2d(F, mat.mu) if d == 2 else neohookean_3d(F, mat.mu, mat.kappa)

    wt = interpolation_weight(rho, soft, stiff, interpolation)
    return wt * (coef * psi(stiff)) + (1.0 - wt) * (coef * psi(soft)), J


@dataclass(frozen=True)
class ElementKernels:
    """Per-element casadi Functions for one element type and one pair of base materials.

    Inputs: ``xe`` (nloc,) deformed nodal positions [unit], element-local vertex-major;
    ``geo`` (d*d + 1,) rest data ``[vec(Dm^-1), c_e]`` with c_e the energy coefficient;
    ``rho`` material weight; ``lam`` (nloc,) multipliers.

    Functions: ``energy(xe, geo, rho) -> W``, ``grad -> (nloc,)``, ``hess -> (nloc, nloc)``,
    ``grad_rho(xe, geo, rho) -> (nloc,)`` (d grad / d rho), ``hess_lag(xe, geo, rho, lam) ->
    (nloc+1, nloc+1)`` the Hessian of ``lam . grad`` in ``(xe, rho)``, ``jdet(xe, geo) -> det F``.
    """

    dim: int
    energy: ca.Function
    grad: ca.Function
    hess: ca.Function
    grad_rho: ca.Function
    hess_lag: ca.Function
    jdet: ca.Function

    @property
    def nloc(self) -> int:
        return self.dim * (self.dim + 1)

    @classmethod
    def build(cls, dim: int, soft: Material, stiff: Material,
              interpolation: str = "linear") -> "ElementKernels":
        d = dim
        xe, geo, rho = _element_symbols(d)
        lam = ca.SX.sym("lam", d * (d + 1))
        w, J = _element_energy(d, soft, stiff, interpolation, xe, geo, rho)
        g = ca.gradient(w, xe)
        h = ca.jacobian(g, xe)
        g_rho = ca.jacobian(g, rho)
        z = ca.vertcat(xe, rho)
        hl = ca.hessian(ca.dot(lam, g), z)[0]
        ok = J > 0
        nan = np.nan

        def guard(expr, bad=nan):
            return ca.if_else(ok, expr, bad)

        opts = {"cse": True}
        return cls(
            dim=d,
            energy=ca.Function("elem_energy", [xe, geo, rho], [guard(w, np.inf)], opts),
            grad=ca.Function("elem_grad", [xe, geo, rho], [guard(g)], opts),
            hess=ca.Function("elem_hess", [xe, geo, rho], [guard(h)], opts),
            grad_rho=ca.Function("elem_grad_rho", [xe, geo, rho], [guard(g_rho)], opts),
            hess_lag=ca.Function("elem_hess_lag", [xe, geo, rho, lam], [guard(hl)], opts),
            jdet=ca.Function("elem_jdet", [xe, geo], [J], opts),
        )

    _NAMES = ("energy", "grad", "hess", "grad_rho", "hess_lag", "jdet")
    # Compiled: the kernels the solvers evaluate. grad builds the NLP's equilibrium rows g,
    # which casadi's nlpsol differentiates once when it is created (a compiled kernel has no
    # derivatives of its own), so its Jacobian is compiled with it (``_WITH_JACOBIAN``).
    # questionmark3d's stage-3 problem, the same 40 IPOPT iterations: function evaluations
    # 1.86-2.78 -> 1.33 s (g 0.42-0.54 -> 0.08 s), with bit-identical g and Jacobian values.
    # energy and jdet serve the forward solver (grampolo3d: 25.6 -> 4.0 and 12.0 -> 2.8 ms).
    # energy gets its Jacobian too, so that energy_expr stays differentiable (once).
    _COMPILED = ("energy", "grad", "hess", "grad_rho", "hess_lag", "jdet")
    _WITH_JACOBIAN = ("energy", "grad")

    @property
    def is_compiled(self) -> bool:
        return not self.hess.is_a("SXFunction")

    def compiled(self) -> "ElementKernels":
        """The same kernels compiled to C (:mod:`characterdesign.codegen`), or ``self`` if no
        compiler is available (logged)."""
        from .codegen import compiled_functions

        if self.is_compiled:
            return self
        funcs = compiled_functions({n: getattr(self, n) for n in self._COMPILED},
                                   with_jacobian=self._WITH_JACOBIAN)
        if funcs is None:
            return self
        return dataclasses.replace(self, **funcs)


def _mode_kernel_functions(dim: int, soft: Material, stiff: Material,
                           interpolation: str) -> dict[str, ca.Function]:
    """SX kernels of the stiffness along a fixed vector on one element, q_e = v_e^T H_e v_e
    (H_e the element stiffness, v_e the vector's nodal values): ``q(xe, geo, rho, ve)``, its
    gradient ``grad -> (nloc+1,)`` and Hessian ``hess -> (nloc+1, nloc+1)`` in ``(xe, rho)``.

    q_e is the energy's second derivative along v_e, by forward-mode AD (two directional
    derivatives), so that its Hessian, the energy's fourth derivatives contracted with v_e
    twice, stays small: 8.4k instructions in 3D, against 48.5k for the Hessian of
    v_e^T H_e v_e built from H_e."""
    d = dim
    xe, geo, rho = _element_symbols(d)
    ve = ca.SX.sym("ve", d * (d + 1))
    w, J = _element_energy(d, soft, stiff, interpolation, xe, geo, rho)
    q = ca.jtimes(ca.jtimes(w, xe, ve), xe, ve)
    z = ca.vertcat(xe, rho)
    ok = J > 0
    nan = np.nan
    opts = {"cse": True}
    return {
        "q": ca.Function("mode_q", [xe, geo, rho, ve], [ca.if_else(ok, q, nan)], opts),
        "grad": ca.Function("mode_grad", [xe, geo, rho, ve],
                            [ca.if_else(ok, ca.gradient(q, z), nan)], opts),
        "hess": ca.Function("mode_hess", [xe, geo, rho, ve],
                            [ca.if_else(ok, ca.hessian(q, z)[0], nan)], opts),
    }


@functools.lru_cache(maxsize=32)
def _mode_kernels(dim: int, soft: Material, stiff: Material, interpolation: str,
                  compiled: bool) -> dict[str, ca.Function]:
    """:func:`_mode_kernel_functions`, built (and compiled) once per process, on first use:
    only problems with eigenvalue rows need them."""
    funcs = _mode_kernel_functions(dim, soft, stiff, interpolation)
    if compiled:
        from .codegen import compiled_functions

        return compiled_functions(funcs) or funcs
    return funcs


@functools.lru_cache(maxsize=32)
def _element_kernels(dim: int, soft: Material, stiff: Material, interpolation: str,
                     compiled: bool) -> ElementKernels:
    """Kernels per (element type, materials, interpolation), built (and compiled) once per
    process."""
    k = ElementKernels.build(dim, soft, stiff, interpolation)
    return k.compiled() if compiled else k


class BufferedCall:
    """A casadi Function evaluated into numpy buffers (``Function.buffer``), one set per
    thread: no conversion of its inputs and outputs to and from casadi matrices. On
    grampolo3d's 20.7k tets the stiffness nonzeros (550k) took 98 ms per matrix through a
    plain call, about half of it converting the output. Inputs are given dense (as many
    values as the input has nonzeros); returns copies of the outputs' nonzeros."""

    def __init__(self, fn: ca.Function) -> None:
        self.fn = fn
        self._local = threading.local()

    def __getstate__(self):  # the buffers are per thread and process: made anew
        return {"fn": self.fn}

    def __setstate__(self, state) -> None:
        self.fn = state["fn"]
        self._local = threading.local()

    def __call__(self, *args) -> list[np.ndarray]:
        st = getattr(self._local, "state", None)
        if st is None:
            fn = self.fn
            buf, trigger = fn.buffer()
            ins = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
            outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            for i, r in enumerate(outs):
                buf.set_res(i, memoryview(r))
            st = self._local.state = (buf, trigger, ins, outs)
        buf, trigger, ins, outs = st
        if len(args) != len(ins):
            raise ValueError(f"{self.fn.name()} takes {len(ins)} inputs, got {len(args)}")
        for a, v in zip(ins, args):
            v = np.ravel(np.asarray(v, dtype=float))
            if v.size != a.size:
                raise ValueError(f"{self.fn.name()}: an input of {v.size} values for "
                                 f"{a.size} nonzeros")
            a[:] = v
        trigger()
        if buf.ret():
            raise RuntimeError(f"evaluating {self.fn.name()} failed (casadi return code "
                               f"{buf.ret()})")
        return [r.copy() for r in outs]


class TripletAssembler:
    """Sums (row, col, value) triplets into a casadi sparse matrix with a constant scatter.

    The sparsity is the set of distinct (row, col) pairs in CSC order; values are summed by a
    constant matrix (0/1, or per-triplet ``weights`` such as NLP scale factors), so the result
    stays an exact symbolic expression. With ``upper=True``
    only entries with row <= col are kept (IPOPT's Hessian convention): pass the triplets of a
    full symmetric matrix.
    """

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int], *,
                 upper: bool = False, weights: np.ndarray | None = None) -> None:
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        if rows.shape != cols.shape:
            raise ValueError("rows and cols must have the same length")
        n_trip = rows.size
        w = np.ones(n_trip) if weights is None else np.asarray(weights, dtype=float).ravel()
        if w.size != n_trip:
            raise ValueError("weights must have one entry per triplet")
        keep = np.flatnonzero(rows <= cols) if upper else np.arange(n_trip)
        r, c = rows[keep], cols[keep]
        key = c * shape[0] + r
        ukey, inv = np.unique(key, return_inverse=True)
        ur, uc = ukey % shape[0], ukey // shape[0]
        self.shape = shape
        self.n_triplets = n_trip
        # CSC arrays built directly, passed as lists (casadi converts lists several times
        # faster than numpy arrays, and than Sparsity.triplet's sort): on grampolo3d this
        # halved the assembly part of build_problem.
        colind = np.zeros(shape[1] + 1, np.int64)
        np.cumsum(np.bincount(uc, minlength=shape[1]), out=colind[1:])
        self.sparsity = ca.Sparsity(shape[0], shape[1], colind.tolist(), ur.tolist())
        # The scatter (n_unique, n_triplets): column t holds the weight of triplet t in the
        # row of its (row, col) pair; triplets not kept have empty columns.
        has = np.zeros(n_trip + 1, np.int64)
        has[keep + 1] = 1
        self.scatter = ca.DM(ca.Sparsity(ukey.size, n_trip, np.cumsum(has).tolist(),
                                         inv.ravel().tolist()), w[keep].tolist())
        self.rows, self.cols = ur, uc

    def __getstate__(self):  # the product's Function is made again at the first call
        state = self.__dict__.copy()
        state.pop("_fn", None)
        return state

    @property
    def nnz(self) -> int:
        return int(self.rows.size)

    def __call__(self, values: ca.MX) -> ca.MX:
        """The assembled sparse matrix for a (n_triplets,) vector of triplet values.

        A call of one casadi Function per assembler (made at the first call): an MX product
        with the scatter works out its sparsity anew each time (65 ms for grampolo3d's 3M
        stiffness triplets, and a build of its design problem assembles six such matrices),
        a call of the Function does not. The same product is evaluated either way."""
        fn = self.__dict__.get("_fn")
        if fn is None:
            v = ca.MX.sym("v", self.n_triplets)
            fn = self._fn = ca.Function("assemble", [v], [ca.mtimes(self.scatter, v)])
        return ca.MX(self.sparsity, fn(values))

    def numeric(self, values: np.ndarray) -> sp.csc_matrix:
        """The same assembly in numpy/scipy (for tests and the forward solver)."""
        nz = np.asarray(self.scatter.sparse() @ np.asarray(values).ravel()).ravel()
        return sp.csc_matrix((nz, (self.rows, self.cols)), shape=self.shape)


class FemModel:
    """Neo-Hookean FEM of a mesh made of a soft and a stiff base material.

    Parameters
    ----------
    mesh : Mesh
        Rest mesh [model length unit].
    soft, stiff : Material
        Base materials; rho = 0 is ``soft``, rho = 1 is ``stiff`` (eq. 15, 18).
        ``stiff`` defaults to ``soft`` (homogeneous character).
    unit : str
        The model's length unit (``"mm"``, ``"cm"``, ``"m"``, ...).
    thickness : float, optional
        Out-of-plane thickness of a 2D character [model unit]; required in 2D, forbidden in 3D.
    parallel : int
        Worker threads for the mapped element kernels (1 = serial).
    interpolation : ``"linear"`` (eq. 15 in rho) or ``"geometric"`` (eq. 15 in w(rho), moduli
        log-uniform in rho); see the module notes.
    compiled : evaluate the element kernels as compiled C code (True), in casadi's virtual
        machine (False), or by mesh size and ``CHARACTERDESIGN_COMPILE`` (None, the default:
        compiled from :data:`characterdesign.codegen.MIN_CELLS` elements). Same expressions
        either way; see :mod:`characterdesign.codegen`.
    gravity : (d,) gravitational acceleration [m/s^2] in the model's frame, or None (the
        default, as the paper: no body force). Each element's weight, its rest volume (2D:
        area x thickness) times its density ((1 - rho) soft + rho stiff: the materials'
        ``density``, required then), is split equally among its vertices:
        :meth:`body_force`. The elastic functions (``energy``, ``grad``, ``stiffness``) do not
        include it; the design problem's equilibrium rows and the forward solver add it.
    """

    def __init__(self, mesh: Mesh, soft: Material, stiff: Material | None = None, *,
                 unit: str = "mm", thickness: float | None = None, parallel: int = 1,
                 interpolation: str = "linear", compiled: bool | None = None,
                 gravity=None) -> None:
        from .codegen import wants_compiled

        if unit not in UNIT_TO_METRE:
            raise ValueError(f"unknown length unit {unit!r}; use one of {sorted(UNIT_TO_METRE)}")
        if mesh.dim == 2:
            if thickness is None or not np.isfinite(thickness) or thickness <= 0:
                raise ValueError(
                    f"a 2D model needs a positive thickness [model unit], got {thickness!r}"
                )
        elif thickness is not None:
            raise ValueError("thickness applies to 2D models only")
        self.mesh = mesh
        self.soft = soft
        self.stiff = soft if stiff is None else stiff
        self.unit = unit
        self.unit_scale = UNIT_TO_METRE[unit]
        self.thickness = thickness
        self.parallel = int(parallel)
        d = mesh.dim
        self.dim = d
        self.n_dof = mesh.n_vertices * d
        self.interpolation = interpolation
        self.compiled = compiled
        self.kernels = _element_kernels(d, self.soft, self.stiff, interpolation,
                                        wants_compiled(mesh.n_cells, compiled))
        nloc = self.kernels.nloc
        self.nloc = nloc
        # Element gather indices, (m, nloc), element-local vertex-major.
        self.elem_dofs = dof_indices(mesh.cells, d).reshape(mesh.n_cells, nloc)
        X = mesh.vertices[mesh.cells]  # (m, d+1, d)
        Dm = np.transpose(X[:, 1:, :] - X[:, :1, :], (0, 2, 1))  # (m, d, d), columns are edges
        Dminv = np.linalg.inv(Dm)
        s = self.unit_scale
        # W_e / s so that d(W_e / s)/dx_unit is a force in newtons:
        # 3D: V [unit^3] s^3 / s; 2D: A [unit^2] t [unit] s^3 / s.
        vol = mesh.volumes * (thickness if d == 2 else 1.0)
        self.energy_to_joule = s
        coef = vol * s**2
        self.geo = ca.DM(
            np.vstack([Dminv.transpose(0, 2, 1).reshape(mesh.n_cells, d * d).T, coef[None, :]])
        )  # (d*d + 1, m): vec(Dm^-1) column-major
        # Characteristic force [N]: mu_soft times a characteristic area [m^2].
        if d == 2:
            area = float(np.sum(mesh.volumes)) * s**2
            self.force_scale = self.soft.mu * np.sqrt(area) * thickness * s
        else:
            self.force_scale = self.soft.mu * (float(np.sum(mesh.volumes)) * s**3) ** (2 / 3)
        # Global scatter of element vectors into dofs.
        m = mesh.n_cells
        self._scatter_vec = sparse_dm(
            sp.csc_matrix(
                (np.ones(m * nloc), (self.elem_dofs.ravel(), np.arange(m * nloc))),
                shape=(self.n_dof, m * nloc),
            )
        )
        # Stiffness triplets of one pose: entry (a, b) of element e at e*nloc^2 + a + nloc*b.
        a = np.tile(np.arange(nloc), nloc)
        b = np.repeat(np.arange(nloc), nloc)
        self.k_rows = self.elem_dofs[:, a].ravel()
        self.k_cols = self.elem_dofs[:, b].ravel()
        self.gravity = None
        if gravity is not None:
            g = np.asarray(gravity, dtype=float)
            if g.shape != (d,) or not np.all(np.isfinite(g)):
                raise ValueError(f"gravity must be {d} finite numbers [m/s^2], got {gravity!r}")
            missing = [mat.name for mat in (self.soft, self.stiff) if mat.density is None]
            if missing:
                raise ValueError(f"gravity needs the materials' density (kg/m^3); "
                                 f"{', '.join(sorted(set(missing)))} has none")
            self.gravity = g
            vol_m3 = vol * s**3  # element volumes [m^3]
            # Nodal weight per element and coordinate [N], element-local vertex-major (m, nloc).
            share = np.tile(g, d + 1)[None, :] / (d + 1)
            self._weight_soft = (vol_m3 * self.soft.density)[:, None] * share
            self._weight_diff = (vol_m3 * (self.stiff.density - self.soft.density))[:, None] \
                * share

    def with_interpolation(self, interpolation: str) -> "FemModel":
        """The same model with another material interpolation (self if unchanged)."""
        if interpolation == self.interpolation:
            return self
        new = FemModel(self.mesh, self.soft, self.stiff, unit=self.unit,
                       thickness=self.thickness, parallel=self.parallel,
                       interpolation=interpolation, compiled=self.compiled,
                       gravity=self.gravity)
        # The stiffness pattern does not depend on the interpolation: its assembler (1.3 s on
        # grampolo3d's 20.7k tets) is shared, if made.
        for name in ("stiffness_assembler", "_stiffness_csc"):
            if name in self.__dict__:
                new.__dict__[name] = self.__dict__[name]
        return new

    # ------------------------------------------------------------------ gravity
    def body_force(self, rho=None) -> np.ndarray:
        """(n_dof,) nodal weights [N] of the layout ``rho`` (default soft); zeros without
        gravity. Sums to the total mass times g."""
        if self.gravity is None:
            return np.zeros(self.n_dof)
        r = self.rho_or_soft(rho)
        w = self._weight_soft + r[:, None] * self._weight_diff
        return np.bincount(self.elem_dofs.ravel(), weights=w.ravel(), minlength=self.n_dof)

    def body_force_expr(self, rho) -> ca.MX | ca.DM | None:
        """:meth:`body_force` of a symbolic (or constant) ``rho`` (m,), (n_dof,) [N]; None
        without gravity."""
        if self.gravity is None:
            return None
        base = ca.DM(self.body_force(np.zeros(self.mesh.n_cells)))
        if not np.any(self._weight_diff):
            return base
        return base + ca.mtimes(self._scatter_vec, ca.vec(
            ca.DM(self._weight_diff.T) * ca.repmat(ca.reshape(rho, 1, self.mesh.n_cells),
                                                   self.nloc, 1)))

    def body_force_rho_values(self) -> np.ndarray | None:
        """(m * nloc,) d body_force / d rho_e, matching :meth:`grad_rho_values`' entries
        (row ``elem_dofs[e, a]``, column e); None without gravity or when the two densities
        are equal."""
        if self.gravity is None or not np.any(self._weight_diff):
            return None
        return self._weight_diff.ravel()

    # ------------------------------------------------------------------ symbolic pieces
    def _map(self, f: ca.Function) -> ca.Function:
        m = self.mesh.n_cells
        if self.parallel > 1:
            return f.map(m, "thread", self.parallel)
        return f.map(m)

    @cached_property
    def _maps(self) -> dict[str, ca.Function]:
        k = self.kernels
        return {name: self._map(getattr(k, name)) for name in k._NAMES}

    def gather(self, x: ca.MX) -> ca.MX:
        """(nloc, m) element nodal positions from a (n_dof,) position vector."""
        return ca.reshape(x[self.elem_dofs.ravel().tolist()], self.nloc, self.mesh.n_cells)

    def _rho_row(self, rho: ca.MX) -> ca.MX:
        return ca.reshape(rho, 1, self.mesh.n_cells)

    def energy_expr(self, x: ca.MX, rho: ca.MX) -> ca.MX:
        """Total energy / unit_scale (so its gradient is in newtons)."""
        return ca.sum2(self._maps["energy"](self.gather(x), self.geo, self._rho_row(rho)))

    def grad_expr(self, x: ca.MX, rho: ca.MX) -> ca.MX:
        """(n_dof,) dW/dx = -f_int [N]."""
        ge = self._maps["grad"](self.gather(x), self.geo, self._rho_row(rho))  # (nloc, m)
        return ca.mtimes(self._scatter_vec, ca.vec(ge))

    def stiffness_values(self, x: ca.MX, rho: ca.MX) -> ca.MX:
        """(m * nloc^2,) stiffness triplet values matching ``k_rows``/``k_cols``."""
        he = self._maps["hess"](self.gather(x), self.geo, self._rho_row(rho))  # (nloc, m*nloc)
        m, nloc = self.mesh.n_cells, self.nloc
        # map horizontally concatenates the (nloc, nloc) blocks: element e in columns e*nloc..
        return ca.vec(ca.reshape(he, nloc * nloc, m))

    def grad_rho_values(self, x: ca.MX, rho: ca.MX) -> ca.MX:
        """(m * nloc,) d grad / d rho_e values; row ``elem_dofs[e, a]``, column e."""
        return ca.vec(self._maps["grad_rho"](self.gather(x), self.geo, self._rho_row(rho)))

    def hess_lag_values(self, x: ca.MX, rho: ca.MX, lam: ca.MX) -> ca.MX:
        """(m * (nloc+1)^2,) Hessian of lam . grad in (x, rho), element-local blocks.

        Block e is column-major over z_e = (xe, rho_e); see :meth:`hess_lag_index`.
        """
        m, nloc = self.mesh.n_cells, self.nloc
        lam_e = self.gather(lam)
        hl = self._maps["hess_lag"](self.gather(x), self.geo, self._rho_row(rho), lam_e)
        return ca.vec(ca.reshape(hl, (nloc + 1) ** 2, m))

    def hess_lag_index(self, x_offset: int, rho_offset: int | None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global (rows, cols) of :meth:`hess_lag_values` and a mask of the entries to keep.

        ``x_offset`` is where this pose's positions start in the variable vector; ``rho_offset``
        where the material weights start, or None if rho is fixed (its rows/cols are dropped).
        """
        m, nloc = self.mesh.n_cells, self.nloc
        z = np.hstack([self.elem_dofs + x_offset,
                       (np.arange(m)[:, None] + (rho_offset if rho_offset is not None else -1))])
        a = np.tile(np.arange(nloc + 1), nloc + 1)
        b = np.repeat(np.arange(nloc + 1), nloc + 1)
        rows, cols = z[:, a].ravel(), z[:, b].ravel()
        keep = np.ones(rows.size, dtype=bool)
        if rho_offset is None:
            keep = ((a < nloc) & (b < nloc))[None, :].repeat(m, axis=0).ravel()
        if self.interpolation == "linear":  # the energy is linear in rho: (rho, rho) is zero
            keep &= ~((a == nloc) & (b == nloc))[None, :].repeat(m, axis=0).ravel()
        return rows, cols, keep

    # ------------------------------------------------------------------ stiffness along v
    @cached_property
    def _mode_maps(self) -> dict[str, ca.Function]:
        from .codegen import wants_compiled

        funcs = _mode_kernels(self.dim, self.soft, self.stiff, self.interpolation,
                              wants_compiled(self.mesh.n_cells, self.compiled))
        return {name: self._map(f) for name, f in funcs.items()}

    def _mode_gather(self, v):
        """(nloc, m) element values of a vector: DM for numbers (checked), MX else."""
        if isinstance(v, ca.MX):  # symbolic (an eigenvector callback's output)
            return self.gather(v)
        v = np.asarray(v, dtype=float).ravel()
        if v.shape != (self.n_dof,) or not np.all(np.isfinite(v)):
            raise ValueError(f"a mode must be {self.n_dof} finite values, got shape {v.shape}")
        return ca.DM(v[self.elem_dofs].T)

    def mode_gradient_values(self, x: ca.MX, rho, v) -> ca.MX:
        """(m * (nloc+1),) gradient of v^T K(x, rho) v per element in z_e = (xe, rho_e),
        element-major (element e's entry c at e * (nloc+1) + c); ``v`` numbers or MX."""
        return ca.vec(self._mode_maps["grad"](self.gather(x), self.geo, self._rho_row(rho),
                                              self._mode_gather(v)))

    def mode_hessian_values(self, x: ca.MX, rho, v, weight) -> ca.MX:
        """(m * (nloc+1)^2,) ``weight`` times the Hessian of v^T K(x, rho) v in (x, rho),
        element-local blocks in :meth:`hess_lag_values`'s layout (so :meth:`hess_lag_index`
        indexes it)."""
        m, nloc = self.mesh.n_cells, self.nloc
        hq = self._mode_maps["hess"](self.gather(x), self.geo, self._rho_row(rho),
                                     self._mode_gather(v))
        return ca.vec(ca.reshape(hq, (nloc + 1) ** 2, m)) * weight

    def _mode_numeric(self, name, x, v, rho):
        return self._mode_maps[name](ca.DM(self._positions(x)[self.elem_dofs].T), self.geo,
                                     ca.DM(self.rho_or_soft(rho)[None, :]),
                                     self._mode_gather(v))

    def mode_curvature(self, x: np.ndarray, v: np.ndarray, rho=None) -> float:
        """v^T K(x, rho) v [N/unit x |v|^2] at numeric positions (``x`` (n, d) or (n_dof,))."""
        return float(ca.sum2(self._mode_numeric("q", x, v, rho)))

    def mode_gradient(self, x: np.ndarray, v: np.ndarray, rho=None) -> np.ndarray:
        """(n_dof + m,) the gradient of v^T K(x, rho) v in (x, rho) at numbers."""
        m, nloc = self.mesh.n_cells, self.nloc
        vals = np.asarray(self._mode_numeric("grad", x, v, rho)).T.reshape(m, nloc + 1)
        out = np.zeros(self.n_dof + m)
        np.add.at(out, self.elem_dofs.ravel(), vals[:, :nloc].ravel())
        out[self.n_dof:] = vals[:, nloc]
        return out

    # ------------------------------------------------------------------ numeric functions
    @cached_property
    def stiffness_assembler(self) -> TripletAssembler:
        return TripletAssembler(self.k_rows, self.k_cols, (self.n_dof, self.n_dof))

    @cached_property
    def functions(self) -> dict[str, ca.Function]:
        """casadi Functions of one pose: ``energy(x, rho)`` [J], ``grad(x, rho)`` [N],
        ``stiffness(x, rho)`` sparse [N/unit], ``jdet(x)`` per element det F."""
        x = ca.MX.sym("x", self.n_dof)
        rho = ca.MX.sym("rho", self.mesh.n_cells)
        asm = self.stiffness_assembler
        kv = self.stiffness_values(x, rho)
        K = asm(kv)
        jd = ca.vec(self._maps["jdet"](self.gather(x), self.geo))
        return {
            # The stiffness' CSC nonzeros as one dense vector (see :meth:`stiffness`).
            # Dense outputs (a structural zero made explicit): BufferedCall hands out the
            # nonzeros.
            "stiffness_nonzeros": ca.Function("stiffness_nonzeros", [x, rho],
                                              [ca.densify(ca.mtimes(asm.scatter, kv))]),
            "energy": ca.Function("energy", [x, rho], [self.energy_to_joule
                                                       * self.energy_expr(x, rho)]),
            "grad": ca.Function("grad", [x, rho], [ca.densify(self.grad_expr(x, rho))]),
            "stiffness": ca.Function("stiffness", [x, rho], [K]),
            "jdet": ca.Function("jdet", [x], [ca.densify(jd)]),
        }

    def rho_or_soft(self, rho: np.ndarray | float | None) -> np.ndarray:
        """Per-element material weights; None means all soft."""
        m = self.mesh.n_cells
        if rho is None:
            return np.zeros(m)
        a = np.asarray(rho, dtype=float)
        if a.ndim > 1 or (a.ndim == 1 and a.size not in (1, m)):
            raise ValueError(f"material weights rho must be one value or {m} (one per element), "
                             f"got shape {a.shape}")
        r = np.broadcast_to(a, (m,)).copy()
        if not np.all(np.isfinite(r)):
            raise ValueError("material weights rho contain non-finite values")
        # (IPOPT may end a bound's width of 1e-8 outside it: bound_relax_factor.)
        out = np.flatnonzero((r < -1e-6) | (r > 1 + 1e-6))
        if out.size:
            raise ValueError(f"material weights rho must lie in [0, 1] (0 soft, 1 stiff); "
                             f"elements {out[:10].tolist()} have {r[out[:10]].round(6).tolist()}")
        return r

    @cached_property
    def _calls(self) -> dict[str, BufferedCall]:
        """The numeric functions evaluated into numpy buffers."""
        return {name: BufferedCall(self.functions[name])
                for name in ("energy", "grad", "stiffness_nonzeros", "jdet")}

    def _positions(self, x) -> np.ndarray:
        """``x`` as (n_dof,): given as (n, d) or (n_dof,), nothing else (a transposed array
        has the right size and the wrong meaning)."""
        x = np.asarray(x, dtype=float)
        n, d = self.mesh.n_vertices, self.dim
        if x.shape not in ((n, d), (n * d,)):
            raise ValueError(f"positions of shape {x.shape}; this mesh needs ({n}, {d}) or "
                             f"({n * d},)")
        return x.ravel()

    def energy(self, x: np.ndarray, rho=None) -> float:
        """Total elastic energy [J] at positions ``x`` (n, d) or (n_dof,) [unit]."""
        return float(self._calls["energy"](self._positions(x), self.rho_or_soft(rho))[0][0])

    def grad(self, x: np.ndarray, rho=None) -> np.ndarray:
        """dW/dx = -f_int [N], shape (n_dof,)."""
        return self._calls["grad"](self._positions(x), self.rho_or_soft(rho))[0]

    def internal_forces(self, x: np.ndarray, rho=None) -> np.ndarray:
        """f_int of eq. 2 [N], shape (n, d)."""
        return -self.grad(x, rho).reshape(-1, self.dim)

    @cached_property
    def _stiffness_csc(self) -> tuple[np.ndarray, np.ndarray]:
        """(row indices, column pointers) of the stiffness in CSC order: the assembler's."""
        asm = self.stiffness_assembler
        colind = np.zeros(self.n_dof + 1, np.int64)
        np.cumsum(np.bincount(asm.cols, minlength=self.n_dof), out=colind[1:])
        return asm.rows.astype(np.int32), colind.astype(np.int32)

    def stiffness(self, x: np.ndarray, rho=None) -> sp.csc_matrix:
        """Sparse tangent stiffness d grad / dx [N/unit], (n_dof, n_dof), symmetric.

        Built from the nonzeros (evaluated into a buffer) and the assembler's constant
        indices: on grampolo3d 0.032 s per matrix, against 0.098 s through a plain casadi
        call and its conversion of the 550k nonzeros."""
        rows, colind = self._stiffness_csc
        data = self._calls["stiffness_nonzeros"](self._positions(x), self.rho_or_soft(rho))[0]
        return sp.csc_matrix((data, rows, colind), shape=(self.n_dof, self.n_dof))

    def jdet(self, x: np.ndarray) -> np.ndarray:
        """(m,) det F of each element at ``x``; <= 0 means inverted."""
        return self._calls["jdet"](self._positions(x))[0]
