"""Off-screen renders of a design (pyvista) and the results report (``report.html``).

Paper style: the rest shape coloured by material (soft blue, stiff grey), simulated poses in
blue over the target poses in red, pins as arrows, strings as lines to their anchors. A fixed
base (``[actuators].fixed_boxes``: vertices held at rest, to be glued or clamped) is drawn as
orange squares. 3D models are viewed with y up from the front (+z), slightly from the right
and above.
"""

from __future__ import annotations

import html
import logging
import os
from pathlib import Path
from urllib.parse import quote

import numpy as np

from .materials import MATERIAL_COLOURS

log = logging.getLogger(__name__)

__all__ = ["actuator_summary", "fixed_base_vertices", "render_design", "write_report"]

SOFT, STIFF = MATERIAL_COLOURS
TARGET = "#d04a4a"
FIXED = "#e69f00"  # the fixed base's vertices (orange squares)


def fixed_base_vertices(run) -> np.ndarray:
    """Sorted rest-mesh vertices of a design's fixed base (its fixed clamps; else the
    model's ``fixed_groups``), empty without one."""
    from .actuators import ClampActuators

    groups = [g for t in run.terms if isinstance(t, ClampActuators) and t.fixed
              for g in t.groups] or list(getattr(run.model, "fixed_groups", []) or [])
    if not groups:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.concatenate([np.asarray(g, dtype=np.int64).ravel() for g in groups]))


def _add_fixed_base(plotter, points) -> None:
    if len(points):
        plotter.add_points(_pad3(points), color=FIXED, point_size=9,
                           render_points_as_spheres=False)  # squares: not a pin


def _grid(mesh, x=None):
    import pyvista as pv

    pts = mesh.vertices if x is None else np.asarray(x)
    if pts.shape[1] == 2:
        pts = np.c_[pts, np.zeros(len(pts))]
    cell_type = pv.CellType.TRIANGLE if mesh.dim == 2 else pv.CellType.TETRA
    k = mesh.cells.shape[1]
    cells = np.hstack([np.full((mesh.n_cells, 1), k), mesh.cells]).ravel()
    return pv.UnstructuredGrid(cells, np.full(mesh.n_cells, cell_type), pts)


def _pad3(a):
    a = np.atleast_2d(np.asarray(a, dtype=float))
    return np.c_[a, np.zeros((len(a), 3 - a.shape[1]))] if a.shape[1] < 3 else a


def _save(plotter, path: Path, dim: int) -> None:
    if dim == 2:
        plotter.view_xy()
    else:  # the bundled 3D characters stand along +y and face +z: a front view from the right
        plotter.view_vector((0.5, 0.35, 1.0), viewup=(0.0, 1.0, 0.0))
    plotter.reset_camera()
    tmp = path.with_name(f".{path.name}.tmp.png")
    plotter.screenshot(str(tmp))
    plotter.close()
    os.replace(tmp, path)


def _headless_window() -> None:
    """Without a display, ask VTK for its EGL render window first (when libEGL is there):
    VTK would try X first and print 'bad X server connection' to the terminal before it falls
    back to EGL. A user's own VTK_DEFAULT_OPENGL_WINDOW is left alone."""
    import ctypes.util

    if (not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")
            and "VTK_DEFAULT_OPENGL_WINDOW" not in os.environ and ctypes.util.find_library("EGL")):
        os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = "vtkEGLRenderWindow"


def _plotter(mesh):
    import pyvista as pv

    _headless_window()
    p = pv.Plotter(off_screen=True, window_size=(900, 700))
    p.set_background("white")
    return p


def render_design(run, out_dir) -> list[Path]:
    """Render the final stage of a DesignRun: ``render_rest.png`` and ``render_<pose>.png``."""
    from .actuators import PinActuators
    from .sliding import SlidingStrings

    out = Path(out_dir)
    m = run.model
    mesh = m.mesh
    rho = run.rho
    files = []
    acts_rest, strings = [], []
    for t in run.terms:
        if isinstance(t, PinActuators):
            acts_rest.append(t.attachment_points(mesh.vertices))
        elif isinstance(t, SlidingStrings):
            strings.append(t)
    p = _plotter(mesh)
    g = _grid(mesh)
    g.cell_data["material"] = rho
    p.add_mesh(g, scalars="material", cmap=[SOFT, STIFF], clim=[0, 1], show_edges=False,
               show_scalar_bar=False)
    if acts_rest:
        p.add_points(_pad3(np.concatenate(acts_rest)), color="black", point_size=12,
                     render_points_as_spheres=True)
    fixed = fixed_base_vertices(run)
    _add_fixed_base(p, mesh.vertices[fixed])
    legend = "soft blue, stiff grey" + ("; black dots: pins" if acts_rest else "") + (
        f"; orange squares: fixed base ({fixed.size} vertices)" if fixed.size else "")
    p.add_text(f"{m.name}: rest shape ({legend})", font_size=10, color="black")
    path = out / "render_rest.png"
    _save(p, path, mesh.dim)
    files.append(path)
    A = m.tracked_matrix()
    for i, name in enumerate(m.pose_names):
        p = _plotter(mesh)
        xi = run.result.x[i]
        p.add_mesh(_grid(mesh, xi), color=SOFT, opacity=0.85)
        p.add_points(_pad3(m.targets[i]), color=TARGET, point_size=5,
                     render_points_as_spheres=True)
        _add_fixed_base(p, xi[fixed])
        for t in run.terms:
            if isinstance(t, PinActuators):
                W = t.weight_matrix(mesh.n_vertices)
                q = t.forces(run.result.values, mesh.n_vertices, m.n_poses, mesh.dim)[i]
                scale = 0.15 * mesh.bbox_size / max(np.linalg.norm(q, axis=1).max(), 1e-30)
                p.add_arrows(_pad3(W @ xi), _pad3(q), mag=scale, color="black")
        for s in strings:
            summ = s.summary(run.result.values, m.n_poses, mesh, run.result.x)
            for a, att in zip(summ["anchors"], summ["poses"][i]["attachment"]):
                import pyvista as pv

                p.add_mesh(pv.Line(_pad3(att)[0], _pad3(a)[0]), color="black", line_width=2)
        err = run.errors[i]
        p.add_text(f"{name}: simulated (blue) vs target (red); max {err['max']:.3g} "
                   f"mean {err['mean']:.3g} {m.unit}", font_size=10, color="black")
        path = out / f"render_{name}.png"
        _save(p, path, mesh.dim)
        files.append(path)
    return files


def actuator_summary(terms, mesh) -> str:
    """The actuators of a design's terms: '5 pins', '5 strings', '2 clamps' (a fixed base is
    not an actuator); 'none' without any. report.html's and the paper tables' column."""
    from .actuators import ClampActuators, PinActuators
    from .sliding import SlidingStrings

    parts = []
    for t in terms:
        if isinstance(t, PinActuators):
            parts.append(f"{t.n_pins(mesh.n_vertices)} pins")
        elif isinstance(t, SlidingStrings):
            parts.append(f"{t.n_strings} strings")
        elif isinstance(t, ClampActuators) and not t.fixed:
            parts.append(f"{len(t.groups)} clamps")
    return ", ".join(parts) or "none"


def write_report(run, out_dir, images: list[Path], fabrication: dict | None = None) -> Path:
    """``report.html``: Table 1 (errors per stage and pose), Table 2 (elements, actuators
    and the fixed base's vertex count, time), the fabrication files (``fabrication``:
    design.json's ``fabrication`` entry, and the fixed base to glue or clamp) and the
    renders."""
    out = Path(out_dir)
    m = run.model
    esc = html.escape
    rows = []
    for st in run.stages:
        cells = "".join(f"<td>{e['max']:.3g} / {e['mean']:.3g}</td>" for e in st.errors)
        rows.append(f"<tr><th>{esc(m.name)} ({esc(st.name)})</th>{cells}<td>{m.size:.4g}</td>"
                    f"</tr>")
    head = "".join(f"<th>{esc(n)}</th>" for n in m.pose_names)
    acts = actuator_summary(run.terms, m.mesh)
    fixed = fixed_base_vertices(run)
    if fixed.size:
        acts += f"; fixed base: {fixed.size} vertices"
    ok = "all stages converged and re-simulated" if run.ok else "NOT all stages verified"
    # The stages' own times (a stage restored from a checkpoint: when it was computed).
    stage_s = sum(st.seconds for st in run.stages)
    restored = [st.name for st in run.stages if st.restored]
    timing = f"stages {stage_s:.1f} s" + (f" ({', '.join(restored)} restored from checkpoints; "
                                          f"this run {run.seconds:.1f} s)" if restored else "")
    if m.gravity is None:
        physics = "static equilibrium, no gravity (as in the paper)"
    else:
        w = run.fem.body_force(run.rho).reshape(-1, run.fem.dim).sum(axis=0)
        physics = (f"static equilibrium under gravity {m.gravity.tolist()} m/s^2 (weight "
                   f"{np.linalg.norm(w):.4g} N)")
    overridden = ("Settings overridden: " + ", ".join(f"{k} = {v!r}"
                                                      for k, v in m.overrides.items())
                  if m.overrides else "The model's own settings")
    fab = ""
    if fabrication is not None:
        measure = "volume" if m.mesh.dim == 3 else "area"
        power = 3 if m.mesh.dim == 3 else 2
        mats = "".join(
            f"<tr><td>{esc(name)}</td><td>{n}</td>"
            f"<td>{fabrication['volumes'][name]:.4g}</td></tr>"
            for name, n in fabrication["element_counts"].items())
        files = "".join(f'<li><a href="{esc(quote(path))}">{esc(name)}</a></li>'
                        for name, path in fabrication["files"].items())
        warn = "".join(f"<li>{esc(w)}</li>" for w in fabrication["warnings"])
        depth = (f" Plate thickness {m.thickness:g} {esc(m.unit)}."
                 if m.mesh.dim == 2 and m.thickness is not None else "")
        stl = "; STL in mm" if m.mesh.dim == 3 else ""
        base = (f" Fixed base: {fixed.size} vertices held at rest (the rest vertices in "
                "[actuators].fixed_boxes; orange in render_rest.png): glue or clamp the "
                "character there." if fixed.size else "")
        fab = (f"<h2>Fabrication</h2><p>Files in fabrication/ (model unit {esc(m.unit)}"
               f"{stl}).{depth}{esc(base)}</p><table><tr><th>material</th><th>elements</th>"
               f"<th>{measure} [{esc(m.unit)}^{power}]</th></tr>{mats}</table><ul>{files}</ul>"
               + (f"<p>Export warnings:</p><ul>{warn}</ul>" if warn else ""))
    imgs = "".join(f'<figure><img src="{esc(quote(p.name))}" width="600"><figcaption>'
                   f"{esc(p.stem)}</figcaption></figure>" for p in images)
    doc = f"""<!doctype html><html><head><meta charset="utf-8"><title>{esc(m.name)}</title>
<style>body{{font-family:sans-serif;margin:2em}}td,th{{border:1px solid #aaa;padding:4px 8px}}
table{{border-collapse:collapse;margin-bottom:1.5em}}figure{{display:inline-block}}</style>
</head><body><h1>{esc(m.name)}</h1><p>{esc(ok)}; {esc(timing)}.</p>
<p>Physics: {esc(physics)}.</p><p>{esc(overridden)}.</p>
<h2>Table 1: max / mean distance to the targets [{esc(m.unit)}]</h2>
<p>Over the tracked points: the rest mesh's boundary vertices (eq. 3's set), or the points of a surface's targets; the paper's Table 1 says vertices.</p>
<table><tr><th>stage</th>{head}<th>size</th></tr>{''.join(rows)}</table>
<h2>Table 2</h2><table><tr><th>elements</th><th>actuators</th><th>time [s]</th></tr>
<tr><td>{m.mesh.n_cells}</td><td>{esc(acts)}</td>
<td>{stage_s:.1f}</td></tr></table>{fab}{imgs}</body></html>"""
    path = out / "report.html"
    tmp = path.with_name(".report.html.tmp")
    tmp.write_text(doc, encoding="utf-8")
    os.replace(tmp, path)
    return path
