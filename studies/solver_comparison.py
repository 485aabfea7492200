"""Solver comparison on the bundled models (issue 8): IPOPT with the exact Hessian, IPOPT with
the Gauss-Newton Hessian, IPOPT switching from Gauss-Newton to the exact Hessian
(``ipopt-gn-exact``), the paper's augmented Lagrangian method and a reduced-space L-BFGS-B
baseline, on each model's first-stage problem, in one run, side by side.

Writes ``solver_comparison.md`` (table, findings, plots), ``solver_comparison.csv``,
``solver_comparison_<model>.png``, the per-iteration histories
(``solver_comparison_histories.json``) and the run's facts (``solver_comparison_run.json``)
into ``--out`` (default: this folder); ``--report-only`` rewrites the report from those.
Stage 1's pin selections (models with an actuator count range) are kept in
``solver_comparison_cache/``.

    python studies/solver_comparison.py                       # the default models
    python studies/solver_comparison.py models/palmy2d ...    # given model folders
    python studies/solver_comparison.py --time-limit 120 --solvers ipopt,lbfgsb
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path


from characterdesign.bench import (BENCH_SOLVERS, bench_models, check_settings, errored,
                                   read_bench, write_bench)
from characterdesign.mesh_io import _atomic_text

HERE = Path(__file__).resolve().parent
MODELS = HERE.parent / "models"
# Always run (if present), then the larger ones the issue asks for.
DEFAULT_MODELS = ("bar2d", "questionmark2d", "palmy2d", "questionmark3d", "palmy3d",
                  "grampolo3d")

METHOD = """\
Each model's first-stage problem (eq. 4 with the actuators fixed: the user's pins or clamps,
or for models with an actuator count range the pins stage 1 selects, then re-posed from a cold
start like a user layout) is built once; every solver gets that same `DesignProblem`, the
same start `z0` (positions from the targets, least-squares forces or fitted clamp motions) and
the same tolerances. **Time to tol** is the wall time, from the solver's start (setup such as
IPOPT's `nlpsol` creation included), of the first iterate in the solver's own history with
max |g| <= constr_tol and stationarity <= tol on the scaled NLP. Stationarity is the max-norm
of the projected Lagrangian gradient with the solver's multiplier estimate (IPOPT: its dual
infeasibility; ALM: lambda - mu g, and at its last, converged iterate the least-squares
multipliers when those met its tolerance; L-BFGS-B: the adjoint multipliers). The column
*stationarity (adjoint)* recomputes it at every solver's final point with one common estimate,
the adjoint multipliers. *success* is each solver's own verdict; *objective* is the scaled NLP
objective (E_d / L^2), *E_d* eq. 3 in model units^2.

Solvers:
- `ipopt`: IPOPT 3.14 (MUMPS), exact Lagrangian Hessian.
- `ipopt-gn`: IPOPT, Gauss-Newton Hessian (objective curvature only); IPOPT still tests the
  exact first-order conditions.
- `ipopt-gn-exact`: IPOPT with the Gauss-Newton Hessian until the max scaled residual is
  small, then the exact Hessian warm-started there (Gauss-Newton again if that fails).
- `alm`: the paper's augmented Lagrangian method (section 4.2), projected Newton inner solves.
- `lbfgsb`: reduced space. The positions are eliminated by a forward Newton solve of all
  constraint rows for the current design (clamp rows included), warm-started with a tangent
  prediction from the previous design and continued in the design when Newton fails; the
  gradient comes from one adjoint solve with the same LU; scipy's L-BFGS-B (memory 20) works
  on the design variables and their bounds. A pose held by forces alone (bar2d) has no
  equilibrium for unbalanced forces, so d + rotations of its force components become state and
  its rigid placement (mean translation, rotation angle) becomes design: the same feasible
  manifold, exactly. A forward solve that fails at a trial design returns a value above every
  objective seen, so the line search backtracks.
"""


def default_models() -> list[Path]:
    return [MODELS / m for m in DEFAULT_MODELS if (MODELS / m / "model.toml").exists()]


def findings(df, tol: float, ctol: float) -> str:
    """Facts read off the table, per model: who reached the tolerance first, by how much."""
    lines = []
    ipopt_first, other_first, nobody = [], [], []
    for model in dict.fromkeys(df["model"]):
        sub = df[df["model"] == model]
        r0 = sub.iloc[0]
        size = (f"{r0['elements']} {'tetrahedra' if r0['dim'] == 3 else 'triangles'}, "
                f"{r0['poses']} pose{'s' if r0['poses'] > 1 else ''}, {r0['variables']} "
                f"variables, {r0['constraints']} constraints, {r0['layout']}")
        reached = sub[sub["reached_tol"]].sort_values("time_to_tol_s")
        if not len(reached):
            nobody.append(model)
            lowest = most_feasible(sub)
            text = (f"- **{model}** ({size}): no solver reached the common tolerance within "
                    f"the time limit")
            if lowest is None:
                lines.append(text + "; no run iterated to a finite residual.")
                continue
            lines.append(text + f"; the most feasible end point of a run that iterated is "
                                f"`{lowest['solver']}`'s (residual "
                                f"{lowest['max_residual']:.1e}, objective "
                                f"{lowest['objective']:.4g}, {lowest['iterations']} "
                                f"iterations).")
            continue
        best = reached.iloc[0]
        (ipopt_first if str(best["solver"]).startswith("ipopt") else other_first).append(model)
        parts = [f"fastest to tolerance: `{best['solver']}` ({best['time_to_tol_s']:.2f} s)"]
        for r in sub.to_dict("records"):
            if r["solver"] == best["solver"]:
                continue
            if r["reached_tol"]:
                parts.append(f"`{r['solver']}` {r['time_to_tol_s']:.2f} s "
                             f"({r['time_to_tol_s'] / best['time_to_tol_s']:.1f}x)")
                continue
            text = (f"`{r['solver']}` did not reach it in {r['total_s']:.1f} s (final residual "
                    f"{r['max_residual']:.1e}, stationarity {_e(r['stationarity'])}")
            if r["max_residual"] <= ctol:  # objectives compare only between feasible points
                gap = (r["objective"] - best["objective"]) / abs(best["objective"])
                text += f", objective {gap:+.1e} relative"
            parts.append(text + ")")
        lines.append(f"- **{model}** ({size}): " + "; ".join(parts) + ".")
    lines.append("")
    goal = "Goal (an IPOPT variant is the fastest to the common tolerance on every model): "
    if not other_first and not nobody:
        goal += "**met** on every model above."
    else:
        goal += "**not met**. "
        if ipopt_first:
            goal += f"IPOPT is the fastest on {', '.join(ipopt_first)}. "
        if other_first:
            goal += f"Another solver is faster on {', '.join(other_first)}. "
        if nobody:
            goal += (f"No solver, IPOPT included, reaches the tolerance within the time limit "
                     f"on {', '.join(nobody)}.")
    lines.append(goal.strip())
    return "\n".join(lines)


def most_feasible(sub):
    """The row with the lowest final max residual among the runs that iterated (iterations
    > 0, finite residual), or None. A run with 0 iterations ends at the start: L-BFGS-B's
    forward-solved start is feasible to round-off, so "most feasible" named it (palmy3d,
    residual 2.9e-14 at the start's objective 539.3, against ALM's 1.1e-5 at 0.038)."""
    pool = sub[(sub["iterations"] > 0) & sub["max_residual"].map(_finite)]
    if not len(pool):
        return None
    return pool.sort_values("max_residual", kind="stable").iloc[0]


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def _e(v) -> str:
    return "-" if v is None or v != v else f"{v:.1e}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="*", help="model folders (default: the bundled ones: "
                                              + ", ".join(DEFAULT_MODELS) + ", if present)")
    ap.add_argument("--solvers", default=",".join(BENCH_SOLVERS),
                    help=f"comma-separated solvers (default: {','.join(BENCH_SOLVERS)})")
    ap.add_argument("--time-limit", type=float, default=600.0, help="per run [s]")
    ap.add_argument("--tol", type=float, default=1e-8)
    ap.add_argument("--constr-tol", type=float, default=None)
    ap.add_argument("--out", default=str(HERE))
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the report (and plots) from the CSV and histories of the "
                         "last run, without solving")
    args = ap.parse_args(argv)
    try:
        check_settings(args.tol, args.constr_tol, args.time_limit)
    except ValueError as exc:
        ap.error(str(exc))
    out = Path(args.out)
    run_file = out / "solver_comparison_run.json"
    if args.report_only:
        df = read_bench(out, "solver_comparison")
        run = json.loads(run_file.read_text())
    else:
        dirs = [Path(m) for m in args.models] or default_models()
        ctol = args.tol if args.constr_tol is None else args.constr_tol
        t0 = time.perf_counter()
        load0 = _load()
        df = bench_models(dirs, [s for s in args.solvers.split(",") if s], tol=args.tol,
                          constr_tol=ctol, time_limit=args.time_limit,
                          progress=lambda m: print(m, flush=True),
                          cache_dir=out / "solver_comparison_cache")
        run = {"date": time.strftime("%Y-%m-%d %H:%M"), "machine": platform.machine(),
               "cores": _cpus(), "python": platform.python_version(),
               "minutes": (time.perf_counter() - t0) / 60, "load_start": load0,
               "load_end": _load(),
               "missing": [] if args.models else
               [m for m in DEFAULT_MODELS if not (MODELS / m / "model.toml").exists()]}
        out.mkdir(parents=True, exist_ok=True)
        _atomic_text(run_file, json.dumps(run, indent=1))
    st = df.attrs.get("settings", {})
    tol, ctol = st.get("tol", args.tol), st.get("constr_tol", args.tol)
    env = (f"Generated by `studies/solver_comparison.py` on {run['date']}, {run['machine']} "
           f"with {run['cores']} cores, Python {run['python']}; all runs in one process, one "
           f"after the other, {run['minutes']:.1f} min in total; load average "
           f"{run['load_start']} at the start, {run['load_end']} at the end (other jobs "
           "shared the cores: read the times as +-30% or worse).")
    notes = [f"Models: {', '.join(dict.fromkeys(df['model']))}."]
    if run["missing"]:
        notes.append(f"Not present when this was generated: {', '.join(run['missing'])}.")
    if not len(df[df["elements"] >= 10_000]):
        notes.append("No model with 10k+ elements was available, so the table has no such "
                     "case yet.")
    pre = "\n\n".join([env, " ".join(notes), "## Method", METHOD,
                        "## Findings", findings(df, tol, ctol), "## Table"])
    paths = write_bench(df, out, stem="solver_comparison",
                        title="Solver comparison on the design problem (eq. 4)", preamble=pre,
                        plots=bool(df.attrs.get("histories")))
    print(f"\nwritten: {', '.join(str(p) for p in [*paths.values(), run_file])}")
    return df


def _load() -> str:
    import os

    try:
        return f"{os.getloadavg()[0]:.1f}"
    except OSError:
        return "?"


def _cpus() -> int:
    import os

    return os.cpu_count() or 1


if __name__ == "__main__":
    bad = errored(main())
    if bad:
        print("error: some runs raised instead of returning a result:\n  " + "\n  ".join(bad),
              file=sys.stderr)
        sys.exit(1)
