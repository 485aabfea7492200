"""Reduced-space L-BFGS-B baseline (derivatives, optimum, failure reports) and the solver
benchmark (table, files, CLI)."""

import numpy as np
import pytest

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.problem import build_problem
from characterdesign.shapes import grid2d
from characterdesign.solvers import solve
from characterdesign.solvers.lbfgsb import ReducedSpace, adjoint_stationarity, solve_lbfgsb


def _planted(soft, stiff, n_poses=2, nx=12):
    """A 24 x 4 mm strip, left end held, two top pins with random forces: the targets are
    forward simulations (so known pins reproduce them exactly)."""
    mesh = grid2d(nx, 2, 24.0, 4.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    top = np.flatnonzero(np.isclose(V[:, 1], 4.0))
    pins = top[[top.size // 2, -1]]
    rng = np.random.default_rng(3)
    Q = 0.1 * fem.force_scale * rng.standard_normal((n_poses, 2, 2))
    X = []
    for i in range(n_poses):
        f = np.zeros_like(V)
        f[pins] = Q[i]
        X.append(simulate(fem, Loading(forces=f, prescribed_vertices=left,
                                       prescribed_positions=V[left])).x)
    return fem, np.array(X), pins, left


def _reduced_value_and_gradient(rs, y, base=None):
    """F(y) and its adjoint gradient; with ``base`` (u, y) the state is continued from there,
    so every point lies on the equilibrium branch through the base point."""
    if base is None:
        u, z, g, J, lu, _ = rs.solve_start(y)
    else:
        u, z, g, J, lu, _ = rs.solve_state(y, base[0], y_from=base[1])
    f, grad, _, _ = rs.adjoint(z, g, J, lu)
    return f, grad, u


def _taylor_rates(P, rng, step):
    rs = ReducedSpace(P, P.z0, forward_tol=1e-13)
    y0 = rs.y0 + 1e-3 * rng.standard_normal(rs.n_design)
    dy = step * rng.standard_normal(rs.n_design)
    f0, g0, u0 = _reduced_value_and_gradient(rs, y0)
    r = [abs(_reduced_value_and_gradient(rs, y0 + h * dy, (u0, y0))[0] - f0 - h * (g0 @ dy))
         for h in 2.0 ** -np.arange(5)]
    return rs, np.log2(np.array(r[:-1]) / np.array(r[1:]))


def test_reduced_gradient_taylor_clamped(soft, stiff, rng):
    """Pins and a free clamp (its rows are part of the state system): remainder rate 2."""
    fem, X, pins, left = _planted(soft, stiff)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B] + 0.2, B), PinActuators(pins),
                            ClampActuators([left])], n_poses=2, x_init=X)
    rs, rates = _taylor_rates(P, rng, 2e-2)
    assert rs.free_poses == [] and rs.n_gauge == 0
    assert np.all(rates > 1.8), rates


def test_reduced_gradient_taylor_force_held(soft, stiff, rng):
    """Pins alone (no kinematic rows): balancing forces become state, a gauge (translation,
    rotation) becomes design; the reduced gradient still passes the Taylor test."""
    fem, X, _, _ = _planted(soft, stiff)
    B = fem.mesh.boundary_vertices
    V = fem.mesh.vertices
    pins = B[np.argsort(V[B, 0])[[0, 1, -2, -1]]]  # two pins at each end
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins)], n_poses=2,
                      x_init=X)
    rs, rates = _taylor_rates(P, rng, 2e-2)
    assert rs.free_poses == [0, 1] and rs.n_gauge == 6 and rs.balance_idx.size == 6
    assert np.all(rates > 1.8), rates


def test_lbfgsb_reaches_the_ipopt_optimum(soft, stiff):
    """Targets made with 2 pins, designed with 1 (E_d > 0 at the optimum): the reduced-space
    solve finds IPOPT's objective and forces."""
    fem, X, pins, left = _planted(soft, stiff)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left], fixed=True)], n_poses=2)
    a = solve(P, "ipopt")
    b = solve(P, "lbfgsb", tol=1e-8)
    assert a.success and b.success, (a.status, b.status)
    assert a.distance > 1e-3
    assert b.objective == pytest.approx(a.objective, rel=1e-7)
    assert b.max_residual < 1e-9
    np.testing.assert_allclose(b.values["pin_forces"], a.values["pin_forces"],
                               atol=1e-4 * fem.force_scale)
    h = b.history
    assert h[0]["iteration"] == 0 and h[-1]["stationarity"] <= 1e-8
    assert all({"iteration", "time", "objective", "residual", "stationarity"} <= set(r)
               for r in h)
    assert np.all(np.diff([r["time"] for r in h]) >= 0)
    # The adjoint multipliers' stationarity of IPOPT's answer is small too.
    assert adjoint_stationarity(P, a.z) < 1e-7


def test_force_held_pose_that_cannot_be_balanced_is_refused(soft, stiff):
    fem, X, pins, _ = _planted(soft, stiff, n_poses=1)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins, off=[0, 1])],
                      n_poses=1, x_init=X)
    with pytest.raises(ValueError, match="held by forces alone"):
        solve_lbfgsb(P)


def test_forward_failure_at_the_start_is_reported(soft, stiff):
    fem, X, pins, left = _planted(soft, stiff, n_poses=1)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins),
                            ClampActuators([left], fixed=True)], n_poses=1, x_init=X + 0.01)
    r = solve_lbfgsb(P, constr_tol=1e-300, forward_tol=1e-300)  # every forward solve fails
    assert not r.success and "forward solve failed at the start" in r.status


# ------------------------------------------------------------------------------ benchmark

def _tiny_model(d, soft_name="silicone"):
    """A 20 x 4 mm strip model folder: fixed left end, two pins, one pose from a forward
    simulation plus a bend the pins cannot make exactly."""
    from characterdesign.materials import get_material
    from characterdesign.mesh_io import write_obj

    mesh = grid2d(10, 2, 20.0, 4.0)
    V = mesh.vertices
    fem = FemModel(mesh, get_material(soft_name), unit="mm", thickness=4.0)
    left = np.flatnonzero(V[:, 0] < 0.5)
    pins = [int(np.flatnonzero(np.isclose(V[:, 0], 20.0) & np.isclose(V[:, 1], 4.0))[0]),
            int(np.flatnonzero(np.isclose(V[:, 0], 10.0) & np.isclose(V[:, 1], 4.0))[0])]
    f = np.zeros_like(V)
    f[pins[0]] = [0.0, 0.2 * fem.force_scale]
    x = simulate(fem, Loading(forces=f, prescribed_vertices=left,
                              prescribed_positions=V[left])).x
    x[:, 1] += 0.05 * np.sin(np.pi * V[:, 0] / 20.0)
    d.mkdir()
    write_obj(d / "rest.obj", np.c_[V, np.zeros(len(V))], mesh.cells)
    write_obj(d / "pose1.obj", np.c_[x, np.zeros(len(V))], mesh.cells)
    (d / "model.toml").write_text(f"""
name = "tiny"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj"]
thickness = 4.0

[materials]
soft = "{soft_name}"
stiff = "veroclear"

[actuators]
kind = "pin"
vertices = {pins}
fixed_boxes = [[-1.0, -1.0, 0.5, 5.0]]
""")
    return d


def test_bench_models_table_and_files(tmp_path):
    from characterdesign.bench import COLUMNS, bench_models

    d = _tiny_model(tmp_path / "tiny")
    out = tmp_path / "bench"
    msgs = []
    df = bench_models([d], tol=1e-8, time_limit=60, out=out, progress=msgs.append)
    assert list(df.columns) == COLUMNS
    assert list(df["solver"]) == ["ipopt", "ipopt-gn", "ipopt-gn-exact", "alm", "lbfgsb"]
    assert df.notna()[["model", "elements", "variables", "constraints", "success",
                       "iterations", "total_s", "objective", "max_residual", "E_d"]].all().all()
    assert (df["elements"] == 40).all() and (df["variables"] > df["constraints"]).all()
    for s in ("ipopt", "ipopt-gn", "ipopt-gn-exact", "lbfgsb"):
        r = df[df["solver"] == s].iloc[0]
        assert r["success"] and r["reached_tol"], (s, r["status"])
        assert 0 < r["time_to_tol_s"] <= r["total_s"] + 1e-9
    ref = df[df["solver"] == "ipopt"]["objective"].iloc[0]
    assert df[df["solver"] == "lbfgsb"]["objective"].iloc[0] == pytest.approx(ref, rel=1e-6)
    assert (out / "bench.csv").exists() and (out / "bench_tiny.png").stat().st_size > 10_000
    md = (out / "bench.md").read_text()
    assert "| tiny | 40 |" in md and "lbfgsb" in md and "bench_tiny.png" in md
    assert any("lbfgsb" in m for m in msgs)
    hist = df.attrs["histories"]["tiny"]["ipopt"]
    assert hist and all("time" in h for h in hist)
    # The frame, histories and settings included, goes to parquet (tuple keys did not).
    pd = pytest.importorskip("pandas")
    pytest.importorskip("pyarrow")
    df.to_parquet(tmp_path / "bench.parquet")
    back = pd.read_parquet(tmp_path / "bench.parquet")
    assert list(back["solver"]) == list(df["solver"])
    assert len(back.attrs["histories"]["tiny"]["ipopt"]) == len(hist)


def test_bench_time_limit_and_time_to_tolerance():
    from characterdesign.bench import time_to_tolerance

    h = [{"iteration": 0, "time": 0.1, "residual": 1.0, "stationarity": 1.0},
         {"iteration": 1, "time": 0.2, "residual": 1e-9, "stationarity": 1e-3},
         {"iteration": 2, "time": 0.3, "residual": 1e-10, "stationarity": 1e-9}]
    assert time_to_tolerance(h, 1e-8, 1e-8) == (2, 0.3)
    it, t = time_to_tolerance(h, 1e-12, 1e-8)
    assert it is None and np.isnan(t)


def test_alm_time_limit_keeps_its_history(soft, stiff):
    """ALM has no time option: the bench stops it through its problem functions and keeps
    the history recorded until then."""
    from characterdesign.bench import _run_solver

    fem, X, pins, left = _planted(soft, stiff, nx=24)
    B = fem.mesh.boundary_vertices
    P = build_problem(fem, [TargetDistance(X[:, B] + 0.1, B), PinActuators(pins[:1]),
                            ClampActuators([left], fixed=True)], n_poses=2)
    z, ok, status, its, secs, hist = _run_solver(P, "alm", 1e-18, 1e-18, 0.3)
    assert not ok and "time limit" in status and secs < 3
    assert hist and hist[-1]["time"] <= 0.3 + 0.2 and z.shape == P.z0.shape


def test_bench_cli(tmp_path, capsys):
    from characterdesign.cli import main

    d = _tiny_model(tmp_path / "tiny")
    out = tmp_path / "o"
    code = main(["-q", "bench", str(d), "--solvers", "ipopt-gn,lbfgsb", "--out", str(out),
                 "--time-limit", "60"])
    text = capsys.readouterr().out
    assert code == 0
    assert "| tiny |" in text and "lbfgsb" in text
    assert (out / "bench.md").exists() and (out / "bench.csv").exists()
    assert main(["-q", "bench", str(d), "--solvers", "newton"]) == 2
    # Settings that would make every run an error are refused before anything runs.
    for bad in (["--tol", "-1"], ["--constr-tol", "nan"], ["--time-limit", "0"]):
        assert main(["-q", "bench", str(d), "--out", str(tmp_path / "x"), *bad]) == 2
    assert not (tmp_path / "x").exists()


def test_bench_cli_exits_1_when_a_run_raised(tmp_path, capsys, monkeypatch):
    import characterdesign.bench as bench
    from characterdesign.cli import main

    def broken(P, solver, *a):
        raise RuntimeError("no such luck")

    monkeypatch.setattr(bench, "_run_solver", broken)
    d = _tiny_model(tmp_path / "tiny")
    assert main(["-q", "bench", str(d), "--solvers", "ipopt", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "tiny / ipopt: error: no such luck" in err


def test_solver_comparison_study_coarse(tmp_path):
    """studies/solver_comparison.py on the tiny model: the generated report has the table,
    the findings and the plot, and IPOPT reaches the tolerance."""
    import runpy
    from pathlib import Path

    script = Path(__file__).resolve().parents[1] / "studies" / "solver_comparison.py"
    d = _tiny_model(tmp_path / "tiny")
    out = tmp_path / "study"
    df = runpy.run_path(str(script))["main"](
        [str(d), "--solvers", "ipopt,lbfgsb", "--time-limit", "60", "--out", str(out)])
    assert list(df["solver"]) == ["ipopt", "lbfgsb"]
    assert df["reached_tol"].all()
    md = (out / "solver_comparison.md").read_text()
    assert "## Findings" in md and "fastest to tolerance" in md and "| tiny | 40 |" in md
    assert (out / "solver_comparison.csv").exists()
    assert (out / "solver_comparison_tiny.png").exists()
    (out / "solver_comparison.md").unlink()
    df2 = runpy.run_path(str(script))["main"](["--report-only", "--out", str(out)])
    assert (out / "solver_comparison.md").read_text() == md
    assert df2.attrs["histories"]["tiny"]["ipopt"]
