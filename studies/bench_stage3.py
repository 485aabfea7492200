"""Stage-3 benchmark (issue #6): time, k_mat steps and IPOPT iterations of the material stage on
the two sizes the issue names, run one after the other in one process:

- ``questionmark3d``: the bundled 80 mm bar, 4,836 tets, end caps clamped, one pose;
- ``palmy2d``: the bundled palm tree, 2,728 triangles, 3 poses, the stage-1/2 pins.

The earlier stages run first through the pipeline (checkpointed in ``--work``, not timed); then
``material_optimization`` runs once per configuration, each from the same previous-stage
solution. A configuration is the model's ``[stage3]`` table with ``key=value`` overrides
(``--config``); several ``--config`` groups compare settings side by side:

    python studies/bench_stage3.py                                   # both models, defaults
    python studies/bench_stage3.py --models questionmark3d \\
        --config "" --config "continuous_max_iter=100 step_max_iter=60"

Writes a Markdown table to stdout and, with ``--out``, to that file (atomically). Wall times
on a shared 2-core machine: compare rows of one run, not across runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import platform
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("questionmark3d", "palmy2d")


def _overrides(text: str) -> dict:
    out = {}
    for item in text.split():
        key, _, value = item.partition("=")
        if not value:
            raise SystemExit(f"--config: expected key=value, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def bench_model(name: str, configs: list[dict], work: Path, progress=None) -> list[dict]:
    from characterdesign.fem import FemModel
    from characterdesign.io import load_model
    from characterdesign.pipeline import (actuator_terms_with_solution, design_model,
                                          pose_errors, stage_config)
    from characterdesign.stages import Stage3Config, material_optimization

    model = load_model(ROOT / "models" / name)
    before = [s for s in model.config.get("stages", ["actuation"]) if s != "materials"]
    run = design_model(model, stages=before, checkpoint_dir=work / name, progress=progress)
    prev = run.stages[-1]
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness, gravity=model.gravity)
    e0 = pose_errors(model, prev.result.x)
    rows = []
    for over in configs:
        cfg = dataclasses.replace(stage_config(model, "stage3", Stage3Config), **over)
        acts = actuator_terms_with_solution(prev.terms, prev.result.values, model.n_poses,
                                            model.mesh.dim)
        t0 = time.perf_counter()
        st = material_optimization(fem, model.targets, model.tracked, acts, cfg,
                                   x_init=prev.result.x, start=prev.result, progress=progress)
        seconds = time.perf_counter() - t0
        e1 = pose_errors(model, st.result.x)
        rows.append({
            "model": name, "elements": model.mesh.n_cells, "poses": model.n_poses,
            "config": " ".join(f"{k}={v}" for k, v in over.items()) or "default",
            "seconds": seconds, "k_mat_steps": max(len(st.steps) - 1, 0), "solves": st.n_solves,
            "iterations": st.total_iterations, "binary": st.binary, "chosen": st.chosen,
            "stopped": st.stopped, "E_d_before": prev.result.distance,
            "E_d_homogeneous": st.start_distance, "E_d_after": st.result.distance,
            "max_before": max(e["max"] for e in e0), "max_after": max(e["max"] for e in e1),
            "mean_before": float(np.mean([e["mean"] for e in e0])),
            "mean_after": float(np.mean([e["mean"] for e in e1])),
            "stiff_fraction": float(st.rho.mean()), "islands": len(st.islands)})
    return rows


def table(rows: list[dict], header: str) -> str:
    lines = [header, "",
             "| model | elements | poses | config | time [s] | k_mat steps | solves | IPOPT its "
             "| layout from | E_d before -> after [mm^2] | max / mean error before -> after [mm] "
             "| stiff | islands |",
             "|---|---:|---:|---|---:|---:|---:|---:|---|---|---|---:|---:|"]
    for r in rows:
        lines.append(
            f"| {r['model']} | {r['elements']} | {r['poses']} | {r['config']} | "
            f"{r['seconds']:.1f} | {r['k_mat_steps']} | {r['solves']} | {r['iterations']} | "
            f"{r['chosen']}{' (binary)' if r['binary'] else ''} | "
            f"{r['E_d_before']:.4g} -> {r['E_d_after']:.4g} | "
            f"{r['max_before']:.3g} / {r['mean_before']:.3g} -> {r['max_after']:.3g} / "
            f"{r['mean_after']:.3g} | {100 * r['stiff_fraction']:.0f}% | {r['islands']} |")
    stopped = [r for r in rows if r["stopped"]]
    for r in stopped:
        lines.append(f"\n{r['model']} ({r['config']}): {r['stopped']}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default=",".join(MODELS), help="comma-separated bundled models")
    ap.add_argument("--config", action="append", default=None,
                    help="space-separated key=value overrides of [stage3] (repeat to compare; "
                         "'' = the model's settings)")
    ap.add_argument("--work", type=Path, default=ROOT / "studies" / "stage3_cache",
                    help="checkpoints of the earlier stages")
    ap.add_argument("--out", type=Path, default=None, help="also write the table here")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s",
                        stream=sys.stderr)
    configs = [_overrides(c) for c in (args.config or [""])]
    t0 = time.perf_counter()
    rows = []
    for name in [m.strip() for m in args.models.split(",") if m.strip()]:
        rows += bench_model(name, configs, args.work)
    header = (f"# Stage-3 benchmark\n\nGenerated by `studies/bench_stage3.py` on {date.today()}, "
              f"{platform.machine()}, Python {platform.python_version()}; "
              f"{time.perf_counter() - t0:.0f} s in total (earlier stages from checkpoints or "
              "recomputed, not in the stage times). Errors: worst pose's max, mean over poses.")
    text = table(rows, header)
    print(text)
    if args.out is not None:
        from characterdesign.mesh_io import _atomic_text

        _atomic_text(args.out, text)
    return rows


if __name__ == "__main__":
    main()
