"""A user's own character: what validate refuses or notes in model folders (pieces held by
nothing, misplaced targets, extreme strain, boxes and counts written the wrong way), and how
the results show a fixed base."""

import json
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import edit_model_toml

from characterdesign.cli import main
from characterdesign.io import ModelError, load_model, validate_model
from characterdesign.mesh_io import read_mesh, read_points, write_obj

BAR = Path(__file__).resolve().parents[1] / "models" / "bar2d"
POSES = ("pose1.obj", "pose2.obj", "pose3.obj")
PINS = "vertices = [564, 277, 339, 48]"


_edit = edit_model_toml


def _xyz(P: np.ndarray) -> np.ndarray:
    return np.c_[P, np.zeros(len(P))]


def _write_pose(d: Path, name: str, P: np.ndarray) -> None:
    write_obj(d / name, _xyz(P), read_mesh(d / "rest.obj").cells)


def _second_piece(d: Path, shift=(200.0, 0.0)) -> int:
    """A copy of the bar beside it, sharing no vertex, in the rest mesh and every pose;
    returns the first vertex of the copy."""
    m = read_mesh(d / "rest.obj")
    n = m.n_vertices
    cells = np.r_[m.cells, m.cells + n]
    write_obj(d / "rest.obj", _xyz(np.r_[m.vertices, m.vertices + shift]), cells)
    for name in POSES:
        P = read_points(d / name, dim=2)
        write_obj(d / name, _xyz(np.r_[P, P + shift]), cells)
    return n


# ---------------------------------------------------------------------- pieces
def test_a_piece_held_by_nothing_is_refused_for_a_user_layout(bar):
    """Two bars sharing no vertex, the 4 pins on the first: the second would float free (the
    re-simulation fails without a hint). Refused, naming the piece; a pin or a fixed base on
    it makes the model valid."""
    n = _second_piece(bar)
    rep = validate_model(bar)
    msg = [p for p in rep.problems if "separate pieces" in p]
    assert len(msg) == 1, rep.problems
    assert msg[0].startswith("the rest mesh is in 2 separate pieces (no vertex in common); "
                             f"piece 2 (1143 elements, vertices e.g. [{n}, {n + 1}, ")
    assert "around [240.0, 5.0]) is held by no actuator or fixed base" in msg[0]
    with pytest.raises(ModelError, match="piece 2 .* is held by no actuator or fixed base"):
        load_model(bar)
    _edit(bar, PINS, f"vertices = [564, 277, 339, 48, {564 + n}]")
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    assert "the rest mesh is in 2 separate pieces (no vertex in common); each is held by an " \
           "actuator or the fixed base" in rep.found
    _edit(bar, f"vertices = [564, 277, 339, 48, {564 + n}]",
          f"{PINS}\nfixed_boxes = [[199.9, -0.1, 200.1, 10.1]]")
    assert validate_model(bar).ok, validate_model(bar).problems


def test_pieces_of_a_count_model_are_noted(bar):
    """With a count range stage 1 chooses the actuators: a piece without a fixed base is a
    note (every piece needs an actuator), not a refusal."""
    _second_piece(bar)
    _edit(bar, PINS, "count = [3, 5]")
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    assert any(f.startswith("note: the rest mesh is in 2 separate pieces") and
               "every piece needs an actuator" in f and "piece 2 (1143 elements" in f
               for f in rep.found), rep.found
    assert not any("separate pieces" in f for f in validate_model(BAR).found)


# ---------------------------------------------------------------------- poses
def test_boundary_vertices_out_of_place_are_refused_interior_ones_noted(bar):
    """The boundary vertices are the targets: one swapped with an interior vertex (10 and 50,
    9 mm apart), or two neighbours on the outline swapped (79, 80: no edge stretched, their
    elements inverted), is refused naming them; a swap of two interior vertices (15 and 50)
    only starts the solves elsewhere and is noted."""
    P0 = read_points(BAR / "pose1.obj", dim=2)
    for (a, b), named, what in [((10, 50), "[10]", "edges at them are more than 3x longer"),
                                ((79, 80), "[79, 80]", "1 element at them is inverted")]:
        P = P0.copy()
        P[[a, b]] = P[[b, a]]
        _write_pose(bar, "pose1.obj", P)
        rep = validate_model(bar)
        assert len(rep.problems) == 1, rep.problems
        assert rep.problems[0].startswith(f"pose pose1.obj: boundary vertices {named}, which "
                                          "are targets, are out of place: ")
        assert what in rep.problems[0]
    P = P0.copy()
    P[[15, 50]] = P[[50, 15]]
    _write_pose(bar, "pose1.obj", P)
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    assert any(f.startswith("note: pose pose1.obj:") and "swapped vertices or extreme strain"
               in f for f in rep.found), rep.found


def test_each_pose_states_its_principal_stretches(bar):
    """The bundled poses are within [0.6, 1.6] (a fact, no note); a bar whose right quarter is
    squashed to 0.4 of its length (a collapsing joint: no edge 3x shorter, nothing inverted)
    is noted as extreme local strain."""
    rep = validate_model(BAR)
    assert "pose pose1.obj: principal stretches 0.928 to 1.07" in rep.found
    X = read_mesh(bar / "rest.obj").vertices
    P = X.copy()
    right = X[:, 0] > 60.0
    P[right, 0] = 60.0 + 0.4 * (X[right, 0] - 60.0)
    _write_pose(bar, "pose2.obj", P)
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    note = [f for f in rep.found if f.startswith("note: pose pose2.obj")]
    assert len(note) == 1, rep.found
    assert re.match(r"note: pose pose2\.obj: principal stretches 0\.4 to 1\.\d+, outside "
                    r"\[0\.6, 1\.6\] in \d+ of 1143 elements .*: extreme local strain \(a rig "
                    r"joint collapsing\?\)", note[0]), note


def test_a_2d_pose_outside_z0_is_named_as_such(bar):
    P = read_points(bar / "pose1.obj", dim=2)
    write_obj(bar / "pose1.obj", np.c_[P, np.full(len(P), 0.5)])
    rep = validate_model(bar)
    assert rep.problems == ["pose pose1.obj: not in the plane z = 0 of the 2D rest mesh: "
                            "vertex 0 has z = 0.5 (638 of 638 vertices off it, max |z| 0.5); "
                            "set z = 0"]


def test_pose_faces_that_differ_from_the_rest_mesh_are_noted(bar):
    """Only a pose file's vertex positions are read: other faces get one note; the same
    triangles (as the bundled poses have) or none get no note."""
    P = read_points(bar / "pose1.obj", dim=2)
    cells = read_mesh(bar / "rest.obj").cells
    write_obj(bar / "pose1.obj", _xyz(P), cells[::-1][:50])
    write_obj(bar / "pose2.obj", _xyz(read_points(bar / "pose2.obj", dim=2)), cells[:, [1, 2, 0]])
    write_obj(bar / "pose3.obj", _xyz(read_points(bar / "pose3.obj", dim=2)))
    rep = validate_model(bar)
    assert rep.ok, rep.problems
    notes = [f for f in rep.found if "faces in pose files are ignored" in f]
    assert notes == ["note: pose files ['pose1.obj'] have other faces than the rest mesh: "
                     "faces in pose files are ignored; only vertex positions are read (in the "
                     "rest mesh's order)"]
    assert not any("faces in pose files" in f for f in validate_model(BAR).found)


# ---------------------------------------------------------------------- rest mesh, boxes, count
def test_a_clockwise_rest_mesh_is_named_once(bar):
    m = read_mesh(bar / "rest.obj")
    write_obj(bar / "rest.obj", _xyz(m.vertices), m.cells[:, ::-1])
    rep = validate_model(bar)
    path = bar / "rest.obj"
    assert rep.problems == [f"rest mesh {path}: every triangle is clockwise: reverse each "
                            "face's vertex order"]


@pytest.mark.parametrize("old, new, message", [
    ('kind = "pin"', 'kind = "pin"\nfixed_boxes = [[0.5, 10.5, -0.5, -0.5]]',
     "[actuators].fixed_boxes[0] = [0.5, 10.5, -0.5, -0.5]: min > max (xmin 0.5 > xmax -0.5, "
     "ymin 10.5 > ymax -0.5); a box is [xmin, ymin, xmax, ymax]"),
    (f'kind = "pin"\n{PINS}', 'kind = "clamp"\nboxes = [[10, 0, 0, 10]]',
     "[actuators].boxes[0] = [10, 0, 0, 10]: min > max (xmin 10 > xmax 0); a box is "
     "[xmin, ymin, xmax, ymax]"),
    (PINS, "count = 4", "[actuators].count must be [min, max] with 1 <= min <= max, got 4: for "
                        "exactly 4 actuators write count = [4, 4]"),
    (PINS, "count = [5, 3]", "got [5, 3]: min first, count = [3, 5]"),
])
def test_boxes_and_counts_written_the_wrong_way_say_the_right_way(bar, old, new, message):
    _edit(bar, old, new)
    rep = validate_model(bar)
    assert any(message in p for p in rep.problems), rep.problems


def test_a_reversed_3d_box_gives_the_3d_order():
    from characterdesign.io import _clamp_groups
    from characterdesign.shapes import box3d

    problems = []
    _clamp_groups({"boxes": [[0, 0, 1, 1, 1, 0]]}, box3d(2, 2, 2), problems)
    assert problems == ["[actuators].boxes[0] = [0, 0, 1, 1, 1, 0]: min > max (zmin 1 > zmax "
                        "0); a box is [xmin, ymin, zmin, xmax, ymax, zmax]"]


# ---------------------------------------------------------------------- results
def test_report_and_render_show_the_fixed_base(bar, tmp_path):
    """bar2d with its left end (7 vertices, at rest in every pose) held instead of its pin
    there: render_rest.png shows the base in its own colour, report.html's Table 2 and
    fabrication notes list "fixed base: 7 vertices"."""
    from characterdesign.pipeline import design_model, write_results
    from characterdesign.viz import FIXED, fixed_base_vertices

    _edit(bar, PINS, "vertices = [277, 339, 48]\nfixed_boxes = [[-0.1, -0.1, 0.1, 10.1]]")
    model = load_model(bar)
    run = design_model(model)
    assert fixed_base_vertices(run).tolist() == sorted(np.concatenate(model.fixed_groups))
    out = tmp_path / "res"
    write_results(run, out)
    report = (out / "report.html").read_text(encoding="utf-8")
    assert "<td>3 pins; fixed base: 7 vertices</td>" in report
    assert "Fixed base: 7 vertices held at rest" in report
    fixed = sorted(np.concatenate(model.fixed_groups).tolist())
    d = json.loads((out / "design.json").read_text(encoding="utf-8"))
    assert d["fabrication"]["fixed_base_vertices"] == fixed
    rows = (out / "fabrication" / "fixed_base.csv").read_text().splitlines()
    assert rows[0].startswith("vertex,x_mm") and len(rows) == 1 + len(fixed)
    import matplotlib.image as mpimg

    img = (mpimg.imread(out / "render_rest.png")[..., :3] * 255).round()
    rgb = np.array([int(FIXED[k:k + 2], 16) for k in (1, 3, 5)])
    assert np.count_nonzero(np.all(np.abs(img - rgb) <= 40, axis=-1)) > 20


def _stage(name, resim_ok, success=True):
    result = SimpleNamespace(success=success, summary=lambda: "ipopt-gn: converged")
    return SimpleNamespace(name=name, result=result, restored=False, build_seconds=0.1,
                           seconds=1.0, details=None, errors=[{"max": 1.0, "mean": 0.5}] * 3,
                           resim={"ok": resim_ok, "max_distance": 0.0 if resim_ok else 10.7,
                                  "relative": 0.0 if resim_ok else 0.067})


def test_design_says_when_only_an_earlier_stage_failed(tmp_path, monkeypatch, capsys):
    """Exit status 1 when any stage failed; one line says so when the final stage (whose
    design is written) re-simulated fine and only an earlier one failed (the reviewer's
    two-piece bar: user_layout 10.7 mm off, locations fine); no such line when the final
    stage failed too, or when every stage is fine."""
    import characterdesign.pipeline as pipeline

    for earlier_ok, final_ok, line in [
        (False, True, "exit status 1: the earlier stage user_layout failed its "
                      "re-simulation, but the final stage (locations) converged and "
                      "re-simulated fine: its design is the one written"),
        (False, False, None),
        (True, True, None),
    ]:
        stages = [_stage("user_layout", earlier_ok), _stage("locations", final_ok)]
        run = SimpleNamespace(stages=stages, seconds=2.0,
                              ok=all(s.result.success and s.resim["ok"] for s in stages))
        monkeypatch.setattr(pipeline, "design_model", lambda *a, r=run, **k: r)
        monkeypatch.setattr(pipeline, "write_results", lambda *a, **k: None)
        code = main(["-q", "design", str(BAR), "--out", str(tmp_path / "res"),
                     "--stages", "actuation,locations"])
        assert code == (0 if run.ok else 1)
        last = capsys.readouterr().out.strip().splitlines()[-1]
        assert last == line if line else last.startswith("total 2.0 s; results written to")
