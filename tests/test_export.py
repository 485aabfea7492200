"""Fabrication export: per-material shells (3D), polygons (2D), refusal of non-binary layouts."""

import re
import xml.etree.ElementTree as ET
import zipfile

import ezdxf
import igl
import numpy as np
import pytest

from characterdesign.export import (
    ExportError,
    export_fabrication,
    manifold_layout,
    material_shells,
    read_3mf_materials,
    read_3mf_objects,
    read_3mf_parts,
    read_dxf_polylines,
)
from characterdesign.mesh_io import read_mesh, read_surface
from characterdesign.shapes import box3d, grid2d

SVG = "{http://www.w3.org/2000/svg}"


# ---------------------------------------------------------------------- helpers (no fixtures)
def closed_manifold_problems(V, F):
    """Independent check of a triangle surface: [] if closed, manifold and oriented."""
    n = len(V)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    und = np.sort(e, axis=1)
    _, ucount = np.unique(und[:, 0] * n + und[:, 1], return_counts=True)
    _, dcount = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    out = []
    if np.any(ucount != 2):
        out.append(f"{np.count_nonzero(ucount != 2)} edges not used exactly twice")
    if np.any(dcount != 1):
        out.append("inconsistent orientation")
    if not igl.is_vertex_manifold(F).all():
        out.append("non-manifold vertices")
    return out


def signed_volume(V, F):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def shoelace(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def svg_loops(path, group):
    """Loops of every <path> in an SVG group, as (closed?, (p, 2) model coordinates)."""
    root = ET.parse(path).getroot()
    g = next(e for e in root.iter(f"{SVG}g") if e.get("id") == group)
    out = []
    for p in g.iter(f"{SVG}path"):
        assert p.get("fill-rule") == "evenodd"
        for sub in re.findall(r"M([^M]*)", p.get("d")):
            closed = sub.strip().endswith("Z")
            xy = np.array([float(t) for t in sub.replace("L", " ").replace("Z", " ").split()])
            xy = xy.reshape(-1, 2) * [1.0, -1.0]  # the SVG has y flipped
            out.append((closed, xy))
    return out


def no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name]


def cube_checkerboard(mesh):
    """Label 1 on the unit cubes with an odd index sum (cubes meet their like along edges)."""
    c = np.floor(mesh.vertices[mesh.cells].mean(axis=1)).astype(int)
    return (c.sum(axis=1) % 2).astype(float)


@pytest.mark.parametrize("names, message", [
    (("soft", "Soft"), "must differ"),  # one file on a case-insensitive file system
    (("soft\nendsolid soft", "stiff"), "file name"),  # would end the STL solid early
    (("a/b", "stiff"), "file name"),
])
def test_material_names_that_cannot_name_files_are_refused(tmp_path, names, message):
    mesh = box3d(2, 1, 1)
    with pytest.raises(ExportError, match=message):
        export_fabrication(mesh, np.array([0.0, 1.0] * (mesh.n_cells // 2)), tmp_path,
                           material_names=names)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------- 3D
def test_3d_shells_stl_3mf_vtu(tmp_path):
    mesh = box3d(4, 2, 2)  # 4 x 1 x 1
    c = mesh.vertices[mesh.cells].mean(axis=1)
    rho = (c[:, 0] < 2.0).astype(float)
    pins = np.array([[4.0, 0.5, 0.5], [0.0, 0.5, 0.5]])
    names = ("TangoBlack", "VeroClear")
    rep = export_fabrication(mesh, rho, tmp_path, unit="cm", actuator_points=pins,
                             material_names=names)
    assert set(rep.files) == {"TangoBlack.stl", "VeroClear.stl", "design.3mf", "actuators.csv",
                              "layout.vtu"}
    assert rep.relabelled.size == 0 and rep.warnings == ()
    # STL has no unit: the shells are written in millimetres (the coordinates x 10)
    total = mesh.volumes.sum()
    vols = []
    for k, name in enumerate(names):
        V, F = read_surface(rep.files[f"{name}.stl"])
        V = V / 10.0  # mm -> cm
        assert np.abs(V[:, None, :] - mesh.vertices[None]).max(axis=2).min(axis=1).max() < 1e-15
        assert closed_manifold_problems(V, F) == []
        v = signed_volume(V, F)
        assert v > 0  # outward
        assert v == pytest.approx(mesh.volumes[rho == k].sum(), rel=1e-9)
        assert rep.volumes[name] == pytest.approx(v, rel=1e-9)
        vols.append(v)
    assert sum(vols) == pytest.approx(total, rel=1e-9)
    assert rep.element_counts == {names[0]: int((rho == 0).sum()), names[1]: int((rho == 1).sum())}

    # the interface x = 2 is in both shells with opposite orientation
    faces = {}
    for name in names:
        V, F = read_surface(rep.files[f"{name}.stl"])
        V = V / 10.0
        on = np.all(np.isclose(V[F][:, :, 0], 2.0), axis=1)
        faces[name] = {frozenset(map(tuple, V[f])) for f in F[on]}
        normal_x = np.cross(V[F[on, 1]] - V[F[on, 0]], V[F[on, 2]] - V[F[on, 0]])[:, 0]
        assert np.all(normal_x > 0) if name == names[1] else np.all(normal_x < 0)
    assert faces[names[0]] == faces[names[1]] and len(faces[names[0]]) == 8

    # 3MF: two named base materials, one object with a part per material, in centimetres
    assert read_3mf_materials(rep.files["design.3mf"]) == list(names)
    assert [o[0] for o in read_3mf_objects(rep.files["design.3mf"])] == ["design"]
    parts = read_3mf_parts(rep.files["design.3mf"])
    assert [(o[0], o[1]) for o in parts] == [("design", n) for n in names]
    for (_, _, V, F), v in zip(parts, vols):
        assert closed_manifold_problems(V, F) == []
        assert signed_volume(V, F) == pytest.approx(v, rel=1e-6)  # 3MF stores float32
    with zipfile.ZipFile(rep.files["design.3mf"]) as z:
        model_xml = z.read("3D/3dmodel.model").decode()
        config = z.read("Metadata/Slic3r_PE_model.config").decode()
    assert 'unit="centimeter"' in model_xml
    # PrusaSlicer's parts: the triangle ranges of the two materials, extruders 1 and 2
    n0 = len(parts[0][3])
    assert f'firstid="0" lastid="{n0 - 1}"' in config
    assert f'firstid="{n0}" lastid="{n0 + len(parts[1][3]) - 1}"' in config
    assert config.count('key="extruder" value="1"') == 1 and 'value="TangoBlack"' in config

    back = read_mesh(rep.files["layout.vtu"])
    assert np.array_equal(back.cells, mesh.cells)
    import pyvista as pv

    assert np.array_equal(pv.read(rep.files["layout.vtu"]).cell_data["material"], rho)
    lines = rep.files["actuators.csv"].read_text().splitlines()
    assert lines == ["index,x_cm,y_cm,z_cm", "0,4.0,0.5,0.5", "1,0.0,0.5,0.5"]  # model unit
    assert no_temp_files(tmp_path) == []


def test_3d_edge_contacts_are_relabelled(tmp_path):
    mesh = box3d(4, 2, 2, size=(4.0, 2.0, 2.0))
    rho = cube_checkerboard(mesh)
    shells = material_shells(mesh, rho)
    assert any(closed_manifold_problems(*s) for s in shells)  # the layout itself is pinched

    with pytest.raises(ExportError, match=r"non-manifold edges: edge \(\d+, \d+\) at") as exc:
        export_fabrication(mesh, rho, tmp_path / "strict", fix_labels=False)
    assert "non-manifold vertices" in str(exc.value) and "fix_labels=True" in str(exc.value)
    assert not (tmp_path / "strict").exists()

    rep = export_fabrication(mesh, rho, tmp_path / "fixed")
    assert rep.relabelled.size > 0
    assert np.array_equal(rep.relabelled, np.flatnonzero(rep.material != rho))
    assert any("relabelled" in w for w in rep.warnings)
    total = 0.0
    for name in ("soft", "stiff"):
        V, F = read_surface(rep.files[f"{name}.stl"])
        assert closed_manifold_problems(V, F) == []
        assert signed_volume(V, F) > 0
        total += signed_volume(V, F)
    assert total == pytest.approx(mesh.volumes.sum(), rel=1e-9)


def test_3d_two_cubes_sharing_an_edge_need_few_flips(tmp_path):
    mesh = box3d(2, 2, 1, size=(2.0, 2.0, 1.0))
    c = mesh.vertices[mesh.cells].mean(axis=1)
    rho = (((c[:, 0] < 1) & (c[:, 1] < 1)) | ((c[:, 0] > 1) & (c[:, 1] > 1))).astype(float)
    labels, flipped = manifold_layout(mesh, rho)
    assert 0 < flipped.size <= 4
    for s in material_shells(mesh, labels):
        assert closed_manifold_problems(*s) == []


def test_3d_random_layout_becomes_manifold():
    mesh = box3d(4, 3, 3, size=(4.0, 3.0, 3.0))
    rho = (np.random.default_rng(7).random(mesh.n_cells) < 0.35).astype(float)
    labels, flipped = manifold_layout(mesh, rho)
    assert np.array_equal(flipped, np.flatnonzero(labels != rho))
    vol = 0.0
    for s in material_shells(mesh, labels):
        if s is not None:
            assert closed_manifold_problems(*s) == []
            vol += signed_volume(*s)
    assert vol == pytest.approx(mesh.volumes.sum(), rel=1e-9)


def test_3d_empty_material_has_no_shell(tmp_path):
    mesh = box3d(2, 1, 1)
    rep = export_fabrication(mesh, np.zeros(mesh.n_cells), tmp_path,
                             actuator_points=[[0.5, 0.5, 0.5], [9.0, 0.0, 0.0]])
    assert "stiff.stl" not in rep.files and "soft.stl" in rep.files
    assert any("'stiff' has no elements" in w for w in rep.warnings)
    assert any("actuator points 1 lie outside the character, by up to 5 mm" in w
               for w in rep.warnings)  # the box ends at x = 4
    assert [o[1] for o in read_3mf_parts(rep.files["design.3mf"])] == ["soft"]
    assert read_3mf_materials(rep.files["design.3mf"]) == ["soft", "stiff"]


# ---------------------------------------------------------------------- 2D
def ring_with_island(mesh):
    c = mesh.vertices[mesh.cells].mean(axis=1)
    x, y = c[:, 0], c[:, 1]

    def box(a, b):
        return (x > a) & (x < b) & (y > a) & (y < b)

    return ((box(2, 10) & ~box(4, 8)) | box(5, 7)).astype(float)


@pytest.mark.parametrize("unit, insunits, svg_unit", [("mm", 4, "mm"), ("in", 1, "in")])
def test_2d_polygons_svg_dxf(tmp_path, unit, insunits, svg_unit):
    mesh = grid2d(12, 12, 12.0, 12.0)
    rho = ring_with_island(mesh)
    pins = np.array([[1.0, 1.0], [11.0, 6.0]])
    rep = export_fabrication(mesh, rho, tmp_path, unit=unit, actuator_points=pins,
                             thickness=3.5)
    assert set(rep.files) == {"stiff_regions.svg", "stiff_regions.dxf", "outline.svg",
                              "outline.dxf", "actuators.csv", "layout.vtu"}
    # the mould's drawing: the outline and the pin holes, no stiff layer; its depth stated
    assert read_dxf_polylines(rep.files["outline.dxf"], "STIFF") == []
    assert [shoelace(p) for p in read_dxf_polylines(rep.files["outline.dxf"], "OUTLINE")] \
        == pytest.approx([144.0], rel=1e-12)
    assert len(ezdxf.readfile(rep.files["outline.dxf"]).modelspace().query("CIRCLE")) == 2
    osvg = rep.files["outline.svg"].read_text()
    assert 'id="stiff"' not in osvg and f"plate thickness 3.5 {unit}" in osvg
    assert [shoelace(p) for _, p in svg_loops(rep.files["outline.svg"], "outline")] \
        == pytest.approx([144.0], rel=1e-12)
    stiff_area = mesh.volumes[rho == 1].sum()
    assert rep.volumes["stiff"] == pytest.approx(stiff_area, rel=1e-12)

    # DXF: closed polylines; outer loops CCW, holes CW; area = outer - holes
    doc = ezdxf.readfile(rep.files["stiff_regions.dxf"])
    assert doc.header["$INSUNITS"] == insunits
    assert all(e.closed for e in doc.modelspace().query("LWPOLYLINE"))
    loops = read_dxf_polylines(rep.files["stiff_regions.dxf"], "STIFF")
    areas = sorted(shoelace(p) for p in loops)
    assert len(loops) == 3 and areas[0] < 0 < areas[1]  # ring outer, ring hole, island
    assert sum(areas) == pytest.approx(stiff_area, rel=1e-9)
    outline = read_dxf_polylines(rep.files["stiff_regions.dxf"], "OUTLINE")
    assert len(outline) == 1 and shoelace(outline[0]) == pytest.approx(144.0, rel=1e-12)
    circles = doc.modelspace().query('CIRCLE[layer=="PINS"]')
    assert len(circles) == 2
    for e, p in zip(circles, pins):
        assert np.allclose([e.dxf.center.x, e.dxf.center.y], p)
        assert e.dxf.radius == pytest.approx(0.01 * mesh.bbox_size)  # diameter 0.02 x size

    # SVG: the same loops, y flipped back; outline and pins in their own groups
    root = ET.parse(rep.files["stiff_regions.svg"]).getroot()
    assert root.get("width").endswith(svg_unit)
    x0, y0, w, h = map(float, root.get("viewBox").split())
    assert x0 < 0 and y0 < -12.0 and w > 12.0 and h > 12.0  # model units, y flipped
    sloops = svg_loops(rep.files["stiff_regions.svg"], "stiff")
    assert len(sloops) == 3 and all(closed for closed, _ in sloops)
    assert sum(shoelace(p) for _, p in sloops) == pytest.approx(stiff_area, rel=1e-9)
    oloops = svg_loops(rep.files["stiff_regions.svg"], "outline")
    assert len(oloops) == 1 and shoelace(oloops[0][1]) == pytest.approx(144.0, rel=1e-12)
    pins_g = next(e for e in root.iter(f"{SVG}g") if e.get("id") == "pins")
    cs = [(float(c.get("cx")), -float(c.get("cy"))) for c in pins_g.iter(f"{SVG}circle")]
    assert np.allclose(cs, pins)
    assert no_temp_files(tmp_path) == []


def test_2d_regions_touching_at_a_vertex(tmp_path):
    mesh = grid2d(6, 6, 6.0, 6.0)
    c = mesh.vertices[mesh.cells].mean(axis=1)
    x, y = c[:, 0], c[:, 1]
    rho = (((x < 2) & (y < 2)) | ((x > 2) & (x < 4) & (y > 2) & (y < 4))).astype(float)

    kept = export_fabrication(mesh, rho, tmp_path / "kept", fix_labels=False)
    assert kept.relabelled.size == 0
    assert any("pinch vertex" in w and "vertex 16 at (2, 2)" in w for w in kept.warnings)
    loops = read_dxf_polylines(kept.files["stiff_regions.dxf"], "STIFF")
    assert sorted(shoelace(p) for p in loops) == pytest.approx([4.0, 4.0])  # split at (2, 2)

    fixed = export_fabrication(mesh, rho, tmp_path / "fixed")
    assert fixed.relabelled.size == 1
    loops = read_dxf_polylines(fixed.files["stiff_regions.dxf"], "STIFF")
    assert len(loops) == 1
    assert shoelace(loops[0]) == pytest.approx(fixed.volumes["stiff"], rel=1e-9)


# ---------------------------------------------------------------------- refusals, atomicity
def test_non_binary_layout_is_refused_and_nothing_written(tmp_path):
    mesh = grid2d(4, 2)
    rho = np.zeros(mesh.n_cells)
    rho[[1, 5]] = 0.5
    rho[3] = np.nan
    with pytest.raises(ExportError, match=r"not binary: 3 of 16 elements .*1 NaN"):
        export_fabrication(mesh, rho, tmp_path)
    near = np.zeros(mesh.n_cells)
    near[2] = 0.9999999
    with pytest.raises(ExportError, match=r"values 0\.9999999\)"):  # not '1'
        export_fabrication(mesh, near, tmp_path)
    with pytest.raises(ExportError, match="one value per element"):
        export_fabrication(mesh, np.zeros(mesh.n_cells - 1), tmp_path / "sub")
    mesh3 = box3d(2, 1, 1)
    with pytest.raises(ExportError, match="1 of 12 elements"):
        export_fabrication(mesh3, np.r_[np.ones(11), 0.999], tmp_path / "sub")
    assert list(tmp_path.iterdir()) == []


def test_writes_are_atomic(tmp_path, monkeypatch):
    mesh = grid2d(4, 2)
    rho = np.zeros(mesh.n_cells)
    rho[:4] = 1
    first = export_fabrication(mesh, rho, tmp_path)
    before = first.files["stiff_regions.dxf"].read_bytes()

    def broken_saveas(self, filename, *args, **kwargs):
        with open(filename, "w") as fh:
            fh.write("0\nSECTION\n")  # a partial file, then a crash
        raise OSError("disk full")

    svg_before = first.files["stiff_regions.svg"].read_bytes()
    monkeypatch.setattr(ezdxf.document.Drawing, "saveas", broken_saveas)
    with pytest.raises(OSError, match="disk full"):
        export_fabrication(mesh, 1 - rho, tmp_path)
    assert first.files["stiff_regions.dxf"].read_bytes() == before  # old file intact
    # ... and so is the SVG written before the DXF failed: no mix of two layouts
    assert first.files["stiff_regions.svg"].read_bytes() == svg_before
    assert no_temp_files(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(first.files)


def test_2d_points_outside_are_named_with_their_distance(tmp_path):
    """A pin 0.25 above the top edge and one 0.5 right of the right edge: both named, with the
    largest distance to the outline; a point inside is not."""
    mesh = grid2d(4, 2, 8.0, 4.0)
    rho = np.zeros(mesh.n_cells)
    rho[:4] = 1
    rep = export_fabrication(mesh, rho, tmp_path,
                             actuator_points=[[4.0, 4.25], [8.5, 2.0], [1.0, 1.0]])
    msg = [w for w in rep.warnings if "outside" in w]
    assert len(msg) == 1 and msg[0].startswith(
        "actuator points 0, 1 lie outside the character, by up to 0.5 mm"), msg
    # within half the pin hole's radius of the outline (here 1.0 / 4): no warning
    rep = export_fabrication(mesh, rho, tmp_path, pin_hole_diameter=1.0,
                             actuator_points=[[4.0, 4.25], [1.0, 1.0]])
    assert not [w for w in rep.warnings if "outside" in w], rep.warnings
    rep = export_fabrication(mesh, rho, tmp_path, pin_hole_diameter=0.9,
                             actuator_points=[[4.0, 4.25], [1.0, 1.0]])
    assert [w for w in rep.warnings if "outside" in w]


def test_fabrication_gets_the_pins_and_the_strings_attachment_points():
    from characterdesign.actuators import ClampActuators, PinActuators
    from characterdesign.pipeline import actuator_points
    from characterdesign.sliding import SlidingStrings

    mesh = grid2d(4, 2, 4.0, 2.0)
    pins = PinActuators(vertices=[0, 3])
    strings = SlidingStrings([[1.0, 2.0], [3.0, 2.0]], [[1.0, 9.0], [3.0, 9.0]], np.zeros((1, 2)),
                             centre=[2.0, 1.0], radius=8.0)
    from characterdesign.sliding import kernel_weights

    P = actuator_points([pins, ClampActuators([np.array([4])], fixed=True), strings], mesh)
    # The strings are tied where they act: eq. 10's kernel points W(l) X, not the points l
    # (toureiffel2d: up to 3.9 mm apart, l outside the outline).
    tied = []
    for loc in strings.locations:
        idx, w = kernel_weights(mesh, loc, strings.pins.h)
        tied.append(w @ mesh.vertices[idx])
    np.testing.assert_allclose(P, np.vstack([mesh.vertices[[0, 3]], tied]), atol=1e-14)
    assert np.abs(P[2:] - strings.locations).max() > 1e-3  # this case tells them apart
    assert actuator_points([ClampActuators([np.array([4])])], mesh) is None


def test_design_json_has_no_nan():
    import json

    from characterdesign.pipeline import design_json

    text = design_json({"resimulation": {"max_distance": float("nan"), "ok": False},
                        "errors": [1.5, float("inf")]})
    assert json.loads(text) == {"resimulation": {"max_distance": None, "ok": False},
                                "errors": [1.5, None]}
    assert "NaN" not in text and "Infinity" not in text



def test_files_of_an_earlier_export_are_named(tmp_path):
    """An export into a folder that holds another layout's files (other material names, an
    actuators.csv this export does not write) names each of them in its warnings."""
    mesh = grid2d(6, 2, 6.0, 2.0)
    c = mesh.vertices[mesh.cells].mean(axis=1)
    rho = (c[:, 0] > 3.0).astype(float)
    export_fabrication(mesh, rho, tmp_path, material_names=("rubber", "plastic"),
                       actuator_points=np.array([[0.0, 1.0]]))
    rep = export_fabrication(mesh, rho, tmp_path, material_names=("soft", "stiff"))
    stale = sorted(w.split(" is left")[0].rsplit("/", 1)[1] for w in rep.warnings
                   if "earlier export" in w)
    assert stale == ["actuators.csv", "plastic_regions.dxf", "plastic_regions.svg"], rep.warnings


def test_a_fixed_base_is_listed_in_the_fabrication_files(tmp_path):
    """A fixed base (the rest vertices held at rest, to be glued or clamped): fixed_base.csv
    lists its vertices with their rest positions, the SVG drawings' description says
    "fixed base: N vertices", the report keeps them; nothing is drawn (a cutter would cut
    it). Without one there is no fixed_base.csv."""
    import csv

    mesh = grid2d(4, 2, 8.0, 4.0)
    base = np.flatnonzero(mesh.vertices[:, 1] == 0.0)  # the bottom row
    rep = export_fabrication(mesh, np.zeros(mesh.n_cells), tmp_path / "a", unit="mm",
                             fixed_vertices=base[::-1])
    assert rep.fixed_vertices.tolist() == base.tolist()
    rows = list(csv.reader(rep.files["fixed_base.csv"].open()))
    assert rows[0] == ["vertex", "x_mm", "y_mm"]
    assert [int(r[0]) for r in rows[1:]] == base.tolist()
    np.testing.assert_array_equal(np.array([r[1:] for r in rows[1:]], dtype=float),
                                  mesh.vertices[base])
    svg = rep.files["outline.svg"].read_text()
    assert f"fixed base: {base.size} vertices held at rest (fixed_base.csv)" in svg
    assert svg.count("<circle") == 0
    rep = export_fabrication(mesh, np.zeros(mesh.n_cells), tmp_path / "b")
    assert "fixed_base.csv" not in rep.files and rep.fixed_vertices.size == 0
    assert "fixed base" not in rep.files["outline.svg"].read_text()
    with pytest.raises(ExportError, match=r"fixed_vertices 99 are outside \[0, 14\]"):
        export_fabrication(mesh, np.zeros(mesh.n_cells), tmp_path / "c", fixed_vertices=[99])
