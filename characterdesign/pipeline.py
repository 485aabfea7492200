"""Designing a model folder: the stages it asks for, each verified by re-simulation and
checkpointed, then the results folder.

Stages: initial actuation (the user's pins or clamps, or stage 1's automatic selection for an
admissible count range), locations (stage 2: sliding pins, or strings to a support ring) and
materials (stage 3: a two-material layout), each warm-started from the one before.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .actuators import ClampActuators, PinActuators, TargetDistance
from .sliding import SlidingStrings
from .fem import FemModel
from .forward import ForwardSolveError, Loading, simulate
from .io import Model
from .mesh_io import _atomic_stream, _atomic_text, _atomic_write
from .problem import DesignProblem, build_problem
from .solvers import SOLVERS, solve
from .solvers.result import SolveResult

log = logging.getLogger(__name__)

__all__ = ["DesignRun", "StageRecord", "design_model", "stage_config", "stage_key",
           "save_checkpoint", "load_checkpoint", "pose_errors", "resimulate", "write_results",
           "check_results_folder", "ResultsFolderError", "final_checkpoint",
           "actuator_points", "model_stages", "check_stage_tables", "SOLVERS", "solve"]

class UnsupportedModelError(ValueError):
    """The model asks for a feature that is not implemented yet."""


def pose_errors(model: Model, x: np.ndarray) -> list[dict]:
    """Table 1's metric per pose: max and mean Euclidean distance [unit] between the tracked
    points of ``x`` (n_poses, n, d) and the targets."""
    e = TargetDistance(model.targets, model.tracked).pose_errors(x)
    return [{"pose": name, "max": float(mx), "mean": float(mn)}
            for name, (mx, mn) in zip(model.pose_names, e)]


def _clamp_path_branches(motions: list, dim: int, flips: list | None = None):
    """Rigid clamp motions to try for the forward path: first the one with the clamps the
    twist of the pose says (``flips``, per clamp of the concatenated terms, from
    :func:`clamp_flip_parity`; None: as optimized) and, if no clamp stands still, the
    complementary set (the same parity relative to the first clamp), then the others: as
    optimized, then (3D) with a clamp's rotation vector r of angle theta replaced by the same
    end rotation turned the other way round, r (1 - 2 pi / theta), one clamp at a time
    (largest rotation first), then all. A rotation vector from a fit has |r| <= pi, so a clamp
    that turns by more than half a turn needs the other way round: the path t r would twist
    the character the wrong way and land on another equilibrium branch."""
    if dim != 3 or not motions or flips is None:
        yield from _clamp_path_branches_ordered(motions, dim)
        return

    def flipped(which):
        out, k = [], 0
        for m in motions:
            n = m.shape[0]
            out.append(_turned_other_way(m, np.asarray(which[k:k + n], bool)))
            k += n
        return out

    tried = [flipped(flips)]
    if all(float(np.linalg.norm(row[:3])) > 1e-9 for m in motions for row in m):
        # No clamp stands still: the parity is relative to the first clamp, taken as it is.
        # The complementary set (that clamp flipped, and every other one that was not) has
        # the same relative twist modulo two turns.
        tried.append(flipped([not f for f in flips]))
    yield from tried
    for mos in _clamp_path_branches_ordered(motions, dim):
        if not any(all(np.array_equal(a, b) for a, b in zip(mos, t)) for t in tried):
            yield mos


def _turned_other_way(m: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """Clamp motions (k, 6) with the rotation vectors r of the rows ``which`` (default all)
    replaced by the same end rotation turned the other way round, r (1 - 2 pi / |r|); rows
    that do not rotate stay."""
    f = m.copy()
    th = np.linalg.norm(m[:, :3], axis=1)
    big = th > 1e-9 if which is None else (th > 1e-9) & which
    f[big, :3] = m[big, :3] * (1.0 - 2.0 * np.pi / th[big])[:, None]
    return f


def _clamp_path_branches_ordered(motions: list, dim: int):
    yield motions
    if dim != 3 or not motions:
        return
    flipped = [_turned_other_way(m) for m in motions]
    items = [(c, k, float(np.linalg.norm(m[k, :3])))
             for c, m in enumerate(motions) for k in range(m.shape[0])]
    items = [it for it in items if it[2] > 1e-9]
    for c, k, _ in sorted(items, key=lambda it: -it[2]):
        mos = [m.copy() for m in motions]
        mos[c][k] = flipped[c][k]
        yield mos
    if len(items) > 1:
        yield flipped


def _quaternion(r: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternion at the end of the rotation path R(t r), t = 0..1 (for |r| > pi
    its w is negative: the path's own sign, not scipy's canonical one)."""
    th = float(np.linalg.norm(r))
    if th < 1e-12:
        return np.array([0.0, 0.0, 0.0, 1.0])
    return np.concatenate([np.sin(th / 2) * r / th, [np.cos(th / 2)]])


def clamp_flip_parity(fem: FemModel, x: np.ndarray, groups: list, rotations: list
                      ) -> list[bool] | None:
    """Which 3D clamps' paths must turn the other way round to reach the pose ``x``: the
    rotation of every element (polar decomposition of its deformation gradient), as a
    quaternion made sign-continuous over the element adjacency (breadth first from a
    reference clamp), ends at a clamp with the sign of its path R(t r) (flip False) or with
    the opposite one (True: the body is twisted by the other way round, r (1 - 2 pi / |r|)).

    ``groups`` are the clamps' vertex groups and ``rotations`` their rotation vectors. The
    reference is a clamp that does not rotate, else the first one, taken as it is (the
    bundled clamp models, questionmark2d/3d, turn both end caps). A rotation's quaternion
    only tells the twist modulo two turns, so with a rotating reference only the flips
    relative to it are known (:func:`_clamp_path_branches` tries the complementary set
    next). A clamp that does not rotate is never flipped (the other way round of no rotation
    has no axis). None if not every clamp could be reached (a disconnected mesh) or a clamp
    touches no element.
    """
    from scipy.sparse.csgraph import breadth_first_order
    from scipy.spatial.transform import Rotation

    mesh = fem.mesh
    T, X = mesh.cells, mesh.vertices
    Dm = np.transpose(X[T[:, 1:]] - X[T[:, [0]]], (0, 2, 1))
    Ds = np.transpose(x[T[:, 1:]] - x[T[:, [0]]], (0, 2, 1))
    U, _, Vt = np.linalg.svd(Ds @ np.linalg.inv(Dm))
    U[np.linalg.det(U @ Vt) < 0, :, -1] *= -1  # a proper rotation (inverted: not expected)
    q = Rotation.from_matrix(U @ Vt).as_quat()  # (m, 4), x y z w
    owner = []
    in_group = np.zeros((len(groups), mesh.n_vertices), bool)
    for k, g in enumerate(groups):
        in_group[k, np.asarray(g)] = True
        count = in_group[k][T].sum(axis=1)
        if count.max() == 0:
            return None
        owner.append(int(np.argmax(count)))  # the element most inside the clamp
    th = [float(np.linalg.norm(r)) for r in rotations]
    ref = next((k for k in range(len(groups)) if th[k] < 1e-9), 0)
    order, pred = breadth_first_order(mesh.adjacency, owner[ref], directed=False,
                                      return_predecessors=True)
    seen = np.zeros(mesh.n_cells, bool)
    seen[order] = True
    if not all(seen[e] for e in owner):
        return None
    if q[owner[ref]] @ _quaternion(rotations[ref]) < 0:
        q[owner[ref]] *= -1
    for e in order[1:]:
        if q[e] @ q[pred[e]] < 0:
            q[e] *= -1
    return [k != ref and th[k] > 1e-9 and bool(q[owner[k]] @ _quaternion(rotations[k]) < 0)
            for k in range(len(groups))]


def resimulate(fem: FemModel, model: Model, problem: DesignProblem | None,
               result: SolveResult, terms, *, match_tol: float = 1e-6, rho=None,
               positions: list | None = None) -> dict:
    """Forward-simulate the design under its actuation and compare with the optimizer's poses.

    Pins are re-simulated as a fabricated character is posed: the pin points are held at the
    optimized positions (pins in holes of a plate, moved there in straight lines), the rest of
    the body finds its equilibrium from the rest shape. Clamps are moved along their rigid path
    R(t r), t t_vec to the optimized motion. Pins between vertices (stage 2, kernel weights)
    hold their weighted points x_w = W x at the optimized positions (``Loading.held_points``).

    Returns a dict with the per-pose max distance [unit] between the optimizer's and the forward
    equilibrium, its maximum relative to the model size, forward-solver statistics, and ``ok``:
    every forward solve converged and landed within ``match_tol`` x size of the optimizer's
    poses (otherwise the forward path found another equilibrium branch, or the design is not
    what the optimizer claims), and no optimizer's pose is an unstable equilibrium. Each pose
    has ``stable`` and ``lowest_eigenvalue`` [N / unit]: :func:`~characterdesign.forward.
    stability` of the optimizer's pose with the actuator points held there (None where not
    known: an actuator kind it does not know, an inverted element, no definite shift; the
    eigenvalue also where ARPACK did not converge). The design problem asks for equilibrium
    only, and an unstable one is not a pose a fabricated character keeps; the forward solve
    from rest, an energy descent, usually ends at a stable state, so its match alone does not
    say it.

    ``problem`` may be None (a stage restored from a checkpoint) with the layout given as
    ``rho``; ``fem`` may then model other physics than the design's (``characterdesign
    simulate --design``: e.g. gravity). ``positions``, a list, receives each pose's forward
    equilibrium (n, d), or None where the solve failed.
    """
    rho = problem.rho(result.z) if problem is not None else fem.rho_or_soft(rho)
    n_poses = result.x.shape[0]
    X = model.mesh.vertices
    n, d = X.shape
    per_pose = []
    clamps = [t for t in terms if isinstance(t, ClampActuators)]
    for i in range(n_poses):
        xi = result.x[i]
        motions = [t.motions(result.values, n_poses, fem.dim)[i] for t in clamps]
        best_x = None

        def loading_with(clamp_motions):
            verts, paths = [], []
            held_pts = None
            for t in terms:
                if isinstance(t, PinActuators) and t.vertices is not None:
                    v = t.vertices
                    verts.append(v)
                    paths.append(lambda s, v=v: X[v] + s * (xi[v] - X[v]))
                elif isinstance(t, PinActuators):  # pins between vertices: held points
                    W = t.weight_matrix(n)
                    held_pts = (W, W @ xi)
            for t, mo in zip(clamps, clamp_motions):
                verts.append(np.concatenate(t.groups))
                paths.append(t.path(mo, X, fem.dim))
            strings = []
            for t in terms:
                if isinstance(t, SlidingStrings):
                    strings += t.string_loads(result.values, i, n_poses, model.mesh)
            held = np.concatenate(verts) if verts else np.zeros(0, np.int64)
            return Loading(
                strings=strings, prescribed_vertices=held,
                prescribed_positions=(lambda s: np.concatenate([p(s) for p in paths]))
                if paths else None,
                held_points=held_pts)

        flips = None
        if d == 3 and any(not t.fixed for t in clamps):
            groups = [g for t in clamps for g in t.groups]
            rots = [row[:3] for mo in motions for row in mo]
            flips = clamp_flip_parity(fem, xi, groups, rots)
        rec = None
        for branch, mos in enumerate(_clamp_path_branches(motions, d, flips)):
            try:
                fr = simulate(fem, loading_with(mos), rho)
                dist = float(np.max(np.linalg.norm(fr.x - xi, axis=1)))
                if rec is None or not rec["converged"] or dist < rec["distance"]:
                    best_x = fr.x
                    rec = {"pose": model.pose_names[i], "distance": dist,
                           "iterations": fr.iterations, "load_steps": fr.load_steps,
                           "residual": fr.residual, "converged": True, "path_branch": branch,
                           "twist_flips": flips}
            except ForwardSolveError as exc:
                if rec is None or not rec["converged"]:
                    rec = {"pose": model.pose_names[i], "distance": float("nan"),
                           "iterations": exc.iterations, "residual": exc.residual,
                           "converged": False, "error": str(exc), "path_branch": branch,
                           "twist_flips": flips}
                continue
            if dist <= match_tol * model.size:
                break
        st = _stability(fem, terms, result.values, n_poses, i, xi, rho)
        rec["stable"] = None if st is None else bool(st.stable)
        rec["lowest_eigenvalue"] = (None if st is None or not np.isfinite(st.lowest_eigenvalue)
                                    else st.lowest_eigenvalue)
        per_pose.append(rec)
        if positions is not None:
            positions.append(best_x)
    # A pose that failed has no distance: then neither has the design (Python's max skips a
    # NaN that is not first, and reported a finite worst beside a failed pose).
    worst = (float("nan") if not all(p["converged"] for p in per_pose)
             else max((p["distance"] for p in per_pose), default=0.0))
    rel = worst / model.size if np.isfinite(worst) else float("nan")
    return {"poses": per_pose, "max_distance": worst, "relative": rel,
            "tolerance": match_tol,
            "ok": (all(p["converged"] and p.get("stable") is not False for p in per_pose)
                   and bool(rel <= match_tol))}


def _stability(fem, terms, values, n_poses, i, x, rho):
    """Stability of pose ``i``'s state ``x`` with the actuator points held there (None if a
    term is neither a known actuator nor a known objective or regularizer term, or if it
    cannot be computed: logged)."""
    from .forward import stability
    from .modes import EigenvalueBound
    from .regularizers import MaterialWeights, SparseForces, _RhoRegularizer
    from .stages import _holding_loading

    actuators = [t for t in terms if isinstance(t, (PinActuators, ClampActuators,
                                                    SlidingStrings))]
    known = (PinActuators, ClampActuators, SlidingStrings, TargetDistance, SparseForces,
             MaterialWeights, _RhoRegularizer, EigenvalueBound)
    if not all(isinstance(t, known) for t in terms):
        return None
    try:
        return stability(fem, _holding_loading(fem, actuators, values, i, n_poses, x, rho),
                         x, rho)
    except (np.linalg.LinAlgError, ValueError) as exc:  # no definite shift, inverted element
        log.warning("pose %d: stability not known (%s)", i + 1, exc)
        return None


@dataclass(frozen=True, eq=False)
class StageRecord:
    """One finished stage: its problem, solver result, Table-1 errors, re-simulation check,
    actuator terms and stage-specific details (stage 1 path, stage 3 steps).

    ``rho`` is the per-element material weight of the stage's solution and ``build_seconds``
    the problem's build time. A record restored from a checkpoint (``restored``) has
    ``problem`` None (casadi functions are not stored; every result is), and its details have
    no ``problem`` either. ``config`` is the stage's resolved settings as it ran
    (:func:`stage_settings`: the stage config dataclass's fields and the solver name; a user
    layout's solver settings), design.json's ``stages[i].config``; None in a record of an
    older version.
    """

    name: str
    problem: DesignProblem | None
    result: SolveResult
    errors: list
    resim: dict
    terms: tuple
    seconds: float
    details: object = None
    rho: np.ndarray | None = None
    build_seconds: float = float("nan")
    restored: bool = False
    config: dict | None = None


def _record(name, problem, result, errors, resim, terms, seconds, details=None,
            config=None) -> StageRecord:
    return StageRecord(name, problem, result, errors, resim, tuple(terms), seconds, details,
                       rho=np.asarray(problem.rho(result.z), float),
                       build_seconds=float(problem.build_seconds), config=config)


@dataclass(frozen=True, eq=False)
class DesignRun:
    """A finished design: the stages in order; the final stage's data at top level."""

    model: Model
    fem: FemModel
    stages: tuple
    seconds: float

    @property
    def final(self) -> StageRecord:
        return self.stages[-1]

    @property
    def problem(self) -> DesignProblem | None:
        """The final stage's problem (None if that stage was restored from a checkpoint)."""
        return self.final.problem

    @property
    def rho(self) -> np.ndarray:
        """(m,) material weight per element of the final design."""
        return self.final.rho

    @property
    def result(self) -> SolveResult:
        return self.final.result

    @property
    def errors(self) -> list:
        return self.final.errors

    @property
    def resim(self) -> dict:
        return self.final.resim

    @property
    def terms(self) -> tuple:
        return self.final.terms

    @property
    def stage1(self):
        return next((s.details for s in self.stages if s.name == "initial_actuation"), None)

    @property
    def ok(self) -> bool:
        """Every stage's solver converged and its re-simulation matched."""
        return all(s.result.success and s.resim["ok"] for s in self.stages)


def _initial_positions(model: Model, fem: FemModel) -> np.ndarray:
    """Start positions per pose: the full targets where every vertex has one (and no element
    is inverted there); for embedded (surface) targets, the elastic extension of the surface
    displacement (boundary vertices moved like their nearest surface points, interior by a
    forward solve); the rest shape where neither works."""
    n, d = model.mesh.n_vertices, model.mesh.dim
    x = np.broadcast_to(model.mesh.vertices, (model.n_poses, n, d)).copy()
    if model.full_targets is not None:
        for i in range(model.n_poses):
            if np.min(fem.jdet(model.full_targets[i])) > 0:
                x[i] = model.full_targets[i]
            else:
                log.warning("pose %s has inverted elements; starting it from the rest shape",
                            model.pose_names[i])
        return x
    from scipy.spatial import cKDTree

    A = model.tracked_matrix()
    rest_pts = A @ model.mesh.vertices  # tracked points at rest (the input surface)
    b = model.mesh.boundary_vertices
    dist, idx = cKDTree(rest_pts).query(model.mesh.vertices[b], k=min(4, rest_pts.shape[0]))
    w = 1.0 / np.maximum(dist, 1e-12 * model.size) ** 2
    w /= w.sum(axis=1, keepdims=True)
    for i in range(model.n_poses):
        u = model.targets[i] - rest_pts
        ub = np.einsum("bk,bkd->bd", w, u[idx])
        try:
            fr = simulate(fem, Loading(prescribed_vertices=b,
                                       prescribed_positions=model.mesh.vertices[b] + ub))
            x[i] = fr.x
        except ForwardSolveError as exc:
            log.warning("pose %s: elastic extension of the targets failed (%s); starting from "
                        "the rest shape", model.pose_names[i], exc)
    return x


def stage_config(model: Model, table: str, cls, **fixed):
    """A stage config dataclass from the model's ``[table]`` (all keys optional); ``fixed``
    values win (a table's ``solver`` key is read by the pipeline, see ``_stage_solver``)."""
    allowed = ({f.name for f in dataclasses.fields(cls)} - (set(fixed) - {"solver"})
               - {"count", "candidates"})
    cfg = dict(model.config.get(table, {}))
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"[{table}]: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    if "eps_schedule" in cfg:
        cfg["eps_schedule"] = tuple(cfg["eps_schedule"])
    # Integer settings: a whole-number float (4.0, as a sweep's range gives) is that integer;
    # 2.5 is refused here, not by a TypeError deep in the stage.
    ints = {f.name for f in dataclasses.fields(cls)
            if str(f.type).replace(" ", "") in ("int", "int|None", "Optional[int]")}
    for k in ints & set(cfg):
        v = cfg[k]
        if isinstance(v, float) and v.is_integer():
            cfg[k] = int(v)
        elif v is not None and (isinstance(v, bool) or not isinstance(v, int)):
            raise ValueError(f"[{table}].{k} must be an integer, got {v!r}")
    cfg.update(fixed)
    return cls(**cfg)


def _stage_dataclass(model: Model, stage: str, solver: str):
    """The config dataclass a stage runs with (``stage``: ``actuation``, ``locations`` or
    ``materials``; ``solver`` the stage's, :func:`_stage_solver`), or None for a user layout
    (no stage-1 config)."""
    from .stages import Stage1Config, Stage2Config, Stage3Config

    if stage == "actuation":
        if model.actuator_count is None:
            return None
        return stage_config(model, "stage1", Stage1Config, count=model.actuator_count,
                            solver=solver)
    if stage == "locations":
        return stage_config(model, "stage2", Stage2Config, solver=solver)
    return stage_config(model, "stage3", Stage3Config)


def _user_layout_settings(model: Model, solver: str, options: dict) -> dict:
    """A user layout's solver settings: the solver, its options (``tol``, ...), the start
    (``[solver].start``) and the target homotopy's steps; strings also the strings' solver."""
    from .stages import Stage1Config

    start = model.solver.get("start", "equilibrium")
    # Clamps default to the direct solve: linear blends of positions under large end-cap
    # rotations are not poses of the bar (on a coarse question mark the t = 0.5 step did not
    # converge in 500 iterations).
    steps = int(model.solver.get("homotopy_steps",
                                 1 if model.actuator_kind == "clamp" or start == "equilibrium"
                                 else 4))
    out = {"solver": solver, "options": dict(options), "start": start, "homotopy_steps": steps}
    if model.actuator_kind == "string":
        out["string_solver"] = model.config.get("stage1", {}).get("string_solver",
                                                                  Stage1Config.string_solver)
    return out


def _json_safe(obj):
    """``obj`` as JSON data: tuples and arrays as lists, numpy scalars as Python ones, any
    other object as its text (a non-finite float stays: :func:`design_json` writes it as
    null)."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (str, bool, int, float)):
        return obj
    return str(obj)


def stage_settings(model: Model, stage: str, solver: str, options: dict | None = None) -> dict:
    """The resolved settings of one stage as :func:`design_model` runs it, as JSON data
    (design.json's ``stages[i].config``): ``solver`` (the stage's solver name) and every
    field of its config dataclass (``dataclasses.asdict`` of the Stage1Config, Stage2Config or
    Stage3Config, code defaults included); a user layout (no stage-1 config) its solver
    settings only (:func:`_user_layout_settings`: ``solver``, ``options``, ``start``,
    ``homotopy_steps``, strings also ``string_solver``)."""
    cfg = _stage_dataclass(model, stage, solver)
    if cfg is None:
        return _json_safe(_user_layout_settings(model, solver, options or {}))
    return _settings_of(cfg, solver)


def _settings_of(cfg, solver: str) -> dict:
    """A stage config dataclass and its solver name as :func:`stage_settings` gives them."""
    return {"solver": solver, **_json_safe(dataclasses.asdict(cfg))}


@functools.cache
def code_digest() -> str:
    """20 hex digits of SHA-256 over the package's own source files (every
    ``characterdesign/**/*.py``, by relative path and content): computed once per process.
    Part of the checkpoint key (:func:`stage_key`) and of a sweep run's key, so that a result
    computed by other code is not reused when the version number was not bumped; written to
    design.json as ``code_digest``."""
    import hashlib

    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()[:20]


def actuator_terms_with_solution(terms, values: dict, n_poses: int, dim: int) -> list:
    """Copies of the actuator terms starting from a solution's actuation (for the next stage)."""
    out = []
    for t in terms:
        if isinstance(t, PinActuators):
            q = t.forces(values, len(values["x"][0]), n_poses, dim)
            if t.vertices is not None:
                out.append(PinActuators(t.vertices, init=q))
            else:
                out.append(PinActuators(weights=t.weights, init=q, locations=t.locations))
        elif isinstance(t, ClampActuators):
            out.append(ClampActuators(t.groups, init=t.motions(values, n_poses, dim),
                                      fixed=t.fixed))
        elif isinstance(t, SlidingStrings):
            out.append(t.with_values(values, n_poses, dim))
    return out


PHYSICS_2D = ("incompressible plane-stress Neo-Hookean plate (eq. 1 with the thickness "
              "stretch 1 / det F): in-plane E = 6 mu_Pa, Poisson's ratio 0.5; kappa_Pa, "
              "youngs_modulus_Pa and poisson_ratio (the material's 3D values) are not used")
PHYSICS_3D = ("compressible Neo-Hookean solid, eq. 1 in its stress-free form "
              "mu (J^-2/3 tr C - 3) + kappa / 2 (J - 1)^2 (mu_Pa, kappa_Pa), on linear "
              "tetrahedra")
STAGE_TABLES = {"actuation": "stage1", "locations": "stage2", "materials": "stage3"}
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_SCHEMA = "characterdesign.checkpoint/1"


def _digest(h, obj) -> None:
    """Feed arrays, sparse matrices and JSON-able data into a hash, deterministically."""
    import scipy.sparse as sp

    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif sp.issparse(obj):
        c = sp.csr_matrix(obj)
        for part in (c.indptr, c.indices, c.data, np.asarray(c.shape)):
            _digest(h, part)
    elif isinstance(obj, (list, tuple)) and any(isinstance(v, (np.ndarray, list, tuple, dict))
                                                or sp.issparse(v) for v in obj):
        h.update(f"[{len(obj)}".encode())  # element by element: str() of an array elides
        for v in obj:
            _digest(h, v)
    elif isinstance(obj, dict) and any(isinstance(v, np.ndarray) or sp.issparse(v)
                                       for v in obj.values()):
        h.update(f"{{{len(obj)}".encode())
        for k in sorted(obj, key=str):
            _digest(h, str(k))
            _digest(h, obj[k])
    else:
        h.update(json.dumps(obj, sort_keys=True, default=str).encode())


def stage_key(model: Model, solver: str, options: dict, stages: list[str], *,
              configs: list | None = None) -> str:
    """The checkpoint key of the last of ``stages``: a hash of everything its result depends
    on (package version and source, :func:`code_digest`; mesh, targets, the model's settings
    without the tables of later stages, solver and options, the stages run so far and their
    resolved settings). The settings enter both as the TOML table and as the resolved
    :class:`~characterdesign.io.Model` fields the stages use (materials, thickness, actuators,
    clamps, fixed groups, ring, gravity, solver), so a model changed in Python
    (``dataclasses.replace``) does not restore another model's checkpoint; and as each
    stage's config dataclass (:func:`stage_settings`), code defaults included, so a changed
    default (``Stage3Config.k_soft``) does not either.

    ``configs`` : the :func:`stage_settings` of each of ``stages`` as run (what
    :func:`design_model` passes: each with its own solver); default: resolved here, the last
    stage with ``solver`` and ``options``, the earlier ones with their own solver keys.
    With ``[stage3] layout_model`` and stage 3 among ``stages``, the files of that folder
    count too (a checkpoint of another layout model is not restored), and with
    ``layout_edge_length_fac`` the layout mesh's cache and its record (:func:`design_model`
    makes them before it keys stage 3)."""
    import hashlib

    from . import __version__

    if configs is None:
        default = model.solver.get("name", "ipopt-gn")
        configs = [stage_settings(model, s, solver, options) if k == len(stages) - 1
                   else stage_settings(model, s, _stage_solver(model, s, None, default))
                   for k, s in enumerate(stages)]
    later = [STAGE_TABLES[n] for n in STAGE_TABLES if n not in stages]
    cfg = {k: v for k, v in model.config.items()
           if k not in later and k not in ("stages", "name", "description")}
    h = hashlib.sha256()
    # The full poses too: the solves start from them (the interior vertices of the targets).
    resolved = [model.unit, dataclasses.asdict(model.soft), dataclasses.asdict(model.stiff),
                model.thickness, model.actuator_kind, model.actuator_vertices,
                model.actuator_count, list(model.clamp_groups), list(model.fixed_groups),
                model.ring, model.gravity, model.solver]
    for part in (__version__, code_digest(), model.mesh.vertices, model.mesh.cells,
                 model.targets, model.full_targets, model.tracked, cfg, resolved, solver,
                 options, list(stages), list(configs)):
        _digest(h, part)
    st3 = model.config.get("stage3", {})
    lm = st3.get("layout_model") if "materials" in stages and isinstance(st3, dict) else None
    files = []
    if isinstance(lm, str) and lm:  # stage 3 ran on that folder's model: its files count
        folder = Path(model.directory) / lm
        files = sorted(f for f in folder.rglob("*") if f.is_file()) if folder.is_dir() else []
    elif "materials" in stages and isinstance(st3, dict) and st3.get("layout_edge_length_fac"):
        cache = Path(model.directory) / str(st3.get("layout_cache", "stage3_tets.vtu"))
        files = [f for f in (cache, cache.with_name(cache.name + ".json")) if f.is_file()]
    for f in files:
        h.update(f.relative_to(model.directory).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()[:20]


def _strip(details):
    """Stage details without their DesignProblem (not stored in checkpoints)."""
    if dataclasses.is_dataclass(details) and any(f.name == "problem"
                                                 for f in dataclasses.fields(details)):
        return dataclasses.replace(details, problem=None)
    return details


def _checkpoint_path(directory: Path, index: int, name: str) -> Path:
    return Path(directory) / CHECKPOINT_DIR / f"{index + 1}-{name}.pkl"


def save_checkpoint(directory, index: int, name: str, key: str, record: StageRecord) -> Path:
    """Store a finished stage (atomically) as ``checkpoints/N-NAME.pkl`` under ``directory``."""
    import pickle

    path = _checkpoint_path(directory, index, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = dataclasses.replace(record, problem=None, details=_strip(record.details))
    data = pickle.dumps({"schema": CHECKPOINT_SCHEMA, "key": key, "name": name, "record": rec},
                        protocol=pickle.HIGHEST_PROTOCOL)
    _atomic_stream(path, lambda fh: fh.write(data))
    return path


def load_checkpoint(directory, index: int, name: str, key: str) -> StageRecord | None:
    """The stored stage if its checkpoint exists and was made with the same inputs (``key``),
    else None (a stale or unreadable checkpoint is logged and ignored, never trusted).
    Checkpoints are pickles: only load results folders you made yourself."""
    import pickle

    path = _checkpoint_path(directory, index, name)
    if not path.is_file():
        return None
    try:
        data = pickle.loads(path.read_bytes())
    except Exception as exc:  # truncated or from an incompatible version
        log.warning("checkpoint %s unreadable (%s); recomputing stage %s", path, exc, name)
        return None
    if not isinstance(data, dict) or data.get("schema") != CHECKPOINT_SCHEMA:
        log.warning("checkpoint %s has an unknown format; recomputing stage %s", path, name)
        return None
    if data.get("key") != key:
        log.info("checkpoint %s was made with other inputs; recomputing stage %s", path, name)
        return None
    try:
        return dataclasses.replace(data["record"], restored=True)
    except (TypeError, AttributeError) as exc:  # a record of another code version
        log.warning("checkpoint %s does not hold a usable stage record (%s); recomputing "
                    "stage %s", path, exc, name)
        return None


def final_checkpoint(directory, model_name: str | None = None) -> StageRecord:
    """The final stage of the design a results folder's design.json describes, from its
    ``checkpoints/`` (whatever inputs made it): for replaying a finished design under other
    settings (``characterdesign simulate --design``). The checkpoint is the one of
    design.json's last stage (an earlier run's checkpoint of a later stage may lie beside it),
    and its Table-1 errors must be design.json's; with ``model_name``, so must its model.
    Raises FileNotFoundError or ValueError naming the problem. Checkpoints are pickles: only load results folders you made
    yourself."""
    import pickle

    out = Path(directory)
    try:
        design = json.loads((out / "design.json").read_text())
        stages = design["stages"]
        last = stages[-1]
    except FileNotFoundError:
        raise FileNotFoundError(f"{out / 'design.json'} is missing (a finished results "
                                "folder of `characterdesign design` has it)") from None
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise ValueError(f"{out / 'design.json'} is not a design of this package ({exc})") \
            from None
    if model_name is not None and design.get("model") != model_name:
        raise ValueError(f"its design is of model {design.get('model')!r}, not "
                         f"{model_name!r}")
    stage = {"initial_actuation": "actuation", "user_layout": "actuation"}.get(
        last.get("name"), last.get("name"))
    if stage not in STAGE_TABLES:
        raise ValueError(f"{out / 'design.json'}: unknown final stage {last.get('name')!r}")
    path = _checkpoint_path(out, len(stages) - 1, stage)
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: the checkpoint of design.json's final "
                                "stage")
    try:
        data = pickle.loads(path.read_bytes())
        if not isinstance(data, dict) or data.get("schema") != CHECKPOINT_SCHEMA:
            raise ValueError("unknown format")
        rec = dataclasses.replace(data["record"], restored=True)
    except Exception as exc:  # truncated, another version's, not a checkpoint
        raise ValueError(f"checkpoint {path} is unreadable ({exc})") from None
    mine = [(e["max"], e["mean"]) for e in rec.errors]
    theirs = [(e["max"], e["mean"]) for e in last.get("errors", [])]
    same = len(mine) == len(theirs) and np.allclose(
        np.asarray(mine, float), np.asarray(theirs, float), rtol=1e-12, equal_nan=True)
    if not same:
        raise ValueError(f"checkpoint {path} is not the design design.json describes (its "
                         "errors differ): a later run with other inputs?")
    return rec


def model_stages(model: Model, stages=None) -> list[str]:
    """The stages a run does: ``stages``, or the model's ``stages`` key, or the default
    (``["actuation"]``; strings: ``["actuation", "locations"]``), checked against the model.
    Raises UnsupportedModelError naming the problem."""
    default = ["actuation", "locations"] if model.actuator_kind == "string" else ["actuation"]
    given = stages if stages is not None else model.config.get("stages", default)
    order = list(STAGE_TABLES)
    if (isinstance(given, str) or not isinstance(given, (list, tuple))
            or not all(isinstance(s, str) for s in given)):
        raise UnsupportedModelError(f"model {model.name}: stages must be a list of stage names "
                                    f"({', '.join(order)}); got {given!r}")
    wanted = list(given)
    if (not wanted or wanted[0] != "actuation" or set(wanted) - set(order)
            or wanted != sorted(wanted, key=order.index) or len(set(wanted)) != len(wanted)):
        raise UnsupportedModelError(
            f"model {model.name}: stages must be 'actuation', then optionally 'locations' and "
            f"'materials', in that order; got {wanted}")
    if "locations" in wanted and model.actuator_kind == "clamp":
        raise UnsupportedModelError(
            f"model {model.name}: stage 2 ('locations') slides pins and strings; clamps keep "
            "their vertex groups")
    if model.actuator_kind == "string" and "locations" not in wanted:
        raise UnsupportedModelError(
            f"model {model.name}: string models run stage 2 ('locations', where the strings "
            "slide): add it")
    if model.actuator_count is not None and model.actuator_kind == "clamp":
        raise UnsupportedModelError(
            f"model {model.name}: automatic selection is for pins and strings, not clamps")
    return wanted


def check_stage_tables(model: Model) -> list[str]:
    """Problems of the model's stage tables ([stage1], [stage2], [stage3]) and of its
    ``stages`` list, found without running anything: each table is read into its config
    (unknown keys, bad values and types are named), as the stages will read it."""
    from .stages import Stage1Config, Stage2Config, Stage3Config

    problems = []
    try:
        model_stages(model)
    except UnsupportedModelError as exc:
        problems.append(str(exc))
    for table, cls, fixed in (("stage1", Stage1Config, {"count": model.actuator_count or (1, 1)}),
                              ("stage2", Stage2Config, {}), ("stage3", Stage3Config, {})):
        cfg = model.config.get(table, {})
        if not isinstance(cfg, dict):
            continue  # named by the model loader
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        bad = False
        for key, value in cfg.items():  # a value of the default's type (None: any)
            default = defaults.get(key, dataclasses.MISSING)
            if isinstance(default, bool):
                ok = isinstance(value, bool)
                what = "true or false"
            elif isinstance(default, (int, float)):
                ok = isinstance(value, (int, float)) and not isinstance(value, bool)
                what = "a number"
            elif isinstance(default, str):
                ok = isinstance(value, str)
                what = "a string"
            else:
                continue
            if not ok:
                problems.append(f"[{table}].{key} must be {what}, got {value!r}")
                bad = True
        if bad:
            continue
        try:
            cfg_obj = stage_config(model, table, cls, **fixed)
        except (TypeError, ValueError) as exc:
            msg = str(exc)
            problems.append(msg if msg.startswith(f"[{table}]") else f"[{table}]: {msg}")
            continue
        if table == "stage3" and (cfg_obj.layout_edge_length_fac or cfg_obj.layout_model):
            problems.extend(layout_mesh_problems(model, cfg_obj))
    return problems


def design_model(model: Model, *, solver: str | None = None, parallel: int = 1,
                 progress=None, stages=None, checkpoint_dir=None, restart: bool = False,
                 **solver_options) -> DesignRun:
    """Design a model with the stages it asks for (``stages`` in model.toml, or the argument):

    - ``"actuation"``: stage 1 if [actuators].count gives a range, else the user's layout;
    - ``"locations"``: stage 2, pins or strings (stage 1 makes a string model's layout
      strings) slide along the surface, a round kept only if E_d and no pose's error grows;
    - ``"materials"``: stage 3, the two-material layout for the actuators found before.

    With ``checkpoint_dir`` every finished stage is stored there (``checkpoints/N-NAME.pkl``,
    written atomically), and a later call with the same inputs restores finished stages
    instead of recomputing them, so an interrupted run resumes at the first unfinished stage.
    A checkpoint made with other inputs (mesh, targets, settings of this or an earlier stage,
    solver) is ignored. ``restart=True`` recomputes every stage (and replaces the checkpoints).

    ``solver`` (the CLI's ``--solver``; one of ``PIPELINE_SOLVERS``) overrides
    ``[solver].name`` and the ``[stage1]``/``[stage2]`` solver keys; stage 3 always uses
    ``[stage3].solver`` (default ``ipopt``: it needs the exact Hessian). ``solver_options``
    (``tol``, ``max_iter``, ... of :func:`characterdesign.solvers.solve`; ``[solver].tol``
    too) reach the user layout's solve only: stages 1-3 take their settings from their
    tables, and a warning names options that no stage of the run uses.

    ``progress`` : None or a callable taking one line of text, called with each stage's and
    sub-solve's progress (what the CLI prints: stage starts, k_sparse path points, stage-2
    rounds, k_mat steps, restored checkpoints). ``parallel`` : worker threads of the FEM's
    mapped element kernels (:class:`~characterdesign.fem.FemModel`'s ``parallel``; 1, the
    default, was as fast on this project's 2-core machine). The checkpoint key covers the
    resolved :class:`~characterdesign.io.Model` fields as well as its TOML table
    (:func:`stage_key`), so a model changed with ``dataclasses.replace`` is recomputed.
    """
    from .solvers import PIPELINE_SOLVERS

    if solver is not None and solver not in PIPELINE_SOLVERS:
        raise ValueError(f"solver {solver!r}: must be one of {', '.join(PIPELINE_SOLVERS)}")
    wanted = model_stages(model, stages)
    runs = {"stage1": "actuation" in wanted and model.actuator_count is not None,
            "stage2": "locations" in wanted, "stage3": "materials" in wanted}
    # A user layout's solve reads [stage1]'s solver keys too (the solver, the strings' solver).
    used_anyway = ({"stage1.solver", "stage1.string_solver"} if "actuation" in wanted
                   else set())
    idle = sorted(k for k in model.overrides
                  if runs.get(k.split(".", 1)[0]) is False and k not in used_anyway)
    if idle:
        log.warning("override%s %s change%s nothing: this run's stages (%s) do not include "
                    "that stage%s", "s" if len(idle) > 1 else "", ", ".join(idle),
                    "" if len(idle) > 1 else "s", ", ".join(wanted),
                    "; stage 1 runs only with [actuators].count"
                    if model.actuator_count is None and any(k.startswith("stage1.") for k in idle)
                    else "")
    if solver_options and not ("actuation" in wanted and model.actuator_count is None):
        log.warning("solver options %s reach only the user layout's solve; this run's stages "
                    "(%s) do not use them (stages 1-3 take their settings from [stage1], "
                    "[stage2], [stage3])", ", ".join(sorted(solver_options)),
                    ", ".join(wanted))
    t0 = time.perf_counter()
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, parallel=parallel, gravity=model.gravity)
    name = solver or model.solver.get("name", "ipopt-gn")
    opts = dict(solver_options)
    if "tol" in model.solver and "tol" not in opts:
        opts["tol"] = float(model.solver["tol"])
    base = [ClampActuators(model.fixed_groups, fixed=True)] if model.fixed_groups else []
    dist = TargetDistance(model.targets, model.tracked)
    if model.gravity is not None and model.fixed_groups:
        _sag_check(model, fem, progress)
    runners = {"actuation": _stage_actuation, "locations": _stage_locations,
               "materials": _stage_materials}
    records: list[StageRecord] = []
    settings: list[dict] = []  # each stage's resolved settings, as it runs (stage_settings)
    for i, stage in enumerate(wanted):
        stage_solver = _stage_solver(model, stage, solver, name)
        user_layout = stage == "actuation" and model.actuator_count is None
        stage_opts = opts if user_layout else {}
        settings.append(stage_settings(model, stage, stage_solver, stage_opts))
        if stage == "materials" and checkpoint_dir is not None:
            cfg3 = _stage_dataclass(model, stage, stage_solver)
            if cfg3.layout_edge_length_fac:  # the layout mesh's cache, which the key covers,
                layout_model(model, cfg3)    # made (or checked against its record) first
        key = stage_key(model, stage_solver, stage_opts, wanted[:i + 1], configs=settings)
        if checkpoint_dir is not None and not restart:
            had = _checkpoint_path(checkpoint_dir, i, stage).exists()
            rec = load_checkpoint(checkpoint_dir, i, stage, key)
            if rec is None and had and progress is not None:  # the log says why (INFO)
                progress(f"stage {stage}: the checkpoint in {checkpoint_dir} is of other "
                         "inputs (model, settings, solver or package version) or unreadable; "
                         "recomputing")
            if rec is not None:
                msg = (f"stage {stage}: restored from the checkpoint "
                       f"({rec.name}, computed in {rec.seconds:.1f} s)")
                log.info(msg)
                if progress is not None:
                    progress(msg)
                records.append(rec)
                continue
        ts = time.perf_counter()
        rec = runners[stage](model, fem, stage_solver, opts, base, dist, records, progress)
        rec = dataclasses.replace(rec, seconds=time.perf_counter() - ts)
        if checkpoint_dir is not None:
            save_checkpoint(checkpoint_dir, i, stage, key, rec)
        records.append(rec)
    return DesignRun(model=model, fem=fem, stages=tuple(records),
                     seconds=time.perf_counter() - t0)


SAG_WARNING = 0.1  # of the model size: a rest shape that sags more under its own weight


def _sag_check(model: Model, fem: FemModel, progress) -> float:
    """How far the soft rest shape, held by its fixed base only, sags under its own weight
    (a forward solve): reported, and a warning above ``SAG_WARNING`` x size or when the solve
    fails (a character that cannot carry its weight; there is no contact, so it may hang
    through its own base). Returns the largest displacement [unit] (NaN if it failed)."""
    from .forward import ForwardSolveError, Loading, simulate

    X = model.mesh.vertices
    held = np.unique(np.concatenate([np.asarray(g) for g in model.fixed_groups]))
    try:
        sag = float(np.max(np.linalg.norm(
            simulate(fem, Loading(prescribed_vertices=held, prescribed_positions=X[held])).x
            - X, axis=1)))
    except ForwardSolveError as exc:  # warnings show through logging, not also as progress
        log.warning(f"gravity: the all-soft rest shape held by its base found no equilibrium "
                    f"under its own weight ({exc}); it may be too weak to carry itself")
        return float("nan")
    msg = (f"gravity: the all-soft rest shape held by its base moves by up to {sag:.3g} "
           f"{model.unit} under its own weight ({sag / model.size:.2%} of the size)")
    if sag > SAG_WARNING * model.size:
        log.warning(msg + f"; more than {SAG_WARNING:.0%}: it may not carry its weight (no "
                    "contact is modelled: it can hang through its own base)")
    else:
        log.info(msg)
        if progress is not None:
            progress(msg)
    return sag


def _stage_solver(model: Model, stage: str, solver: str | None, name: str) -> str:
    """The solver of one stage: the run's ``solver`` argument (the CLI's ``--solver``) if
    given, else the stage's own ``solver`` key (``[stage2] solver``), else ``[solver].name``;
    stage 3: ``[stage3].solver`` or its default, always."""
    if stage == "materials":
        from .stages import Stage3Config

        return model.config.get("stage3", {}).get("solver", Stage3Config.solver)
    if solver is not None:
        return solver
    return model.config.get(STAGE_TABLES[stage], {}).get("solver", name)


def _stage_actuation(model, fem, name, opts, base, dist, records, progress) -> StageRecord:
    if model.actuator_count is not None:
        x0 = _initial_positions(model, fem)
        from .stages import initial_actuation

        cfg1 = _stage_dataclass(model, "actuation", name)
        st1 = initial_actuation(fem, model.targets, model.tracked, cfg1,
                                x_init=x0, progress=progress, other_terms=base,
                                ring=model.ring if model.actuator_kind == "string" else None)
        terms = (dist, st1.pins, *base)
        return _record("initial_actuation", st1.problem, st1.result,
                       pose_errors(model, st1.result.x),
                       resimulate(fem, model, st1.problem, st1.result, terms), terms, 0.0, st1,
                       config=_settings_of(cfg1, name))
    act = (ClampActuators(model.clamp_groups) if model.actuator_kind == "clamp"
           else PinActuators(model.actuator_vertices))
    layout = _user_layout_settings(model, name, opts)
    start, steps = layout["start"], layout["homotopy_steps"]
    if start == "equilibrium":
        def x_init():
            return _equilibrium_start(model, fem, [act, *base], progress)
    else:
        def x_init():
            return _initial_positions(model, fem)
    problem, result = solve_with_target_homotopy(
        fem, model, [act, *base], name, opts, steps, x_init=x_init, progress=progress)
    if model.actuator_kind == "string":
        # The user's places become strings (anchors and tensions from the pin solve), so the
        # stage-1 layout is one strings can realize.
        from .stages import strings_at_points, strings_from_pins

        q = act.forces(result.values, model.mesh.n_vertices, model.n_poses, fem.dim)
        anchors, tens = strings_from_pins(act.weight_matrix(model.mesh.n_vertices), q,
                                          result.x, model.ring)
        problem, result, act = strings_at_points(
            fem, model.targets, model.tracked, act.rest_positions(model.mesh.vertices),
            anchors, tens, result.x, model.ring, solver=layout["string_solver"],
            other_terms=base)
        msg = f"strings at the user's places: E_d {result.distance:.4g}"
        log.info(msg)
        if progress is not None:
            progress(msg)
    terms = (dist, act, *base)
    return _record("user_layout", problem, result, pose_errors(model, result.x),
                   resimulate(fem, model, problem, result, terms), terms, 0.0,
                   config=_json_safe(layout))


def _equilibrium_start(model: Model, fem: FemModel, actuators: list, progress=None):
    """A user layout's start: per pose the equilibrium of the homogeneous (soft) body nearest
    to the targets' elastic extension (:func:`_initial_positions`) with the actuators held
    where the extension has them (:func:`characterdesign.stages.equilibrium_start`), so the
    solve starts feasible; the re-simulation from rest checks that the design is on the
    branch connected to the rest shape.

    - Pins: held at the extension's positions, with the reactions that hold them there as pin
      forces. On grampolo3d: 52 IPOPT iterations (42.1 s) from here, against 99 (81.0 s) from
      the extension, to the same E_d.
    - Clamps: each group at the rigid motion fitted to the extension's positions of it (the
      block's default initialization), which the clamp rows then hold exactly; the targets'
      own end caps need not be rigid. On questionmark3d: 33 ipopt-gn iterations (3.7 s with
      the build) from here, against 81 (14.4 s) from the targets, to the same E_d.
    - A fixed base stays at rest, as the design problem holds it (the extension of surface
      targets moves it).

    Returns (positions, block values)."""
    from .stages import equilibrium_start

    x0 = _initial_positions(model, fem)
    X = model.mesh.vertices
    vals = {}
    for t in actuators:
        if isinstance(t, ClampActuators) and t.fixed:
            # palmy3d: the extension moved its base up to 0.52 mm (start residual 5.7e-3)
            for g in t.groups:
                x0[:, g] = X[g]
        elif isinstance(t, ClampActuators):
            motions = t.fitted_motions(model.mesh, x0)
            pv = np.concatenate(t.groups)
            for i in range(model.n_poses):
                x0[i, pv] = t.path(motions[i], X, fem.dim)(1.0)
            vals[t.block] = motions.ravel()
    # A pose whose forward solve fails keeps x0 and these forces: the least-squares forces
    # at x0, the pins' default initialization.
    vals.update({t.block: np.stack([t.balancing_forces(fem, x0[i])
                                    for i in range(model.n_poses)]).ravel()
                 for t in actuators if isinstance(t, PinActuators)})
    x, vals, solved = equilibrium_start(fem, actuators, vals, x0, fem.rho_or_soft(None))
    kind = "clamps" if any(isinstance(t, ClampActuators) and not t.fixed
                           for t in actuators) else "pins"
    msg = (f"equilibrium start: {solved} of {model.n_poses} poses at equilibrium with the "
           f"{kind} held at the targets")
    (log.info if solved == model.n_poses else log.warning)(
        msg + ("" if solved == model.n_poses else "; the others start at the targets"))
    if progress is not None:
        progress(msg)
    return x, vals


def solve_with_target_homotopy(fem: FemModel, model: Model, actuators: list, solver: str,
                               options: dict, steps: int, *, x_init=None, progress=None):
    """Solve the design problem of fixed actuators, following the targets from the rest shape.

    With ``steps`` = n > 1 the targets are blended, T_t = (1 - t) X_rest + t T for
    t = 1/n, 2/n, ..., 1; the first problem starts from the rest shape, each later one is
    warm-started from the previous solution (positions, actuation, multipliers), and the last
    one is the real problem. ``steps`` = 1 solves directly from ``x_init`` (positions, or a
    function that computes them or (positions, block values); None: the rest shape). The
    path keeps the
    design on the equilibrium branch that is connected to the rest shape, the one a fabricated
    character posed from rest (and the forward re-simulation) reaches. On palmy3d (7,782 tets,
    4 pins, 2 poses) the direct solve stopped at 500 IPOPT iterations (max error 10 % of the
    size); 4 steps converged in 59 iterations (13 + 20 + 12 + 14), 50 s. User pins and clamps
    now default to one direct solve from their equilibrium start (:func:`_equilibrium_start`,
    ``[solver].start``): the equilibrium nearest the targets' extension, on every bundled
    model the branch connected to rest too (the re-simulation checks it; if it flags another
    branch, ``start = "targets"`` with ``homotopy_steps = 4`` follows the targets from rest).
    With ``homotopy_steps`` > 1, ``x_init`` only starts the direct fallback solve.

    If an intermediate step fails, the rest of the path is skipped and the real problem is
    solved directly from ``x_init``; if the real problem fails from the path's end, it is also
    solved directly, and the better result (converged first, then lower E_d) is kept.
    Returns (problem, result) of the real problem.
    """
    tracked_rest = model.tracked_matrix() @ model.mesh.vertices
    prev = None
    for k in range(1, steps):
        t = k / steps
        T = tracked_rest[None] + t * (model.targets - tracked_rest[None])
        prob = build_problem(fem, [TargetDistance(T, model.tracked), *actuators],
                             n_poses=model.n_poses,
                             x_init=None if prev is None else prev.x,
                             block_init=None if prev is None else prev.values)
        res = solve(prob, solver, warm_start=prev, **options)
        msg = (f"target homotopy t = {t:.2f}: E_d {res.distance:.4g}, {res.iterations} "
               f"iterations ({'converged' if res.success else res.status})")
        log.info(msg)
        if progress is not None:
            progress(msg)
        if not res.success:
            log.warning("target homotopy: the t = %.2f step failed (%s); solving the real "
                        "problem directly from the start positions", t, res.status)
            prev = None
            break
        prev = res

    def real_problem(start):
        if start is not None:
            x, values = start.x, start.values
        else:
            x, values = x_init() if callable(x_init) else x_init, None
            if isinstance(x, tuple):
                x, values = x
        prob = build_problem(fem, [TargetDistance(model.targets, model.tracked), *actuators],
                             n_poses=model.n_poses, x_init=x, block_init=values)
        return prob, solve(prob, solver, warm_start=start, **options)

    problem, result = real_problem(prev)
    if prev is not None and not result.success:
        log.warning("target homotopy: the real problem failed from the path (%s); solving it "
                    "directly from the start positions", result.status)
        direct = real_problem(None)
        if (direct[1].success, -direct[1].distance) > (result.success, -result.distance):
            problem, result = direct
    return problem, result


def _stage_locations(model, fem, name, opts, base, dist, records, progress) -> StageRecord:
    from .stages import actuator_locations

    prev = records[-1]
    cfg2 = _stage_dataclass(model, "locations", name)
    config = _settings_of(cfg2, name)
    if model.actuator_kind == "string":
        from .stages import string_locations

        strings = next(t for t in prev.terms if isinstance(t, SlidingStrings))
        st2 = string_locations(fem, model.targets, model.tracked, strings.locations, None,
                               None, model.ring, cfg2, other_terms=base,
                               start=prev.result, start_term=strings, progress=progress)
    else:
        pins = next(t for t in prev.terms if isinstance(t, PinActuators))
        q = pins.forces(prev.result.values, model.mesh.n_vertices, model.n_poses, fem.dim)
        st2 = actuator_locations(fem, model.targets, model.tracked,
                                 pins.rest_positions(model.mesh.vertices), q, cfg2,
                                 other_terms=base, x_init=prev.result.x,
                                 start_distance=prev.result.distance, start_x=prev.result.x,
                                 progress=progress)
    if st2.accepted:
        terms = (dist, st2.pins, *base)
        return _record("locations", st2.problem, st2.result, pose_errors(model, st2.result.x),
                       resimulate(fem, model, st2.problem, st2.result, terms), terms, 0.0, st2,
                       config=config)
    # Keep the previous layout, but record the attempt and why it was not taken.
    return dataclasses.replace(prev, name="locations", details=st2, restored=False,
                               config=config)


def _stage_materials(model, fem, name, opts, base, dist, records, progress) -> StageRecord:
    from .stages import material_optimization

    prev = records[-1]
    acts = actuator_terms_with_solution(prev.terms, prev.result.values, model.n_poses, fem.dim)
    cfg3 = _stage_dataclass(model, "materials", name)
    if cfg3.layout_edge_length_fac or cfg3.layout_model:
        st3 = _materials_on_layout_mesh(model, fem, acts, cfg3, prev.result, progress)
    else:
        st3 = material_optimization(fem, model.targets, model.tracked, acts, cfg3,
                                    x_init=prev.result.x, start=prev.result,
                                    progress=progress)
    terms = (dist, *acts)
    return _record("materials", st3.problem, st3.result, pose_errors(model, st3.result.x),
                   resimulate(st3.problem.fem, model, st3.problem, st3.result, terms), terms,
                   0.0, st3, config=_settings_of(cfg3, name))


def layout_mesh_problems(model: Model, config) -> list[str]:
    """Why stage 3 cannot run on a layout mesh for this model (``config``: its
    Stage3Config with ``layout_model`` or ``layout_edge_length_fac``), or []: strings; a
    layout model folder without model.toml, the model's own, or one whose model.toml differs
    in unit, pose names, actuator kind or boxes; for ``layout_edge_length_fac`` a rest that
    is not a closed 3D surface, an edge length not above ``[meshing]``'s, or the model's
    own cache file."""
    from .io import _is_3d_surface

    problems = []
    if model.actuator_kind == "string":
        problems.append("[stage3] layout mesh: pins and clamps only (strings' anchors and "
                        "paths are not carried to another mesh)")
    if config.layout_model:
        d = model.directory / config.layout_model
        if not (d / "model.toml").is_file():
            problems.append(f"[stage3].layout_model: {d} holds no model.toml")
        elif d.resolve() == Path(model.directory).resolve():
            problems.append("[stage3].layout_model is the model's own folder")
        else:
            problems.extend(_layout_toml_problems(model, d))
        return problems
    rest = model.config.get("rest")
    if not (isinstance(rest, str) and (model.directory / rest).is_file()
            and _is_3d_surface(model.directory / rest)):
        problems.append(f"[stage3].layout_edge_length_fac: the layout mesh is a coarser "
                        f"tetrahedralization of the rest surface, and this model's rest "
                        f"({rest!r}) is not a closed 3D surface")
    meshing = model.config.get("meshing", {})
    meshing = meshing if isinstance(meshing, dict) else {}
    own = meshing.get("cache", "rest_tets.vtu")
    fac = meshing.get("edge_length_fac", 0.05)
    if isinstance(fac, (int, float)) and not config.layout_edge_length_fac > fac:
        problems.append(f"[stage3].layout_edge_length_fac {config.layout_edge_length_fac:g} "
                        f"must be larger than [meshing] edge_length_fac {fac:g} (a coarser "
                        "mesh than the model's)")
    if config.layout_cache == own:
        problems.append(f"[stage3].layout_cache {config.layout_cache!r} is the model's own "
                        "tetrahedra cache ([meshing] cache): name another file")
    return problems


def _layout_toml_problems(model: Model, folder: Path) -> list[str]:
    """What in the layout model's model.toml differs from the model's, where it must not:
    the unit, the pose files' names, the actuator kind and boxes (clamps, fixed base)."""
    import tomllib

    try:
        sub = tomllib.loads((folder / "model.toml").read_text())
    except (OSError, ValueError) as exc:
        return [f"[stage3].layout_model: {folder / 'model.toml'} unreadable ({exc})"]
    cfg = model.config

    def stems(c):
        poses = c.get("poses")
        return ([Path(p).stem for p in poses] if isinstance(poses, list)
                and all(isinstance(p, str) for p in poses) else poses)

    def act(c, key):
        a = c.get("actuators")
        return a.get(key) if isinstance(a, dict) else None

    out = []
    for what, a, b in (("unit", sub.get("unit"), cfg.get("unit")),
                       ("poses", stems(sub), stems(cfg)),
                       ("[actuators] kind", act(sub, "kind"), act(cfg, "kind")),
                       ("[actuators] boxes", act(sub, "boxes"), act(cfg, "boxes")),
                       ("[actuators] fixed_boxes", act(sub, "fixed_boxes"),
                        act(cfg, "fixed_boxes"))):
        if a != b:
            out.append(f"[stage3].layout_model {folder.name!r} is not a version of this "
                       f"model: its {what} {a!r}, the model's {b!r}")
    return out


def layout_model(model: Model, config) -> Model:
    """The model on stage 3's layout mesh (``config``: a Stage3Config): with
    ``layout_model`` that folder's model (its mesh and targets; :func:`layout_mesh_problems`
    checks its model.toml against this one's, and here its dimension, pose names and clamp
    and fixed group counts are compared; it is loaded without this model's overrides, and
    stage 3 simulates it with this model's materials, thickness and gravity); with
    ``layout_edge_length_fac`` this model loaded from its folder again with ``[meshing]``'s
    ``edge_length_fac``, ``epsilon`` (``layout_epsilon``, if given) and ``cache``
    (``layout_cache``) replaced, so its targets and actuator groups are the model's on that
    mesh. Raises UnsupportedModelError (:func:`layout_mesh_problems`, a mismatch) or the
    loader's ModelError."""
    from .io import load_model

    problems = layout_mesh_problems(model, config)
    if problems:
        raise UnsupportedModelError(f"model {model.name}: " + "; ".join(problems))
    if config.layout_model:
        sub = load_model(model.directory / config.layout_model)
        diff = [f"{what} {a!r} (the model's: {b!r})" for what, a, b in (
            ("dimension", sub.mesh.dim, model.mesh.dim),
            ("poses", sub.pose_names, model.pose_names),
            ("clamps", len(sub.clamp_groups), len(model.clamp_groups)),
            ("fixed groups", len(sub.fixed_groups), len(model.fixed_groups))) if a != b]
        if diff:
            raise UnsupportedModelError(f"model {model.name}: [stage3].layout_model "
                                        f"{config.layout_model!r} is not a version of it: "
                                        + "; ".join(diff))
        return sub
    over = {**model.overrides, "meshing.edge_length_fac": float(config.layout_edge_length_fac),
            "meshing.cache": config.layout_cache, "stage3.layout_edge_length_fac": 0.0}
    if config.layout_epsilon is not None:
        over["meshing.epsilon"] = float(config.layout_epsilon)
    return load_model(model.directory, overrides=over)


def layout_actuators(model: Model, coarse: Model, actuators: list) -> list:
    """The actuator terms ``actuators`` (on ``model``'s mesh, with their actuation as
    ``init``) carried to the layout mesh's model ``coarse``: pins to their rest points
    projected onto its IMLS surface (eq. 9, where stage 2's sliding pins live; a projection
    that moves a point by more than half a mean boundary edge, as at a sharp edge that the
    IMLS surface rounds, is replaced by the nearest point of its boundary facets), with
    eq. 10 kernel weights there and their forces kept; clamps and the fixed base to its
    vertex groups of the same boxes (motions fitted to its start positions: a motion is
    about its group's centroid, which differs between the meshes)."""
    import igl

    from .sliding import project_to_surface
    from .stages import kernel_weight_matrix

    out = []
    F = np.ascontiguousarray(coarse.mesh.boundary_facets, dtype=np.int64)
    V = np.ascontiguousarray(coarse.mesh.vertices, dtype=float)
    for t in actuators:
        if isinstance(t, PinActuators):
            P = np.ascontiguousarray(t.rest_positions(model.mesh.vertices), dtype=float)
            loc = np.array([project_to_surface(coarse.mesh, p) for p in P])
            moved = np.linalg.norm(loc - P, axis=1)
            far = moved > 0.5 * coarse.mesh.boundary_edge_length
            if far.any():
                loc[far] = np.asarray(igl.point_mesh_squared_distance(
                    np.ascontiguousarray(P[far]), V, F)[2], dtype=float)
                log.info("layout mesh: pins %s carried to the nearest boundary point (the "
                         "IMLS projection moved them by %s)", np.flatnonzero(far).tolist(),
                         np.round(moved[far], 3).tolist())
            out.append(PinActuators(weights=kernel_weight_matrix(coarse.mesh, loc),
                                    init=t.init, locations=loc, off=t.off))
        elif isinstance(t, ClampActuators):
            groups = coarse.fixed_groups if t.fixed else coarse.clamp_groups
            if len(groups) != len(t.groups):
                raise UnsupportedModelError(
                    f"model {model.name}: the layout mesh has {len(groups)} "
                    f"{'fixed' if t.fixed else 'clamp'} groups, the model's mesh "
                    f"{len(t.groups)}")
            out.append(ClampActuators(groups, fixed=t.fixed))
        else:
            raise UnsupportedModelError(f"model {model.name}: stage 3's layout mesh takes "
                                        f"pins and clamps, not {type(t).__name__}")
    return out


def _materials_on_layout_mesh(model, fem, acts, cfg3, prev_result, progress):
    """Stage 3's continuation on the layout mesh, its layout re-solved on the model's mesh
    (:func:`characterdesign.stages.transferred_materials`)."""
    from .stages import material_optimization, transferred_materials

    coarse = layout_model(model, cfg3)
    # The model's physics (its materials, also when overridden, thickness and gravity).
    fem_c = FemModel(coarse.mesh, model.soft, model.stiff, unit=model.unit,
                     thickness=model.thickness, parallel=fem.parallel, gravity=model.gravity)
    acts_c = layout_actuators(model, coarse, acts)
    msg = (f"stage 3: the layout on a layout mesh of {coarse.mesh.n_cells} elements "
           f"(the model's: {model.mesh.n_cells}), "
           + (f"model {cfg3.layout_model}" if cfg3.layout_model
              else f"cached as {cfg3.layout_cache}"))
    log.info(msg)
    if progress is not None:
        progress(msg)
    # Its homogeneous layout's optimum, from its targets as a user layout starts (the
    # measured grampolo3d path starts there), with the model's user-layout solver and tol.
    solver = model.solver.get("name", "ipopt-gn")
    tol = {"tol": float(model.solver["tol"])} if "tol" in model.solver else {}
    prob = build_problem(fem_c, [TargetDistance(coarse.targets, coarse.tracked), *acts_c],
                         n_poses=coarse.n_poses, x_init=_initial_positions(coarse, fem_c))
    start_c = solve(prob, solver, **tol)
    layout, why = None, ""
    if not start_c.success:
        why = (f"its homogeneous layout's solve ({solver}) did not converge ({start_c.status}, "
               f"max residual {start_c.max_residual:.2g})")
    else:
        acts_c = actuator_terms_with_solution(acts_c, start_c.values, coarse.n_poses, fem.dim)
        try:
            layout = material_optimization(fem_c, coarse.targets, coarse.tracked, acts_c, cfg3,
                                           x_init=start_c.x, start=start_c, progress=progress)
        except RuntimeError as exc:  # its continuous solve failed
            why = str(exc)
    if layout is None:
        log.warning("stage 3: the layout mesh gave no layout: %s", why)
    return transferred_materials(fem, model.targets, model.tracked, acts, cfg3, layout,
                                 coarse.mesh, x_init=prev_result.x, start=prev_result,
                                 progress=progress, why_none=why)


def _actuators_dict(model: Model, terms, values: dict, x: np.ndarray) -> dict:
    m = model
    acts: dict = {"kind": m.actuator_kind}
    for t in terms:
        if isinstance(t, PinActuators):
            q = t.forces(values, m.mesh.n_vertices, m.n_poses, m.mesh.dim)
            W = t.weight_matrix(m.mesh.n_vertices)
            if t.vertices is not None:
                acts["vertices"] = t.vertices.tolist()
            # Where the pins act, W X: the rest value of each pose's `positions` (W x). A
            # sliding pin's location on the outline (eq. 9-11) is reported beside it.
            acts["rest_positions"] = t.attachment_points(m.mesh.vertices).tolist()
            if t.vertices is None and t.locations is not None:
                acts["locations"] = np.asarray(t.locations, dtype=float).tolist()
            acts["poses"] = [{"name": m.pose_names[i], "positions": (W @ x[i]).tolist(),
                              "forces_N": q[i].tolist()} for i in range(m.n_poses)]
        elif isinstance(t, SlidingStrings):
            acts["strings"] = t.summary(values, m.n_poses, m.mesh, x)
            for k, p in enumerate(acts["strings"]["poses"]):
                p["name"] = m.pose_names[k]
        elif isinstance(t, ClampActuators) and t.fixed:
            acts["fixed_base"] = [g.tolist() for g in t.groups]
        elif isinstance(t, ClampActuators):
            mo = t.motions(values, m.n_poses, m.mesh.dim)
            acts["groups"] = [g.tolist() for g in t.groups]
            acts["poses"] = [{"name": m.pose_names[i], "motions": mo[i].tolist()}
                             for i in range(m.n_poses)]
    return acts


def _stage3_dict(st) -> dict:
    return {"binary": st.binary, "steps": st.steps, "total_iterations": st.total_iterations,
            "n_solves": st.n_solves, "seconds": st.seconds,
            "chosen": getattr(st, "chosen", ""),
            "homogeneous_distance": getattr(st, "start_distance", float("nan")),
            "stopped": getattr(st, "stopped", ""),
            "stop_reason": getattr(st, "stop_reason", ""),
            "stiff_elements": int(st.rho.sum()), "layout": "poses.vtu:material_rho",
            "relabelled_elements": np.asarray(getattr(st, "relabelled", ()),
                                              dtype=np.int64).tolist(),
            "gated": [{"layout": lab, "reason": why} for lab, why in getattr(st, "gated", ())],
            "bounded_poses": list(getattr(st, "bounded_poses", ())),
            "layout_mesh": getattr(st, "layout_mesh", None),
            "islands": [{"material": "stiff" if mat else "soft", "elements": e.tolist()}
                        for mat, e in st.islands]}


def design_dict(run: DesignRun) -> dict:
    """The ``design.json`` content (schema ``characterdesign.design/1``)."""
    m = run.model
    stages = []
    for st in run.stages:
        r = st.result
        rec = {"name": st.name,
               "actuators": _actuators_dict(m, st.terms, r.values, r.x),
               "errors": st.errors,
               "solver": {**r.to_dict(), "build_seconds": st.build_seconds},
               "resimulation": st.resim,
               "wall_seconds": st.seconds, "restored": bool(st.restored)}
        if st.config is not None:  # the settings it ran with (a record of an older version:
            rec["config"] = st.config  # none)
        if st.name == "initial_actuation":
            rec["stage1"] = _stage1_dict(st.details)
        elif st.name == "locations":
            rec["stage2"] = {"accepted": st.details.accepted, "status": st.details.status,
                             "rounds": st.details.rounds, "seconds": st.details.seconds,
                             "locations": st.details.locations.tolist()}
            start = getattr(st.details, "start", None)
            if start is not None:  # strings solved at pin places: what the rounds start from
                rec["stage2"]["start"] = {"distance": start.distance, "success": start.success,
                                          "status": start.status,
                                          "max_residual": start.max_residual,
                                          "errors": pose_errors(m, start.x)}
        elif st.name == "materials":
            rec["stage3"] = _stage3_dict(st.details)
        stages.append(rec)
    from . import __version__

    out = {"schema": "characterdesign.design/1", "version": __version__,
           # The package source that made it (pipeline.code_digest): runs of equal versions
           # but other code differ here.
           "code_digest": code_digest(), "model": m.name, "unit": m.unit,
           "size": m.size, "dim": m.mesh.dim,
           # 2D: the plate's thickness (the depth to cut or cast) [unit]; 3D: None.
           "thickness": m.thickness if m.mesh.dim == 2 else None,
           # Coordinates are the model's (3D: z up as in the rest mesh); rho 0 = soft.
           "materials": {role: {"name": mat.name, "mu_Pa": mat.mu, "kappa_Pa": mat.kappa,
                                "shear_modulus_Pa": mat.shear_modulus,
                                "youngs_modulus_Pa": mat.youngs_modulus,
                                "poisson_ratio": mat.poisson_ratio,
                                "density_kg_m3": mat.density, "source": mat.source}
                         for role, mat in (("soft", m.soft), ("stiff", m.stiff))},
           # What the simulation models (README, "Units and conventions"): static
           # equilibrium, gravity only with [gravity].
           "physics": {"equilibrium": "static",
                       "gravity": (False if m.gravity is None
                                   else {"acceleration_m_s2": m.gravity.tolist(),
                                         "weight_N": _weight_dict(run)}),
                       "constitutive": PHYSICS_2D if m.mesh.dim == 2 else PHYSICS_3D},
           "elements": m.mesh.n_cells, "poses": list(m.pose_names),
           "overrides": dict(m.overrides),
           "stages": stages, "wall_seconds": run.seconds}
    final_strings = stages[-1]["actuators"].get("strings")
    if final_strings is not None:
        # The servo controller's input (characterdesign.hardware.design reads this block).
        out["strings"] = {
            "count": len(final_strings["anchors"]),
            "anchors": [list(a) + [0.0] * (3 - len(a)) for a in final_strings["anchors"]],
            "rest_attachment": [list(a) + [0.0] * (3 - len(a))
                                for a in final_strings["rest_attachment"]],
            "rest_length": final_strings["rest_length"],
            "poses": [{"name": p["name"], "length": p["length"], "tension": p["tension_N"]}
                      for p in final_strings["poses"]]}
    return out


def _stage1_dict(st) -> dict:
    path = [{"k_sparse": p.k_sparse, "n_active": p.n_active, "active": p.active.tolist(),
             "distance": p.distance, "objective": p.objective, "success": p.success,
             "iterations": _path_iterations(p), "seconds": p.seconds} for p in st.path]
    k = getattr(st, "k_sparse", None)  # None in a record of an older version
    return {"status": st.status, "in_range": st.in_range, "n_solves": st.n_solves,
            "seconds": st.seconds, "k_sparse": None if k is None else float(k),
            # every solve of the stage: each k_sparse's eps steps and the debias solve
            "total_iterations": sum(p["iterations"] for p in path) + int(st.result.iterations),
            "candidates": st.candidates.tolist(), "path": path}


def _path_iterations(p) -> int:
    """Solver iterations of a stage-1 path point over its eps steps (an older version's point:
    those of its last step)."""
    it = getattr(p, "iterations", None)
    return int(it if it is not None else p.result.iterations)


def actuator_points(terms, mesh) -> np.ndarray | None:
    """(k, d) rest positions of the actuators' attachment points [unit], for the fabrication
    files (``actuators.csv``, and pin holes in 2D): where the pins and strings act, W X
    (eq. 10's kernel points at rest: design.json's ``rest_positions`` and strings'
    ``rest_attachment``, not the sliding locations), in the order of ``terms``; None if there
    are none (clamps only)."""
    pts = []
    for t in terms:
        if isinstance(t, PinActuators):
            pts.append(t.attachment_points(mesh.vertices))
        elif isinstance(t, SlidingStrings):
            pts.append(t.rest_attachments(mesh))
    return np.concatenate(pts) if pts else None


RESULTS_MARKER = ".characterdesign-results"


class ResultsFolderError(ValueError):
    """A results folder holds files that this package would replace or remove, but did not
    write (no earlier results in it)."""


def _earlier_run_files(out: Path) -> list[Path]:
    """The files of ``out`` that :func:`write_results` removes before it writes (a run need
    not write them all: renders, the report, the sparsity plot)."""
    return [out / "report.html", out / "sparsity_path.png", *sorted(out.glob("render_*.png"))]


def _owned_files(out: Path) -> list[Path]:
    """The files and folders in ``out`` that :func:`write_results` replaces or removes."""
    return [p for p in [out / "design.json", out / "poses.vtu", out / "fabrication",
                        *_earlier_run_files(out)] if p.exists()]


def check_results_folder(out_dir) -> None:
    """Raise :class:`ResultsFolderError` if ``out_dir`` holds any of the files
    :func:`write_results` replaces or removes (``design.json``, ``poses.vtu``,
    ``report.html``, ``sparsity_path.png``, ``render_*.png``, ``fabrication/``) while it is
    not a results folder of this package (no ``.characterdesign-results`` marker, which
    :func:`write_results` leaves, no ``design.json`` of this package, and no stage
    checkpoints in ``checkpoints/``). A missing or empty folder, or one with other files
    only, is fine; nothing is changed."""
    out = Path(out_dir)
    if not out.is_dir() or (out / RESULTS_MARKER).exists():
        return
    # This package's stage checkpoints: a run of an older version (no marker) whose write
    # was cut after it had removed design.json.
    ck = out / CHECKPOINT_DIR
    name = re.compile(r"\d+-(" + "|".join(STAGE_TABLES) + r")\.pkl")
    if ck.is_dir() and any(name.fullmatch(p.name) for p in ck.iterdir()):
        return
    try:
        if json.loads((out / "design.json").read_text()).get("schema", "").startswith(
                "characterdesign"):
            return
    except (OSError, ValueError, AttributeError):
        pass
    foreign = _owned_files(out)
    if foreign:
        raise ResultsFolderError(
            f"results folder {out} holds {', '.join(p.name for p in foreign[:6])}"
            + (" ..." if len(foreign) > 6 else "") + ", which this package would replace or "
            "remove, but it holds no earlier results of this package (no "
            f"{RESULTS_MARKER} marker, no design.json of this package); choose another "
            "folder, or move those files away")


def write_results(run: DesignRun, out_dir, *, render: bool = True) -> Path:
    """Write the results folder, every file atomically: ``design.json``, ``poses.vtu`` (rest
    mesh with material and simulated/target displacements per pose), ``sparsity_path.png``
    after stage 1, ``fabrication/`` (export_fabrication; all soft without a material stage),
    and with ``render``
    off-screen renders (``render_*.png``) and ``report.html``.

    The files of an earlier run in the folder are replaced or removed, so that none stays
    beside this run's design.json. A folder that holds such files without being a results
    folder of this package is refused (:func:`check_results_folder`) before anything is
    written; a results folder is marked with an empty ``.characterdesign-results``."""
    from .mesh_io import write_mesh_vtu

    out = Path(out_dir)
    check_results_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / RESULTS_MARKER).touch()
    # design.json is written last: an older one goes first, so that a write cut short
    # (Ctrl-C while rendering) leaves no design.json of another run beside this run's files.
    (out / "design.json").unlink(missing_ok=True)
    # The other files this function writes, from an earlier run (another model or solver,
    # more poses, a render=False run after a rendered one): removed so that none stays beside
    # this run's design.json.
    for old in _earlier_run_files(out):
        old.unlink(missing_ok=True)
    m = run.model
    pdata = {}
    for i, name in enumerate(m.pose_names):
        u = run.result.x[i] - m.mesh.vertices
        pdata[f"displacement_{name}"] = np.hstack([u, np.zeros((u.shape[0], 3 - u.shape[1]))]) \
            if u.shape[1] == 2 else u
        if m.full_targets is not None:
            pdata[f"target_displacement_{name}"] = (
                np.hstack([m.full_targets[i] - m.mesh.vertices,
                           np.zeros((u.shape[0], 3 - u.shape[1]))])
                if u.shape[1] == 2 else m.full_targets[i] - m.mesh.vertices)
    write_mesh_vtu(out / "poses.vtu", m.mesh, point_data=pdata,
                   cell_data={"material_rho": run.rho})
    if run.stage1 is not None:
        from .stages import plot_sparsity_path

        _atomic_write(out / "sparsity_path.png",
                      lambda tmp: plot_sparsity_path(m.mesh, run.stage1, tmp), ".png")
    d = design_dict(run)
    from .export import export_fabrication

    fab_dir = out / "fabrication"  # made anew: no file of an earlier layout (or material) stays
    if fab_dir.is_dir():
        shutil.rmtree(fab_dir)
    # Every design is fabricable: without a material stage it is all soft (one shell in 3D,
    # the outline and pin holes in 2D).
    rep = export_fabrication(m.mesh, run.rho, fab_dir, unit=m.unit,
                             actuator_points=actuator_points(run.terms, m.mesh),
                             material_names=(m.soft.name, m.stiff.name),
                             pin_hole_diameter=(m.config.get("fabrication") or {}).get(
                                 "pin_hole_diameter"),
                             # 2D: keep the optimized layout (loops split at pinch
                             # vertices); 3D: manifold shells need relabelling.
                             fix_labels=m.mesh.dim == 3,
                             single_material=run.final.name != "materials",
                             thickness=m.thickness if m.mesh.dim == 2 else None,
                             fixed_vertices=(np.concatenate(m.fixed_groups) if m.fixed_groups
                                             else None))
    if rep.relabelled.size:
        log.warning("fabrication export relabelled %d elements to get manifold shells; "
                    "the fabricated layout differs from the optimized one there",
                    rep.relabelled.size)
    d["fabrication"] = {"files": {k: str(Path(v).relative_to(out))
                                  for k, v in rep.files.items()},
                        "relabelled_elements": rep.relabelled.tolist(),
                        "warnings": list(rep.warnings),
                        "element_counts": rep.element_counts,
                        "volumes": rep.volumes,
                        "fixed_base_vertices": rep.fixed_vertices.tolist()}
    if render:
        from .viz import render_design, write_report

        images = render_design(run, out)
        if run.stage1 is not None:
            images.append(out / "sparsity_path.png")
        write_report(run, out, images, d["fabrication"])
    _atomic_text(out / "design.json", design_json(d))
    return out


def _weight_dict(run) -> dict:
    """The weight [N] of the final layout and of the all-soft one, under the model's
    gravity (the vector sum of the nodal weights)."""
    d = run.fem.dim
    out = {"all_soft": run.fem.body_force(None).reshape(-1, d).sum(axis=0).tolist(),
           "final_layout": run.fem.body_force(run.rho).reshape(-1, d).sum(axis=0).tolist()}
    return out


def _finite_or_null(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    return obj


def design_json(d: dict) -> str:
    """design.json's text: standard JSON, a non-finite number (e.g. the distance of a
    re-simulation that failed) written as null."""
    return json.dumps(_finite_or_null(d), indent=2, allow_nan=False)
