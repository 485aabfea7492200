"""Model folders: validation of good and bad models, the design command end to end."""

import shutil
from pathlib import Path

import numpy as np
import pytest

from characterdesign.cli import main
from characterdesign.io import ModelError, load_model, validate_model
from characterdesign.pipeline import design_model

BAR = Path(__file__).resolve().parents[1] / "models" / "bar2d"


@pytest.fixture
def bar(tmp_path):
    d = tmp_path / "bar2d"
    shutil.copytree(BAR, d)
    return d


def _edit(d: Path, old: str, new: str) -> None:
    p = d / "model.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))


def test_bundled_model_is_valid():
    rep = validate_model(BAR)
    assert rep.ok, rep.problems
    assert main(["validate", str(BAR)]) == 0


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
])
def test_bad_models_give_clear_errors(bar, tmp_path, breakage, message):
    breakage(bar)
    rep = validate_model(bar)
    assert not rep.ok
    assert any(message in p for p in rep.problems), rep.problems
    with pytest.raises(ModelError, match=message):
        load_model(bar)
    out = tmp_path / "out"
    assert main(["design", str(bar), "--out", str(out)]) == 2
    assert not out.exists()  # nothing written for an invalid model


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
    size = d["size"]
    for e in stage["errors"]:
        assert e["mean"] < 0.01 * size and e["max"] < 0.03 * size
    assert (out / "poses.vtu").is_file()
    for name in ("render_rest.png", "render_pose1.png", "render_pose3.png"):
        assert (out / name).stat().st_size > 5000  # a picture, not an empty frame
    report = (out / "report.html").read_text()
    assert "Table 1" in report and "pose3" in report and "render_rest.png" in report
    assert not list(out.glob(".*tmp*"))


def test_ipopt_and_alm_agree_on_bar2d():
    model = load_model(BAR)
    a = design_model(model, solver="ipopt-gn")
    b = design_model(model, solver="alm", tol=1e-7, constr_tol=1e-10)
    assert a.result.success and b.result.success
    assert b.result.objective == pytest.approx(a.result.objective, rel=1e-6)
    assert np.isclose(a.errors[0]["max"], b.errors[0]["max"], rtol=1e-3)


def test_simulate_command_holds_pins_at_targets(capsys):
    assert main(["-q", "simulate", str(BAR)]) == 0
    out = capsys.readouterr().out
    assert out.count("Newton iterations") == 3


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
    """Stage 1 picks 5 string places, stage 2 makes them strings to the ring; the servo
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
    for e in d["stages"][-1]["errors"]:
        assert e["mean"] <= 0.005 * d["size"] and e["max"] <= 0.03 * d["size"]
    assert d["stages"][-1]["resimulation"]["ok"]
    from characterdesign.hardware.design import load_string_design

    design = load_string_design(out)
    assert design.count == 5 and len(design.poses) == 5
