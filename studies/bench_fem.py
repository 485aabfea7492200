"""Benchmark of the FEM layer: casadi build time, force / stiffness evaluation, sparse
factorization and a forward solve, on structured 2D strips and 3D bars of growing size.

    python studies/bench_fem.py            # full table (2D 1k/10k/100k, 3D 1k/10k/50k)
    python studies/bench_fem.py --quick    # small sizes only (used by the tests)

Factorization of the free stiffness with both backends of
:func:`characterdesign.linalg.factor_positive_definite`, side by side: SuperLU, and CHOLMOD
for the first matrix of a pattern (with its symbolic analysis) and for a later one (numeric
only, as in a Newton loop). Forward solve: a cantilever (left end clamped) under a tip load
of 0.2 x the force scale, with each backend; the two equilibria are compared.
All numbers come from one run on this machine; compare ratios, not absolute times.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from characterdesign.fem import FemModel  # noqa: E402
from characterdesign.forward import Loading, simulate  # noqa: E402
from characterdesign import linalg  # noqa: E402
from characterdesign.linalg import factor_positive_definite  # noqa: E402
from characterdesign.materials import get_material  # noqa: E402
from characterdesign.shapes import box3d, grid2d  # noqa: E402


def case_2d(n_tri: int):
    ny = max(2, int(round(np.sqrt(n_tri / 2 / 10))))
    nx = int(round(n_tri / 2 / ny))
    # A 1000 x (100 ny / nx) mm strip of 10:1 cells (the expression is what the recorded
    # numbers in studies/PERFORMANCE.md were measured with; square cells would be
    # grid2d(nx, ny, 100, 100 ny / nx)).
    return grid2d(nx, ny, 10.0 * nx / nx * 100.0, 100.0 * ny / nx)


def case_3d(n_tet: int):
    k = max(1, int(round((n_tet / 6 / 8) ** (1 / 3))))
    return box3d(8 * k, k, k, (80.0, 10.0, 10.0))


def bench(mesh, solve: bool = True) -> dict:
    soft = get_material("silicone")
    t0 = time.perf_counter()
    fem = FemModel(mesh, soft, unit="mm", thickness=5.0 if mesh.dim == 2 else None)
    fns = fem.functions
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    x = (mesh.vertices + 1e-3 * mesh.bbox_size / 100 * rng.standard_normal(mesh.vertices.shape))
    fem.grad(x)
    reps = 3
    t0 = time.perf_counter()
    for _ in range(reps):
        fem.grad(x)
    t_force = (time.perf_counter() - t0) / reps
    t0 = time.perf_counter()
    for _ in range(reps):
        K = fem.stiffness(x)
    t_stiff = (time.perf_counter() - t0) / reps
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], V[:, 0].min()))
    free = np.setdiff1d(np.arange(fem.n_dof), (left[:, None] * mesh.dim + np.arange(mesh.dim)).ravel())
    Kff = K[free][:, free].tocsc()
    t0 = time.perf_counter()
    factor_positive_definite(Kff, backend="superlu")
    t_superlu = time.perf_counter() - t0
    linalg.clear_factor_cache()
    t0 = time.perf_counter()
    factor_positive_definite(Kff, backend="cholmod")
    t_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    factor_positive_definite(Kff, backend="cholmod")
    t_cholmod = time.perf_counter() - t0
    row = {"dim": mesh.dim, "elements": mesh.n_cells, "dofs": fem.n_dof, "build_s": build,
           "force_s": t_force, "stiffness_s": t_stiff, "factor_superlu_s": t_superlu,
           "factor_cholmod_first_s": t_first, "factor_cholmod_s": t_cholmod}
    if solve:
        right = np.flatnonzero(np.isclose(V[:, 0], V[:, 0].max()))
        f = np.zeros_like(V)
        f[right, 1] = 0.2 * fem.force_scale / right.size
        loading = Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left])
        real = linalg.default_backend
        out = {}
        try:
            for backend in ("superlu", "cholmod"):
                linalg.default_backend = lambda b=backend: b
                t0 = time.perf_counter()
                r = simulate(fem, loading)
                out[backend] = (time.perf_counter() - t0, r)
        finally:
            linalg.default_backend = real
        (t_s, r_s), (t_c, r_c) = out["superlu"], out["cholmod"]
        row.update(forward_superlu_s=t_s, forward_s=t_c, newton_iterations=r_c.iterations,
                   newton_iterations_superlu=r_s.iterations, load_steps=r_c.load_steps,
                   backends_differ=float(np.max(np.abs(r_c.x - r_s.x))) / mesh.bbox_size)
    return row


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-solve-above", type=int, default=60000,
                    help="skip the forward solve above this many elements")
    args = ap.parse_args(argv)
    sizes2 = [1000, 4000] if args.quick else [1000, 10000, 100000]
    sizes3 = [1000] if args.quick else [1000, 10000, 50000]
    rows = []
    for n in sizes2:
        m = case_2d(n)
        rows.append(bench(m, solve=m.n_cells <= args.no_solve_above))
    for n in sizes3:
        m = case_3d(n)
        rows.append(bench(m, solve=m.n_cells <= args.no_solve_above))
    print("| dim | elements | dofs | build [s] | force eval [s] | stiffness eval [s] | "
          "factorization SuperLU [s] | CHOLMOD first / later [s] | forward solve SuperLU / "
          "CHOLMOD [s] | Newton its SuperLU / CHOLMOD | load steps | max difference / size |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        fs = (f"{r['forward_superlu_s']:.2f} / {r['forward_s']:.2f} | "
              f"{r['newton_iterations_superlu']} / {r['newton_iterations']} | "
              f"{r['load_steps']} | {r['backends_differ']:.1e}"
              if "forward_s" in r else "- | - | - | -")
        print(f"| {r['dim']}D | {r['elements']} | {r['dofs']} | {r['build_s']:.3f} | "
              f"{r['force_s']:.4f} | {r['stiffness_s']:.4f} | {r['factor_superlu_s']:.4f} | "
              f"{r['factor_cholmod_first_s']:.4f} / {r['factor_cholmod_s']:.4f} | {fs} |")
    return rows


if __name__ == "__main__":
    main()
