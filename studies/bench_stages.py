"""Stage benchmarks: stage-1 time and sub-solves on a ~3k-triangle 2D character (3 poses),
stage-2 rounds, and stage-3 time, k_mat steps and IPOPT iterations on the 2D question mark and
a 1.3k-tet 3D bar with clamped end caps. One run, side by side. The issue's stage-3 sizes (the
bundled 4.8k-tet question mark and 2.7k-triangle palmy2d) are in ``bench_stage3.py``.

    python studies/bench_stages.py           # full
    python studies/bench_stages.py --quick   # ~1k triangles, 2D only (used by the tests)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.materials import get_material
from characterdesign.problem import build_problem
from characterdesign.rigs import curve_deform
from characterdesign.shapes import box3d
from characterdesign.solvers import solve
from characterdesign.stages import (Stage1Config, Stage2Config, Stage3Config,
                                    actuator_locations, initial_actuation,
                                    material_optimization)


def stage1_and_2(n_tri: int) -> list[dict]:
    import runpy
    from pathlib import Path

    ns = runpy.run_path(str(Path(__file__).with_name("bench_solvers.py")))
    character, make_targets = ns["character"], ns["make_targets"]
    rng = np.random.default_rng(0)
    mesh = character(n_tri)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    B = mesh.boundary_vertices
    V = mesh.vertices
    c = V.mean(axis=0)
    pins = np.unique([B[np.argmax((V[B] - c) @ s)] for s in np.eye(2)[[0, 0, 1, 1]] *
                      np.array([[1], [-1], [1], [-1]])])
    X = make_targets(fem, pins, 3, rng)
    t0 = time.perf_counter()
    st1 = initial_actuation(fem, X[:, B], B, Stage1Config(count=(3, 5)), x_init=X)
    t1 = time.perf_counter() - t0
    rows = [{"stage": "1 (initial actuation)", "model": f"character ~{n_tri}",
             "elements": mesh.n_cells, "seconds": t1, "sub_solves": st1.n_solves,
             "result": f"{st1.vertices.size} actuators ({st1.status}), E_d {st1.result.distance:.4g}"}]
    t0 = time.perf_counter()
    st2 = actuator_locations(fem, X[:, B], B, V[st1.vertices], st1.forces, Stage2Config(),
                             x_init=st1.result.x, start_distance=st1.result.distance)
    rows.append({"stage": "2 (locations)", "model": f"character ~{n_tri}",
                 "elements": mesh.n_cells, "seconds": time.perf_counter() - t0,
                 "sub_solves": len(st2.rounds),
                 "result": f"E_d {st1.result.distance:.4g} -> {st2.result.distance:.4g}"
                           f"{'' if st2.accepted else ' (not accepted)'}"})
    return rows


def stage3_questionmark_2d() -> dict:
    from pathlib import Path

    from characterdesign.io import load_model
    from characterdesign.pipeline import design_model

    model = load_model(Path(__file__).resolve().parents[1] / "models" / "questionmark2d")
    run = design_model(model)
    st = run.stages[-1].details
    e0, e1 = run.stages[0].errors[0], run.stages[-1].errors[0]
    return {"stage": "3 (materials)", "model": "questionmark2d", "elements": model.mesh.n_cells,
            "seconds": st.seconds, "sub_solves": st.n_solves,
            "result": f"{len(st.steps) - 1} k_mat steps, {st.total_iterations} IPOPT its; max/mean "
                      f"{e0['max']:.3g}/{e0['mean']:.3g} -> {e1['max']:.3g}/{e1['mean']:.3g} mm"}


def stage3_bar_3d() -> dict:
    mesh = box3d(24, 3, 3, (80.0, 8.0, 8.0))  # 1,296 tets (5k tets: box3d(24, 6, 6), slower)
    fem = FemModel(mesh, get_material("tangoblack"), get_material("veroclear"), unit="mm")
    V = mesh.vertices
    left = np.flatnonzero(V[:, 0] <= 3.4)
    right = np.flatnonzero(V[:, 0] >= 76.6)
    L = 80.0

    def kappa(s):
        return np.where(s < 0.4 * L, 0.0, np.deg2rad(200.0) / (0.6 * L))

    T = curve_deform(V, kappa, L, 4.0)[None]
    B = mesh.boundary_vertices
    x0 = T if np.min(fem.jdet(T[0])) > 0 else None
    clamps = ClampActuators([left, right])
    hom = solve(build_problem(fem, [TargetDistance(T[:, B], B), clamps], n_poses=1, x_init=x0),
                "ipopt-gn")
    acts = [ClampActuators([left, right], init=clamps.motions(hom.values, 1, 3))]
    st = material_optimization(fem, T[:, B], B, acts, Stage3Config(), x_init=hom.x)
    e0 = np.linalg.norm(hom.x[0, B] - T[0, B], axis=1)
    e1 = np.linalg.norm(st.result.x[0, B] - T[0, B], axis=1)
    return {"stage": "3 (materials)", "model": "3D bar (question mark)",
            "elements": mesh.n_cells, "seconds": st.seconds, "sub_solves": st.n_solves,
            "result": f"{len(st.steps) - 1} k_mat steps, {st.total_iterations} IPOPT its; max/mean "
                      f"{e0.max():.3g}/{e0.mean():.3g} -> {e1.max():.3g}/{e1.mean():.3g} mm"}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--stages", default="1,3", help="which benchmarks: 1 (stages 1-2), 3")
    args = ap.parse_args(argv)
    which = args.stages.split(",")
    rows = stage1_and_2(1000 if args.quick else 3000) if "1" in which else []
    if not args.quick and "3" in which:
        rows.append(stage3_questionmark_2d())
        rows.append(stage3_bar_3d())
    print("| stage | model | elements | time [s] | sub-solves | result |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['stage']} | {r['model']} | {r['elements']} | {r['seconds']:.1f} | "
              f"{r['sub_solves']} | {r['result']} |")
    return rows


if __name__ == "__main__":
    main()
