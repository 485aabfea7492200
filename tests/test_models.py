"""Model folders: validation of good and bad models, the design command end to end."""

import functools
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import edit_model_toml

from characterdesign.cli import main
from characterdesign.io import ModelError, load_model, validate_model
from characterdesign.pipeline import design_model

BAR = Path(__file__).resolve().parents[1] / "models" / "bar2d"


_edit = edit_model_toml


def test_bundled_model_is_valid():
    rep = validate_model(BAR)
    assert rep.ok, rep.problems
    assert main(["validate", str(BAR)]) == 0


def _scale_pose(d: Path, name: str, factor: float) -> None:
    lines = (d / name).read_text().splitlines()
    out = []
    for line in lines:
        if line.startswith("v "):
            xyz = [float(v) * factor for v in line.split()[1:]]
            line = "v " + " ".join(repr(v) for v in xyz)
        out.append(line)
    (d / name).write_text("\n".join(out) + "\n")


def _shuffle_pose(d: Path, name: str) -> None:
    lines = (d / name).read_text().splitlines()
    idx = [i for i, line in enumerate(lines) if line.startswith("v ")]
    vs = [lines[i] for i in idx]
    perm = np.random.default_rng(3).permutation(len(vs))
    for i, k in zip(idx, perm):
        lines[i] = vs[k]
    (d / name).write_text("\n".join(lines) + "\n")


def _pin_inside(d: Path) -> None:
    from characterdesign.mesh_io import read_mesh

    mesh = read_mesh(d / "rest.obj")
    inner = int(np.setdiff1d(np.arange(mesh.n_vertices), mesh.boundary_vertices)[0])
    _edit(d, "vertices = [564, 277, 339, 48]", f"vertices = [564, 277, 339, {inner}]")


def _base_on_moving_end(d: Path) -> None:
    from characterdesign.mesh_io import read_mesh, read_points

    mesh = read_mesh(d / "rest.obj")
    P = read_points(d / "pose1.obj", dim=2)
    v = int(np.argmax(np.linalg.norm(P - mesh.vertices, axis=1)))
    x, y = mesh.vertices[v]
    _edit(d, 'kind = "pin"', f'kind = "pin"\nfixed_boxes = [[{x - 0.1}, {y - 0.1}, {x + 0.1}, '
                              f'{y + 0.1}]]')


def _wound_strip(d: Path) -> None:
    """A strip wound 400 degrees round: every triangle counter-clockwise, each edge in at most
    two triangles, yet the mesh overlaps itself."""
    n = 81  # no vertex at 360 degrees (it would coincide with the first: a crack)
    a = np.linspace(0.0, np.deg2rad(400.0), n + 1)
    V = np.vstack([np.column_stack([10 * np.cos(a), 10 * np.sin(a)]),
                   np.column_stack([12 * np.cos(a), 12 * np.sin(a)])])
    T = []
    for k in range(n):
        i0, i1, o0, o1 = k, k + 1, n + 1 + k, n + 2 + k
        T += [(i0, o0, o1), (i0, o1, i1)]
    text = "".join(f"v {float(x)!r} {float(y)!r} 0.0\n" for x, y in V)
    (d / "rest.obj").write_text(text + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in T))
    for k in (1, 2, 3):
        (d / f"pose{k}.obj").write_text(text)
    _edit(d, "vertices = [564, 277, 339, 48]", "vertices = [0, 40]")


# Pose files that do not belong to the rest mesh, and layouts that cannot act (session 19).
_BAD_POSES = [
    (lambda d: _scale_pose(d, "pose2.obj", 0.1), "another unit or scale"),
    (lambda d: _shuffle_pose(d, "pose2.obj"), "vertex order"),
    (_pin_inside, "are not on the boundary"),
    (lambda d: _edit(d, 'unit = "mm"\n', ""), "'unit' is required"),
    (_base_on_moving_end, "the fixed base (fixed_boxes) moves by up to"),
    (lambda d: (d / "rest.obj").write_text("\n".join(
        " ".join(["v", ln.split()[1], "0", ln.split()[2]]) if ln.startswith("v ") else ln
        for ln in (d / "rest.obj").read_text().splitlines()) + "\n"),  # in the xz plane
     "2D meshes must lie in z = 0"),
    (_wound_strip, "it overlaps itself"),
    (lambda d: _edit(d, "vertices = [564, 277, 339, 48]", "count = [2000, 3000]"),
     "candidate boundary vertices, fewer than the minimum 2000"),
]


def test_pose_check_compares_mesh_edges_not_points_across_a_gap():
    """Two prongs 0.2 apart (closer than the edge length 1) spread to 10 apart: each point's
    nearest rest point is across the gap, but no edge of the rest shape changes length, so
    the pose is not taken for another vertex order; a shuffled pose is."""
    from characterdesign.io import _pose_problems

    x = np.arange(10.0)
    rest = np.vstack([np.column_stack([x, np.zeros(10)]), np.column_stack([x, np.full(10, 0.2)])])
    edges = np.array([(k, k + 1) for k in range(9)] + [(k, k + 1) for k in range(10, 19)])
    spread = rest.copy()
    spread[10:, 1] = 10.0
    assert _pose_problems("spread", rest, spread, edges, None) == []
    shuffled = spread[np.random.default_rng(0).permutation(20)]
    assert "vertex order" in _pose_problems("shuffled", rest, shuffled, edges, None)[0]
    assert "another unit" in _pose_problems("cm", rest, 0.1 * spread, edges, None)[0]


@pytest.mark.parametrize("breakage, message", _BAD_POSES)
def test_bad_poses_and_layouts_are_named_by_validate(bar, breakage, message):
    breakage(bar)
    rep = validate_model(bar)
    assert not rep.ok
    assert any(message in p for p in rep.problems), rep.problems


@pytest.mark.parametrize("breakage, message", [
    (lambda d: (d / "pose2.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n"), "3 vertices"),
    (lambda d: _edit(d, "vertices = [564, 277, 339, 48]", "vertices = [564, 99999]"),
     "outside"),
    (lambda d: (d / "pose3.obj").unlink(), "does not exist"),
    (lambda d: _edit(d, 'soft = "silicone"', 'soft = "unobtainium"'), "unknown material"),
    (lambda d: (d / "pose1.obj").write_text(
        (d / "pose1.obj").read_text().replace("v ", "v nan ", 1).replace("nan ", "", 0)),
     "pose1"),
    (lambda d: _edit(d, 'unit = "mm"', 'unit = "parsec"'), "unit"),
    # The fabrication files are named by the materials: checked before anything runs.
    (lambda d: (_edit(d, 'soft = "silicone"', 'soft = {name = "rubber", mu = 1e5, kappa = 1e7}'),
                _edit(d, 'stiff = "veroclear"',
                      'stiff = {name = "Rubber", mu = 1e8, kappa = 1e9}')), "must differ"),
    (lambda d: _edit(d, 'soft = "silicone"', 'soft = {name = "a/b", mu = 1e5, kappa = 1e7}'),
     "file name"),
    (lambda d: _edit(d, 'stiff = "veroclear"', 'stiff = "silicone"'), "must be stiffer"),
    # Misspelt keys of the other tables would be ignored (here: no base held).
    (lambda d: _edit(d, 'kind = "pin"', 'kind = "pin"\nfixed_box = [[0, 0, 1, 1]]'),
     "[actuators]: unknown keys ['fixed_box']"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'nmae = "alm"'), "[solver]: unknown keys"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'tol = -1'), "[solver].tol must be a positive"),
    (lambda d: _edit(d, 'vertices = [564, 277, 339, 48]', 'vertices = [564, 277, 339, true]'),
     "list of vertex indices"),
    (lambda d: _edit(d, 'thickness = 5.0', 'thickness = true'), "thickness must be"),
    (lambda d: _edit(d, 'thickness = 5.0', 'thickness = 5.0\n[fabrication]\npin_hole_diameter = 0'),
     "pin_hole_diameter must be a positive number [mm]"),
    (lambda d: _edit(d, 'thickness = 5.0', 'thickness = 5.0\n[fabrication]\npin_hole = 2'),
     "[fabrication]: unknown keys ['pin_hole']"),
    (lambda d: _edit(d, 'kind = "pin"', 'kind = "pin"\nfixed_boxes = []'),
     "[actuators].fixed_boxes must be a non-empty list"),
    (lambda d: _edit(d, 'kind = "pin"', 'kind = "pin"\nfixed_boxes = [[0, 0, "a", 7]]'),
     "[actuators].fixed_boxes[0] must list 4 numbers"),
    (lambda d: (_edit(d, 'kind = "pin"', 'kind = "clamp"\ngroups = 5'),
                _edit(d, "vertices = [564, 277, 339, 48]\n", "")),
     "[actuators].groups must be a non-empty list"),
    (lambda d: (shutil.copy(d / "pose1.obj", d / "pose1.ply"),
                _edit(d, 'poses = ["pose1.obj",', 'poses = ["pose1.obj", "pose1.ply",')),
     "pose files with the same name ['pose1']"),
    # The stage tables and the stage list, checked before anything runs.
    (lambda d: _edit(d, 'thickness = 5.0', 'thickness = 5.0\nstages = ["actuation", "materialz"]'),
     "stages must be"),
    (lambda d: _edit(d, 'thickness = 5.0', 'thickness = 5.0\nstages = 5'),
     "stages must be a list"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'name = "ipopt-gn"\n[stage3]\nk_smoth = 0.1'),
     "[stage3]: unknown keys ['k_smoth']"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'name = "ipopt-gn"\n[stage3]\nk_soft = "abc"'),
     "[stage3].k_soft must be a number"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'name = "ipopt-gn"\n[stage3]\nk_mat_factor = 0.5'),
     "[stage3]"),
    (lambda d: _edit(d, 'name = "ipopt-gn"', 'name = "ipopt-gn"\n[stage3]\nsolver = "bogus"'),
     "[stage3].solver must be one of"),
])
def test_bad_models_give_clear_errors(bar, tmp_path, breakage, message):
    breakage(bar)
    rep = validate_model(bar)
    assert not rep.ok
    assert any(message in p for p in rep.problems), rep.problems
    with pytest.raises(ModelError, match=re.escape(message)):
        load_model(bar)
    out = tmp_path / "out"
    assert main(["design", str(bar), "--out", str(out)]) == 2
    assert not out.exists()  # nothing written for an invalid model


@pytest.mark.parametrize("old, new, message", [
    ("count = [5, 5]\n", "", "give 'vertices' (user layout) or 'count'"),
    ("radius = 150.0", "radius = 5.0", "[actuators.ring] does not enclose the character"),
    ("radius = 150.0", "radius = 150.0\nnormal = [0.0, 0.0, 1.0]", "applies to 3D rings only"),
])
def test_string_model_problems(tmp_path, old, new, message):
    """A string model needs vertices or a count, and a ring around the character."""
    d = tmp_path / "te"
    shutil.copytree(TE, d)
    _edit(d, old, new)
    rep = validate_model(d)
    assert any(message in p for p in rep.problems), rep.problems


def test_unnamed_custom_materials_are_named_by_their_role(bar):
    _edit(bar, 'soft = "silicone"', 'soft = {mu = 1e5, kappa = 1e7}')
    _edit(bar, 'stiff = "veroclear"', 'stiff = {mu = 1e8, kappa = 1e9}')
    m = load_model(bar)
    assert (m.soft.name, m.stiff.name) == ("soft", "stiff")
    assert (m.soft.mu, m.stiff.mu) == (1e5, 1e8)


def test_nan_in_pose_is_named(bar):
    lines = (bar / "pose1.obj").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("v "))
    lines[k] = "v nan 0 0"
    (bar / "pose1.obj").write_text("\n".join(lines) + "\n")
    rep = validate_model(bar)
    assert any("non-finite" in p and "pose1" in p for p in rep.problems), rep.problems


def test_stage1_on_bar2d_count_range(bar, tmp_path):
    """[actuators].count runs stage 1; the chosen layout beats the hand-picked 4 pins."""
    import json

    _edit(bar, "vertices = [564, 277, 339, 48]", "count = [3, 5]")
    out = tmp_path / "res"
    assert main(["-q", "design", str(bar), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    st = d["stages"][0]
    assert st["name"] == "initial_actuation" and st["stage1"]["in_range"]
    n = len(st["actuators"]["vertices"])
    assert 3 <= n <= 5
    counts = [p["n_active"] for p in st["stage1"]["path"]]
    assert all(a >= b for a, b in zip(counts, counts[1:]))
    assert (out / "sparsity_path.png").stat().st_size > 1000
    hand = design_model(load_model(BAR))
    assert max(e["mean"] for e in st["errors"]) < max(e["mean"] for e in hand.errors)


def test_design_bar2d_end_to_end(tmp_path):
    import json

    out = tmp_path / "res"
    assert main(["-q", "design", str(BAR), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    stage = d["stages"][0]
    assert stage["solver"]["success"]
    assert stage["resimulation"]["relative"] < 1e-6
    assert all(p["stable"] and p["lowest_eigenvalue"] > 0
               for p in stage["resimulation"]["poses"])
    size = d["size"]
    for e in stage["errors"]:
        assert e["mean"] < 0.01 * size and e["max"] < 0.03 * size
    # What a fabricator needs beside the files: which material is which, the plate depth.
    model = load_model(BAR)
    assert d["dim"] == 2 and d["thickness"] == model.thickness
    assert d["materials"]["soft"]["name"] == model.soft.name
    assert d["materials"]["stiff"]["mu_Pa"] == model.stiff.mu
    soft = d["materials"]["soft"]  # silicone: E 0.259 MPa, nu 0.49 (materials.py's source)
    assert soft["shear_modulus_Pa"] == 2 * soft["mu_Pa"]
    assert soft["youngs_modulus_Pa"] == pytest.approx(2 * 0.0869e6 * 1.49, rel=1e-12)
    assert soft["poisson_ratio"] == pytest.approx(0.49, rel=1e-12)
    assert d["physics"]["gravity"] is False and "plane-stress" in d["physics"]["constitutive"]
    assert (out / "poses.vtu").is_file()
    for name in ("render_rest.png", "render_pose1.png", "render_pose3.png"):
        assert (out / name).stat().st_size > 5000  # a picture, not an empty frame
    report = (out / "report.html").read_text(encoding="utf-8")
    assert "Table 1" in report and "pose3" in report and "render_rest.png" in report
    assert "<td>4 pins</td>" in report
    # An all-soft design is fabricable too: the mould's outline with the 4 pin holes.
    fab = d["fabrication"]
    assert sorted(fab["files"]) == ["actuators.csv", "layout.vtu", "outline.dxf", "outline.svg"]
    assert fab["warnings"] == [] and fab["element_counts"][model.stiff.name] == 0
    assert fab["volumes"][model.soft.name] == pytest.approx(model.mesh.volumes.sum(), rel=1e-12)
    svg = (out / fab["files"]["outline.svg"]).read_text()
    assert svg.count("<circle") == 4 and f"plate thickness {model.thickness:g} mm" in svg
    assert "<h2>Fabrication</h2>" in report and 'href="fabrication/outline.dxf"' in report
    assert not list(out.glob(".*tmp*"))


def test_report_names_strings_and_time_of_restored_stages(tmp_path):
    """A string design's report says strings (it said clamps), and a rerun restored from the
    checkpoints reports the stages' own times, not the rerun's."""
    from characterdesign.pipeline import DesignRun, write_results
    from characterdesign.viz import actuator_summary

    model = load_model(TE)
    from characterdesign.actuators import ClampActuators
    from characterdesign.sliding import SlidingStrings

    strings = SlidingStrings(np.zeros((5, 2)), np.ones((5, 2)), np.zeros((1, 5)),
                             centre=[0.0, 0.0], radius=2.0)
    assert actuator_summary([ClampActuators([np.array([0])], fixed=True), strings],
                             model.mesh) == "5 strings"
    out = tmp_path / "bar"
    run = design_model(load_model(BAR), checkpoint_dir=out)
    again = design_model(load_model(BAR), checkpoint_dir=out)
    assert all(s.restored for s in again.stages)
    write_results(again, out)
    report = (out / "report.html").read_text(encoding="utf-8")
    stage_s = sum(s.seconds for s in again.stages)
    assert f"<td>{stage_s:.1f}</td>" in report and "restored from checkpoints" in report
    assert isinstance(run, DesignRun)


def test_design_set_changes_one_run_only(bar, tmp_path, capsys):
    """``--set`` overrides a model.toml key for the run (here the pins in another order): the
    design uses it, design.json records it, the file stays as it was, and a rerun without it
    does not resume from its checkpoint."""
    import json

    before = (bar / "model.toml").read_text()
    out = tmp_path / "res"
    assert main(["design", str(bar), "--out", str(out),
                 "--set", "actuators.vertices=[48, 339, 277, 564]"]) == 0
    printed = capsys.readouterr().out
    assert "settings overridden: actuators.vertices = [48, 339, 277, 564]" in printed
    d = json.loads((out / "design.json").read_text())
    assert d["overrides"] == {"actuators.vertices": [48, 339, 277, 564]}
    assert d["stages"][0]["actuators"]["vertices"] == [48, 339, 277, 564]
    assert (bar / "model.toml").read_text() == before
    assert main(["-q", "design", str(bar), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    assert d["overrides"] == {}
    assert d["stages"][0]["actuators"]["vertices"] == [564, 277, 339, 48]


@pytest.mark.parametrize("setting, message", [
    ("actuators.vertices", "expected KEY=VALUE"),
    ("actuators.vertices=[564, 99999]", "outside"),
    ("stage9.k_init=1", "unknown table or key 'stage9'"),
    ("stage3.k_smoth=0.1", "has no key 'k_smoth'"),
    ("stage1.count=[1, 2]", "has no key 'count'"),  # [actuators].count sets it
])
def test_bad_set_is_named(bar, tmp_path, capsys, setting, message):
    out = tmp_path / "res"
    assert main(["design", str(bar), "--out", str(out), "--set", setting]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
    assert main(["validate", str(bar), "--set", setting]) == 2
    cap = capsys.readouterr()
    assert message in cap.err + cap.out


@pytest.mark.parametrize("setting", ["stage1.solver=ipopt", "stage2.solver=ipopt",
                                     "stage3.solver=ipopt"])
def test_set_takes_the_stage_solver_keys(bar, setting):
    """The stage tables' solver keys are model.toml keys (README): --set takes them too."""
    assert main(["validate", str(bar), "--set", setting]) == 0


def test_ipopt_and_alm_agree_on_bar2d():
    model = load_model(BAR)
    a = design_model(model, solver="ipopt-gn")
    b = design_model(model, solver="alm", tol=1e-7, constr_tol=1e-10)
    assert a.result.success and b.result.success
    assert b.result.objective == pytest.approx(a.result.objective, rel=1e-6)
    assert np.isclose(a.errors[0]["max"], b.errors[0]["max"], rtol=1e-3)


def test_overrides_and_options_no_stage_uses_are_named(caplog):
    """bar2d has user pins and no material stage: a stage-1 or stage-3 key, or solver options
    with no user-layout solve to reach, change nothing, and the run says so."""
    import logging

    model = load_model(BAR, overrides={"stage1.k_init": 1e-2, "stage3.k_smooth": 0.1,
                                       "stage1.solver": "ipopt-gn"})  # the layout's solver
    with caplog.at_level(logging.WARNING, logger="characterdesign.pipeline"):
        design_model(model, stages=["actuation"])
    assert "overrides stage1.k_init, stage3.k_smooth change nothing" in caplog.text
    assert "stage 1 runs only with [actuators].count" in caplog.text
    assert "stage1.solver" not in caplog.text
    with pytest.raises(ValueError, match="solver 'lbfgsb': must be one of"):
        design_model(model, solver="lbfgsb")


def test_cli_verbosity_after_the_subcommand_quiet_and_a_bad_results_folder(bar, tmp_path,
                                                                           capsys):
    from characterdesign.cli import build_parser

    args = build_parser().parse_args(["design", str(bar), "-vv"])
    assert args.verbose == 2 and not args.quiet
    args = build_parser().parse_args(["-v", "validate", str(bar)])
    assert args.verbose == 1
    # -q: no progress lines or summary, the last line only
    assert main(["design", str(bar), "--out", str(tmp_path / "r"), "-q"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1 and out[0].startswith("total "), out
    # a results folder that cannot be made is named before anything is computed (exit 2)
    (tmp_path / "afile").write_text("x")
    assert main(["-q", "design", str(bar), "--out", str(tmp_path / "afile" / "r")]) == 2
    err = capsys.readouterr().err
    assert "results folder" in err and "afile" in err
    assert main(["-q", "design", str(bar), "--out", str(tmp_path / "r2"),
                 "--stages", " actuation "]) == 0


def test_alm_converges_from_the_feasible_start_at_its_default_tolerance():
    """The pipeline starts a user layout at its equilibrium (residual ~1e-10). ALM used to
    measure its first "sufficient decrease" against that residual, grew mu to mu_max, where
    its round-off floor is above the tolerance, and ended NOT CONVERGED at the optimum."""
    from characterdesign import solve

    run = design_model(load_model(BAR), solver="ipopt-gn")
    r = solve(run.problem, "alm")
    assert r.success, r.status
    assert r.objective == pytest.approx(run.result.objective, rel=1e-6)


def test_alm_converges_where_its_round_off_floor_is_above_the_tolerance():
    """questionmark2d's clamps: ALM reached the optimum at mu 1e5 by outer step 13, where
    lambda - mu g's round-off (|pg| 1.2-2.4e-7) is above the tolerance (1e-9; 1e-7 with the
    old 100x allowance); it ran the other 47 of its 60 outer steps (230 iterations) and ended
    NOT CONVERGED there. The least-squares multipliers meet the tolerance."""
    from characterdesign import solve

    run = design_model(load_model(MODELS / "questionmark2d"), solver="ipopt",
                       stages=["actuation"])
    r = solve(run.problem, "alm")
    assert r.success, r.status
    assert "least-squares multipliers" in r.status
    assert r.history[-1]["stationarity"] <= 1e-9 and r.history[-1]["residual"] <= 1e-9
    assert r.objective == pytest.approx(run.result.objective, rel=1e-5)
    assert r.max_residual < 1e-8


def test_a_failed_resimulation_pose_leaves_no_finite_worst_distance(monkeypatch):
    """bar2d's second pose fails to re-simulate: max_distance and relative are NaN (null in
    design.json), not the worst of the other poses (Python's max skipped the NaN)."""
    import characterdesign.pipeline as pl
    from characterdesign.forward import ForwardSolveError

    run = design_model(load_model(BAR))
    calls = []
    inner = pl.simulate

    def flaky(fem, loading, rho=None, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise ForwardSolveError("planted failure", iterations=3, residual=1.0,
                                    load_fraction=0.5)
        return inner(fem, loading, rho, **kw)

    monkeypatch.setattr(pl, "simulate", flaky)
    st = run.stages[-1]
    r = pl.resimulate(run.fem, run.model, st.problem, st.result, st.terms)
    assert [p["converged"] for p in r["poses"]] == [True, False, True]
    assert np.isnan(r["max_distance"]) and np.isnan(r["relative"]) and not r["ok"]


def test_simulate_command_holds_pins_at_targets(capsys, monkeypatch):
    import characterdesign.forward as fwd

    model = load_model(BAR)
    seen = []
    inner = fwd.simulate

    def spy(fem, loading, **kw):
        r = inner(fem, loading, **kw)
        seen.append((loading, r.x))
        return r

    monkeypatch.setattr(fwd, "simulate", spy)
    assert main(["-q", "simulate", str(BAR)]) == 0
    out = capsys.readouterr().out
    assert out.count("Newton iterations") == 3
    pins = model.actuator_vertices
    for i, (loading, x) in enumerate(seen):
        np.testing.assert_array_equal(loading.prescribed_vertices, pins)
        np.testing.assert_allclose(x[pins], model.full_targets[i][pins], atol=1e-9)


def test_simulate_holds_a_fixed_base_at_rest(bar, capsys, monkeypatch):
    import characterdesign.forward as fwd

    _edit(bar, "vertices = [564, 277, 339, 48]",
          "vertices = [564, 277, 339, 48]\nfixed_boxes = [[-1.0, -1.0, 0.5, 11.0]]")
    # A pin in the base is refused (it could not act)...
    assert any("lie in the fixed base" in p for p in validate_model(bar).problems)
    _edit(bar, "vertices = [564, 277, 339, 48]", "vertices = [277, 339, 48]")
    model = load_model(bar)  # ... one pin fewer
    base = np.concatenate(model.fixed_groups)
    assert base.size > 0 and not np.isin(base, model.actuator_vertices).any()
    seen = []
    inner = fwd.simulate

    def spy(fem, loading, **kw):
        seen.append(loading)
        return inner(fem, loading, **kw)

    monkeypatch.setattr(fwd, "simulate", spy)
    assert main(["-q", "simulate", str(bar)]) == 0
    assert len(seen) == 3
    for ld in seen:
        at = np.flatnonzero(np.isin(ld.prescribed_vertices, base))
        assert at.size == base.size
        np.testing.assert_array_equal(ld.prescribed_positions[at],
                                      model.mesh.vertices[ld.prescribed_vertices[at]])


def test_simulate_refuses_string_models(capsys):
    assert main(["-q", "simulate", str(TE)]) == 2
    assert "strings pull through a ring" in capsys.readouterr().err


def test_rest_surface_out_of_plane_is_not_a_2d_mesh(bar):
    lines = (bar / "rest.obj").read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if ln.startswith("v "))
    x, y, _ = lines[k].split()[1:4]
    lines[k] = f"v {x} {y} 0.5"
    (bar / "rest.obj").write_text("\n".join(lines) + "\n")
    rep = validate_model(bar)
    # An open triangle sheet out of z = 0 is read as a 3D surface, which is not closed.
    assert not rep.ok and any("rest surface" in p for p in rep.problems), rep.problems


def _write_surface_model(d: Path, kind="pin"):
    """A closed box surface (the boundary of a structured tet box) bent by a curve rig."""
    from characterdesign.mesh_io import write_obj
    from characterdesign.shapes import box3d

    box = box3d(6, 1, 1, (30.0, 6.0, 6.0))
    F = box.boundary_facets
    used = np.unique(F)
    remap = np.full(box.n_vertices, -1)
    remap[used] = np.arange(used.size)
    V = box.vertices[used]
    F = remap[F]
    d.mkdir()
    write_obj(d / "rest.obj", V, F)
    for k, kappa in enumerate([1 / 60.0, -1 / 80.0]):
        th = kappa * V[:, 0]
        r = 1 / kappa
        y = V[:, 1] - 3.0
        P = V.copy()
        P[:, 0] = (r - y) * np.sin(th)
        P[:, 1] = 3.0 + r - (r - y) * np.cos(th)
        write_obj(d / f"pose{k + 1}.obj", P, F)
    ends = [int(np.argmin(np.linalg.norm(V - p, axis=1)))
            for p in ([0, 0, 0], [0, 6, 6], [30, 0, 6], [30, 6, 0])]
    (d / "model.toml").write_text(f"""
name = "box3d"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj", "pose2.obj"]
[materials]
soft = "silicone"
[actuators]
kind = "pin"
vertices = {ends}
[meshing]
edge_length_fac = 0.1
""")
    return V


def test_tet_cache_is_made_again_when_its_surface_or_settings_change(tmp_path):
    d = tmp_path / "box3d"
    _write_surface_model(d)
    assert any("tetrahedralized" in f for f in validate_model(d).found)
    record = d / "rest_tets.vtu.json"
    assert record.is_file()
    assert any(f == "tetrahedra read from cache rest_tets.vtu" for f in validate_model(d).found)
    n_cells = load_model(d).mesh.n_cells
    # Another [meshing] setting (here as a --set would give it): tetrahedralized again.
    rep = validate_model(d, overrides={"meshing.edge_length_fac": 0.2})
    assert any("replacing a cache made before a change of edge_length_fac" in f
               for f in rep.found), rep.found
    assert load_model(d, overrides={"meshing.edge_length_fac": 0.2}).mesh.n_cells < n_cells
    # The surface scaled by 2 (a changed file): tetrahedralized again, at the new size.
    text = (d / "rest.obj").read_text().splitlines()
    scaled = [" ".join(["v"] + [f"{2 * float(c):.17g}" for c in ln.split()[1:]])
              if ln.startswith("v ") else ln for ln in text]
    (d / "rest.obj").write_text("\n".join(scaled) + "\n")
    for k in (1, 2):  # the poses too, so the model stays valid
        p = d / f"pose{k}.obj"
        lines = p.read_text().splitlines()
        p.write_text("\n".join(" ".join(["v"] + [f"{2 * float(c):.17g}" for c in ln.split()[1:]])
                               if ln.startswith("v ") else ln for ln in lines) + "\n")
    rep = validate_model(d)
    assert rep.ok, rep.problems
    assert any("a change of the surface file, edge_length_fac" in f for f in rep.found), rep.found
    assert load_model(d).size == pytest.approx(60.0, rel=0.01)
    # A cache without its record is used, with a message that says so.
    record.unlink()
    rep = validate_model(d)
    assert any("has no record rest_tets.vtu.json" in f for f in rep.found), rep.found
    def scale_x(f):
        for name in ("rest.obj", "pose1.obj", "pose2.obj"):
            p = d / name
            p.write_text("\n".join(
                " ".join(["v", f"{f * float(ln.split()[1]):.17g}", *ln.split()[2:]])
                if ln.startswith("v ") else ln for ln in p.read_text().splitlines()) + "\n")

    # ... unless it does not hold the surface (here stretched 1.5x in x since it was made).
    scale_x(1.5)
    rep = validate_model(d)
    assert any("does not fit the surface" in p for p in rep.problems), rep.problems
    # ... or holds more than the surface (shrunk to 0.8x in x: the surface lies inside it).
    scale_x(0.8 / 1.5)
    rep = validate_model(d)
    assert any("does not fit the surface" in p and "boundary vertices lie up to" in p
               for p in rep.problems), rep.problems


def test_meshing_max_tets_caps_the_tetrahedralization(tmp_path):
    d = tmp_path / "box3d"
    _write_surface_model(d)
    # edge_length_fac 0.1 of the 30 x 6 x 6 box asks for ~300 tets: refused before meshing.
    rep = validate_model(d, overrides={"meshing.max_tets": 50})
    assert not (d / "rest_tets.vtu").exists()
    assert any("more than max_tets = 50" in p and "[meshing] max_tets" in p
               for p in rep.problems), rep.problems
    for bad in (-1, 2.5, True):
        rep = validate_model(d, overrides={"meshing.max_tets": bad})
        assert any("[meshing] max_tets must be an integer >= 0" in p for p in rep.problems), bad
    # 0: no cap; a cap only, so the cache made with it serves a model without it.
    assert validate_model(d, overrides={"meshing.max_tets": 0}).ok
    assert any(f == "tetrahedra read from cache rest_tets.vtu" for f in validate_model(d).found)


def test_surface_model_3d_embedded_targets(tmp_path):
    d = tmp_path / "box3d"
    V = _write_surface_model(d)
    rep = validate_model(d)
    assert rep.ok, rep.problems
    assert any("tetrahedralized" in f for f in rep.found)
    assert (d / "rest_tets.vtu").is_file()
    model = load_model(d)  # second load reads the cached tet mesh
    assert model.mesh.dim == 3 and np.all(model.mesh.volumes > 0)
    assert model.targets.shape == (2, V.shape[0], 3)
    A = model.tracked_matrix()
    np.testing.assert_allclose(A.sum(axis=1), 1.0)
    # The embedding reproduces the surface at rest (fTetWild's envelope is 1e-3 of the size).
    assert np.max(np.linalg.norm(A @ model.mesh.vertices - V, axis=1)) < 5e-3 * model.size
    run = design_model(model, solver="ipopt-gn")
    assert run.result.success, run.result.status
    assert run.resim["ok"] and run.resim["relative"] < 1e-6
    assert len(run.errors) == 2
    for e in run.errors:
        assert e["mean"] < 0.02 * model.size


TE = Path(__file__).resolve().parents[1] / "models" / "toureiffel2d"


def test_toureiffel_strings_end_to_end_and_servo_dry_run(tmp_path):
    """Stage 1 picks 5 strings to the ring, stage 2 slides their attachment points; the servo
    controller reads the design and plans the playback (dry run, no port)."""
    import json

    out = tmp_path / "te"
    assert main(["-q", "design", str(TE), "--out", str(out)]) == 0
    d = json.loads((out / "design.json").read_text())
    strings = d["strings"]
    assert strings["count"] == 5
    ring = d["stages"][-1]["actuators"]["strings"]["ring"]
    for a in strings["anchors"]:
        assert np.hypot(a[0] - ring["centre"][0], a[1] - ring["centre"][1]) == pytest.approx(
            ring["radius"], rel=1e-6)
    for p in strings["poses"]:
        assert min(p["tension"]) >= 0
    # Each string is tied at its rest attachment (on the character), at its rest length from
    # its anchor; the optimizer's points l may lie off the outline (here by up to ~4 mm).
    np.testing.assert_allclose(np.linalg.norm(np.subtract(strings["anchors"],
                                                          strings["rest_attachment"]), axis=1),
                               strings["rest_length"], rtol=1e-9)
    from characterdesign.export import _points_outside
    from characterdesign.io import load_model as _load

    te = _load(TE)
    assert not _points_outside(te.mesh, np.asarray(strings["rest_attachment"])[:, :2]).size
    for e in d["stages"][-1]["errors"]:
        assert e["mean"] <= 0.005 * d["size"] and e["max"] <= 0.03 * d["size"]
    assert d["stages"][-1]["resimulation"]["ok"]
    # Stage 1 selected strings (not free pins), and stage 2 starts from them: it never ends
    # above them, in E_d and in every pose's max and mean error.
    s1, s2 = d["stages"]
    assert all(max(p["tension_N"]) > 0 for p in s1["actuators"]["strings"]["poses"])
    assert s1["solver"]["max_residual"] < 1e-6  # an equilibrium: a real string design
    assert s2["solver"]["distance"] <= s1["solver"]["distance"] * (1 + 1e-9)
    # Per pose this is observed, not guaranteed (stage 2 lowers E_d; margins >= 4 % here).
    for e1, e2 in zip(s1["errors"], s2["errors"]):
        assert e2["max"] <= e1["max"] and e2["mean"] <= e1["mean"]
    from characterdesign.hardware.design import load_string_design

    design = load_string_design(out)
    assert design.count == 5 and len(design.poses) == 5


# ---------------------------------------------------------------- the bundled characters
MODELS = Path(__file__).resolve().parents[1] / "models"
BUNDLED = sorted(p.name for p in MODELS.iterdir() if (p / "model.toml").is_file())
# Element counts the issue asks for (#7); a bundled model must be within 30 % of them.
ELEMENTS = {"palmy2d": 2700, "wormeye2d": 800, "questionmark3d": 4500, "palmy3d": 8000,
            "grampolo3d": 18000, "toureiffel2d": 500}
GENERATED = ("palmy2d", "wormeye2d", "questionmark3d", "palmy3d", "grampolo3d")


def _make_model(name: str):
    """The model's make_model.py as a module (it is a script, not part of the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(f"make_{name}", MODELS / name / "make_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@functools.lru_cache(maxsize=None)
def _bundled(name: str):
    """A bundled model, loaded once per test session (3D loads embed thousands of points)."""
    return load_model(MODELS / name)


def _toml_keys(table: dict, prefix: str = "") -> set:
    keys = set()
    for k, v in table.items():
        keys.add(prefix + k)
        if isinstance(v, dict):
            keys |= _toml_keys(v, f"{prefix}{k}.")
    return keys


def test_every_new_character_is_bundled():
    assert set(GENERATED) <= set(BUNDLED)


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_model_folder_loads(name):
    d = MODELS / name
    rep = validate_model(d)
    assert rep.ok, rep.problems
    assert (d / "make_model.py").is_file()
    model = _bundled(name)
    if name in ELEMENTS:
        assert 0.7 * ELEMENTS[name] <= model.mesh.n_cells <= 1.3 * ELEMENTS[name]
    assert np.all(model.mesh.volumes > 0)
    assert np.all(np.isfinite(model.targets))
    if model.mesh.dim == 3 and model.full_targets is None:
        # A surface rest shape: the cached tets are what the loader used (no re-meshing), and
        # the embedding reproduces the rest surface within fTetWild's envelope.
        from characterdesign.mesh_io import read_surface

        assert any("cache" in f for f in rep.found), rep.found
        V, _ = read_surface(d / model.config["rest"])
        A = model.tracked_matrix()
        assert np.max(np.linalg.norm(A @ model.mesh.vertices - V, axis=1)) < 0.01 * model.size


@pytest.mark.parametrize("name", GENERATED)
def test_bundled_poses_come_from_the_documented_rig(name):
    """make_model.py's rig, applied to the bundled rest shape, gives the bundled targets; the
    keyframes invert no element and stay within stretches silicone takes."""
    from characterdesign.rigs import principal_stretches

    mod = _make_model(name)
    model = _bundled(name)
    rest_pts = model.mesh.vertices
    if model.full_targets is None:  # a surface rest shape: poses are given on its vertices
        from characterdesign.mesh_io import read_surface

        rest_pts, _ = read_surface(MODELS / name / model.config["rest"])
    posed = mod.poses(rest_pts)
    assert len(posed) == model.n_poses
    for i, P in enumerate(posed):
        got = model.full_targets[i] if model.full_targets is not None else model.targets[i]
        np.testing.assert_allclose(got, P, atol=1e-9)
        # Not a trivial pose: the targets move by at least 2 % of the size somewhere.
        assert np.max(np.linalg.norm(P - rest_pts, axis=1)) > 0.02 * model.size
    # The rig applied to the simulation mesh itself (interior included).
    for P in mod.poses(model.mesh.vertices):
        s = principal_stretches(model.mesh.vertices, model.mesh.cells, P)
        assert s.min() > 0.45 and s.max() < 1.8, (s.min(), s.max())


# A coarse run (build + all stages) took 13-20 s on a 2-core machine shared with other jobs,
# 15-31 s when it was busier; those above ~20 s there are slow-marked.
_SLOW_COARSE = ("palmy2d", "wormeye2d", "palmy3d")
# fTetWild gives a different tet mesh on every run (212-362 tets for the coarse bar), so the
# 3D coarse runs use meshes cached from one build(coarse=True) each (regenerate: build a coarse
# model and copy its rest_tets.vtu here); test_coarse_3d_build_meshes_fresh checks that a
# fresh fTetWild build still gives a valid model. On about 3 of 30 fresh coarse bars the
# optimizer's pose was an unstable equilibrium, which the re-simulation rightly flags (see
# test_resimulation_flags_an_unstable_equilibrium, on one of those meshes).
COARSE_TETS = Path(__file__).resolve().parent / "data" / "coarse"


def _build_coarse(name: str, out: Path) -> Path:
    from characterdesign.mesh_io import read_mesh

    cached = COARSE_TETS / f"{name}.vtu"
    tets = read_mesh(cached) if cached.is_file() else None
    kw = {"tets": tets} if tets else {}
    layout = COARSE_TETS / f"{name}_medium.vtu"  # grampolo3d's layout model: another mesh
    if layout.is_file():
        kw["layout_tets"] = read_mesh(layout)
    return _make_model(name).build(out, coarse=True, **kw)


def test_resimulation_flags_an_unstable_equilibrium(tmp_path):
    """On this cached coarse bar (333 tets) the clamps' optimized pose is a saddle of the
    elastic energy: the stiffness of the free vertices has a negative eigenvalue there. The
    forward re-simulation lands on another, lower-energy equilibrium, and the stage's
    ``resim`` says so instead of passing the design."""
    import scipy.sparse.linalg as spla

    from characterdesign.actuators import ClampActuators
    from characterdesign.mesh_io import read_mesh

    tets = read_mesh(COARSE_TETS / "questionmark3d_unstable.vtu")
    model = load_model(_make_model("questionmark3d").build(tmp_path / "qm", coarse=True,
                                                           tets=tets))
    st = design_model(model, stages=["actuation"]).stages[0]
    assert st.result.success, st.result.status
    assert not st.resim["ok"] and st.resim["poses"][0]["converged"], st.resim
    assert st.resim["relative"] > 0.01, st.resim
    clamps = next(t for t in st.terms if isinstance(t, ClampActuators))
    free = np.setdiff1d(np.arange(model.mesh.n_vertices), np.concatenate(clamps.groups))
    dofs = (free[:, None] * 3 + np.arange(3)).ravel()
    K = st.problem.fem.stiffness(st.result.x[0]).tocsc()[dofs][:, dofs]
    lowest = spla.eigsh(K, k=2, sigma=-1e-3, which="LM", return_eigenvectors=False)
    assert lowest.min() < 0, lowest
    # The record says it itself: the optimizer's pose is unstable, with that eigenvalue.
    pose = st.resim["poses"][0]
    assert pose["stable"] is False
    assert pose["lowest_eigenvalue"] == pytest.approx(lowest.min(), rel=1e-5)


@pytest.mark.parametrize("name", ["questionmark3d"])
def test_coarse_3d_build_meshes_fresh(name, tmp_path):
    """Without a cached mesh, build(coarse=True) runs fTetWild and writes a valid model (build
    itself refuses a pose that inverts a tet)."""
    d = _make_model(name).build(tmp_path / name, coarse=True)
    rep = validate_model(d)
    assert rep.ok, rep.problems
    model = load_model(d)
    assert 100 <= model.mesh.n_cells <= 600, model.mesh


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW_COARSE
                                  else n for n in GENERATED])
def test_coarse_character_through_all_its_stages(name, tmp_path):
    """build(coarse=True) writes a small model with the bundled model's keys; the pipeline runs
    every stage the model asks for, and no stage worsens the previous stage's error by more
    than 0.5 % of the model size."""
    import tomllib

    d = _build_coarse(name, tmp_path / name)
    rep = validate_model(d)
    assert rep.ok, rep.problems
    model = load_model(d)
    assert 100 <= model.mesh.n_cells <= 600, model.mesh
    bundled = tomllib.loads((MODELS / name / "model.toml").read_text())
    assert _toml_keys(model.config) == _toml_keys(bundled)
    stages = model.config["stages"]
    run = design_model(model, stages=stages)
    assert len(run.stages) == len(stages)
    tol = 0.005 * model.size
    for prev, cur in zip(run.stages, run.stages[1:]):
        for e0, e1 in zip(prev.errors, cur.errors):
            assert e1["max"] <= e0["max"] + tol, (cur.name, e0, e1)
            assert e1["mean"] <= e0["mean"] + tol, (cur.name, e0, e1)
    assert run.stages[0].result.success, run.stages[0].result.status
    for e in run.errors:
        assert e["mean"] < 0.02 * model.size and e["max"] < 0.06 * model.size, e
    if model.actuator_count is not None:
        lo, hi = model.actuator_count
        from characterdesign.actuators import PinActuators

        pins = next(t for t in run.stages[0].terms if isinstance(t, PinActuators))
        assert lo <= len(pins.rest_positions(model.mesh.vertices)) <= hi
    # design.json's rest points of the actuators are where they act: at the rest shape each
    # pose's pin positions (W x) and string attachments (W(l) x) are the rest values, and a
    # string's rest length is its anchor's distance to its rest attachment.
    from characterdesign.pipeline import _actuators_dict

    X = np.broadcast_to(model.mesh.vertices, (model.n_poses,) + model.mesh.vertices.shape)
    for st in run.stages:
        acts = _actuators_dict(model, st.terms, st.result.values, X)
        if "rest_positions" in acts:
            for p in acts["poses"]:
                np.testing.assert_allclose(p["positions"], acts["rest_positions"], atol=1e-12)
            if "locations" in acts:  # sliding pins: the outline points stage 2 moved
                assert np.shape(acts["locations"]) == np.shape(acts["rest_positions"])
        if "strings" in acts:
            s = acts["strings"]
            for p in s["poses"]:
                np.testing.assert_allclose(p["attachment"], s["rest_attachment"], atol=1e-12)
                np.testing.assert_allclose(p["length"], s["rest_length"], rtol=1e-12)
            np.testing.assert_allclose(
                np.linalg.norm(np.subtract(s["anchors"], s["rest_attachment"]), axis=1),
                s["rest_length"], rtol=1e-12)
    # Every stage's design, re-simulated forward from the rest shape, lands on its poses.
    bad = [(st.name, st.resim["max_distance"]) for st in run.stages if not st.resim["ok"]]
    assert not bad, bad
    if run.final.name == "materials":
        # Stage 3 optimized a fabricable layout: the export has nothing left to relabel.
        from characterdesign.export import manifold_layout

        st3 = run.final.details
        assert np.array_equal(manifold_layout(model.mesh, st3.rho)[0], st3.rho)
        assert np.array_equal(run.final.problem.fixed_rho, st3.rho)
        lm = model.config.get("stage3", {}).get("layout_model")
        if lm:  # grampolo3d: the continuation ran on the layout model's (other) mesh
            sub = load_model(d / lm)
            assert sub.mesh.n_cells != model.mesh.n_cells
            assert st3.layout_mesh["elements"] == sub.mesh.n_cells, st3.layout_mesh
            assert (st3.layout_mesh["transferred"] is None) == (st3.layout_mesh["chosen"]
                                                                == "homogeneous start")
        else:
            assert st3.layout_mesh is None


def test_user_pins_follow_the_targets_from_rest():
    """With ``homotopy_steps = 4`` a user pin layout is solved along blended targets (t = 1/4,
    1/2, 3/4, then the real problem); on bar2d it ends at the optimum of the direct solves
    from the targets and from the pins' equilibrium (the default)."""
    msgs = []
    run = design_model(load_model(MODELS / "bar2d", overrides={"solver.homotopy_steps": 4}),
                       stages=["actuation"], progress=msgs.append)
    steps = [m.split(":")[0] for m in msgs if m.startswith("target homotopy")]
    assert steps == [f"target homotopy t = {t}" for t in ("0.25", "0.50", "0.75")], msgs
    assert not any(m.startswith("equilibrium start") for m in msgs), msgs
    msgs_t, msgs_e = [], []
    targets = design_model(load_model(MODELS / "bar2d", overrides={"solver.start": "targets",
                                                                   "solver.homotopy_steps": 1}),
                           stages=["actuation"], progress=msgs_t.append)
    default = design_model(load_model(MODELS / "bar2d"), stages=["actuation"],
                           progress=msgs_e.append)
    assert not any(m.startswith(("target homotopy", "equilibrium start")) for m in msgs_t)
    assert "equilibrium start: 3 of 3 poses at equilibrium with the pins held at the " \
        "targets" in msgs_e, msgs_e
    a, b, c = run.stages[0].result, targets.stages[0].result, default.stages[0].result
    assert a.success and b.success and c.success
    assert a.distance == pytest.approx(b.distance, rel=1e-6)
    assert c.distance == pytest.approx(b.distance, rel=1e-6)
    with pytest.raises(ModelError, match="homotopy_steps"):
        load_model(MODELS / "bar2d", overrides={"solver.homotopy_steps": 0})
    with pytest.raises(ModelError, match=r"\[solver\].start must be"):
        load_model(MODELS / "bar2d", overrides={"solver.start": "rest"})


@pytest.mark.parametrize("name", ["bar2d", "palmy3d", "questionmark2d"])
def test_equilibrium_start_is_feasible(name, tmp_path):
    """The default start of a user layout: per pose the soft body's equilibrium with the
    actuators held where the targets' extension has them, a fixed base at rest, so the design
    problem starts feasible. Pins get the reactions as forces; clamps the rigid motions fitted
    to the targets' end caps (those are not rigid in questionmark2d's targets). bar2d has full
    targets; coarse palmy3d has surface targets, whose extension moves the base, and a fixed
    base."""
    from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
    from characterdesign.fem import FemModel
    from characterdesign.forward import Loading, simulate
    from characterdesign.pipeline import _equilibrium_start, _initial_positions
    from characterdesign.problem import build_problem

    model = load_model(MODELS / name if name != "palmy3d" else _build_coarse(name, tmp_path / name))
    fem = FemModel(model.mesh, model.soft, model.stiff, unit=model.unit,
                   thickness=model.thickness)
    act = (ClampActuators(model.clamp_groups) if name == "questionmark2d"
           else PinActuators(model.actuator_vertices))
    terms = [act] + ([ClampActuators(model.fixed_groups, fixed=True)]
                     if model.fixed_groups else [])
    assert (name == "palmy3d") == bool(model.fixed_groups)
    x, vals = _equilibrium_start(model, fem, terms)
    X = model.mesh.vertices
    for g in model.fixed_groups:
        assert np.array_equal(x[:, g], np.broadcast_to(X[g], x[:, g].shape))
    prob = build_problem(fem, [TargetDistance(model.targets, model.tracked), *terms],
                         n_poses=model.n_poses, x_init=x, block_init=vals)
    assert prob.max_residual(prob.z0) < 1e-8
    if name == "questionmark2d":
        # The targets' start is not feasible: their caps are not a rigid motion.
        x0 = _initial_positions(model, fem)
        cold = build_problem(fem, [TargetDistance(model.targets, model.tracked), *terms],
                             n_poses=model.n_poses, x_init=x0)
        assert cold.max_residual(cold.z0) > 1e-3
        return
    # Without the reactions (zero pin forces) the same positions are far from feasible.
    zero = build_problem(fem, [TargetDistance(model.targets, model.tracked), *terms],
                         n_poses=model.n_poses, x_init=x,
                         block_init={k: np.zeros_like(a) for k, a in vals.items()})
    assert zero.max_residual(zero.z0) > 1e-3
    if name == "bar2d":  # from rest, as the re-simulation poses the character: the same
        v = model.actuator_vertices
        for i in range(model.n_poses):
            fr = simulate(fem, Loading(prescribed_vertices=v, prescribed_positions=x[i][v]))
            assert np.max(np.linalg.norm(fr.x - x[i], axis=1)) < 1e-6 * model.size


def test_clamp_path_branches_try_the_twist_first():
    """The forward path's clamp motions: the set the twist says first, then (no clamp
    standing still) its complement, then the old order without repeats; with a clamp that
    stands still, no complement."""
    from characterdesign.pipeline import _clamp_path_branches

    def flip(r):
        th = np.linalg.norm(r)
        return r * (1 - 2 * np.pi / th)

    a = np.array([[0.3, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    old = list(_clamp_path_branches([a, b], 3))
    new = list(_clamp_path_branches([a, b], 3, [False, False, True]))
    key = [tuple(np.concatenate([m.ravel() for m in mos])) for mos in new]
    assert len(key) == len(set(key))  # no branch twice
    # Every old branch is still tried; the complement may be a new one.
    assert set(key[2:]) == {tuple(np.concatenate([m.ravel() for m in mos]))
                            for mos in old} - set(key[:2])
    first, second = new[0], new[1]
    assert np.array_equal(first[0], a) and np.allclose(first[1][0, :3], flip(b[0, :3]))
    assert np.allclose(second[0][0, :3], flip(a[0, :3]))
    assert np.allclose(second[0][1, :3], flip(a[1, :3]))
    assert np.array_equal(second[1], b)
    # A clamp standing still (a fixed base): only the suggested set comes first.
    z = np.zeros((1, 6))
    new = list(_clamp_path_branches([z, b], 3, [False, True]))
    assert np.allclose(new[0][1][0, :3], flip(b[0, :3]))
    assert np.array_equal(new[1][1], b)  # then the old order: as optimized
    # 2D, or no flips: the old order.
    assert all(np.array_equal(p[0], q[0]) for p, q in
               zip(_clamp_path_branches([a, b], 3, None), old))


@pytest.mark.parametrize("turn", [0.5, 1.5, -1.5])
def test_clamp_flip_parity_reads_the_twist_of_the_pose(turn):
    """A box twisted about its axis by ``turn`` half turns from a fixed end to a clamped end:
    the fitted rotation vector of the end (|r| <= pi) ends the path R(t r) with the pose's
    twist for half a turn, and for one and a half turns only if turned the other way round."""
    from characterdesign.fem import FemModel
    from characterdesign.materials import get_material
    from characterdesign.pipeline import clamp_flip_parity
    from characterdesign.shapes import box3d
    from scipy.spatial.transform import Rotation

    mesh = box3d(12, 2, 2, size=(12.0, 1.0, 1.0))
    X = mesh.vertices
    fem = FemModel(mesh, get_material("silicone"), get_material("veroclear"))
    angle = turn * np.pi * X[:, 0] / 12.0  # twist grows along x
    c = np.array([0.5, 0.5])
    yz = X[:, 1:] - c
    x = X.copy()
    x[:, 1] = c[0] + np.cos(angle) * yz[:, 0] - np.sin(angle) * yz[:, 1]
    x[:, 2] = c[1] + np.sin(angle) * yz[:, 0] + np.cos(angle) * yz[:, 1]
    fixed = np.flatnonzero(X[:, 0] < 1e-9)
    end = np.flatnonzero(X[:, 0] > 12.0 - 1e-9)
    r_end = Rotation.from_rotvec([turn * np.pi, 0.0, 0.0]).as_rotvec()  # a fit: |r| <= pi
    assert np.linalg.norm(r_end) <= np.pi + 1e-12
    flips = clamp_flip_parity(fem, x, [fixed, end], [np.zeros(3), r_end])
    assert flips == [False, abs(turn) > 1]
    # The non-rotating clamp is the reference in any order.
    assert clamp_flip_parity(fem, x, [end, fixed], [r_end, np.zeros(3)]) == [abs(turn) > 1,
                                                                              False]
    # Without a fixed one the first clamp is the reference, taken as it is: the other end of
    # a box turned rigidly as a whole by the same rotation needs no flip relative to it.
    R = Rotation.from_rotvec(r_end).as_matrix()
    xr = (X - X.mean(axis=0)) @ R.T + X.mean(axis=0)
    assert clamp_flip_parity(fem, xr, [end, fixed], [r_end, r_end]) == [False, False]


def test_default_verbosity_shows_progress_once():
    """The CLI prints the stages' progress; at its default verbosity their INFO records (the
    same text) are not shown again, while warnings and a long solve's notes are."""
    import logging

    from characterdesign.cli import _DefaultView

    def rec(level, name="characterdesign.stages", **extra):
        r = logging.LogRecord(name, level, __file__, 1, "msg", (), None)
        r.__dict__.update(extra)
        return r

    view = _DefaultView()
    assert not view.filter(rec(logging.INFO))
    assert view.filter(rec(logging.WARNING)) and view.filter(rec(logging.ERROR, "ezdxf"))
    assert view.filter(rec(logging.INFO, "characterdesign.solvers.ipopt", progress=True))


def test_validate_lists_stage_table_problems_beside_others(bar):
    _edit(bar, 'name = "ipopt-gn"', 'tol = -1\n[stage3]\nk_soft = "abc"')
    problems = validate_model(bar).problems
    assert any("[solver].tol" in p for p in problems), problems
    assert any("[stage3].k_soft must be a number" in p for p in problems), problems
    # stage 3 also runs the reduced-space baseline
    _edit(bar, 'tol = -1\n[stage3]\nk_soft = "abc"', 'name = "ipopt-gn"\n[stage3]\nsolver = "lbfgsb"')
    assert validate_model(bar).ok


def test_misspelt_meshing_key_is_named_before_tetrahedralizing(tmp_path):
    d = tmp_path / "box3d"
    _write_surface_model(d)
    _edit(d, "edge_length_fac = 0.1", "edge_lenght_fac = 0.1")
    rep = validate_model(d)
    assert any("[meshing]: unknown keys ['edge_lenght_fac']" in p for p in rep.problems)
    assert not (d / "rest_tets.vtu").exists()  # no cache made for the default settings


def test_cli_logging_leaves_a_configured_logging_alone(monkeypatch):
    import logging

    from characterdesign.cli import _setup_logging

    root, pkg = logging.getLogger(), logging.getLogger("characterdesign")
    handler = logging.NullHandler()
    monkeypatch.setattr(root, "handlers", [handler])
    before = pkg.level
    _setup_logging(1)
    assert root.handlers == [handler] and pkg.level == before


def test_validate_notes_what_it_lets_pass(bar, capsys):
    """A pose with two swapped interior vertex pairs passes (below the 10 % refusal) but is
    noted; a mesh 1000x too small for its unit and a plate thicker than the character are
    noted; a top-level key inside a table gets a hint; model.toml's own path names the
    folder."""
    from characterdesign.mesh_io import read_mesh, write_obj

    m = read_mesh(bar / "rest.obj")
    pose = read_mesh(bar / "pose1.obj").vertices.copy()
    pose[[15, 50]] = pose[[50, 15]]  # interior: a swap with boundary vertex 10 is refused
    pose[[60, 120]] = pose[[120, 60]]
    write_obj(bar / "pose1.obj", np.c_[pose, np.zeros(len(pose))], m.cells)
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    notes = [f for f in rep.found if f.startswith("note: pose pose1.obj")]
    assert any("edges are more than 3x longer or shorter" in n for n in notes), rep.found
    assert not any(f.startswith("note: pose pose2") for f in rep.found)
    _edit(bar, 'unit = "mm"', 'unit = "um"')
    rep = validate_model(bar)
    assert any("m large" in f and 'unit = "um"' in f for f in rep.found), rep.found
    _edit(bar, "thickness = 5.0", "thickness = 100.0")
    assert any("thicker" in f for f in validate_model(bar).found)
    assert not any("m large" in f or "thicker" in f for f in validate_model(BAR).found)
    _edit(bar, "[solver]\n", '[solver]\nstages = ["actuation"]\n')
    rep = validate_model(bar)
    assert any("stages: a top-level key; move it above the first [table]" in p
               for p in rep.problems), rep.problems
    assert main(["validate", str(BAR / "model.toml")]) == 2
    assert f"give the model folder (the one that holds model.toml): {BAR}" in capsys.readouterr().out


def test_ctrl_c_while_writing_results_is_reported_not_a_traceback(tmp_path, monkeypatch,
                                                                  capsys):
    import characterdesign.pipeline as pipeline_mod

    def interrupted(run, out, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline_mod, "write_results", interrupted)
    assert main(["-q", "design", str(BAR), "--out", str(tmp_path / "res")]) == 130
    err = capsys.readouterr().err
    assert "interrupted while writing the results" in err and "without recomputing" in err
    assert (tmp_path / "res" / "checkpoints" / "1-actuation.pkl").is_file()


def test_a_results_folder_that_cannot_be_written_is_an_error_not_a_traceback(
        tmp_path, monkeypatch, capsys):
    import characterdesign.pipeline as pipeline_mod

    out = tmp_path / "res"
    denied = out / "fabrication" / "soft.stl"

    def unwritable(run, folder, **kw):
        raise PermissionError(13, "Permission denied", str(denied))

    real = pipeline_mod.write_results
    monkeypatch.setattr(pipeline_mod, "write_results", unwritable)
    assert main(["-q", "design", str(BAR), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"error: writing the results: Permission denied: {denied}" in err, err
    assert "writes the results without recomputing" in err
    assert not (out / "design.json").exists()
    # once it can write, the same command writes the results from the checkpoint
    monkeypatch.setattr(pipeline_mod, "write_results", real)
    assert main(["design", str(BAR), "--out", str(out)]) == 0
    assert "(restored from checkpoint)" in capsys.readouterr().out
    assert (out / "design.json").is_file()


def test_an_unwritable_sub_folder_is_found_before_anything_is_computed(tmp_path, monkeypatch,
                                                                         capsys):
    """An earlier run's fabrication/ that cannot be written: refused up front (exit 2), not
    after the whole computation."""
    import pathlib

    out = tmp_path / "res"
    (out / "fabrication").mkdir(parents=True)
    (out / ".characterdesign-results").touch()
    real_touch = pathlib.Path.touch

    def touch(self, *a, **kw):
        if self.parent.name == "fabrication":
            raise PermissionError(13, "Permission denied", str(self))
        return real_touch(self, *a, **kw)

    monkeypatch.setattr(pathlib.Path, "touch", touch)
    assert main(["-q", "design", str(BAR), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"error: results folder {out}: Permission denied" in err, err
    assert not (out / "checkpoints").exists()  # nothing computed
