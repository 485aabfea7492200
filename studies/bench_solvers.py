"""Solver benchmark on the design problem (eq. 4): IPOPT exact Hessian, IPOPT Gauss-Newton and
the augmented Lagrangian method, on the same problem objects, side by side in one run.

Cases: a 2D strip and a character-like 2D shape (a "T" with a hole) at ~1k, ~3k and ~10k
triangles (the case labels; the character's quality mesh has about 1.6x that, 1,585 and
4,764 triangles at ~1k and ~3k: the table's elements column gives the counts), and a 3D bar
at ~5k tets; 3 poses (1 in 3D), 4 pins. Targets: forward simulations
under known pin forces, plus a smooth bend the pins cannot reproduce (so E_d > 0 at the optimum).

Case ``stage1``: the whole stage 1 (sparse selection over k_sparse, count range 3-5, then the
debias solve) on the ~3k-character with 3 poses and its 294 boundary candidates, per solver:
time, number of NLP sub-solves, chosen pins and E_d.

    python studies/bench_solvers.py            # full table (2d, 3d)
    python studies/bench_solvers.py --cases stage1 --solvers ipopt-gn,ipopt
    python studies/bench_solvers.py --quick    # ~1k triangles only (used by the tests)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from characterdesign.actuators import PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.materials import get_material
from characterdesign.meshing import triangulate_outline
from characterdesign.solvers import solve
from characterdesign.problem import build_problem
from characterdesign.shapes import box3d, grid2d


def strip(n_tri):
    ny = max(2, int(round(np.sqrt(n_tri / 16))))
    nx = int(round(n_tri / 2 / ny))
    return grid2d(nx, ny, 100.0, 100.0 * ny / nx)


def character(n_tri):
    outline = np.array([[40, 0], [60, 0], [60, 70], [100, 70], [100, 100], [0, 100], [0, 70],
                        [40, 70]], float)
    hole = np.array([[45, 20], [55, 20], [55, 40], [45, 40]], float)
    area = 20 * 70 + 100 * 30 - 200
    return triangulate_outline(outline, [hole], max_area=area / n_tri)


def make_targets(fem, pins, n_poses, rng):
    V = fem.mesh.vertices
    d = fem.dim
    anchor = np.argsort(np.linalg.norm(V - V.mean(axis=0), axis=1))[:6]
    out = []
    for i in range(n_poses):
        f = np.zeros_like(V)
        q = 0.1 * fem.force_scale * rng.standard_normal((len(pins), d))
        f[pins] = q - q.mean(axis=0)
        x = simulate(fem, Loading(forces=f, prescribed_vertices=anchor,
                                  prescribed_positions=V[anchor])).x
        L = fem.mesh.bbox_size
        bend = 0.02 * L * np.sin(np.pi * (V[:, 0] - V[:, 0].min()) / L)
        x[:, 1] += bend
        out.append(x)
    return np.array(out)


def run_case(name, mesh, n_poses, solvers, rng):
    fem = FemModel(mesh, get_material("silicone"), unit="mm",
                   thickness=5.0 if mesh.dim == 2 else None)
    B = mesh.boundary_vertices
    V = mesh.vertices
    c = V.mean(axis=0)
    # 4 pins: boundary vertices farthest along four directions.
    dirs = np.eye(mesh.dim)[:2]
    cand = [B[np.argmax((V[B] - c) @ s)] for s in (dirs[0], -dirs[0], dirs[1], -dirs[1])]
    pins = np.unique(cand)
    X = make_targets(fem, pins, n_poses, rng)
    rows = []
    for solver in solvers:
        t0 = time.perf_counter()
        P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins)],
                          n_poses=n_poses, x_init=X)
        build = time.perf_counter() - t0
        kw = {"max_iter": 300} if solver == "alm" else {}
        r = solve(P, solver, **kw)
        rows.append({"case": name, "elements": mesh.n_cells, "poses": n_poses,
                     "solver": solver, "build_s": build, "solve_s": r.seconds,
                     "iterations": r.iterations, "objective": r.objective,
                     "max_residual": r.max_residual, "success": r.success})
    return rows


def stage1_rows(n_tri, solvers, rng):
    """Stage 1 on the character: time and sub-solves per solver, same targets."""
    from characterdesign.stages import Stage1Config, initial_actuation

    mesh = character(n_tri)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    B, V = mesh.boundary_vertices, mesh.vertices
    c = V.mean(axis=0)
    pins = np.unique([B[np.argmax((V[B] - c) @ d)] for d in ([1, 0], [-1, 0], [0, 1], [0, -1])])
    X = make_targets(fem, pins, 3, rng)
    rows = []
    for solver in solvers:
        t0 = time.perf_counter()
        st = initial_actuation(fem, X[:, B], B, Stage1Config(count=(3, 5), solver=solver),
                               x_init=X)
        rows.append({"case": f"stage 1, character ~{n_tri}", "elements": mesh.n_cells,
                     "solver": solver, "seconds": time.perf_counter() - t0,
                     "sub_solves": st.n_solves, "k_values": len(st.path),
                     "pins": st.vertices.size, "planted": pins.size,
                     "same_as_planted": bool(np.array_equal(np.sort(st.vertices), pins)),
                     "distance": st.result.distance, "status": st.status})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--solvers", default="ipopt,ipopt-gn,alm")
    ap.add_argument("--cases", default="2d,3d", help="which cases: 2d, 3d, stage1")
    args = ap.parse_args(argv)
    solvers = args.solvers.split(",")
    rng = np.random.default_rng(0)
    sizes = [1000] if args.quick else [1000, 3000, 10000]
    cases = args.cases.split(",")
    rows = []
    if "2d" in cases:
        for n in sizes:
            rows += run_case(f"strip ~{n}", strip(n), 3, solvers, rng)
            rows += run_case(f"character ~{n}", character(n), 3, solvers, rng)
    if not args.quick and "3d" in cases:
        rows += run_case("3D bar ~5k", box3d(24, 6, 6, (80.0, 20.0, 20.0)), 1, solvers, rng)
    if "stage1" in cases:
        s1 = stage1_rows(1000 if args.quick else 3000, [v for v in solvers if v != "alm"], rng)
        print("| case | elements | solver | time [s] | sub-solves | k values | pins (planted) "
              "| planted pins found | E_d [mm^2] | status |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for r in s1:
            print(f"| {r['case']} | {r['elements']} | {r['solver']} | {r['seconds']:.1f} | "
                  f"{r['sub_solves']} | {r['k_values']} | {r['pins']} ({r['planted']}) | "
                  f"{r['same_as_planted']} | {r['distance']:.4g} | {r['status']} |")
        if not rows:
            return s1
    print("| case | elements | poses | solver | build [s] | solve [s] | iterations | objective "
          "| max residual | converged |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['elements']} | {r['poses']} | {r['solver']} | "
              f"{r['build_s']:.2f} | {r['solve_s']:.2f} | {r['iterations']} | "
              f"{r['objective']:.6g} | {r['max_residual']:.1e} | {r['success']} |")
    return rows


if __name__ == "__main__":
    main()
