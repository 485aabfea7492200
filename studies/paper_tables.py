"""The paper's Tables 1 and 2 for the bundled models: errors after stages (1), (2), (3) per pose,
and elements, actuators, time and regularization weights per model.

Each model runs through `design_model` with the stages its model.toml asks for, checkpointed in
``--results/MODEL`` (a rerun resumes; ``--restart`` recomputes). Writes
``paper_tables.md``, ``table1.csv`` and ``table2.csv`` to ``--out`` (default: studies/tables,
the committed tables, for a run of every model; a run of given model folders must name
``--out``).

    python studies/paper_tables.py                         # every folder under models/
    python studies/paper_tables.py models/palmy2d models/wormeye2d --out /tmp/tables   # some
"""

from __future__ import annotations

import argparse
import csv
import logging
import os
import re
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COLUMNS = {"initial_actuation": 1, "user_layout": 1, "locations": 2, "materials": 3}
# The paper's Table 2 computation times [s] of the characters our bundled models stand in
# for (their meshes, stages and machine differ: e.g. the paper's Palmy2D includes material
# optimization, our palmy2d does not).
PAPER_SECONDS = {"toureiffel2d": 20 * 60 + 2, "palmy2d": 5 * 3600 + 26 * 60,
                 "palmy3d": 7 * 3600 + 17 * 60, "wormeye2d": 3 * 3600 + 10 * 60,
                 "questionmark2d": 3600 + 9 * 60, "questionmark3d": 3600 + 9 * 60,
                 "grampolo3d": 4 * 3600 + 44 * 60}


def _atomic(path: Path, text: str) -> None:
    from characterdesign.mesh_io import _atomic_text

    _atomic_text(path, text)


def _weights(run) -> str:
    """k_sparse (stage 1's chosen value) / k_soft / k_smooth (stage 3), '-' where unused."""
    ks = soft = smooth = "-"
    for st in run.stages:
        if st.name == "initial_actuation" and st.details is not None:
            found = re.findall(r"k_sparse ([0-9.eE+-]+)", st.details.status)
            ks = found[-1] if found else "?"
        if st.name == "materials":
            from characterdesign.pipeline import stage_config
            from characterdesign.stages import Stage3Config

            c = stage_config(run.model, "stage3", Stage3Config)
            soft, smooth = f"{c.k_soft:g}", f"{c.k_smooth:g}"
    return f"{ks}/{soft}/{smooth}"


def _cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else platform's guess: hosts differ in
    speed (an AMD EPYC host ran the FEM benchmark 1.4-3x slower than session 12's host)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _ratio(r: float) -> str:
    """A speed-up as printed: one decimal below 100 (99.7 is not 100x), whole numbers above."""
    return f"{r:.1f}" if r < 100 else f"{r:.0f}"


def _version() -> str:
    import characterdesign

    return characterdesign.__version__


def run_models(model_dirs, results: Path, restart: bool = False):
    from characterdesign.io import load_model
    from characterdesign.pipeline import design_model, write_results

    runs = []
    for d in model_dirs:
        model = load_model(d)
        out = results / model.name
        print(f"== {model.name}: {model.mesh}, {model.n_poses} poses", flush=True)
        t0 = time.perf_counter()
        run = design_model(model, checkpoint_dir=out, restart=restart,
                           progress=lambda m: print(f"   {m}", flush=True))
        write_results(run, out)
        print(f"   done in {time.perf_counter() - t0:.1f} s "
              f"(stages computed now or before: {sum(s.seconds for s in run.stages):.1f} s)",
              flush=True)
        runs.append(run)
    return runs


def tables(runs):
    from characterdesign.pipeline import pose_errors
    from characterdesign.viz import actuator_summary

    t1, t2 = [], []
    for run in runs:
        m = run.model
        for i, pose in enumerate(m.pose_names):
            row = {"model": m.name, "pose": pose, "size": round(m.size, 4)}
            for c in (1, 2, 3):
                row[f"({c}) max"] = row[f"({c}) mean"] = ""
            row["(1s) max"] = row["(1s) mean"] = ""
            for st in run.stages:
                c = COLUMNS[st.name]
                row[f"({c}) max"] = f"{st.errors[i]['max']:.3g}"
                row[f"({c}) mean"] = f"{st.errors[i]['mean']:.3g}"
                start = getattr(st.details, "start", None) if st.name == "locations" else None
                if start is not None:  # strings made at stage-1 pin points (stage 2's start)
                    e = pose_errors(m, start.x)[i]
                    row["(1s) max"], row["(1s) mean"] = f"{e['max']:.3g}", f"{e['mean']:.3g}"
            fin = run.final.errors[i]
            row["final max % size"] = f"{100 * fin['max'] / m.size:.2f}"
            row["final mean % size"] = f"{100 * fin['mean'] / m.size:.2f}"
            t1.append(row)
        secs = sum(s.seconds for s in run.stages)
        paper = PAPER_SECONDS.get(m.name)
        t2.append({"model": m.name, "elements": m.mesh.n_cells, "dim": m.mesh.dim,
                   "actuation points": actuator_summary(run.final.terms, run.model.mesh),
                   "time [s]": f"{secs:.1f}",
                   "paper time [s]": "" if paper is None else str(paper),
                   "x faster": "" if paper is None else _ratio(paper / secs),
                   "stages": ",".join(s.name for s in run.stages),
                   "weights k_sparse/k_soft/k_smooth": _weights(run),
                   "converged": run.ok})
    if t1 and all(r["(1s) max"] == "" for r in t1):  # only for strings made from pins
        for r in t1:
            del r["(1s) max"], r["(1s) mean"]
    return t1, t2


def _markdown(rows) -> str:
    if not rows:
        return "(none)\n"
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _csv(path: Path, rows) -> None:
    import io

    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _atomic(path, buf.getvalue())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("models", nargs="*", help="model folders (default: all under models/)")
    ap.add_argument("--out", default=None,
                    help="folder for paper_tables.md, table1.csv and table2.csv (default: "
                         "studies/tables, the committed tables, for a run of every model; "
                         "required when model folders are given)")
    ap.add_argument("--results", default=str(ROOT / "results"),
                    help="results folders (and checkpoints) per model")
    ap.add_argument("--restart", action="store_true")
    args = ap.parse_args(argv)
    if args.out is None:
        if args.models:  # a partial table would replace the committed full one
            ap.error("--out is required when model folders are given (the default, "
                     "studies/tables, holds the committed tables of every model)")
        args.out = str(ROOT / "studies" / "tables")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    dirs = [Path(p) for p in args.models] or sorted(
        p for p in (ROOT / "models").iterdir() if (p / "model.toml").is_file())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = run_models(dirs, Path(args.results), args.restart)
    t1, t2 = tables(runs)
    md = ("# Paper tables on this machine\n\n"
          f"Generated by `studies/paper_tables.py` on {time.strftime('%Y-%m-%d %H:%M')}; "
          f"{os.cpu_count()} cores ({_cpu_model()}), characterdesign {_version()}. "
          "Errors in each model's unit (max/mean distance between "
          "simulated and target positions of the tracked points after stage (1) initial "
          "actuation, (2) actuator locations, (3) materials; the tracked points are the "
          "boundary vertices, eq. 3's set, or a surface's target points: interior vertices "
          "are not counted). Times are the stages' wall "
          "times (from their checkpoints where restored); 'paper time' is the paper's Table 2 "
          "time of the character the model stands in for (other mesh, machine and, for some, "
          "stages).\n\n"
          "## Table 1: errors\n\n" + _markdown(t1) + "\n## Table 2: statistics\n\n"
          + _markdown(t2))
    _atomic(out / "paper_tables.md", md)
    _csv(out / "table1.csv", t1)
    _csv(out / "table2.csv", t2)
    print(md)
    return t1, t2


if __name__ == "__main__":
    main()
