"""The solvers' interface: refused options and settings, failures at the start, iteration
counts, the benchmark's time limit and the solver comparison's summary."""

import runpy
import types
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.problem import build_problem
from characterdesign.shapes import grid2d
from characterdesign.solvers import solve

IPOPTS = ("ipopt", "ipopt-gn", "ipopt-gn-exact")


@pytest.fixture
def strip(soft, stiff):
    """A 24 x 4 mm strip (48 triangles), left end held, one pin; the target is a forward
    simulation under two pins (E_d > 0 at the optimum). Returns (problem, top vertices)."""
    mesh = grid2d(12, 2, 24.0, 4.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    top = np.flatnonzero(np.isclose(V[:, 1], 4.0))
    pins = top[[top.size // 2, -1]]
    f = np.zeros_like(V)
    f[pins] = 0.1 * fem.force_scale * np.random.default_rng(3).standard_normal((2, 2))
    X = simulate(fem, Loading(forces=f, prescribed_vertices=left,
                              prescribed_positions=V[left])).x[None]
    P = build_problem(fem, [TargetDistance(X[:, B], B), PinActuators(pins[:1]),
                            ClampActuators([left], fixed=True)], n_poses=1)
    return P, top


def _inverted_start(P, top):
    """P's start with an interior top vertex pulled 3 mm down through the strip: an element
    inverts, so the constraints there are NaN."""
    x = P.unpack(P.z0)["x"].copy()
    x[0, top[3], 1] -= 3.0
    return P.pack(x)


# ------------------------------------------------------------------------- IPOPT options

@pytest.mark.parametrize("name", IPOPTS)
def test_an_option_ipopt_cannot_use_is_a_value_error(strip, name):
    """A linear solver whose library IPOPT cannot load ends the solve with Invalid_Option and
    uninitialized statistics (iterations 560449664, objective NaN): a ValueError with
    IPOPT's reason, for every IPOPT variant."""
    P, _ = strip
    opts = {"linear_solver": "ma27", "hsllib": "/nonexistent/libhsl_test.so"}
    with pytest.raises(ValueError, match=r"Invalid_Option.*libhsl_test\.so.*linear_solver"):
        solve(P, name, options=opts)


@pytest.mark.parametrize("name", ["ipopt", "ipopt-gn-exact"])
def test_unknown_option_or_invalid_value_is_a_value_error(strip, name):
    P, _ = strip
    with pytest.raises(ValueError, match="No such IPOPT option: no_such_option"):
        solve(P, name, options={"no_such_option": 1})
    with pytest.raises(ValueError, match=r"refused its options: an invalid value .*"
                                         r"'mu_strategy': 'bogus'"):
        solve(P, name, options={"mu_strategy": "bogus", "print_level": 0})


@pytest.mark.parametrize("name", ["ipopt", "ipopt-gn-exact"])
def test_options_that_contradict_an_argument_are_refused(strip, name):
    """options used to override the arguments silently (tol=1e-3 ran at 1e-12)."""
    P, _ = strip
    for kw, key in ((dict(tol=1e-3, options={"tol": 1e-12}), "'tol'"),
                    (dict(constr_tol=1e-8, options={"constr_viol_tol": 1e-10}),
                     "'constr_viol_tol'"),
                    (dict(max_iter=5, options={"max_iter": 50}), "'max_iter'")):
        with pytest.raises(ValueError, match=rf"and options\[{key}\]=.* two values"):
            solve(P, name, **kw)
    # The same value twice, and options that refine tol's parts, are fine.
    r = solve(P, name, tol=1e-6, max_iter=50,
              options={"tol": 1e-6, "max_iter": 50, "dual_inf_tol": 1e-9})
    assert r.success, r.status


def test_option_conflict_message_names_both():
    from characterdesign.solvers.ipopt import _check_option_conflicts

    with pytest.raises(ValueError, match=r"tol=0\.001 and options\['tol'\]=1e-12 give "
                                         r"IPOPT's 'tol' two values"):
        _check_option_conflicts({"tol": 1e-12}, tol=1e-3, constr_tol=None, max_iter=None)
    _check_option_conflicts({"tol": 1e-12, "max_iter": 3}, tol=None, constr_tol=None,
                            max_iter=3.0)  # no argument given / the same value: no error


# ------------------------------------------------------------------- failure at the start

@pytest.mark.parametrize("name", IPOPTS)
def test_ipopt_failing_at_the_start_reports_the_start(strip, name):
    """At a start with an inverted element IPOPT stops before its first iterate
    (Invalid_Number_Detected): its own objective is 0 there and its iteration count
    unset. The result has the objective of the point returned, residual NaN, no
    iterations and an empty history."""
    P, top = strip
    z0 = _inverted_start(P, top)
    assert np.isnan(P.max_residual(z0)) and P.objective(z0) > 1.0
    r = solve(P, name, z0=z0)
    assert not r.success and r.status == "Invalid_Number_Detected"
    assert r.iterations == 0 and r.history == []
    assert r.objective == P.objective(r.z) > 1.0
    assert np.isnan(r.max_residual)
    assert r.to_dict()["max_residual"] is None


def test_ipopt_iterations_follow_its_history(strip):
    P, _ = strip
    r = solve(P, "ipopt-gn", max_iter=3)
    assert not r.success and r.iterations == 3
    assert [h["iteration"] for h in r.history] == [0, 1, 2, 3]
    assert r.objective == r.history[-1]["objective"]


def test_documented_result_fields(strip):
    """``bound_multipliers`` close the KKT conditions with ``multipliers``
    (grad f + J^T lam + lam_x = 0 at IPOPT's solution); ALM's Gauss-Newton variant is named
    ``alm-gn``; ALM's iterations are its Newton steps (one history record each)."""
    P, _ = strip
    r = solve(P, "ipopt")
    assert r.success
    _, gf = P.functions["grad_f"](r.z)
    _, J = P.functions["jac_g"](r.z)
    kkt = np.asarray(gf).ravel() + J.sparse().T @ r.multipliers + r.bound_multipliers
    assert np.max(np.abs(kkt)) < 1e-9 * max(1.0, np.max(np.abs(r.bound_multipliers)))
    gn = solve(P, "alm", hessian="gauss-newton", tol=1e-7)
    assert gn.solver == "alm-gn" and gn.success and gn.bound_multipliers is None
    assert [h["iteration"] for h in gn.history] == list(range(gn.iterations + 1))


# ------------------------------------------------------------------------- settings

@pytest.mark.parametrize("kw, match", [
    ({"mu0": 0.0}, "mu0 must be a finite number > 0"),
    ({"mu0": -1.0}, "mu0 must be a finite number > 0"),
    ({"mu0": float("nan")}, "mu0 must be a finite number > 0"),
    ({"decrease": 0.0}, r"decrease must be a number in \(0, 1\)"),
    ({"decrease": 1.0}, r"decrease must be a number in \(0, 1\)"),
    ({"decrease": float("nan")}, r"decrease must be a number in \(0, 1\)"),
    ({"mu_factor": 0.5}, "mu_factor must be a finite number >= 1"),
    ({"mu0": 10.0, "mu_max": 1.0}, r"mu_max must be a finite number >= mu0"),
])
def test_alm_refuses_settings_out_of_range(strip, kw, match):
    P, _ = strip
    with pytest.raises(ValueError, match=match):
        solve(P, "alm", **kw)


@pytest.mark.parametrize("kw, match", [
    ({"memory": 0}, "memory must be an integer >= 1"),
    ({"memory": -3}, "memory must be an integer >= 1"),
    ({"memory": 2.5}, "memory must be an integer >= 1"),
    ({"time_limit": 0.0}, "time_limit must be a number of seconds > 0"),
    ({"time_limit": -5}, "time_limit must be a number of seconds > 0"),
    ({"time_limit": float("nan")}, "time_limit must be a number of seconds > 0"),
    ({"forward_tol": 0.0}, "forward_tol must be a finite number > 0"),
])
def test_lbfgsb_refuses_settings_out_of_range(strip, kw, match, monkeypatch):
    import characterdesign.solvers.lbfgsb as lb

    def no_forward_solve(*a, **k):
        raise AssertionError("nothing may be solved before the settings are checked")

    monkeypatch.setattr(lb, "ReducedSpace", no_forward_solve)
    P, _ = strip
    with pytest.raises(ValueError, match=match):
        solve(P, "lbfgsb", **kw)


# ------------------------------------------------------------------ L-BFGS-B iterations

def test_lbfgsb_max_iter_0_returns_the_start_without_scipy(strip, monkeypatch):
    """scipy's maxiter=0 still takes a step (iterations were reported as 1)."""
    import scipy.optimize

    P, _ = strip
    ref = solve(P, "lbfgsb", max_iter=1)
    assert ref.iterations == 1 and len(ref.history) == 2

    def no_scipy(*a, **k):
        raise AssertionError("L-BFGS-B must not run with max_iter=0")

    monkeypatch.setattr(scipy.optimize, "minimize", no_scipy)
    r = solve(P, "lbfgsb", max_iter=0)
    assert r.iterations == 0 and not r.success and "max_iter is 0" in r.status
    assert len(r.history) == 1 and r.history[0]["iteration"] == 0
    # the forward-solved start: the first record of a run that iterates
    assert r.objective == ref.history[0]["objective"] == pytest.approx(P.objective(r.z))
    assert r.max_residual < 1e-9


def test_lbfgsb_iterations_are_scipys(strip, monkeypatch):
    """iterations is scipy's nit (it was len(history) - 1, which counted a record of the
    final point that was not an iteration)."""
    import scipy.optimize

    real = scipy.optimize.minimize
    seen = []

    def spy(*a, **k):
        res = real(*a, **k)
        seen.append(int(res.nit))
        return res

    monkeypatch.setattr(scipy.optimize, "minimize", spy)
    P, _ = strip
    r = solve(P, "lbfgsb", max_iter=4)
    assert seen == [4] and r.iterations == 4
    r = solve(P, "lbfgsb", tol=1e-8)
    assert r.success and r.iterations == seen[-1] > 4


# --------------------------------------------------------------- benchmark time limit

def test_bench_keeps_an_alm_run_that_converged_before_the_deadline(strip, monkeypatch):
    """The deadline passes right after ALM's last iterate is evaluated, before the solver
    computes its result's max_residual (problem.max_residual, i.e. functions["g"]): the
    converged run is reported as converged, not "time limit reached" with the last point."""
    import dataclasses
    import time as real_time

    import characterdesign.bench as bench

    P, _ = strip
    calls = {"n": 0, "past": False}
    jac_g = P.functions["jac_g"]

    def counted(*args):
        calls["n"] += 1
        return jac_g(*args)

    Pc = dataclasses.replace(P, functions={**P.functions, "jac_g": counted})
    ref = solve(Pc, "alm", tol=1e-8, constr_tol=1e-8)
    assert ref.success
    last_call, calls["n"] = calls["n"], 0  # ALM's last jac_g call evaluates its last iterate

    def at_last(*args):  # after that call, the clock jumps past the deadline
        out = counted(*args)
        calls["past"] = calls["n"] >= last_call
        return out

    def perf_counter():
        return real_time.perf_counter() + (1e6 if calls["past"] else 0.0)

    monkeypatch.setattr(bench, "time", types.SimpleNamespace(perf_counter=perf_counter))
    Pd = dataclasses.replace(P, functions={**P.functions, "jac_g": at_last})
    z, ok, status, its, secs, hist = bench._run_solver(Pd, "alm", 1e-8, 1e-8, 100.0)
    assert calls["past"], "the deadline must have passed during the run"
    assert ok and status == ref.status and its == ref.iterations
    np.testing.assert_array_equal(z, ref.z)
    assert len(hist) == len(ref.history)


@pytest.mark.parametrize("limit", [-1.0, 0.0, float("nan")])
def test_bench_problem_refuses_a_bad_time_limit(limit):
    """A negative or NaN limit cut every ALM run at its start ("time limit reached", 0
    iterations): refused before any run, as bench_models does."""
    from characterdesign.bench import StageProblem, bench_problem

    sp_ = StageProblem(model=None, problem=None, layout="", setup_seconds=0.0)
    with pytest.raises(ValueError, match="time_limit must be a finite number > 0"):
        bench_problem(sp_, ["alm"], time_limit=limit)


# -------------------------------------------------------------- solver comparison study

def _row(solver, iterations, residual, objective, **kw):
    return {"model": "palmy3d", "dim": 3, "elements": 7782, "poses": 2, "variables": 13290,
            "constraints": 13254, "layout": "user pins (4)", "solver": solver,
            "success": False, "reached_tol": False, "iterations": iterations,
            "time_to_tol_s": float("nan"), "total_s": 150.0, "objective": objective,
            "max_residual": residual, "stationarity": 1.0, **kw}


def test_study_most_feasible_end_point_is_of_a_run_that_iterated():
    """palmy3d: no solver reached the tolerance; L-BFGS-B's 0-iteration run (its
    forward-solved start, residual 2.9e-14) was named the most feasible end point."""
    study = runpy.run_path(str(Path(__file__).resolve().parents[1] / "studies"
                               / "solver_comparison.py"))
    df = pd.DataFrame([_row("ipopt", 10, 1.45, 0.319), _row("alm", 191, 1.1e-5, 0.038),
                       _row("ipopt-gn", 295, float("nan"), 0.88),
                       _row("lbfgsb", 0, 2.9e-14, 539.3)])
    assert study["most_feasible"](df)["solver"] == "alm"
    text = study["findings"](df, 1e-8, 1e-8)
    assert "the most feasible end point of a run that iterated is `alm`'s (residual " \
           "1.1e-05, objective 0.038, 191 iterations)" in text
    assert "`lbfgsb`'s" not in text
    none = pd.DataFrame([_row("lbfgsb", 0, 2.9e-14, 539.3)])
    assert study["most_feasible"](none) is None
    assert "no run iterated to a finite residual" in study["findings"](none, 1e-8, 1e-8)


# ------------------------------------------------------------------- a common time limit

@pytest.mark.parametrize("name", ["ipopt", "ipopt-gn", "ipopt-gn-exact", "alm", "lbfgsb"])
def test_every_solver_takes_a_time_limit(strip, name):
    """solve(..., time_limit=) ends every solver (IPOPT's max_wall_time, ALM's and L-BFGS-B's
    own), and a solve it ends is not a success; an infinite limit is none."""
    P, _ = strip
    full = solve(P, name)
    assert full.success, full.status
    cut = solve(P, name, time_limit=1e-6)
    assert not cut.success and cut.iterations < full.iterations, (cut.status, cut.iterations)
    assert any(w in cut.status.lower() for w in ("time", "wall")), cut.status
    for unlimited in (float("inf"), 1e9):  # inf: none; a limit never reached changes nothing
        same = solve(P, name, time_limit=unlimited)
        assert same.success and same.iterations == full.iterations
        assert np.array_equal(same.z, full.z)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), True, "5"])
def test_a_bad_time_limit_is_refused(strip, bad):
    P, _ = strip
    with pytest.raises(ValueError, match=r"time_limit must be a number of seconds > 0"):
        solve(P, "alm", time_limit=bad)
    with pytest.raises(ValueError, match=r"time_limit must be a number of seconds > 0"):
        from characterdesign.solvers.alm import solve_alm

        solve_alm(P, time_limit=bad)


def test_time_limit_and_max_wall_time_must_agree(strip):
    P, _ = strip
    with pytest.raises(ValueError, match="give it once"):
        solve(P, "ipopt", time_limit=5.0, options={"max_wall_time": 10.0})
    assert solve(P, "ipopt", time_limit=5.0, options={"max_wall_time": 5.0}).success
