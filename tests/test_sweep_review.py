"""Review findings on sweeps: the table and the plot keep the last sweep's runs apart from an
edited model's, each stage's resolved settings are in design.json and the table, stage 1's
iterations count every eps step, a run cut by stage 3's time budget is not ``ok``, the plot
draws only ``ok`` runs as lines, and a failed forward solve says why it stopped.

The model is the 40 x 8 mm bar of 32 triangles posed by two planted pins (tests/conftest.py);
stage 1 picks 1-3 pins, stage 2 slides them, stage 3 lays out two materials: a design takes
about a second."""

import dataclasses
import json
import re
import shutil

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from conftest import pinned_bar_toml, write_pinned_bar_model  # noqa: E402

from characterdesign.cli import main  # noqa: E402
from characterdesign.io import load_model  # noqa: E402
from characterdesign.pipeline import (code_digest, design_dict, design_json,  # noqa: E402
                                      design_model)
from characterdesign.sweep import (STATUSES, _summary_of, model_hash, plot_sweep,  # noqa: E402
                                   read_sweep, run_sweep)

MODEL_TOML = pinned_bar_toml("tinybar", '"actuation", "locations", "materials"')


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_pinned_bar_model(tmp_path_factory.mktemp("review") / "tinybar", MODEL_TOML)


@pytest.fixture(scope="module")
def scheduler():
    """One worker process, reached by address (the machine has two cores)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        yield cluster.scheduler_address


@pytest.fixture
def figures(monkeypatch):
    """The matplotlib figures plot_sweep saves, in order."""
    from matplotlib.figure import Figure

    saved, original = [], Figure.savefig

    def savefig(self, *args, **kwargs):
        saved.append(self)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", savefig)
    return saved


# ---------------------------------------------------------------- 1: runs of an edited model


def test_read_sweep_and_plot_keep_the_last_sweeps_runs(tiny, tmp_path, scheduler, figures):
    """The same grid on a model, then on the model edited: the folder holds both runs, but
    read_sweep and sweep-plot show the last sweep's only (all_runs / --all-runs: both), and
    the table's model_hash, model_dir and settings columns tell them apart."""
    model = tmp_path / "model"
    shutil.copytree(tiny, model)
    out = tmp_path / "sweep"
    grid = {"stage3.k_smooth": [0.1]}
    first = run_sweep(model, grid, out, scheduler=scheduler)
    with open(model / "model.toml", "a") as fh:
        fh.write("\n[stage3]\nk_soft = 1e-4\n")
    second = run_sweep(model, grid, out, scheduler=scheduler)
    assert first["key"].tolist() != second["key"].tolist()
    mine = read_sweep(out)
    assert mine["key"].tolist() == second["key"].tolist()
    both = read_sweep(out, all_runs=True)
    assert sorted(both["key"]) == sorted(first["key"].tolist() + second["key"].tolist())
    assert set(both["model_hash"]) == {model_hash(tiny), model_hash(model)}
    assert set(both["model_dir"]) == {str(model.resolve())}
    assert set(both["code_digest"]) == {code_digest()}
    by_key = both.set_index("key")
    assert by_key.loc[first["key"][0], "config[materials].k_soft"] == 1e-5  # the code default
    assert by_key.loc[second["key"][0], "config[materials].k_soft"] == 1e-4
    assert main(["sweep-plot", str(out), "--x", "stage3.k_smooth"]) == 0
    assert main(["sweep-plot", str(out), "--x", "stage3.k_smooth", "--all-runs"]) == 0
    titles = [f._suptitle.get_text() for f in figures]
    assert "(1 runs: 1 ok)" in titles[0] and "(2 runs: 2 ok)" in titles[1], titles


# ---------------------------------------------------------------- 2: the settings used


def _json_safe_asdict(cfg) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(cfg)))  # tuples as lists


def test_design_json_and_table_record_each_stages_resolved_settings(tiny):
    from characterdesign.stages import Stage1Config, Stage2Config, Stage3Config

    run = design_model(load_model(tiny, overrides={"stage3.k_smooth": 0.2,
                                                   "stage1.max_candidates": 40}))
    d = json.loads(design_json(design_dict(run)))  # standard JSON (no NaN, no infinity)
    s1, s2, s3 = d["stages"]
    assert s1["config"] == {"solver": "ipopt-gn", **_json_safe_asdict(
        Stage1Config(count=(1, 3), max_candidates=40, solver="ipopt-gn"))}
    assert s1["config"]["eps_schedule"] == [1e-2, 1e-3, 1e-4] and s1["config"]["count"] == [1, 3]
    assert s2["config"] == {"solver": "ipopt-gn", **_json_safe_asdict(Stage2Config())}
    assert s3["config"] == {"solver": "ipopt", **_json_safe_asdict(Stage3Config(k_smooth=0.2))}
    assert s3["config"]["k_soft"] == 1e-5 and s3["config"]["max_seconds"] is None
    assert d["code_digest"] == code_digest() and re.fullmatch(r"[0-9a-f]{20}", d["code_digest"])
    for st in d["stages"]:
        assert st[{"initial_actuation": "stage1", "locations": "stage2",
                   "materials": "stage3"}[st["name"]]]["seconds"] > 0
    row, _ = _summary_of(run)
    assert row["config[materials].k_smooth"] == 0.2 and row["config[materials].k_soft"] == 1e-5
    assert row["config[initial_actuation].k_init"] == 1e-3
    assert row["config[initial_actuation].max_candidates"] == 40
    assert row["config[locations].k_rep"] == 1.0 and row["config[materials].solver"] == "ipopt"


def test_a_user_layout_records_its_solver_settings(tmp_path):
    from characterdesign.shapes import grid2d

    mesh = grid2d(8, 2, 40.0, 8.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    pins = [int(B[np.argmin(np.linalg.norm(V[B] - p, axis=1))]) for p in ([0, 4], [40, 4])]
    toml = MODEL_TOML.replace("count = [1, 3]", f"vertices = {pins}").replace(
        'stages = ["actuation", "locations", "materials"]', 'stages = ["actuation"]')
    d = write_pinned_bar_model(tmp_path / "userpins", toml + "tol = 1e-7\n")
    run = design_model(load_model(d))
    st = json.loads(design_json(design_dict(run)))["stages"][0]
    assert st["name"] == "user_layout"
    assert st["config"] == {"solver": "ipopt-gn", "options": {"tol": 1e-7},
                            "start": "equilibrium", "homotopy_steps": 1}


# ---------------------------------------------------------------- 4 and 6: statuses, plot


def test_plot_draws_lines_through_ok_runs_only(tmp_path, figures):
    """A run that did not converge, one cut by the time budget and one out of range are
    hollow markers of their own (the not-converged one has the lowest error: it is not drawn
    as the best point of the line); the title counts every status."""
    table = pd.DataFrame({
        "key": list("abcdefg"),
        "status": ["ok", "ok", "ok", "not_converged", "budget_stopped", "out_of_range",
                   "failed"],
        "error": [None] * 6 + ["ValueError: boom"],
        "stage3.k_smooth": [1e-2, 1e-1, 1.0, 1e-3, 0.3, 3e-2, 10.0],
        "n_actuators": [2, 2, 2, 2, 2, 3, None],
        "max_error": [0.6, 0.9, 0.9, 0.1, 0.7, 0.8, np.nan],
        "model": ["m"] * 7, "unit": ["mm"] * 7})
    table.attrs["overrides"] = ["stage3.k_smooth"]
    plot_sweep(table, tmp_path / "p.png")
    fig = figures[-1]
    ax, ax_r = fig.axes[0], fig.axes[1]
    line = next(ln for ln in ax.get_lines() if ln.get_label() == "max_error")
    np.testing.assert_allclose(line.get_xdata(), [1e-2, 1e-1, 1.0])
    assert line.get_linestyle() == "-"
    marks = {ln.get_label(): ln for ln in ax.get_lines()}
    hollow = [marks[f"{s} (1)"] for s in ("not_converged", "budget_stopped", "out_of_range")]
    assert len({ln.get_marker() for ln in hollow}) == 3
    assert all(ln.get_linestyle() == "None" and ln.get_markerfacecolor() == "none"
               for ln in hollow)
    np.testing.assert_allclose(marks["not_converged (1)"].get_xdata(), [1e-3])
    assert "failed (1)" in marks
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"not_converged (1)", "budget_stopped (1)", "out_of_range (1)", "failed (1)"} \
        <= set(legend)
    np.testing.assert_allclose(ax_r.collections[0].get_offsets()[:, 1], [0.6, 0.9, 0.9])
    assert fig._suptitle.get_text() == (
        "m: sweep over stage3.k_smooth (7 runs: 3 ok, 1 budget_stopped, 1 out_of_range, "
        "1 not_converged, 1 failed)")


def test_a_run_cut_by_the_stage3_budget_is_budget_stopped(tiny, tmp_path, scheduler, capsys):
    out = tmp_path / "sweep"
    rc = main(["sweep", str(tiny), "--grid", "stage3.max_seconds=1e-6,100", "--out", str(out),
               "--scheduler", scheduler])
    text = capsys.readouterr().out
    assert rc == 1  # not every run is ok
    assert "2 runs: 1 ok, 1 budget_stopped, 0 out_of_range, 0 not_converged, 0 failed" in text
    table = read_sweep(out).set_index("stage3.max_seconds")
    cut, full = table.loc[1e-6], table.loc[100.0]
    assert cut["status"] == "budget_stopped" and bool(cut["budget_stopped"])
    assert cut["stopped[materials]"].startswith("the time budget (1e-06 s) ended the "
                                                "continuation")
    assert cut["chosen[materials]"] != "" and cut["stop_reason[materials]"] == "budget"
    assert full["status"] == "ok" and full["stopped[materials]"] == ""
    assert full["stop_reason[materials]"] == ""
    assert full["chosen[materials]"] != "" and not bool(full["budget_stopped"])
    assert "budget_stopped" in STATUSES


# ---------------------------------------------------------------- 5 and 7: stage 1's count


def test_stage1_counts_every_eps_step_and_records_the_chosen_k_sparse(tiny, monkeypatch):
    """Every solve of stage 1 (each k_sparse's eps steps and the debias solve), counted as it
    happens, is the stage's total in design.json and in the sweep row."""
    from characterdesign import stages

    done, solve = [], stages.solve

    def counting(*args, **kwargs):
        res = solve(*args, **kwargs)
        done.append(int(res.iterations))
        return res

    monkeypatch.setattr(stages, "solve", counting)
    run = design_model(load_model(tiny), stages=["actuation"])
    s1 = json.loads(design_json(design_dict(run)))["stages"][0]["stage1"]
    assert s1["n_solves"] == len(done) > len(s1["path"]) + 1  # several eps steps per point
    assert s1["total_iterations"] == sum(done)
    deb = int(run.final.result.iterations)
    assert sum(p["iterations"] for p in s1["path"]) == sum(done) - deb
    # what the last eps steps alone count: fewer (the finding)
    assert deb + sum(p.result.iterations for p in run.stage1.path) < sum(done)
    assert all(p["seconds"] > 0 for p in s1["path"])
    row, _ = _summary_of(run)
    assert row["iterations[initial_actuation]"] == row["iterations"] == sum(done)
    k = s1["k_sparse"]
    assert isinstance(k, float) and k in [p["k_sparse"] for p in s1["path"]]
    assert f"at k_sparse {k:.3g}" in s1["status"]
    chosen = next(p for p in s1["path"] if p["k_sparse"] == k)
    assert sorted(chosen["active"]) == sorted(run.stage1.vertices.tolist())
    assert row["k_sparse[initial_actuation]"] == k


# ---------------------------------------------------------------- 8: forward failure message


def _pulled_cantilever():
    from characterdesign.fem import FemModel
    from characterdesign.forward import Loading
    from characterdesign.materials import get_material
    from characterdesign.shapes import grid2d

    mesh = grid2d(30, 3, 60.0, 6.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    right = np.flatnonzero(np.isclose(V[:, 0], 60))
    f = np.zeros_like(V)
    f[right, 1] = 5 * fem.force_scale / right.size
    return fem, Loading(forces=f, prescribed_vertices=left, prescribed_positions=V[left])


def test_forward_failure_reports_the_failing_attempt_and_why_it_stopped():
    """Two Newton iterations per step: small load steps are accepted, then one fails and the
    load-step limit ends the solve. The message gives the failed attempt's residual (above
    the tolerance), not the last accepted step's (below it by definition)."""
    from characterdesign.forward import ForwardSolveError, simulate

    fem, loading = _pulled_cantilever()
    with pytest.raises(ForwardSolveError, match="forward simulation failed at load fraction") \
            as info:
        simulate(fem, loading, max_iter=2, max_load_steps=200)
    msg = str(info.value)
    assert info.value.load_fraction > 0  # some steps were accepted
    assert "the load-step limit (200 attempts) was reached" in msg
    m = re.search(r"failed at residual ([0-9.e+-]+) N \(tolerance ([0-9.e+-]+) N\)", msg)
    assert m, msg
    residual, tol = float(m.group(1)), float(m.group(2))
    assert residual > tol and info.value.residual > tol
    with pytest.raises(ForwardSolveError) as info:  # every step fails: halved to the minimum
        simulate(fem, loading, max_iter=1, max_load_steps=200)
    msg = str(info.value)
    assert msg.startswith("forward simulation failed at load fraction 0 after")
    assert "fell below its minimum 1e-06" in msg and "200 attempts" not in msg
    assert info.value.residual > 0 and np.isfinite(info.value.residual)
