"""Designing a model folder: build the problem, solve, verify by re-simulation, write results.

Implemented so far: the user-selected actuator layout (pins at given vertices, or clamps), or
stage 1 (automatic pin selection for an admissible count range), solved by IPOPT or the
augmented Lagrangian method. Sliding actuators and strings (stage 2) and material optimization
(stage 3) are not built yet; a model asking for them gets a clear error.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .actuators import ClampActuators, PinActuators, TargetDistance
from .fem import FemModel
from .forward import ForwardSolveError, Loading, simulate
from .io import Model
from .problem import DesignProblem, build_problem
from .solvers import SOLVERS, solve
from .solvers.result import SolveResult

log = logging.getLogger(__name__)

__all__ = ["DesignRun", "design_model", "stage1_config", "pose_errors", "resimulate", "write_results",
           "SOLVERS", "solve"]

class UnsupportedModelError(ValueError):
    """The model asks for a feature that is not implemented yet."""


def pose_errors(model: Model, x: np.ndarray) -> list[dict]:
    """Table 1's metric per pose: max and mean Euclidean distance [unit] between the tracked
    points of ``x`` (n_poses, n, d) and the targets."""
    A = model.tracked_matrix()
    out = []
    for i in range(model.n_poses):
        dist = np.linalg.norm(A @ x[i] - model.targets[i], axis=1)
        out.append({"pose": model.pose_names[i], "max": float(dist.max()),
                    "mean": float(dist.mean())})
    return out


def resimulate(fem: FemModel, model: Model, problem: DesignProblem, result: SolveResult,
               terms) -> dict:
    """Forward-simulate the design under its actuation and compare with the optimizer's poses.

    Pins are re-simulated as a fabricated character is posed: the pin points are held at the
    optimized positions (pins in holes of a plate), the rest of the body finds its equilibrium
    from the rest shape. Clamps hold their vertices at the optimized rigid motion.

    Returns a dict with the per-pose max distance [unit] between the optimizer's and the forward
    equilibrium, its maximum relative to the model size, and forward-solver statistics.
    """
    rho = problem.rho(result.z)
    fixed = []
    for t in terms:
        if isinstance(t, PinActuators) and t.vertices is not None:
            fixed.append(t.vertices)
        elif isinstance(t, ClampActuators):
            fixed.extend(t.groups)
    fixed_v = np.unique(np.concatenate(fixed)) if fixed else np.zeros(0, np.int64)
    per_pose = []
    for i in range(problem.n_poses):
        xi = result.x[i]
        try:
            fr = simulate(fem, Loading(prescribed_vertices=fixed_v,
                                       prescribed_positions=xi[fixed_v]), rho)
            dist = float(np.max(np.linalg.norm(fr.x - xi, axis=1)))
            per_pose.append({"pose": model.pose_names[i], "distance": dist,
                             "iterations": fr.iterations, "load_steps": fr.load_steps,
                             "residual": fr.residual, "ok": True})
        except ForwardSolveError as exc:
            per_pose.append({"pose": model.pose_names[i], "distance": float("nan"),
                             "iterations": exc.iterations, "residual": exc.residual,
                             "ok": False, "error": str(exc)})
    worst = max((p["distance"] for p in per_pose), default=0.0)
    return {"poses": per_pose, "max_distance": worst,
            "relative": worst / model.size if np.isfinite(worst) else float("nan"),
            "ok": all(p["ok"] for p in per_pose)}


@dataclass(frozen=True, eq=False)
class DesignRun:
    """A finished design: model, problem, solver result, errors and verification."""

    model: Model
    fem: FemModel
    problem: DesignProblem
    result: SolveResult
    errors: list
    resim: dict
    seconds: float
    terms: tuple
    stage1: object = None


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


def stage1_config(model: Model, solver: str) -> "Stage1Config":
    """Stage-1 settings from the model's ``[stage1]`` table (all keys optional)."""
    from .stages import Stage1Config

    allowed = {"k_init", "bracket_factor", "max_solves", "alpha", "eps_schedule",
               "active_threshold", "max_candidates"}
    cfg = dict(model.config.get("stage1", {}))
    unknown = set(cfg) - allowed
    if unknown:
        raise ValueError(f"[stage1]: unknown keys {sorted(unknown)}; allowed: {sorted(allowed)}")
    if "eps_schedule" in cfg:
        cfg["eps_schedule"] = tuple(cfg["eps_schedule"])
    return Stage1Config(count=model.actuator_count, solver=solver, **cfg)


def design_model(model: Model, *, solver: str | None = None, parallel: int = 1,
                 progress=None, **solver_options) -> DesignRun:
    """Design a model: stage 1 if it gives an actuator count range, else the user's layout.

    Stage 2 (sliding actuators, strings) and stage 3 (materials) are not implemented yet.
    """
    if model.actuator_kind == "string":
        raise UnsupportedModelError(
            f"model {model.name}: string actuators (stage 2) are not implemented yet")
    t0 = time.perf_counter()
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, parallel=parallel)
    name = solver or model.solver.get("name", "ipopt-gn")
    opts = dict(solver_options)
    if "tol" in model.solver and "tol" not in opts:
        opts["tol"] = float(model.solver["tol"])
    x0 = _initial_positions(model, fem)
    stage1 = None
    if model.actuator_count is not None:
        if model.actuator_kind != "pin":
            raise UnsupportedModelError(
                f"model {model.name}: automatic selection is implemented for pins only")
        from .stages import initial_actuation

        stage1 = initial_actuation(fem, model.targets, model.tracked,
                                   stage1_config(model, name), x_init=x0, progress=progress)
        problem, result = stage1.problem, stage1.result
        terms: list = [TargetDistance(model.targets, model.tracked), stage1.pins]
    else:
        terms = [TargetDistance(model.targets, model.tracked)]
        if model.actuator_kind == "pin":
            terms.append(PinActuators(model.actuator_vertices))
        else:
            terms.append(ClampActuators(model.clamp_groups))
        problem = build_problem(fem, terms, n_poses=model.n_poses, x_init=x0)
        result = solve(problem, name, **opts)
    errors = pose_errors(model, result.x)
    resim = resimulate(fem, model, problem, result, terms)
    return DesignRun(model=model, fem=fem, problem=problem, result=result, errors=errors,
                     resim=resim, seconds=time.perf_counter() - t0, terms=tuple(terms),
                     stage1=stage1)


def _atomic_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def design_dict(run: DesignRun) -> dict:
    """The ``design.json`` content (schema ``characterdesign.design/1``)."""
    m, r, p = run.model, run.result, run.problem
    acts: dict = {"kind": m.actuator_kind}
    for t in run.terms:
        if isinstance(t, PinActuators):
            q = t.forces(r.values, m.mesh.n_vertices, m.n_poses, m.mesh.dim)
            acts["vertices"] = t.vertices.tolist()
            acts["rest_positions"] = m.mesh.vertices[t.vertices].tolist()
            acts["poses"] = [{"name": m.pose_names[i], "positions": r.x[i][t.vertices].tolist(),
                              "forces_N": q[i].tolist()} for i in range(m.n_poses)]
        elif isinstance(t, ClampActuators):
            mo = t.motions(r.values, m.n_poses, m.mesh.dim)
            acts["groups"] = [g.tolist() for g in t.groups]
            acts["poses"] = [{"name": m.pose_names[i], "motions": mo[i].tolist()}
                             for i in range(m.n_poses)]
    return {
        "schema": "characterdesign.design/1",
        "model": m.name,
        "unit": m.unit,
        "size": m.size,
        "elements": m.mesh.n_cells,
        "stages": [{
            "name": "initial_actuation" if run.stage1 is not None else "user_layout",
            **({"stage1": _stage1_dict(run.stage1)} if run.stage1 is not None else {}),
            "actuators": acts,
            "errors": run.errors,
            "solver": {"name": r.solver, "status": r.status, "success": r.success,
                       "iterations": r.iterations, "factorizations": r.factorizations,
                       "seconds": r.seconds, "objective": r.objective,
                       "max_residual": r.max_residual, "build_seconds": p.build_seconds},
            "resimulation": run.resim,
            "wall_seconds": run.seconds,
        }],
    }


def _stage1_dict(st) -> dict:
    return {"status": st.status, "in_range": st.in_range, "n_solves": st.n_solves,
            "seconds": st.seconds, "candidates": st.candidates.tolist(),
            "path": [{"k_sparse": p.k_sparse, "n_active": p.n_active,
                      "active": p.active.tolist(), "distance": p.distance,
                      "objective": p.objective, "success": p.success} for p in st.path]}


def write_results(run: DesignRun, out_dir) -> Path:
    """Write ``design.json`` and ``poses.vtu`` (rest mesh with simulated poses) atomically."""
    from .mesh_io import write_mesh_vtu

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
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
                   cell_data={"material_rho": run.problem.rho(run.result.z)})
    if run.stage1 is not None:
        from .stages import plot_sparsity_path

        tmp = out / ".sparsity_path.tmp.png"
        plot_sparsity_path(m.mesh, run.stage1, tmp)
        os.replace(tmp, out / "sparsity_path.png")
    _atomic_text(out / "design.json", json.dumps(design_dict(run), indent=2, allow_nan=True))
    return out
