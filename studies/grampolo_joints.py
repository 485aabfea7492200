"""Where stage 3 puts soft material on grampolo3d (issue #7; the paper, section 5: "putting soft
material at joint locations and rigid material at limbs").

The bundled grampolo3d (20.7k tets) needs 2.2-2.7 s per stage-3 IPOPT iteration on the 2-core
host; in two 40-minute runs its snapped layouts re-solved far above the homogeneous E_d, or
did not converge, and the homogeneous layout was kept (studies/stage3_bench.md, session 27).
This study runs the same rig on a medium mesh of ~3.9k tets, where the stage takes about a
minute (the bundled model now runs its continuation there too, ``[stage3] layout_model``,
and transfers the layout: ``--results`` tabulates its results folder as well), and measures
the layout against the skeleton:

- per bent joint (the pose rotates a bone against its parent: the waist, the neck, both
  shoulders and elbows), the soft share of the elements whose centroid has skinning weight
  > 0.1 on both bones;
- the soft share of the rigidly skinned elements (one bone's weight > 0.999): together, in the
  limbs and per bone;
- the soft share by the target pose's strain (max |log principal stretch| per element).

    python studies/grampolo_joints.py --work /tmp/gj          # build, design (~2 min), table
    python studies/grampolo_joints.py --results /tmp/gj/results   # the table of a finished run

The medium mesh is ``models/grampolo3d/medium/rest_tets.vtu``, the bundled model's layout
model (``[stage3] layout_model``; fTetWild is not deterministic: the file makes the run
repeatable); ``--new-mesh`` makes another (one such, 4,261 tets, kept the
homogeneous layout: from its third k_mat step on the path's states were unstable equilibria,
and its snapped layouts' stable equilibria were far above the steps' E_d). The
model is built with ``coarse=True``, which skips make_model's stretch bounds for the bundled
mesh ([0.45, 1.8]): the pose compresses a tet of the medium mesh to 0.396 (``zone_rows``
refuses inverted ones).
The design runs stages 1-3 with ``[stage3]`` k_smooth 1.0, freeze_tol 1e-4 and no error gate
(``--set`` adds overrides).
Writes a Markdown table to stdout and, with ``--out``, to that file (atomically).
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MESH = ROOT / "models" / "grampolo3d" / "medium" / "rest_tets.vtu"
STAGE3 = {"stage3.k_smooth": 1.0, "stage3.freeze_tol": 1e-4, "stage3.error_gate": False}
# Bones the waving pose rotates against their parent (make_model.keyframe): child -> parent.
BENT = {"spine": "pelvis", "head": "neck", "r_upperarm": "r_shoulder",
        "r_forearm": "r_upperarm", "l_upperarm": "l_shoulder", "l_forearm": "l_upperarm"}
LIMBS = ("upperarm", "forearm", "thigh", "shin")
JOINT_NAMES = {"spine": "waist", "head": "neck", "r_upperarm": "right shoulder",
               "r_forearm": "right elbow", "l_upperarm": "left shoulder",
               "l_forearm": "left elbow"}


def make_model():
    """models/grampolo3d/make_model.py as a module (a script, not part of the package)."""
    spec = importlib.util.spec_from_file_location(
        "make_grampolo3d", ROOT / "models" / "grampolo3d" / "make_model.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def zone_rows(vertices: np.ndarray, cells: np.ndarray, rho: np.ndarray, mm=None) -> list[dict]:
    """Soft shares of a two-material layout on a grampolo3d tet mesh.

    Parameters
    ----------
    vertices, cells : (n, 3) rest positions [mm] and (m, 4) tetrahedra of the mesh.
    rho : (m,) material weights, 1 = stiff (an element below 0.5 counts as soft).
    mm : models/grampolo3d/make_model.py as a module (None: load it), for its skeleton,
        skinning blend and pose.

    Returns
    -------
    Rows ``{"zone", "elements", "soft_percent"}`` (soft_percent NaN for an empty zone): every
    element; per bent joint the elements whose centroid has skinning weight > 0.1 on both of
    its bones, and those joints together; the rigidly skinned elements (one weight > 0.999),
    together, in the limbs and per bone; four bins of the target pose's strain (max |log
    principal stretch| per element, dimensionless) split at its 50th, 80th and 95th
    percentiles, each element in one bin (a strain equal to an edge goes to the upper bin).
    """
    from characterdesign.rigs import bone_weights, principal_stretches

    if mm is None:
        mm = make_model()
    rho = np.asarray(rho, dtype=float)
    if rho.shape != (len(cells),):
        raise ValueError(f"rho has {rho.shape} values for {len(cells)} tets")
    stretches = principal_stretches(vertices, cells, mm.poses(vertices)[0])
    bad = np.flatnonzero(~(stretches.min(axis=1) > 0))
    if bad.size:
        raise ValueError(f"the target pose inverts or degenerates {bad.size} tets (first: "
                         f"{bad[0]}); their strain is undefined")
    sk = mm.skeleton()
    names = list(mm.BONES)
    W = bone_weights(vertices[cells].mean(axis=1), sk, mm.BLEND)
    soft = rho < 0.5
    rows = []

    def row(zone, sel):
        n = int(sel.sum())
        rows.append({"zone": zone, "elements": n,
                     "soft_percent": float(100 * soft[sel].mean()) if n else float("nan")})

    row("all", np.ones(len(cells), bool))
    joint = np.zeros(len(cells), bool)
    for child, parent in BENT.items():
        sel = (W[:, names.index(child)] > 0.1) & (W[:, names.index(parent)] > 0.1)
        joint |= sel
        row(f"joint: {JOINT_NAMES[child]} ({parent}-{child})", sel)
    row("joints together", joint)
    rigid = W.max(axis=1) > 0.999
    row("rigidly skinned together", rigid)
    top = W.argmax(axis=1)
    limbs = [names.index(n) for n in names if n.endswith(LIMBS)]
    row("rigid limbs (upper arms, forearms, thighs, shins)", rigid & np.isin(top, limbs))
    for j, n in enumerate(names):
        row(f"rigid: {n}", rigid & (top == j))
    strain = np.abs(np.log(stretches)).max(axis=1)
    edges = np.quantile(strain, [0.0, 0.5, 0.8, 0.95, 1.0])
    bins = np.searchsorted(edges[1:-1], strain, side="right")
    for k, q in enumerate(("0-50", "50-80", "80-95", "95-100")):
        row(f"target strain, percentile {q} ({edges[k]:.3f}-{edges[k + 1]:.3f})", bins == k)
    return rows


def results_rows(results: Path) -> list[dict]:
    """``zone_rows`` of a finished design (its poses.vtu's material_rho); the design must have
    run stage 3 (design.json's stages), since every results folder has a material_rho."""
    import json

    import pyvista as pv

    results = Path(results)
    path, record = results / "poses.vtu", results / "design.json"
    for f in (path, record):
        if not f.is_file():
            raise FileNotFoundError(f"{f}: missing (is {results} a finished design?)")
    stages = [st.get("name") for st in json.loads(record.read_text()).get("stages", [])]
    if "materials" not in stages:
        raise ValueError(f"{record}: the design ran no stage 3 (stages {stages}), so its "
                         "material_rho is the homogeneous soft layout")
    m = pv.read(path)
    if "material_rho" not in m.cell_data:
        raise ValueError(f"{path} has no material_rho")
    cells = m.cells_dict[pv.CellType.TETRA]
    return zone_rows(np.asarray(m.points), cells, np.asarray(m.cell_data["material_rho"]))


def markdown(rows: list[dict], header: str = "") -> str:
    """``zone_rows`` as a Markdown table (an empty zone's share as "-"), after ``header``."""
    lines = [header, ""] if header else []
    lines += ["| zone | elements | soft % |", "|---|---:|---:|"]
    for r in rows:
        share = "-" if np.isnan(r["soft_percent"]) else f"{r['soft_percent']:.1f}"
        lines.append(f"| {r['zone']} | {r['elements']} | {share} |")
    return "\n".join(lines) + "\n"


def run_design(work: Path, new_mesh: bool, overrides: dict) -> tuple[Path, str]:
    """Build the medium model in ``work/model`` and design it into ``work/results``."""
    from characterdesign import design_model, load_model, write_results
    from characterdesign.mesh_io import read_mesh

    mm = make_model()
    tets = None if new_mesh else read_mesh(MESH)
    model_dir = mm.build(work / "model", coarse=True, tets=tets, res=mm.MEDIUM, layout=False)
    model = load_model(model_dir, overrides={**STAGE3, **overrides})
    out = work / "results"
    run = design_model(model, checkpoint_dir=out,
                       stages=["actuation", "locations", "materials"])
    write_results(run, out, render=True)
    lines = [f"grampolo3d, medium mesh: {model.mesh.n_cells} tets, {model.mesh.n_vertices} "
             f"vertices; overrides "
             f"{', '.join(f'{k}={v}' for k, v in model.overrides.items())}", ""]
    for st in run.stages:
        errs = ", ".join(f"{e['max']:.3g}/{e['mean']:.3g}" for e in st.errors)
        lines.append(f"- {st.name}: {st.result.status}, E_d {st.result.distance:.4g}, "
                     f"max/mean error {errs} {model.unit}, {st.seconds:.1f} s")
    return out, "\n".join(lines)


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 1)[1])
    ap.add_argument("--work", type=Path, help="folder for the medium model and its results")
    ap.add_argument("--results", type=Path, help="only tabulate this finished design")
    ap.add_argument("--new-mesh", action="store_true", help="run fTetWild for a new mesh")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="another model.toml override (as TOML reads the value)")
    ap.add_argument("--out", type=Path, help="also write the table here (Markdown)")
    args = ap.parse_args(argv)
    if (args.work is None) == (args.results is None):
        ap.error("give exactly one of --work (build and design) and --results (tabulate)")
    if args.results is not None and (args.set or args.new_mesh):
        ap.error("--set and --new-mesh only apply to a design run (--work)")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    header = ""
    if args.work is not None:
        import tomllib

        overrides = {}
        for kv in args.set:
            k, sep, v = kv.partition("=")
            if not sep:
                ap.error(f"--set {kv!r}: expected KEY=VALUE")
            try:
                overrides[k] = tomllib.loads(f"v = {v}")["v"]
            except tomllib.TOMLDecodeError:  # a bare word, as the CLI's --set reads it
                overrides[k] = v
        results, header = run_design(args.work, args.new_mesh, overrides)
    else:
        results = args.results
    try:
        rows = results_rows(results)
    except (FileNotFoundError, ValueError) as exc:
        ap.error(str(exc))
    text = markdown(rows, header)
    sys.stdout.write(text)
    if args.out is not None:
        from characterdesign.mesh_io import _atomic_text

        _atomic_text(args.out, text)
    return rows


if __name__ == "__main__":
    main()
