"""Coarse runs of the benchmark scripts under studies/ (numbers asserted, not timed)."""

import runpy
from pathlib import Path

import numpy as np
import pytest

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def test_bench_fem_quick():
    rows = runpy.run_path(str(STUDIES / "bench_fem.py"))["main"](["--quick"])
    assert {r["dim"] for r in rows} == {2, 3}
    for r in rows:
        assert r["newton_iterations"] >= 1 and np.isfinite(r["forward_s"])
        # The two factorization backends reach the same cantilever equilibrium.
        assert r["backends_differ"] < 1e-8
        assert r["factor_cholmod_s"] > 0 and r["factor_superlu_s"] > 0


def test_bench_solvers_quick():
    rows = runpy.run_path(str(STUDIES / "bench_solvers.py"))["main"](
        ["--quick", "--solvers", "ipopt-gn"])
    assert len(rows) == 2
    for r in rows:
        assert r["success"] and r["max_residual"] < 1e-9 and r["objective"] > 0


@pytest.mark.slow  # ~1-2 min: stage 1 on a 1.6k-triangle character
def test_bench_stages_quick():
    rows = runpy.run_path(str(STUDIES / "bench_stages.py"))["main"](["--quick"])
    assert [r["stage"] for r in rows] == ["1 (initial actuation)", "2 (locations)"]
    assert rows[0]["sub_solves"] >= 2 and "actuators" in rows[0]["result"]


def test_bench_stage3_on_the_2d_question_mark(tmp_path):
    """bench_stage3.py runs stage 3 once per configuration from the same previous stage, and
    writes the table atomically; a budget is reported in the row's config."""
    out = tmp_path / "stage3.md"
    rows = runpy.run_path(str(STUDIES / "bench_stage3.py"))["main"](
        ["--models", "questionmark2d", "--config", "", "--config", "snap_max_iter=0",
         "--work", str(tmp_path / "work"), "--out", str(out)])
    assert [r["config"] for r in rows] == ["default", "snap_max_iter=0"]
    for r in rows:
        assert r["binary"] and r["E_d_after"] < 0.5 * r["E_d_before"]
        assert r["iterations"] > 0 and r["k_mat_steps"] >= 1
    text = out.read_text()
    assert text.count("| questionmark2d |") == 2 and not list(tmp_path.glob("*.tmp"))


def test_paper_tables_on_bar2d(tmp_path):
    """paper_tables.py writes both tables (Markdown and CSV) with the final errors relative to
    the size; every bundled stand-in for a paper character has the paper's time to compare."""
    import csv

    root = STUDIES.parent
    mod = runpy.run_path(str(STUDIES / "paper_tables.py"))
    named = {p.name for p in (root / "models").iterdir() if (p / "model.toml").is_file()}
    assert set(mod["PAPER_SECONDS"]) == named - {"bar2d"}
    t1, t2 = mod["main"]([str(root / "models" / "bar2d"), "--out", str(tmp_path / "tables"),
                          "--results", str(tmp_path / "results")])
    assert [r["pose"] for r in t1] == ["pose1", "pose2", "pose3"]
    for r in t1:
        assert 0 < float(r["final max % size"]) < 3 and float(r["(1) max"]) > 0
    assert t2[0]["model"] == "bar2d" and t2[0]["paper time [s]"] == ""
    assert t2[0]["converged"] is True
    with open(tmp_path / "tables" / "table2.csv") as fh:
        assert next(csv.DictReader(fh))["elements"] == str(t2[0]["elements"])
    md = (tmp_path / "tables" / "paper_tables.md").read_text()
    assert "## Table 2" in md
    import characterdesign

    assert f"characterdesign {characterdesign.__version__}" in md  # which code, on which CPU
    assert mod["_cpu_model"]() in md
    assert mod["_ratio"](17040 / 170.9) == "99.7" and mod["_ratio"](17040 / 136.3) == "125"


def test_paper_tables_needs_out_for_given_models(capsys):
    """A run of some models must name --out: the default folder holds the committed tables of
    every model, which a partial run would replace."""
    mod = runpy.run_path(str(STUDIES / "paper_tables.py"))
    with pytest.raises(SystemExit) as exc:
        mod["main"]([str(STUDIES.parent / "models" / "bar2d")])
    assert exc.value.code == 2
    assert "--out is required" in capsys.readouterr().err


def test_grampolo_joints_zones_of_planted_layouts(tmp_path, capsys):
    """grampolo_joints.py's zones on the cached coarse grampolo3d mesh: an all-stiff layout
    has no soft share anywhere; a soft waist band counts in the waist zone and in no rigid
    limb; each element is in one strain bin; a layout of the wrong length, a missing results
    folder and a design without stage 3 are refused."""
    import json

    import pyvista as pv

    from characterdesign.mesh_io import read_mesh

    mod = runpy.run_path(str(STUDIES / "grampolo_joints.py"))
    mesh = read_mesh(Path(__file__).resolve().parent / "data" / "coarse" / "grampolo3d.vtu")
    V, C = mesh.vertices, mesh.cells
    rows = {r["zone"]: r for r in mod["zone_rows"](V, C, np.ones(len(C)))}
    assert rows["all"]["elements"] == len(C)
    assert all(r["soft_percent"] == 0 for r in rows.values() if r["elements"])
    strain_bins = [r for z, r in rows.items() if z.startswith("target strain")]
    assert len(strain_bins) == 4 and sum(r["elements"] for r in strain_bins) == len(C)
    cen = V[C].mean(axis=1)
    band = (cen[:, 1] > 43) & (cen[:, 1] < 53) & (np.abs(cen[:, 0]) < 12)  # around y = 48
    rho = np.where(band, 0.0, 1.0)
    rows = {r["zone"]: r for r in mod["zone_rows"](V, C, rho)}
    assert rows["all"]["soft_percent"] == pytest.approx(100 * band.mean())
    waist = rows["joint: waist (pelvis-spine)"]
    assert waist["elements"] > 0 and waist["soft_percent"] > 50
    for limb in ("r_forearm", "l_forearm", "r_shin", "l_shin"):
        assert rows[f"rigid: {limb}"]["elements"] > 0
        assert rows[f"rigid: {limb}"]["soft_percent"] == 0
    assert rows["rigid limbs (upper arms, forearms, thighs, shins)"]["soft_percent"] == 0
    md = mod["markdown"](list(rows.values()))
    assert "| joint: waist (pelvis-spine) |" in md and "nan" not in md
    with pytest.raises(ValueError, match="values for"):
        mod["zone_rows"](V, C, np.ones(len(C) - 1))
    # A results folder: poses.vtu with the layout, design.json naming the stages.
    grid = pv.UnstructuredGrid({pv.CellType.TETRA: C}, V)
    grid.cell_data["material_rho"] = rho
    grid.save(tmp_path / "poses.vtu")
    (tmp_path / "design.json").write_text(json.dumps({"stages": [{"name": "user_layout"}]}))
    with pytest.raises(SystemExit) as exc:
        mod["main"](["--results", str(tmp_path)])
    assert exc.value.code == 2 and "ran no stage 3" in capsys.readouterr().err
    (tmp_path / "design.json").write_text(json.dumps({"stages": [{"name": "materials"}]}))
    got = mod["main"](["--results", str(tmp_path), "--out", str(tmp_path / "zones.md")])
    assert got[0]["soft_percent"] == pytest.approx(100 * band.mean())
    assert (tmp_path / "zones.md").read_text() == mod["markdown"](got)
    with pytest.raises(SystemExit):
        mod["main"](["--results", str(tmp_path / "missing")])
    assert "missing" in capsys.readouterr().err
