"""Solver comparison on the design problems of model folders (issue 8, part 1).

Every solver gets the same :class:`~characterdesign.problem.DesignProblem` object, the same
start ``problem.z0`` and the same tolerances, and the comparison uses one stopping test for all:

    max |g(z_k)| <= constr_tol   and   stationarity_k <= tol            (scaled NLP)

checked on each solver's per-iteration history, so "time to tolerance" is the wall time (since
the solver started, setup included) of the first iterate that passes it. ``stationarity_k`` is
the max-norm of the projected Lagrangian gradient with the solver's own multiplier estimate
(IPOPT: its dual infeasibility; ALM: the gradient of the augmented Lagrangian, i.e. multipliers
lambda - mu g; L-BFGS-B: the adjoint multipliers). At the final point of every solver the same
quantity is also computed with one common estimate, the adjoint multipliers
(:func:`~characterdesign.solvers.lbfgsb.adjoint_stationarity`), reported as
``adjoint stationarity``.

The stage problem (``stage="actuation"``, the only one so far) is the problem of the first
pipeline stage with the actuators fixed (see :func:`~characterdesign.pipeline.design_model`):
the user's pins or clamps, and for a model with an admissible actuator count the pins chosen by
stage 1 (run once beforehand with the model's solver, not timed), re-posed cold (positions from
the targets, least-squares forces) like a user layout. Fixed bases stay in. For a string model
the bench times this pin problem too (pins chosen by a pin stage 1): a relaxation of the string
problem that the pipeline solves, not that problem itself.

Time limits: IPOPT gets ``max_wall_time``, L-BFGS-B its ``time_limit``; the augmented
Lagrangian solver's own ``time_limit`` is checked only between Newton steps, so the bench
keeps a deadline instead: its per-iteration problem functions (gradient, Jacobian, Hessian)
raise once the budget is spent, inside a step, and the run is reported from the history
recorded until then; a run that converged before that is reported as converged.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import sys
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["BENCH_SOLVERS", "StageProblem", "stage_problem", "bench_problem", "bench_models",
           "time_to_tolerance", "write_bench", "read_bench", "plot_convergence",
           "markdown_table",
           "add_bench_parser"]

BENCH_SOLVERS = ("ipopt", "ipopt-gn", "ipopt-gn-exact", "alm", "lbfgsb")

COLUMNS = ["model", "dim", "elements", "poses", "variables", "constraints", "layout", "solver",
           "success", "reached_tol", "iterations", "iterations_to_tol", "time_to_tol_s",
           "total_s", "objective", "max_residual", "stationarity", "adjoint_stationarity",
           "E_d", "status"]


@dataclasses.dataclass(frozen=True, eq=False)
class StageProblem:
    """A model's stage problem for benchmarking.

    Attributes
    ----------
    model : the loaded Model.
    problem : the DesignProblem every solver gets.
    layout : how the actuators were fixed (text for the table).
    setup_seconds : wall time to build it (stage-1 selection included), not part of any
        solver's time.
    """

    model: object
    problem: object
    layout: str
    setup_seconds: float


def _model_digest(model) -> str:
    """Hash of a model folder's files (model.toml, meshes, poses), the overrides and the
    package version (the stage-1 code that chose the pins): a cache key."""
    import hashlib
    import json

    from . import __version__

    h = hashlib.sha256(__version__.encode())
    h.update(json.dumps(model.overrides, sort_keys=True, default=str).encode())
    for p in sorted(Path(model.directory).iterdir()):
        if p.is_file() and p.suffix in (".toml", ".obj", ".vtu", ".stl", ".ply", ".off"):
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()[:16]


def _stage1_pins(model, fem, x0, base, progress, cache_dir):
    """Stage 1's selected pin vertices (cached in ``cache_dir`` by the model's file hash)."""
    import json

    from .pipeline import stage_config
    from .stages import Stage1Config, initial_actuation

    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{model.name}_stage1_pins.json"
        if cache.exists():
            try:
                data = json.loads(cache.read_text())
            except (OSError, ValueError) as exc:  # unreadable: recomputed, never trusted
                log.warning("%s is unreadable (%s): stage 1 runs again", cache, exc)
                data = {}
            if data.get("digest") == _model_digest(model):
                return np.asarray(data["vertices"], dtype=np.int64), True
    name = model.solver.get("name", "ipopt-gn")
    if progress is not None:
        progress(f"{model.name}: stage 1 selects the pins (solver {name}, not timed)")
    st1 = initial_actuation(fem, model.targets, model.tracked,
                            stage_config(model, "stage1", Stage1Config,
                                         count=model.actuator_count, solver=name),
                            x_init=x0, other_terms=base)
    if cache is not None:
        from .mesh_io import _atomic_text

        cache.parent.mkdir(parents=True, exist_ok=True)
        _atomic_text(cache, json.dumps({"model": model.name, "digest": _model_digest(model),
                                        "vertices": st1.vertices.tolist(),
                                        "status": st1.status}, indent=1))
    return st1.vertices, False


def stage_problem(model, stage: str = "actuation", *, progress=None,
                  cache_dir=None) -> StageProblem:
    """The stage problem of ``model`` (a Model or a model folder), as described above.

    ``cache_dir``: where stage 1's pin selection is kept between runs (keyed by a hash of the
    model's files), so a rerun does not repeat it.
    """
    from .actuators import ClampActuators, PinActuators, TargetDistance
    from .fem import FemModel
    from .io import Model, load_model
    from .pipeline import _initial_positions
    from .problem import build_problem

    if stage != "actuation":
        raise ValueError(f"bench stage {stage!r} is not supported yet; use 'actuation' (the "
                         "first pipeline stage with the actuators fixed)")
    if not isinstance(model, Model):
        model = load_model(model)
    t0 = time.perf_counter()
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, gravity=model.gravity)
    x0 = _initial_positions(model, fem)
    base = [ClampActuators(model.fixed_groups, fixed=True)] if model.fixed_groups else []
    dist = TargetDistance(model.targets, model.tracked)
    if model.actuator_count is not None:
        if model.actuator_kind == "clamp":
            raise ValueError(f"model {model.name}: automatic selection is for pins and strings")
        pins, cached = _stage1_pins(model, fem, x0, base, progress, cache_dir)
        act = PinActuators(pins)
        layout = f"stage-1 pins ({pins.size}{', cached' if cached else ''})"
    elif model.actuator_kind == "clamp":
        act = ClampActuators(model.clamp_groups)
        layout = f"user clamps ({len(model.clamp_groups)})"
    else:
        act = PinActuators(model.actuator_vertices)
        layout = f"user pins ({len(model.actuator_vertices)})"
    if base:
        layout += " + fixed base"
    problem = build_problem(fem, [dist, act, *base], n_poses=model.n_poses, x_init=x0)
    return StageProblem(model=model, problem=problem, layout=layout,
                        setup_seconds=time.perf_counter() - t0)


def time_to_tolerance(history, tol: float, constr_tol: float):
    """(iteration, seconds) of the first history record with residual <= constr_tol and
    stationarity <= tol, or (None, nan)."""
    for h in history:
        if (h.get("residual", math.inf) <= constr_tol
                and h.get("stationarity", math.inf) <= tol and "time" in h):
            return int(h["iteration"]), float(h["time"])
    return None, math.nan


class _OutOfTime(Exception):
    pass


# The functions the augmented Lagrangian solver calls once per Newton step (evaluation at a
# new iterate, Newton matrix): the deadline is checked there. Not "f" and "g": the line
# search's merit calls them, but so do problem.objective and problem.max_residual, which the
# solver calls for its result after it has converged; with them wrapped, a deadline that fell
# between the last iterate and that call discarded a converged run as "time limit reached".
DEADLINE_FUNCTIONS = ("grad_f", "jac_g", "hess_lag", "hess_lag_gn")


def _with_deadline(problem, deadline: float, last: dict):
    """A copy of ``problem`` whose per-iteration functions (:data:`DEADLINE_FUNCTIONS`) raise
    _OutOfTime after ``deadline`` (perf_counter) and remember the last point given to
    ``jac_g``."""
    fns = dict(problem.functions)

    def wrap(key):
        fn = problem.functions[key]

        def call(*args):
            if time.perf_counter() > deadline:
                raise _OutOfTime
            if key == "jac_g":
                last["z"] = np.asarray(args[0], dtype=float).copy()
            return fn(*args)
        return call

    for key in DEADLINE_FUNCTIONS:
        fns[key] = wrap(key)
    return dataclasses.replace(problem, functions=fns)


def _run_solver(problem, solver: str, tol: float, constr_tol: float, time_limit: float | None):
    """Run one solver; returns (z, success, status, iterations, seconds, history)."""
    from .solvers import solve

    if solver in ("ipopt", "ipopt-gn", "ipopt-gn-exact"):
        # IPOPT's max_wall_time (gn-exact: shared by its phases) is checked between
        # iterations: a run can end one iteration past the limit (grampolo3d's exact-Hessian
        # iterations took 30-50 s); its seconds say how long it took.
        opts = {"constr_viol_tol": constr_tol, "max_iter": 3000}
        if time_limit is not None:
            opts["max_wall_time"] = float(time_limit)
        r = solve(problem, solver, tol=tol, options=opts)
        return r.z, r.success, r.status, r.iterations, r.seconds, r.history
    if solver == "lbfgsb":
        r = solve(problem, "lbfgsb", tol=tol, constr_tol=constr_tol, time_limit=time_limit)
        return r.z, r.success, r.status, r.iterations, r.seconds, r.history
    if solver == "alm":
        history: list = []
        last = {"z": problem.z0}
        t0 = time.perf_counter()
        prob = problem if time_limit is None else _with_deadline(
            problem, t0 + float(time_limit), last)
        try:
            r = solve(prob, "alm", tol=tol, constr_tol=constr_tol, history=history)
            return r.z, r.success, r.status, r.iterations, r.seconds, r.history
        except _OutOfTime:
            secs = time.perf_counter() - t0
            its = int(history[-1]["iteration"]) if history else 0
            return (last["z"], False, f"time limit {time_limit:g} s reached", its, secs,
                    history)
    raise ValueError(f"unknown solver {solver!r}; use some of {', '.join(BENCH_SOLVERS)}")


def bench_problem(sp_: StageProblem, solvers=BENCH_SOLVERS, *, tol: float = 1e-8,
                  constr_tol: float | None = None, time_limit: float | None = 600.0,
                  progress=None) -> tuple[list[dict], dict]:
    """Run every solver on one stage problem. Returns (table rows, {solver: history}).
    Settings as for :func:`bench_models` (ValueError before any run if one is out of range:
    a negative or NaN time limit cut every ALM run at its start)."""
    from .solvers.lbfgsb import adjoint_stationarity

    check_settings(tol, constr_tol, time_limit)
    if time_limit == math.inf:
        time_limit = None
    ctol = tol if constr_tol is None else constr_tol
    P, m = sp_.problem, sp_.model
    rows, histories = [], {}
    for solver in solvers:
        if progress is not None:
            progress(f"{m.name}: {solver} ...")
        try:
            z, ok, status, its, secs, hist = _run_solver(P, solver, tol, ctol, time_limit)
        except Exception as exc:  # a solver that cannot run on this problem is a result too
            # (an error row; the CLIs then exit 1)
            log.warning("%s on %s failed: %s", solver, m.name, exc)
            z, ok, status, its, secs, hist = P.z0, False, f"error: {exc}", 0, math.nan, []
        it_tol, t_tol = time_to_tolerance(hist, tol, ctol)
        try:
            adj = adjoint_stationarity(P, z)
        except Exception as exc:  # e.g. a singular state Jacobian at that point
            log.warning("adjoint stationarity of %s on %s: %s", solver, m.name, exc)
            adj = math.nan
        row = {
            "model": m.name, "dim": m.mesh.dim, "elements": m.mesh.n_cells,
            "poses": m.n_poses, "variables": P.n_variables, "constraints": P.n_constraints,
            "layout": sp_.layout, "solver": solver, "success": bool(ok),
            "reached_tol": it_tol is not None, "iterations": int(its),
            "iterations_to_tol": it_tol, "time_to_tol_s": t_tol, "total_s": secs,
            "objective": P.objective(z), "max_residual": P.max_residual(z),
            "stationarity": float(hist[-1]["stationarity"]) if hist else math.nan,
            "adjoint_stationarity": adj, "E_d": P.distance_objective(z), "status": status}
        rows.append(row)
        histories[solver] = hist
        if progress is not None:
            progress(f"{m.name}: {solver}: {'converged' if ok else 'NOT converged'} "
                     f"({status}), {its} iterations, {secs:.2f} s, time to tolerance "
                     f"{t_tol:.2f} s, objective {row['objective']:.6g}")
    return rows, histories


def check_settings(tol, constr_tol=None, time_limit=None) -> None:
    """Raise ValueError unless tol (and constr_tol) are finite numbers > 0 and time_limit is
    None, inf (both: no limit) or a number > 0: a bad setting would make every run an error
    row."""
    for name, v in (("tol", tol), ("constr_tol", constr_tol), ("time_limit", time_limit)):
        if v is None and name != "tol":
            continue
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not (
                (math.isfinite(v) or (name == "time_limit" and v == math.inf)) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0"
                             + (" or inf (no limit)" if name == "time_limit" else "")
                             + f", got {v!r}")


def errored(df) -> list[str]:
    """'model / solver: status' of the runs that raised instead of returning a result."""
    return [f"{r['model']} / {r['solver']}: {r['status']}" for r in df.to_dict("records")
            if str(r["status"]).startswith("error:")]


def bench_models(model_dirs, solvers=BENCH_SOLVERS, stage: str = "actuation", *,
                 tol: float = 1e-8, constr_tol: float | None = None,
                 time_limit: float | None = 600.0, out=None, stem: str = "bench",
                 progress=None, cache_dir=None):
    """Compare solvers on the stage problem of each model folder.

    Parameters
    ----------
    model_dirs : model folders (or loaded Models).
    solvers : names from ``BENCH_SOLVERS``.
    stage : ``"actuation"``.
    tol, constr_tol : the common stopping test (scaled NLP; constr_tol defaults to tol); each
        solver also gets them as its own tolerances.
    time_limit : wall-time budget per solver run [s] (None: unlimited).
    out : folder for ``{stem}.md``, ``{stem}.csv`` and ``{stem}_<model>.png`` (None: no files).
    progress : optional callable(str) told about every run.
    cache_dir : folder that keeps stage 1's pin selections between runs (see
        :func:`stage_problem`); None: stage 1 runs every time for such models.

    Returns
    -------
    pandas.DataFrame with the columns of ``COLUMNS``; ``df.attrs["histories"][model][solver]``
    is the per-iteration history and ``df.attrs["settings"]`` holds the tolerances and time
    limit (string keys only, so the frame's ``to_parquet`` can store them).
    """
    import pandas as pd

    unknown = [s for s in solvers if s not in BENCH_SOLVERS]
    if unknown:
        raise ValueError(f"unknown solvers {unknown}; use some of {', '.join(BENCH_SOLVERS)}")
    check_settings(tol, constr_tol, time_limit)
    if time_limit == math.inf:
        time_limit = None
    ctol = tol if constr_tol is None else constr_tol
    rows, histories = [], {}
    for d in model_dirs:
        sp_ = stage_problem(d, stage, progress=progress, cache_dir=cache_dir)
        if progress is not None:
            P = sp_.problem
            progress(f"{sp_.model.name}: {sp_.model.mesh.n_cells} elements, {P.n_variables} "
                     f"variables, {P.n_constraints} constraints, {sp_.layout} (setup "
                     f"{sp_.setup_seconds:.1f} s)")
        r, h = bench_problem(sp_, solvers, tol=tol, constr_tol=ctol, time_limit=time_limit,
                             progress=progress)
        rows += r
        histories.setdefault(sp_.model.name, {}).update(h)
    df = pd.DataFrame(rows, columns=COLUMNS)
    df.attrs["histories"] = histories
    df.attrs["settings"] = {"tol": tol, "constr_tol": ctol, "time_limit": time_limit,
                            "stage": stage}
    if out is not None:
        write_bench(df, out, stem=stem)
    return df


def _fmt(v, spec):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return format(v, spec)


def read_bench(out, stem: str = "bench"):
    """The DataFrame written by :func:`write_bench` (CSV, with histories and settings from
    the JSON file when present), e.g. to rewrite the report without rerunning."""
    import json

    import pandas as pd

    out = Path(out)
    df = pd.read_csv(out / f"{stem}.csv")
    df["status"] = df["status"].fillna("")
    df["iterations_to_tol"] = df["iterations_to_tol"].astype(object).where(
        df["iterations_to_tol"].notna(), None)
    hp = out / f"{stem}_histories.json"
    if hp.exists():
        data = json.loads(hp.read_text())
        df.attrs["settings"] = data.get("settings", {})
        hist = {}
        for r in data["runs"]:
            hist.setdefault(r["model"], {})[r["solver"]] = r["history"]
        df.attrs["histories"] = hist
    return df


def markdown_table(df) -> str:
    """The comparison table as Markdown (sizes, outcome, times, final values)."""
    lines = ["| model | elements | variables | constraints | solver | success | iterations "
             "| time to tol [s] | total [s] | objective | max residual | stationarity "
             "(adjoint) | E_d |",
             "|---|---:|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in df.to_dict("records"):
        lines.append(
            f"| {r['model']} | {r['elements']} | {r['variables']} | {r['constraints']} | "
            f"{r['solver']} | {'yes' if r['success'] else 'no'} | {r['iterations']} | "
            f"{_fmt(r['time_to_tol_s'], '.2f')} | {_fmt(r['total_s'], '.2f')} | "
            f"{_fmt(r['objective'], '.7g')} | {_fmt(r['max_residual'], '.1e')} | "
            f"{_fmt(r['adjoint_stationarity'], '.1e')} | {_fmt(r['E_d'], '.5g')} |")
    return "\n".join(lines)


def write_bench(df, out, *, stem: str = "bench", title: str = "Solver comparison",
                preamble: str = "", plots: bool = True) -> dict:
    """Write ``{stem}.md`` (table, settings, solver statuses, plot links), ``{stem}.csv``,
    ``{stem}_histories.json`` (per-iteration histories and settings, for redrawing) and, with
    ``plots``, one convergence plot per model; returns {kind: path}."""
    import json

    from .mesh_io import _atomic_text as text_file  # every file written atomically

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / f"{stem}.csv", "md": out / f"{stem}.md"}
    text_file(paths["csv"], df.to_csv(index=False))
    st = df.attrs.get("settings", {})
    hist = df.attrs.get("histories", {})
    if hist:
        paths["histories"] = out / f"{stem}_histories.json"
        text_file(paths["histories"], json.dumps(
            {"settings": st, "runs": [{"model": m, "solver": s, "history": h}
                                      for m, per in hist.items() for s, h in per.items()]},
            default=float))

    def num(key):  # a setting as text ('?' when a re-read run file lacks it)
        v = st.get(key)
        return f"{v:g}" if isinstance(v, (int, float)) else "?"

    lines = [f"# {title}", ""]
    if preamble:
        lines += [preamble.rstrip(), ""]
    lines += [f"Common stopping test: max residual <= {num('constr_tol')} and "
              f"stationarity <= {num('tol')} (scaled NLP), first met in each "
              f"solver's history; time limit {st.get('time_limit')} s per run; stage "
              f"`{st.get('stage', 'actuation')}`.", "", markdown_table(df), "",
              "Status per run:", ""]
    for r in df.to_dict("records"):
        lines.append(f"- {r['model']} / {r['solver']} ({r['layout']}): {r['status']}")
    lines.append("")
    for model in dict.fromkeys(df["model"]):
        png = out / f"{stem}_{model}.png"
        sub = df[df["model"] == model]
        if not plots:
            if png.is_file():  # drawn before: linked, not redrawn
                lines.append(f"![{model}]({png.name})")
            continue
        lines.append(f"![{model}]({png.name})")
        plot_convergence({s: hist.get(model, {}).get(s, []) for s in sub["solver"]}, png,
                         title=f"{model}: {int(sub['elements'].iloc[0])} elements, "
                               f"{int(sub['variables'].iloc[0])} variables",
                         tol=st.get("tol"), constr_tol=st.get("constr_tol"),
                         fstar=_reference_objective(sub))
        paths[f"png:{model}"] = png
    text_file(paths["md"], "\n".join(lines) + "\n")
    return paths


def _reference_objective(sub):
    """f* for the plots: the final objective of the most feasible run among those that passed
    the common test (else among all runs)."""
    ok = sub[sub["reached_tol"]]
    pool = ok if len(ok) else sub
    pool = pool[np.isfinite(pool["max_residual"])]
    if not len(pool):
        return None
    return float(pool.sort_values("max_residual")["objective"].iloc[0])


def plot_convergence(histories: dict, path, *, title: str = "", tol=None,
                     constr_tol=None, fstar=None) -> None:
    """Objective gap, residual and stationarity vs iteration and vs time, one line per solver
    (matplotlib Agg). The gap is |f - f*| / |f*| (f* e.g. the converged objective); without
    ``fstar`` the objective itself is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharey="row")
    for k, (solver, h) in enumerate(histories.items()):
        if not h:
            continue
        it = np.array([r["iteration"] for r in h], dtype=float)
        tt = np.array([r.get("time", np.nan) for r in h], dtype=float)
        f = np.array([r["objective"] for r in h], dtype=float)
        series = [
            (np.abs(f - fstar) / max(abs(fstar), 1e-300) if fstar is not None else f),
            np.array([r["residual"] for r in h], dtype=float),
            np.array([r["stationarity"] for r in h], dtype=float)]
        for row, y in enumerate(series):
            y = np.maximum(y, 1e-17)
            for col, x in enumerate((it, tt)):
                axes[row, col].semilogy(x, y, "-o", ms=2.5, lw=1.2, color=f"C{k}",
                                        label=solver)
    for row in range(3):  # seconds span 0.1 s (IPOPT, 2D) to the time limit: log axis
        axes[row, 1].set_xscale("log")
    labels = ["|f - f*| / |f*|" if fstar is not None else "objective",
              "max residual |g|", "stationarity"]
    for row in range(3):
        axes[row, 0].set_ylabel(labels[row])
        for col in range(2):
            axes[row, col].grid(True, which="major", alpha=0.3)
            ref = constr_tol if row == 1 else tol if row == 2 else None
            if ref is not None:
                axes[row, col].axhline(ref, color="k", ls=":", lw=0.8)
    axes[2, 0].set_xlabel("iteration")
    axes[2, 1].set_xlabel("time [s]")
    if any(histories.values()):
        axes[0, 0].legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------- command line

def add_bench_parser(sub) -> None:
    """Register ``characterdesign bench MODEL_DIR... [--solvers ...] [--out DIR]
    [--time-limit S] [--tol T] [--constr-tol T]`` on an argparse subparsers object."""
    b = sub.add_parser("bench", help="compare solvers on the models' stage problems (same "
                                     "start, same tolerances); writes a table and plots")
    b.add_argument("model_dirs", nargs="+", metavar="MODEL_DIR")
    b.add_argument("--solvers", default=",".join(BENCH_SOLVERS),
                   help=f"comma-separated, from {','.join(BENCH_SOLVERS)} (default: all)")
    b.add_argument("--out", default="bench", help="folder for bench.md, bench.csv and the "
                                                  "convergence plots (default: ./bench)")
    b.add_argument("--time-limit", type=float, default=600.0,
                   help="wall-time budget per solver run [s] (default 600; inf: none)")
    b.add_argument("--tol", type=float, default=1e-8,
                   help="common tolerance on the stationarity (scaled NLP, default 1e-8)")
    b.add_argument("--constr-tol", type=float, default=None,
                   help="common tolerance on max |g| (default: --tol)")
    b.add_argument("--cache", default=None, metavar="DIR",
                   help="keep stage 1's pin selections (models with an actuator count) here")
    b.set_defaults(func=_cmd_bench)


def _cmd_bench(args) -> int:
    """The ``bench`` command: progress to stdout, then the Markdown table. The command layer
    (output and exit codes) of this module; the functions above never print."""
    from .io import ModelError

    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in BENCH_SOLVERS]
    if bad or not solvers:
        print(f"error: unknown solvers {bad}; use some of {','.join(BENCH_SOLVERS)}",
              file=sys.stderr)
        return 2
    try:
        df = bench_models(args.model_dirs, solvers, tol=args.tol, constr_tol=args.constr_tol,
                          time_limit=args.time_limit, out=args.out, cache_dir=args.cache,
                          progress=lambda msg: print(msg, flush=True))
    except (ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print()
    print(markdown_table(df))
    print(f"\nwritten to {args.out}/ (bench.md, bench.csv, bench_<model>.png)")
    bad = errored(df)
    if bad:
        print("error: some runs raised instead of returning a result:\n  "
              + "\n  ".join(bad), file=sys.stderr)
        return 1
    return 0
