"""Model folders: ``model.toml`` plus mesh files, loaded and validated.

A model folder holds::

    name = "bar2d"
    unit = "mm"                       # length unit of every mesh file
    rest = "rest.obj"                 # triangles (z = 0), tetrahedra (.vtu/.vtk/.msh), or a
                                      # closed surface (tetrahedralized, cached in the folder)
    poses = ["pose1.obj", "pose2.obj"]
    thickness = 5.0                   # 2D only [unit]; default 5
    [materials]
    soft = {mu = 1.0e5, kappa = 1.0e7}   # or a library name, e.g. "tangoblack"
    stiff = "veroclear"
    [actuators]
    kind = "pin"                      # pin | string | clamp
    vertices = [12, 40, 77]           # user-selected rest-mesh vertex indices (pins)
    # count = [3, 5]                  # instead: admissible range for automatic selection
    # groups = [[0, 1, 2], [7, 8]]    # clamps: vertex groups, or
    # boxes = [[xmin, ymin, xmax, ymax], ...]   # clamps: rest vertices inside each box
    # fixed_boxes = [[...]]          # pins/strings: rest vertices held at rest (a base)
    # [actuators.ring]               # strings: support ring
    # centre = [0, 120]; radius = 90; normal = [0, 0, 1] (3D)
    [solver]                          # optional
    name = "ipopt"                    # ipopt | ipopt-gn | alm
    tol = 1e-9
    start = "equilibrium"             # user pins or clamps: start at the equilibrium with
                                      # them held at the targets (pins: reactions as
                                      # forces; clamps: at the rigid motions fitted there);
                                      # "targets": at the targets' elastic extension
    homotopy_steps = 1                # > 1: blended targets followed from rest
                                      # (default 1; pins with start = "targets": 4)
                                      # (start and homotopy_steps: user layouts only)
    [meshing]                         # optional, for a surface rest shape
    edge_length_fac = 0.05            # also epsilon (1e-3), coarsen (false) and
    cache = "rest_tets.vtu"           # max_volume_error (0.03: the tets' volume vs the
                                      # surface's, see meshing.tetrahedralize_surface),
                                      # max_tets (2000000; 0: no cap; checked before meshing)
    [fabrication]                     # optional, 2D
    pin_hole_diameter = 1.6           # [unit]; default 2 % of the size

Target poses have the same vertex count and order as the rest mesh (for a surface rest shape:
as the rest surface; the surface vertices are then embedded barycentrically in the tet mesh
and errors are measured on them). For a surface rest shape, ``[actuators].vertices`` are
rest-surface vertex indices, mapped to the nearest boundary vertex of the generated tet mesh.

``load_model(d, overrides={"stage1.k_init": 1e-2, "solver.name": "ipopt"})`` sets dotted keys
on the parsed model.toml before validation (a weight sweep's runs, the CLI's ``--set
KEY=VALUE``), without touching the file; ``Model.overrides`` keeps them.
"""

from __future__ import annotations

import copy
import json
import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .fem import UNIT_TO_METRE
from .materials import Material, material_from_spec
from .mesh import Mesh, MeshError
from .solvers import PIPELINE_SOLVERS, SOLVERS

log = logging.getLogger(__name__)

__all__ = ["Model", "ModelError", "load_model", "validate_model", "ValidationReport",
           "parse_override", "parse_value"]

ACTUATOR_KINDS = ("pin", "string", "clamp")
TOP_KEYS = {"name", "unit", "rest", "poses", "thickness", "materials", "actuators", "solver",
            "meshing", "stages", "description", "stage1", "stage2", "stage3", "fabrication",
            "gravity"}
# The keys of the tables that are not stage tables (those are checked against their config
# dataclasses); a misspelt key would otherwise be ignored (e.g. fixed_box: no base held).
TABLE_KEYS = {
    "materials": {"soft", "stiff"},
    "actuators": {"kind", "vertices", "count", "groups", "boxes", "fixed_boxes", "ring"},
    "actuators.ring": {"centre", "radius", "normal"},
    "solver": {"name", "tol", "start", "homotopy_steps"},
    "meshing": {"edge_length_fac", "epsilon", "coarsen", "cache", "max_volume_error",
                "max_tets"},
    "fabrication": {"pin_hole_diameter"},
    "gravity": {"acceleration"},
}


class ModelError(ValueError):
    """A model folder is invalid; ``problems`` lists every problem found."""

    def __init__(self, model_dir, problems: list[str]):
        self.problems = list(problems)
        lines = "\n  - ".join(self.problems)
        super().__init__(f"invalid model {model_dir}:\n  - {lines}")


@dataclass(frozen=True, eq=False)
class Model:
    """A loaded, validated model.

    Attributes
    ----------
    directory : the model folder.
    name, unit : model name and length unit.
    mesh : rest simulation mesh [unit].
    targets : (n_poses, k, d) target positions of the tracked points [unit].
    tracked : (k,) vertex indices, or (k, n) sparse barycentric embedding of the tracked points.
    pose_names : names (file stems) of the poses.
    soft, stiff : base materials.
    thickness : 2D thickness [unit] or None.
    actuator_kind : "pin", "string" or "clamp".
    actuator_vertices : user-selected pin vertices (or None).
    actuator_count : admissible (min, max) count for automatic selection (or None).
    clamp_groups : list of vertex groups (clamps).
    fixed_groups : vertex groups held at rest (``[actuators].fixed_boxes``, e.g. a base).
    ring : string support ring ``{"centre", "radius", "normal"}`` (strings).
    gravity : (d,) gravitational acceleration [m/s^2] (``[gravity].acceleration``), or None
        (the default: no gravity, as in the paper).
    solver : solver settings from the file.
    config : the raw TOML table (with the overrides applied).
    full_targets : (n_poses, n, d) every vertex's target position [unit] when the pose files
        hold the whole mesh (the solves start from them), None for a surface model's poses.
    overrides : the dotted keys set on it when loading (``load_model(overrides=...)``, the
        CLI's ``--set``), as TOML values (tuples and numpy values converted); empty
        if none.
    """

    directory: Path
    name: str
    unit: str
    mesh: Mesh
    targets: np.ndarray
    tracked: object
    pose_names: tuple
    soft: Material
    stiff: Material
    thickness: float | None
    actuator_kind: str
    actuator_vertices: np.ndarray | None
    actuator_count: tuple | None
    clamp_groups: list = field(default_factory=list)
    fixed_groups: list = field(default_factory=list)
    ring: dict | None = None
    gravity: np.ndarray | None = None
    solver: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)
    full_targets: np.ndarray | None = None
    overrides: dict = field(default_factory=dict)

    @property
    def n_poses(self) -> int:
        return int(self.targets.shape[0])

    @property
    def size(self) -> float:
        """Largest bounding-box side of the rest shape [unit] (Table 1's 'size')."""
        return self.mesh.bbox_size

    def tracked_matrix(self) -> sp.csr_matrix:
        """(k, n) matrix mapping vertex positions to tracked points."""
        if sp.issparse(self.tracked):
            return sp.csr_matrix(self.tracked)
        idx = np.asarray(self.tracked)
        return sp.csr_matrix((np.ones(idx.size), (np.arange(idx.size), idx)),
                             shape=(idx.size, self.mesh.n_vertices))


@dataclass(frozen=True)
class ValidationReport:
    """What :func:`validate_model` found: facts and problems (valid iff no problems)."""

    found: list
    problems: list

    @property
    def ok(self) -> bool:
        return not self.problems


def _embed(points: np.ndarray, mesh: Mesh) -> sp.csr_matrix:
    """Barycentric weights of ``points`` in the tets of ``mesh``: among the 16 tets with the
    nearest centroids, the first (nearest) that contains the point, else the one it is least
    outside of (weights clipped at 0 and renormalized). Vectorized over points and candidates."""
    from scipy.spatial import cKDTree

    X = mesh.vertices
    T = mesh.cells
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    cent = X[T].mean(axis=1)
    k = min(16, T.shape[0])
    _, cand = cKDTree(cent).query(points, k=k)
    cand = cand.reshape(len(points), k)
    v0 = X[T[cand, 0]]  # (N, k, 3)
    A = np.stack([X[T[cand, j]] - v0 for j in (1, 2, 3)], axis=-1)  # (N, k, 3, 3) columns
    lam = np.linalg.solve(A, (points[:, None, :] - v0)[..., None])[..., 0]
    bary = np.concatenate([1.0 - lam.sum(axis=-1, keepdims=True), lam], axis=-1)  # (N, k, 4)
    worst = bary.min(axis=-1)  # (N, k)
    inside = worst >= -1e-9
    pick = np.where(inside.any(axis=1), inside.argmax(axis=1), worst.argmax(axis=1))
    rows = np.arange(len(points))
    b = np.clip(bary[rows, pick], 0.0, None)
    b /= b.sum(axis=1, keepdims=True)
    tets = cand[rows, pick]
    return sp.csr_matrix((b.ravel(), (np.repeat(rows, 4), T[tets].ravel())),
                         shape=(len(points), mesh.n_vertices))


def _toml_value(value):
    """``value`` as TOML could hold it (numpy scalars and tuples converted), else None."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple, np.ndarray)):
        items = [_toml_value(v) for v in value]
        return None if any(v is None for v in items) else items
    if isinstance(value, Mapping):
        items = {k: _toml_value(v) for k, v in value.items()}
        return None if any(not isinstance(k, str) or v is None for k, v in items.items()) \
            else items
    return None


def parse_value(text: str):
    """A value as TOML reads it (``1e-3``, ``4``, ``true``, ``"a b"``, ``[1, 3]``); a bare
    word (``ipopt``) stays a string (the CLI's ``--set`` values and the sweeps' grid values)."""
    text = text.strip()
    if not text:
        raise ValueError("empty value")
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        pass
    try:
        return float(text)  # ".5", "1.", which TOML refuses
    except ValueError:
        return text


def parse_override(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` (the CLI's ``--set``) as (dotted key, :func:`parse_value` of VALUE).

    >>> parse_override("stage3.k_smooth=0.1")
    ('stage3.k_smooth', 0.1)
    >>> parse_override("solver.name=alm")
    ('solver.name', 'alm')
    """
    key, eq, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not eq or not key or not raw:
        raise ValueError(f"--set {text!r}: expected KEY=VALUE, e.g. stage3.k_smooth=0.1")
    return key, parse_value(raw)


def _apply_overrides(cfg: dict, overrides) -> tuple[dict, list[str]]:
    """A copy of the parsed model.toml ``cfg`` with dotted keys set (``"stage1.k_init"`` is
    ``k_init`` in ``[stage1]``; ``"thickness"`` a top-level key), and the problems found."""
    if not overrides:
        return cfg, []
    if not isinstance(overrides, Mapping):
        return cfg, [f"overrides must map dotted keys to values, got {type(overrides).__name__}"]
    out = copy.deepcopy(cfg)
    problems = []
    for key, value in overrides.items():
        parts = key.split(".") if isinstance(key, str) else []
        if not parts or not all(p and p.strip() == p for p in parts):
            problems.append(f"override {key!r}: keys are dotted names, e.g. 'stage1.k_init'")
            continue
        if parts[0] not in TOP_KEYS:
            problems.append(f"override {key!r}: unknown table or key {parts[0]!r} (model.toml "
                            f"knows {sorted(TOP_KEYS)})")
            continue
        v = _toml_value(value)
        if v is None:
            problems.append(f"override {key!r}: {value!r} is not a TOML value (a finite number, "
                            "bool, string, list or table)")
            continue
        node = out
        for i, p in enumerate(parts[:-1]):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                problems.append(f"override {key!r}: {'.'.join(parts[:i + 1])!r} is a value, "
                                "not a table")
                break
        else:
            if isinstance(node.get(parts[-1]), dict) and not isinstance(v, dict):
                problems.append(f"override {key!r}: [{key}] is a table; override its keys")
            else:
                node[parts[-1]] = v
    return out, problems


def _read_model(model_dir, overrides=None) -> tuple[Model | None, list[str], list[str]]:
    from .mesh_io import read_mesh, read_points

    d = Path(model_dir)
    found: list[str] = []
    toml = d / "model.toml"
    if d.is_file():
        return None, found, [f"{d} is a file; give the model folder (the one that holds "
                             "model.toml)" + (f": {d.parent}" if d.name == "model.toml" else "")]
    if not d.is_dir():
        return None, found, [f"model folder {d} does not exist"]
    if not toml.is_file():
        return None, found, [f"{toml} is missing"]
    try:
        cfg = tomllib.loads(toml.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        return None, found, [f"{toml}: not valid TOML ({exc})"]
    cfg, problems = _apply_overrides(cfg, overrides)
    unknown = set(cfg) - TOP_KEYS
    if unknown:
        problems.append(f"model.toml: unknown keys {sorted(unknown)}")
    for table, keys in TABLE_KEYS.items():
        head, _, sub = table.partition(".")
        t = cfg.get(head)
        if sub and isinstance(t, dict):
            t = t.get(sub)
        if isinstance(t, dict) and set(t) - keys:
            top = sorted((set(t) - keys) & TOP_KEYS)
            problems.append(f"[{table}]: unknown keys {sorted(set(t) - keys)}; allowed: "
                            f"{sorted(keys)}"
                            + (f" ({', '.join(top)}: a top-level key; move it above the first "
                               "[table] of model.toml)" if top else ""))
    name = cfg.get("name", d.name)
    unit = cfg.get("unit")
    if unit is None:
        problems.append(f"model.toml: 'unit' is required (the length unit of every mesh file: "
                        f"one of {sorted(UNIT_TO_METRE)})")
    elif unit not in UNIT_TO_METRE:
        problems.append(f"model.toml: unit must be one of {sorted(UNIT_TO_METRE)}, got {unit!r}")
    # ---------------- rest shape
    mesh = None
    tracked = None
    surface_pts = surface_faces = None
    surface_rest = False
    rest = cfg.get("rest")
    if not isinstance(rest, str):
        problems.append("model.toml: 'rest' (the rest mesh file) is missing")
    else:
        path = d / rest
        try:
            surface_rest = _is_3d_surface(path)
            if not surface_rest:
                mesh = read_mesh(path)
        except FileNotFoundError:
            problems.append(f"rest mesh {path} does not exist")
        except ValueError as exc:  # MeshError, MeshFileError
            problems.append(f"rest mesh {path}: {_without_path(exc, path)}")
        if surface_rest and any(p.startswith("[meshing]") for p in problems):
            problems.append(f"rest surface {path}: not tetrahedralized (fix [meshing] first)")
        elif surface_rest:
            try:
                mesh, tracked, surface_pts, surface_faces = _tets_from_surface(
                    d, path, cfg.get("meshing", {}), found)
            except (ValueError, RuntimeError) as exc:
                problems.append(f"rest surface {path}: {_without_path(exc, path)}")
        if mesh is not None and mesh.dim == 2:
            hits = _crossing_boundary_edges(mesh)
            if hits.size:
                F = mesh.boundary_facets
                problems.append(f"rest mesh {path}: it overlaps itself: {len(hits)} pairs of "
                                "boundary edges cross, e.g. edges "
                                f"{F[hits[0, 0]].tolist()} and {F[hits[0, 1]].tolist()}")
        if mesh is not None:
            kind = "triangles" if mesh.dim == 2 else "tetrahedra"
            found.append(f"rest mesh {rest}: {mesh.n_vertices} vertices, {mesh.n_cells} {kind}, "
                         f"size {mesh.bbox_size:.4g}" + (f" {unit}" if unit else ""))
            if tracked is None:
                tracked = mesh.boundary_vertices.copy()
    # ---------------- poses
    poses = cfg.get("poses")
    targets, full = [], []
    names = []
    if not isinstance(poses, list) or not poses or not all(isinstance(p, str) for p in poses):
        problems.append("model.toml: 'poses' must be a non-empty list of mesh files")
        poses = []
    stems = [Path(p).stem for p in poses]
    twice = sorted({n for n in stems if stems.count(n) > 1})
    if twice:  # the poses are named by their file stems (poses.vtu's arrays, design.json)
        problems.append(f"model.toml: pose files with the same name {twice}: the poses are "
                        "named by their file names without the extension; rename one")
    n_expected = None
    pose_edges = None  # the rest shape's edges, for the poses' plausibility check
    # The rest shape's triangles, to tell a user that a pose file's own faces are ignored.
    rest_faces = None
    if mesh is not None:
        n_expected = tracked.shape[0] if surface_rest else mesh.n_vertices
        rest_faces = surface_faces if surface_rest else mesh.cells if mesh.dim == 2 else None
    other_faces = []
    for p in poses:
        path = d / p
        names.append(Path(p).stem)
        try:
            # A 2D model's pose is read with its z (None: 2D only if every z is 0), so that
            # one outside z = 0 is named as such below.
            pts = read_points(path, dim=3 if mesh is not None and mesh.dim == 3 else None)
        except FileNotFoundError:
            problems.append(f"pose {path} does not exist")
            continue
        except ValueError as exc:
            problems.append(f"pose {path}: unreadable ({_without_path(exc, path)})")
            continue
        if not np.all(np.isfinite(pts)):
            bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
            problems.append(f"pose {p}: non-finite coordinates at vertices {bad[:10].tolist()}")
            continue
        if mesh is not None and mesh.dim == 2 and pts.shape[1] == 3:
            off = np.flatnonzero(pts[:, 2] != 0)
            problems.append(f"pose {p}: not in the plane z = 0 of the 2D rest mesh: vertex "
                            f"{off[0]} has z = {pts[off[0], 2]:.4g} ({off.size} of "
                            f"{len(pts)} vertices off it, max |z| "
                            f"{np.abs(pts[:, 2]).max():.4g}); set z = 0")
            continue
        if rest_faces is not None and _faces_differ(path, rest_faces):
            other_faces.append(p)
        if n_expected is not None and pts.shape[0] != n_expected:
            what = "rest surface" if surface_rest else "rest mesh"
            problems.append(f"pose {p}: {pts.shape[0]} vertices, but the {what} has "
                            f"{n_expected}")
            continue
        if mesh is not None:
            if pose_edges is None:
                pose_edges = _edges(surface_faces if surface_rest else mesh.cells)
            rest_pts = surface_pts if surface_rest else mesh.vertices
            bad_pose = _pose_problems(p, rest_pts, pts, pose_edges,
                                      None if surface_rest else mesh,
                                      tracked=None if surface_rest else tracked)
            problems.extend(bad_pose)
            if not bad_pose:
                found.extend(_pose_notes(p, rest_pts, pts, pose_edges,
                                         None if surface_rest else mesh,
                                         faces=surface_faces if surface_rest else None))
            if surface_rest:
                targets.append(pts)
            else:
                full.append(pts)
                targets.append(pts[tracked])
    if other_faces:
        found.append(f"note: pose files {other_faces} have other faces than the rest "
                     f"{'surface' if surface_rest else 'mesh'}: faces in pose files are "
                     "ignored; only vertex positions are read (in the rest mesh's order)")
    if targets and len(targets) == len(poses):
        found.append(f"{len(targets)} target poses")
    # ---------------- materials
    mats = cfg.get("materials", {})
    soft = stiff = None
    if not isinstance(mats, dict):
        problems.append("model.toml: [materials] must be a table")
        mats = {}
    try:
        soft = material_from_spec(mats.get("soft", "silicone"), where="[materials].soft",
                                  default_name="soft")
    except ValueError as exc:
        problems.append(str(exc))
    try:
        stiff = material_from_spec(mats.get("stiff", "veroclear"), where="[materials].stiff",
                                   default_name="stiff")
    except ValueError as exc:
        problems.append(str(exc))
    if soft is not None and stiff is not None:
        # The fabrication files (STL shells, 3MF materials) are named by the materials:
        # checked here, not after the stages have run.
        from .export import ExportError, check_material_names

        try:
            check_material_names((soft.name, stiff.name))
        except ExportError as exc:
            problems.append(f"[materials]: {exc} (set name = \"...\" in a custom material's "
                            "table)")
        found.append(f"materials: soft {soft.name} (mu {soft.mu:.3g} Pa), stiff {stiff.name} "
                     f"(mu {stiff.mu:.3g} Pa)")
    # ---------------- thickness
    thickness = None
    if mesh is not None and mesh.dim == 2:
        thickness = cfg.get("thickness", 5.0)
        if not _is_number(thickness) or thickness <= 0:
            problems.append(f"model.toml: thickness must be a positive number, got {thickness!r}")
            thickness = None
        else:
            thickness = float(thickness)
            if thickness > mesh.bbox_size:
                found.append(f"note: the plate is thicker ({thickness:g} {unit}) than the "
                             f"character is large ({mesh.bbox_size:.4g} {unit}): is the mesh "
                             "in another unit, or the thickness?")
    elif "thickness" in cfg and mesh is not None:
        problems.append("model.toml: thickness applies to 2D models only")
    if mesh is not None and unit in UNIT_TO_METRE:
        size_m = mesh.bbox_size * UNIT_TO_METRE[unit]
        if not 1e-3 <= size_m <= 10.0:
            found.append(f"note: the character is {size_m:.3g} m large (size "
                         f"{mesh.bbox_size:.4g} {unit}): is unit = \"{unit}\" the mesh "
                         "files' unit? Forces scale with it")
    fab = cfg.get("fabrication", {})
    if not isinstance(fab, dict):
        problems.append(f"model.toml: fabrication must be a table, got {fab!r}")
    elif "pin_hole_diameter" in fab:
        dia = fab["pin_hole_diameter"]
        if not _is_number(dia) or dia <= 0:
            problems.append("[fabrication]: pin_hole_diameter must be a positive number "
                            f"[{cfg.get('unit', 'unit')}], got {dia!r}")
        elif mesh is not None and mesh.dim == 3:
            problems.append("[fabrication]: pin_hole_diameter applies to 2D models only "
                            "(3D exports have no pin holes)")
    # ---------------- gravity (off unless given, as in the paper)
    gravity = None
    grav = cfg.get("gravity")
    if grav is not None:
        acc = grav.get("acceleration") if isinstance(grav, dict) else None
        dim = mesh.dim if mesh is not None else None
        if not isinstance(grav, dict) or acc is None:
            problems.append("model.toml: [gravity] needs acceleration = [gx, gy(, gz)] in m/s^2 "
                            "(e.g. [0.0, -9.81]: -y is down)")
        elif (not isinstance(acc, list) or not all(_is_number(v) for v in acc)
              or (dim is not None and len(acc) != dim)):
            problems.append(f"[gravity]: acceleration must be {dim or 'dim'} finite numbers "
                            f"[m/s^2], got {acc!r}")
        else:
            gravity = np.asarray(acc, dtype=float)
            lacking = [f"{role} ({mat.name})" for role, mat in (("soft", soft), ("stiff", stiff))
                       if mat is not None and mat.density is None]
            if lacking:
                problems.append(f"[gravity]: the materials need a density: {', '.join(lacking)} "
                                "has none (add density = ... in kg/m^3 to its table)")
            else:
                g_abs = float(np.linalg.norm(gravity))
                found.append(f"gravity {gravity.tolist()} m/s^2 (the character's own weight "
                             "is a load)" if g_abs > 0 else
                             "gravity [0, ...] m/s^2: no weight (remove [gravity] to say so)")
                if g_abs > 0 and not 0.1 <= g_abs <= 100.0:
                    found.append(f"note: [gravity].acceleration is {g_abs:.4g} m/s^2 "
                                 f"({g_abs / 9.81:.4g} g): is it in m/s^2 (not the model's "
                                 "unit per s^2)?")
                for role, mat in (("soft", soft), ("stiff", stiff)):
                    if mat is not None and mat.density < 100.0:
                        found.append(f"note: {role} material {mat.name}: density {mat.density:g} "
                                     "kg/m^3 is below any solid's: g/cm^3 written for kg/m^3?")
    # ---------------- actuators
    act = cfg.get("actuators")
    kind, verts, count, groups, fixed, ring = None, None, None, [], [], None
    if not isinstance(act, dict):
        problems.append("model.toml: [actuators] table is missing")
    else:
        kind = act.get("kind")
        if kind not in ACTUATOR_KINDS:
            problems.append(f"[actuators].kind must be one of {list(ACTUATOR_KINDS)}, got {kind!r}")
        if "vertices" in act and "count" in act:
            problems.append("[actuators]: give either 'vertices' or 'count', not both")
        nv = mesh.n_vertices if mesh is not None else None
        if "vertices" in act:
            v = act["vertices"]
            if not isinstance(v, list) or not v or not all(_is_int(i) for i in v):
                problems.append("[actuators].vertices must be a non-empty list of vertex indices")
            else:
                verts = np.asarray(v, dtype=np.int64)
                if surface_rest and mesh is not None:
                    nv = None
                    ns = tracked.shape[0]
                    bad = verts[(verts < 0) | (verts >= ns)]
                    if bad.size:
                        problems.append(f"[actuators].vertices: indices {bad.tolist()} outside "
                                        f"the rest surface's [0, {ns - 1}]")
                    else:
                        given = verts
                        verts = _surface_to_tet_vertices(verts, surface_pts, mesh)
                        moved = np.linalg.norm(mesh.vertices[verts] - surface_pts[given], axis=1)
                        found.append("actuator vertices given on the rest surface, mapped to "
                                     f"the nearest tet-mesh boundary vertices {verts.tolist()} "
                                     f"(moved by up to {moved.max():.3g} {unit}: the tet mesh "
                                     "does not keep the surface's vertices)")
                        if np.unique(verts).size != verts.size:
                            problems.append("[actuators].vertices: surface vertices "
                                            f"{given.tolist()} map to the same tet-mesh vertices "
                                            f"{verts.tolist()} (too close together for this "
                                            "mesh)")
                            verts = np.unique(verts)
                if nv is not None:
                    bad = verts[(verts < 0) | (verts >= nv)]
                    if bad.size:
                        problems.append(f"[actuators].vertices: indices {bad.tolist()} outside "
                                        f"[0, {nv - 1}]")
                if np.unique(verts).size != verts.size:
                    problems.append("[actuators].vertices: repeated indices")
                elif nv is not None and kind in ("pin", "string") and not (
                        (verts < 0) | (verts >= nv)).any():
                    inner = np.setdiff1d(verts, mesh.boundary_vertices)
                    if inner.size:
                        problems.append(f"[actuators].vertices {inner.tolist()} are not on the "
                                        "boundary: pins and strings act on the surface")
        if "count" in act:
            c = act["count"]
            if (not isinstance(c, list) or len(c) != 2 or not all(_is_int(i) for i in c)
                    or c[0] < 1 or c[0] > c[1]):
                hint = ""
                if _is_int(c) and c >= 1:
                    hint = f": for exactly {c} actuators write count = [{c}, {c}]"
                elif (isinstance(c, list) and len(c) == 2 and all(_is_int(i) for i in c)
                      and 1 <= c[1] < c[0]):
                    hint = f": min first, count = [{c[1]}, {c[0]}]"
                problems.append(f"[actuators].count must be [min, max] with 1 <= min <= max, "
                                f"got {c!r}{hint}")
            else:
                count = (int(c[0]), int(c[1]))
                if mesh is not None:  # stage 1 picks among boundary vertices (at most
                    # [stage1].max_candidates of them)
                    mc = cfg.get("stage1", {}).get("max_candidates", 300) \
                        if isinstance(cfg.get("stage1", {}), dict) else 300
                    n_cand = mesh.boundary_vertices.size
                    if _is_int(mc) and mc > 0:
                        n_cand = min(n_cand, int(mc))
                    if count[0] > n_cand:
                        problems.append(f"[actuators].count {list(c)}: stage 1 chooses among "
                                        f"{n_cand} candidate boundary vertices, fewer than the "
                                        f"minimum {count[0]}")
        if kind == "clamp":
            groups = _clamp_groups(act, mesh, problems)
            if groups:
                found.append(f"{len(groups)} clamps with {[len(g) for g in groups]} vertices")
        if kind in ("pin", "string") and "fixed_boxes" in act:
            fb = act["fixed_boxes"]
            if not isinstance(fb, list) or not fb:
                problems.append(f"[actuators].fixed_boxes must be a non-empty list of boxes, "
                                f"got {fb!r}")
            else:
                sub: list[str] = []
                fixed = _clamp_groups({"boxes": fb}, mesh, sub)
                problems.extend(p.replace("[actuators].boxes", "[actuators].fixed_boxes")
                                for p in sub)
            if fixed:
                found.append(f"fixed base: {sum(len(g) for g in fixed)} vertices held at rest")
        if verts is not None and fixed:
            inside = np.intersect1d(verts, np.concatenate(fixed))
            if inside.size and kind != "clamp":
                problems.append(f"[actuators].vertices {inside.tolist()} lie in the fixed base "
                                "(fixed_boxes), which is held at rest: such a pin could not act")
        if kind == "string":
            ring = _ring(act.get("ring"), mesh, problems)
            if ring is not None and mesh is not None:
                far = _outside_ring(ring, mesh.vertices)
                if far.size:
                    problems.append(f"[actuators.ring] does not enclose the character: "
                                    f"{far.size} rest vertices lie outside it (up to "
                                    f"{far.max():.3g} {unit} beyond the radius); the strings "
                                    "run from the ring inwards")
            if ring is not None:
                found.append(f"string support ring: centre {ring['centre']}, radius "
                             f"{ring['radius']}")
        if kind in ("pin", "string") and verts is None and count is None \
                and "vertices" not in act and "count" not in act:
            problems.append("[actuators]: give 'vertices' (user layout) or 'count' (range)")
        if verts is not None:
            found.append(f"{verts.size} user-selected {kind} actuators")
        if count is not None:
            found.append(f"automatic {kind} actuator selection, {count[0]}-{count[1]} actuators")
        if mesh is not None and kind in ACTUATOR_KINDS:
            _piece_problems(mesh, kind, verts, count, groups, fixed, problems, found)
    solver = cfg.get("solver", {})
    if not isinstance(solver, dict):
        problems.append("model.toml: [solver] must be a table")
        solver = {}
    stage_tables = {t: cfg.get(t, {}) for t in ("stage1", "stage2", "stage3")}
    for t, st in stage_tables.items():
        if not isinstance(st, dict):
            problems.append(f"model.toml: [{t}] must be a table")
    for label, table, field in (("solver", solver, "name"),
                                ("stage1", stage_tables["stage1"], "solver"),
                                ("stage1", stage_tables["stage1"], "string_solver"),
                                ("stage2", stage_tables["stage2"], "solver"),
                                ("stage2", stage_tables["stage2"], "string_solver"),
                                ("stage3", stage_tables["stage3"], "solver")):
        value = table.get(field, "ipopt") if isinstance(table, dict) else "ipopt"
        # stage 3 runs the reduced-space baseline too (with its time limit)
        allowed = SOLVERS if label == "stage3" else PIPELINE_SOLVERS
        if value not in allowed:
            problems.append(f"[{label}].{field} must be one of {', '.join(allowed)}, "
                            f"got {value!r}")
    if isinstance(solver, dict) and "homotopy_steps" in solver:
        hs = solver["homotopy_steps"]
        if not _is_int(hs) or hs < 1:
            problems.append(f"[solver].homotopy_steps must be an integer >= 1, got {hs!r}")
    if isinstance(solver, dict) and "start" in solver:
        st = solver["start"]
        if st not in ("targets", "equilibrium"):
            problems.append(f"[solver].start must be 'targets' or 'equilibrium', got {st!r}")
    if isinstance(solver, dict) and "tol" in solver:
        tol = solver["tol"]
        if not _is_number(tol) or not tol > 0:
            problems.append(f"[solver].tol must be a positive number, got {tol!r}")
    if soft is not None and stiff is not None and not stiff.mu > soft.mu:
        problems.append(f"[materials]: the stiff material ({stiff.name}, mu {stiff.mu:.3g} Pa) "
                        f"must be stiffer than the soft one ({soft.name}, mu {soft.mu:.3g} Pa)")
    if fixed and full and mesh is not None and len(full) == len(names):
        base = np.concatenate(fixed)
        for pname, P in zip(names, full):
            move = np.linalg.norm(P[base] - mesh.vertices[base], axis=1).max()
            if move > 0.05 * mesh.bbox_size:
                problems.append(f"pose {pname}: the fixed base (fixed_boxes) moves by up to "
                                f"{move:.3g} {unit} in it ({100 * move / mesh.bbox_size:.0f} % "
                                "of the size), but it is held at rest: move the boxes onto "
                                "the part that stays")
    if problems or mesh is None:
        # The stage tables too, so that one validation lists every problem.
        problems.extend(_stage_table_problems(cfg, kind, count, name, d))
        return None, found, problems
    model = Model(
        directory=d, name=str(name), unit=unit, mesh=mesh, targets=np.asarray(targets),
        tracked=tracked, pose_names=tuple(names), soft=soft, stiff=stiff, thickness=thickness,
        actuator_kind=kind, actuator_vertices=verts, actuator_count=count, clamp_groups=groups,
        fixed_groups=fixed, ring=ring, gravity=gravity,
        solver=dict(solver), config=cfg, full_targets=np.asarray(full) if full else None,
        overrides={k: _toml_value(v) for k, v in (overrides or {}).items()})
    problems.extend(_stage_table_problems(cfg, kind, count, name, d))
    if problems:
        return None, found, problems
    return model, found, problems


def _stage_table_problems(cfg: dict, kind, count, name, directory: Path) -> list[str]:
    """The stage tables read into their configs, as the stages will read them, and the
    ``stages`` list (:func:`characterdesign.pipeline.check_stage_tables`), from the raw
    configuration (also when other problems keep the model from being built)."""
    from types import SimpleNamespace

    from .pipeline import check_stage_tables

    return check_stage_tables(SimpleNamespace(config=cfg, actuator_kind=kind,
                                              actuator_count=count, name=str(name),
                                              directory=Path(directory)))


def _is_int(v) -> bool:
    """An integer that is not a boolean (TOML's true is not vertex 1)."""
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    """A finite real number that is not a boolean."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _is_3d_surface(path: Path) -> bool:
    """True for a triangle file (OBJ/PLY/STL/OFF) whose vertices are not all in z = 0."""
    from .mesh_io import read_surface

    if path.suffix.lower() not in (".obj", ".ply", ".stl", ".off"):
        return False
    V, _ = read_surface(path)
    if not (V.shape[1] == 3 and bool(np.any(V[:, 2] != 0))):
        return False
    # A flat triangle mesh in another plane (a y-up export puts a 2D character in xz) is
    # neither: refused with that reason, not sent to the tetrahedralizer as an open surface.
    c = V - V.mean(axis=0)
    sv = np.linalg.svd(c, compute_uv=False)
    if sv[0] > 0 and sv[-1] <= 1e-9 * sv[0]:
        normal = np.linalg.svd(c, full_matrices=False)[2][-1]
        if abs(normal[2]) > 1 - 1e-9:
            raise ValueError(f"a flat triangle mesh whose z is not exactly 0 (max |z| "
                             f"{np.abs(V[:, 2]).max():.3g}): 2D meshes lie in z = 0; set z = 0")
        raise ValueError("a flat triangle mesh outside the plane z = 0 (its normal is "
                         f"{np.round(normal, 3).tolist()}): 2D meshes must lie in z = 0 "
                         "(rotate it; a y-up export puts it in the xz plane)")
    return True


def _crossing_boundary_edges(mesh: Mesh) -> np.ndarray:
    """(k, 2) pairs of boundary edges of a 2D mesh that cross each other (not at a shared
    vertex): a mesh that overlaps itself, which the element checks (all counter-clockwise,
    each edge in at most two triangles) do not see, e.g. a strip wound past a full turn.
    Sweep and prune on x (edges sorted by their left end), then the exact test."""
    F = mesh.boundary_facets
    P, Q = mesh.vertices[F[:, 0]], mesh.vertices[F[:, 1]]
    lo, hi = np.minimum(P, Q), np.maximum(P, Q)
    order = np.argsort(lo[:, 0], kind="stable")
    lox = lo[order, 0]
    stop = np.searchsorted(lox, hi[order, 0], side="right")  # candidates order[k+1:stop[k]]
    n = np.maximum(stop - np.arange(len(F)) - 1, 0)
    if not n.sum():
        return np.zeros((0, 2), np.int64)
    a = np.repeat(np.arange(len(F)), n)
    b = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + a + 1
    a, b = order[a], order[b]
    keep = (lo[a, 1] <= hi[b, 1]) & (lo[b, 1] <= hi[a, 1])
    keep &= ~(F[a][:, :, None] == F[b][:, None, :]).any(axis=(1, 2))  # no shared vertex
    a, b = a[keep], b[keep]

    def cross(u, v):
        return u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]

    p, r, q, t = P[a], Q[a] - P[a], P[b], Q[b] - P[b]
    den = cross(r, t)
    ok = np.abs(den) > 1e-14 * np.linalg.norm(r, axis=1) * np.linalg.norm(t, axis=1)
    safe = np.where(ok, den, 1.0)
    u, v = cross(q - p, t) / safe, cross(q - p, r) / safe
    hit = ok & (u > 1e-12) & (u < 1 - 1e-12) & (v > 1e-12) & (v < 1 - 1e-12)
    return np.column_stack([a[hit], b[hit]]).astype(np.int64)


def _edges(cells: np.ndarray) -> np.ndarray:
    """(k, 2) unique vertex pairs of the elements or faces ``cells`` (m, c)."""
    c = cells.shape[1]
    e = np.concatenate([cells[:, [a, b]] for a in range(c) for b in range(a + 1, c)])
    return np.unique(np.sort(e, axis=1), axis=0)


def _edge_ratios(rest: np.ndarray, pose: np.ndarray, edges: np.ndarray):
    """(indices of the edges of nonzero rest length, their pose / rest length ratios)."""
    d0 = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
    ok = np.flatnonzero(d0 > 0)
    return ok, np.linalg.norm(pose[edges[ok, 0]] - pose[edges[ok, 1]], axis=1) / d0[ok]


def _inverted(pose: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Indices of the elements of ``mesh`` whose signed volume at ``pose`` is <= 0."""
    e = pose[mesh.cells][:, 1:] - pose[mesh.cells][:, :1]
    vol = np.linalg.det(e) if mesh.dim == 3 else e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0]
    return np.flatnonzero(vol <= 0)


def _pose_problems(name: str, rest: np.ndarray, pose: np.ndarray, edges: np.ndarray,
                   mesh: Mesh | None, *, tracked: np.ndarray | None = None,
                   inverted_frac: float = 0.1, scale_range=(0.5, 2.0),
                   torn_ratio: float = 3.0, torn_frac: float = 0.1) -> list[str]:
    """Signs that a pose file does not belong to the rest shape, from the length ratios of
    the rest shape's ``edges`` (its element or surface edges, so that points across a narrow
    gap are not compared): more than ``torn_frac`` of them more than ``torn_ratio`` times
    longer or shorter, unevenly (another vertex order), or all alike and at median outside
    ``scale_range`` (another unit or scale); with ``mesh`` (poses of every vertex) also more
    than ``inverted_frac`` of the elements inverted.

    Otherwise, a few edges more than ``torn_ratio`` times longer, or (with ``mesh``) a few
    inverted elements, are a problem too where they put a ``tracked`` vertex (default: every
    vertex, as for a rest surface's own poses) out of place (:func:`_tracked_problems`): the
    tracked points are the targets, and two swapped or misplaced ones make a target the
    character cannot reach. At interior vertices only they are left to :func:`_pose_notes`
    (interior positions only start the solves), as are edges more than ``torn_ratio``
    times shorter (a tight rig joint)."""
    out = []
    if edges.size:
        _, ratio = _edge_ratios(rest, pose, edges)
        if ratio.size:
            med = float(np.median(ratio))
            torn = float(np.mean((ratio > torn_ratio) | (ratio < 1.0 / torn_ratio)))
            q25, q75 = np.percentile(ratio, [25, 75])
            uniform = q75 <= 1.5 * q25  # a scale changes every edge alike
            if uniform and not scale_range[0] <= med <= scale_range[1]:
                out.append(f"pose {name}: its edges are {med:.3g}x as long as the rest "
                           "shape's (median): another unit or scale than the rest mesh?")
            elif torn > torn_frac:
                out.append(f"pose {name}: {100 * torn:.0f} % of the rest shape's edges are "
                           f"more than {torn_ratio:g}x longer or shorter in it: is the vertex "
                           "order the rest mesh's?")
    if mesh is not None and not out:
        bad = _inverted(pose, mesh)
        if bad.size > inverted_frac * mesh.n_cells:
            out.append(f"pose {name}: {bad.size} of {mesh.n_cells} elements are inverted "
                       f"(e.g. {bad[:5].tolist()}): is the vertex order the rest mesh's?")
    if not out:
        out.extend(_tracked_problems(name, rest, pose, edges, mesh, tracked, torn_ratio))
    return out


def _tracked_problems(name: str, rest: np.ndarray, pose: np.ndarray, edges: np.ndarray,
                      mesh: Mesh | None, tracked: np.ndarray | None,
                      torn_ratio: float) -> list[str]:
    """:func:`_pose_problems`' check of the tracked vertices: one is out of place if at least
    half of its edges are more than ``torn_ratio`` times longer than at rest (a swapped or
    misplaced vertex has all of them), or (with ``mesh``) if it belongs to an inverted
    element that no such vertex explains (two neighbours on the outline swapped, or a rig
    folding the outline over). An interior vertex out of place stretches the edges to its
    boundary neighbours too and inverts elements at them, but leaves most of their edges
    alone: only noted."""
    n = len(rest)
    is_tr = np.ones(n, dtype=bool)
    if tracked is not None:
        is_tr = np.zeros(n, dtype=bool)
        is_tr[np.asarray(tracked, dtype=np.int64)] = True
    long = np.zeros(0, dtype=np.int64)
    if edges.size:
        ok, ratio = _edge_ratios(rest, pose, edges)
        long = ok[ratio > torn_ratio]
    degree = np.bincount(edges.ravel(), minlength=n)
    hits = np.bincount(edges[long].ravel(), minlength=n)
    moved = (hits > 0) & (2 * hits >= degree)  # (n,) vertices out of place, by their edges
    culprits = np.flatnonzero(is_tr & moved)
    inv = np.zeros(0, dtype=np.int64)
    if mesh is not None:
        inv = _inverted(pose, mesh)
        unexplained = inv[~moved[mesh.cells[inv]].any(axis=1)]
        at = np.unique(mesh.cells[unexplained])
        culprits = np.union1d(culprits, at[is_tr[at]])
    if not culprits.size:
        return []
    what = []
    near = np.isin(edges[long], culprits).any(axis=1)
    if near.any():
        pairs = edges[long[near]]
        k = pairs.shape[0]
        what.append(f"{k} edge{'s' * (k != 1)} at them {'are' if k != 1 else 'is'} more than "
                    f"{torn_ratio:g}x longer than at rest (e.g. vertex pairs "
                    f"{pairs[:3].tolist()})")
    if inv.size:
        at = inv[np.isin(mesh.cells[inv], culprits).any(axis=1)]
        if at.size:
            what.append(f"{at.size} element{'s' * (at.size != 1)} at them "
                        f"{'are' if at.size != 1 else 'is'} inverted (e.g. {at[:5].tolist()})")
    kind = "surface" if tracked is None else "boundary"
    more = f", ... ({culprits.size} in all)" if culprits.size > 10 else ""
    return [f"pose {name}: {kind} vertices {culprits[:10].tolist()}{more}, which are "
            f"targets, are out of place: {' and '.join(what)}: swapped or misplaced "
            "vertices, or a rig folding the outline over? (interior vertices out of place "
            "are only noted: they only start the solves)"]


def _stretches(rest: np.ndarray, cells: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(m, k) principal stretches of the elements (:func:`characterdesign.rigs.
    principal_stretches`, signed) or of a 3D surface's triangles (in their planes, unsigned)."""
    from .rigs import principal_stretches

    if cells.shape[1] == rest.shape[1] + 1:
        return principal_stretches(rest, cells, pose)
    dm = np.swapaxes(rest[cells[:, 1:]] - rest[cells[:, :1]], 1, 2)  # (m, 3, 2)
    ds = np.swapaxes(pose[cells[:, 1:]] - pose[cells[:, :1]], 1, 2)
    F = ds @ np.linalg.pinv(dm)  # (m, 3, 3), rank 2: the map of the triangle's plane
    return np.linalg.svd(F, compute_uv=False)[:, :2]


def _pose_notes(name: str, rest: np.ndarray, pose: np.ndarray, edges: np.ndarray,
                mesh: Mesh | None, *, faces: np.ndarray | None = None,
                torn_ratio: float = 3.0, stretch_range=(0.6, 1.6)) -> list[str]:
    """What :func:`_pose_problems` lets pass but a user should see: the range of the
    principal stretches of the elements (with ``mesh``) or of the surface ``faces``, noted
    outside ``stretch_range`` (a rig joint collapsing), the rest shape's edges more than
    ``torn_ratio`` times longer or shorter in the pose, and inverted elements (two swapped
    interior vertices, or a tight joint of a skinned keyframe)."""
    out = []
    cells = mesh.cells if mesh is not None else faces
    if cells is not None and len(cells):
        s = _stretches(rest, np.asarray(cells), pose)
        lo, hi = float(s.min()), float(s.max())
        line = (f"pose {name}: principal stretches {lo:.3g} to {hi:.3g}"
                + (" (negative: inverted)" if lo < 0 else ""))
        if lo < stretch_range[0] or hi > stretch_range[1]:
            bad = np.flatnonzero((s.min(axis=1) < stretch_range[0])
                                 | (s.max(axis=1) > stretch_range[1]))
            what = "elements" if mesh is not None else "faces"
            line = (f"note: {line}, outside [{stretch_range[0]:g}, {stretch_range[1]:g}] in "
                    f"{bad.size} of {len(s)} {what} (e.g. {bad[:5].tolist()}): extreme local "
                    "strain (a rig joint collapsing?); silicone targets should stay within it")
        out.append(line)
    if edges.size:
        ok, ratio = _edge_ratios(rest, pose, edges)
        far = ok[(ratio > torn_ratio) | (ratio < 1.0 / torn_ratio)]
        if far.size:
            out.append(f"note: pose {name}: {far.size} of {len(edges)} edges are more than "
                       f"{torn_ratio:g}x longer or shorter than at rest, e.g. vertex pairs "
                       f"{edges[far[:3]].tolist()} (swapped vertices or extreme strain?)")
    if mesh is not None:
        bad = _inverted(pose, mesh)
        if bad.size:
            out.append(f"note: pose {name}: {bad.size} of {mesh.n_cells} elements inverted "
                       f"(e.g. {bad[:5].tolist()})")
    return out


def _faces_differ(path: Path, faces: np.ndarray) -> bool:
    """True if the triangle file ``path`` (OBJ, PLY, OFF) has faces and they are not the
    triangles ``faces`` (in any order and rotation); False for a file of points only."""
    from .mesh_io import read_surface

    if path.suffix.lower() not in (".obj", ".ply", ".off"):
        return False
    try:
        _, F = read_surface(path)
    except (OSError, ValueError):  # no faces (points only), or unreadable: said elsewhere
        return False
    if F.shape != faces.shape:
        return True
    a = np.unique(np.sort(F, axis=1), axis=0)
    b = np.unique(np.sort(np.asarray(faces), axis=1), axis=0)
    return a.shape != b.shape or not np.array_equal(a, b)


def _pieces(mesh: Mesh) -> np.ndarray:
    """(m,) piece number of each element: elements connected through shared vertices."""
    from scipy.sparse.csgraph import connected_components

    c = mesh.cells
    k = c.shape[1] - 1
    rows = np.repeat(c[:, 0], k)
    cols = c[:, 1:].ravel()
    g = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(mesh.n_vertices,) * 2)
    _, labels = connected_components(g, directed=False)
    # Numbered in the order of their first elements.
    _, first, inv = np.unique(labels[c[:, 0]], return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first)] = np.arange(first.size)
    return rank[inv.ravel()]


def _piece_problems(mesh: Mesh, kind: str, verts, count, groups: list, fixed: list,
                    problems: list[str], found: list[str]) -> None:
    """A rest mesh in several pieces: each needs an actuator, a clamp or a fixed base, or
    it floats free (the design's re-simulation fails, or stage 1 spends actuators on it). A
    problem for a user layout, a note for ``count`` (stage 1 chooses the actuators)."""
    piece = _pieces(mesh)
    n = int(piece.max()) + 1
    if n == 1:
        return
    nv = mesh.n_vertices
    vpiece = np.empty(nv, dtype=np.int64)
    vpiece[mesh.cells.ravel()] = np.repeat(piece, mesh.cells.shape[1])

    def held_by(arrays) -> set:
        idx = [np.asarray(a, dtype=np.int64).ravel() for a in arrays if a is not None]
        idx = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        idx = idx[(idx >= 0) & (idx < nv)]
        return set(vpiece[idx].tolist())

    base = held_by(fixed)
    actuated = held_by(([verts] if verts is not None else [])
                       + (list(groups) if kind == "clamp" else []))

    def describe(k: int) -> str:
        v = np.unique(mesh.cells[piece == k])
        centre = 0.5 * (mesh.vertices[v].min(axis=0) + mesh.vertices[v].max(axis=0))
        return (f"piece {k + 1} ({int(np.count_nonzero(piece == k))} elements, vertices e.g. "
                f"{v[:5].tolist()}, around {np.round(centre, 3).tolist()})")

    automatic = count is not None and verts is None and not (kind == "clamp" and groups)
    free = [k for k in range(n) if k not in base and (automatic or k not in actuated)]
    head = f"the rest mesh is in {n} separate pieces (no vertex in common)"
    if not free:
        found.append(f"{head}; each is held by an actuator or the fixed base")
        return
    listed = ", ".join(describe(k) for k in free[:5]) + (
        f", and {len(free) - 5} more" if len(free) > 5 else "")
    if automatic:
        found.append(f"note: {head}: every piece needs an actuator, which stage 1 must "
                     f"choose there, or a fixed base: {listed} "
                     f"{'has' if len(free) == 1 else 'have'} no fixed-base vertex")
    else:
        problems.append(f"{head}; {listed} {'is' if len(free) == 1 else 'are'} held by no "
                        "actuator or fixed base: it would float free (connect the pieces, "
                        "or put an actuator or a fixed_boxes box on each)")


def _without_path(exc: Exception, path: Path) -> str:
    """The message of a mesh reader's error without the file name it starts with (the
    caller names the file)."""
    msg = str(exc)
    for prefix in (f"{path}: ", f"{Path(path).resolve()}: "):
        if msg.startswith(prefix):
            return msg[len(prefix):]
    return msg


def _outside_ring(ring: dict, X: np.ndarray) -> np.ndarray:
    """How far beyond the ring's radius each rest vertex outside it lies (in 3D after
    projection onto the ring plane); empty if the ring encloses them all."""
    c = np.asarray(ring["centre"], dtype=float)
    r = X - c
    n = ring.get("normal")
    if X.shape[1] == 3 and n is not None:
        n = np.asarray(n, dtype=float) / np.linalg.norm(n)
        r = r - np.outer(r @ n, n)
    gap = np.linalg.norm(r, axis=1) - ring["radius"]
    return gap[gap > 1e-9 * ring["radius"]]


def _ring(spec, mesh: Mesh | None, problems: list[str]) -> dict | None:
    """``[actuators.ring]``: centre (d), radius > 0, and in 3D the ring plane's normal."""
    if not isinstance(spec, dict):
        problems.append("string actuators need [actuators.ring] with centre and radius")
        return None
    d = mesh.dim if mesh is not None else len(spec.get("centre", []))
    c, r, n = spec.get("centre"), spec.get("radius"), spec.get("normal")
    ok = True
    if not isinstance(c, list) or len(c) != d or not all(_is_number(v) for v in c):
        problems.append(f"[actuators.ring].centre must be {d} numbers, got {c!r}")
        ok = False
    if not _is_number(r) or not r > 0:
        problems.append(f"[actuators.ring].radius must be a positive number, got {r!r}")
        ok = False
    if d == 3 and (not isinstance(n, list) or len(n) != 3 or not all(_is_number(v) for v in n)
                   or not np.all(np.isfinite(np.asarray(n, dtype=float)))
                   or not np.any(np.asarray(n, dtype=float))):
        problems.append("[actuators.ring].normal (3 numbers, the ring plane's normal) is "
                        "needed in 3D")
        ok = False
    if d == 2 and n is not None:
        problems.append("[actuators.ring].normal applies to 3D rings only (a 2D ring lies in "
                        "the character's plane)")
        ok = False
    if not ok:
        return None
    return {"centre": [float(v) for v in c], "radius": float(r),
            "normal": [float(v) for v in n] if n is not None else None}


def _clamp_groups(act: dict, mesh: Mesh | None, problems: list[str]) -> list[np.ndarray]:
    groups = []
    for key in ("groups", "boxes"):
        if key in act and (not isinstance(act[key], list) or not act[key]):
            problems.append(f"[actuators].{key} must be a non-empty list, got {act[key]!r}")
            return groups
    if "groups" in act:
        for k, g in enumerate(act["groups"]):
            if not isinstance(g, list) or not g or not all(_is_int(i) for i in g):
                problems.append(f"[actuators].groups[{k}] must be a non-empty list of indices")
                continue
            groups.append(np.asarray(g, dtype=np.int64))
    if "boxes" in act:
        if mesh is None:
            return groups
        d = mesh.dim
        for k, b in enumerate(act["boxes"]):
            if not isinstance(b, list) or len(b) != 2 * d or not all(_is_number(v) for v in b):
                problems.append(f"[actuators].boxes[{k}] must list {2 * d} numbers "
                                f"(min corner, max corner), got {b!r}")
                continue
            lo, hi = np.asarray(b[:d], float), np.asarray(b[d:], float)
            if np.any(lo > hi):
                order = "[xmin, ymin, xmax, ymax]" if d == 2 else \
                    "[xmin, ymin, zmin, xmax, ymax, zmax]"
                axes = ", ".join(f"{'xyz'[i]}min {lo[i]:g} > {'xyz'[i]}max {hi[i]:g}"
                                 for i in np.flatnonzero(lo > hi))
                problems.append(f"[actuators].boxes[{k}] = {b!r}: min > max ({axes}); a box is "
                                f"{order}")
                continue
            inside = np.flatnonzero(np.all((mesh.vertices >= lo) & (mesh.vertices <= hi), axis=1))
            if inside.size == 0:
                problems.append(f"[actuators].boxes[{k}] contains no rest vertex")
                continue
            groups.append(inside)
    if not groups and not problems:
        problems.append("[actuators]: clamps need 'groups' or 'boxes'")
    if mesh is not None:
        for k, g in enumerate(groups):
            bad = g[(g < 0) | (g >= mesh.n_vertices)]
            if bad.size:
                problems.append(f"clamp {k}: vertex indices {bad.tolist()} out of range")
        if groups:
            allv = np.concatenate(groups)
            if np.unique(allv).size != allv.size:
                problems.append("clamp groups overlap")
    return groups


def _meshing_settings(meshing: dict) -> dict:
    """The [meshing] settings that determine the tetrahedra (with their defaults)."""
    return {"edge_length_fac": float(meshing.get("edge_length_fac", 0.05)),
            "epsilon": float(meshing.get("epsilon", 1e-3)),
            "coarsen": bool(meshing.get("coarsen", False))}


def _max_tets(meshing: dict) -> int | None:
    """``[meshing] max_tets``: the cap on the estimated tetrahedron count that
    :func:`~characterdesign.meshing.tetrahedralize_surface` checks before it runs fTetWild
    (default :data:`~characterdesign.meshing.MAX_ELEMENTS`; 0: no cap, TOML has no None). A
    cap, not a setting of the tetrahedra: it is not in the cache record."""
    from .meshing import MAX_ELEMENTS

    cap = meshing.get("max_tets", MAX_ELEMENTS)
    if isinstance(cap, bool) or not isinstance(cap, int) or cap < 0:
        raise ValueError(f"[meshing] max_tets must be an integer >= 0 (0: no cap), got {cap!r}")
    return cap or None


def tet_cache_record(surface: Path, meshing: dict) -> dict:
    """What a cached tetrahedralization was made from: the surface file (its name and a
    SHA-256 of its bytes) and the meshing settings. Stored next to the cache as
    ``<cache>.json``; a cache whose record differs is made again."""
    import hashlib

    return {"surface": Path(surface).name,
            "surface_sha256": hashlib.sha256(Path(surface).read_bytes()).hexdigest(),
            **_meshing_settings(meshing)}


def write_tet_cache(cache: Path, mesh: Mesh, surface: Path, meshing: dict) -> None:
    """Write a tetrahedralization cache and its record (:func:`tet_cache_record`), each
    atomically; the record last, so an interrupted write leaves no valid-looking cache."""
    from .mesh_io import _atomic_text, write_mesh_vtu

    cache = Path(cache)
    record = _record_path(cache)
    record.unlink(missing_ok=True)
    write_mesh_vtu(cache, mesh)
    _atomic_text(record, json.dumps(tet_cache_record(surface, meshing), indent=1) + "\n")


def _record_path(cache: Path) -> Path:
    return cache.with_name(cache.name + ".json")


def _tets_from_surface(d: Path, path: Path, meshing: dict, found: list[str]):
    from .mesh_io import read_mesh, read_surface
    from .meshing import tetrahedralize_surface

    V, F = read_surface(path)
    cache = d / meshing.get("cache", "rest_tets.vtu")
    why = None
    if cache.is_file():
        rec = _record_path(cache)
        try:
            stored = json.loads(rec.read_text())
        except FileNotFoundError:
            stored = None
        except (OSError, ValueError) as exc:
            stored = {"unreadable": str(exc)}
        if stored is None:
            mesh = read_mesh(cache)
            found.append(f"tetrahedra read from cache {cache.name} (it has no record "
                         f"{rec.name} of the surface and settings it was made from: delete it "
                         "to tetrahedralize the surface again)")
            log.warning("%s has no record %s: it is used as it is, though the surface or the "
                        "[meshing] settings may have changed since", cache, rec.name)
            # It must at least hold the surface: each surface vertex within fTetWild's
            # envelope (10 epsilon of the diagonal) of its embedded point.
            E = _embed(V, mesh)
            gap = np.linalg.norm(E @ mesh.vertices - V, axis=1)
            diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
            tol = 10.0 * _meshing_settings(meshing)["epsilon"] * diag
            if gap.max() > tol:
                raise ValueError(
                    f"the cached tet mesh {cache.name} (no record) does not fit the surface: "
                    f"{int((gap > tol).sum())} surface vertices lie up to {gap.max():.3g} "
                    f"outside it (tolerance {tol:.3g}); delete {cache.name} to tetrahedralize "
                    "the surface again")
            # ... and no more than the surface: each of its boundary vertices on the surface
            # (a surface shrunk or cut since passes the test above).
            import igl

            b = mesh.boundary_vertices
            d2 = igl.point_mesh_squared_distance(
                np.ascontiguousarray(mesh.vertices[b], dtype=float),
                np.ascontiguousarray(V, dtype=float), np.ascontiguousarray(F, dtype=np.int64))[0]
            off = np.sqrt(np.asarray(d2, dtype=float))
            if off.max() > tol:
                raise ValueError(
                    f"the cached tet mesh {cache.name} (no record) does not fit the surface: "
                    f"{int((off > tol).sum())} of its boundary vertices lie up to "
                    f"{off.max():.3g} off the surface (tolerance {tol:.3g}); delete "
                    f"{cache.name} to tetrahedralize the surface again")
            return mesh, E, V, F
        now = tet_cache_record(path, meshing)
        if stored == now:
            mesh = read_mesh(cache)
            found.append(f"tetrahedra read from cache {cache.name}")
            return mesh, _embed(V, mesh), V, F
        changed = [k for k in [*now, *sorted(set(stored) - set(now))]
                   if stored.get(k) != now.get(k)]  # the surface first, as in the record
        why = ", ".join({"surface": "the surface file name",
                         "surface_sha256": "the surface file"}.get(k, k) for k in changed)
    s = _meshing_settings(meshing)
    mesh = tetrahedralize_surface(V, F, edge_length_fac=s["edge_length_fac"],
                                  epsilon=s["epsilon"], coarsen=s["coarsen"],
                                  max_volume_error=float(meshing.get("max_volume_error", 0.03)),
                                  max_tets=_max_tets(meshing))
    write_tet_cache(cache, mesh, path, meshing)
    found.append(f"tetrahedralized the rest surface; cached as {cache.name}"
                 + (f" (replacing a cache made before a change of {why})" if why else ""))
    if why:
        log.info("%s: %s changed since the cache was made: tetrahedralized again", cache, why)
    return mesh, _embed(V, mesh), V, F


def _surface_to_tet_vertices(surface_idx: np.ndarray, surface_pts: np.ndarray,
                             mesh: Mesh) -> np.ndarray:
    """Nearest tet-mesh boundary vertex of each given rest-surface vertex."""
    b = mesh.boundary_vertices
    P = surface_pts[surface_idx]
    dist = np.linalg.norm(mesh.vertices[b][None, :, :] - P[:, None, :], axis=2)
    return b[np.argmin(dist, axis=1)].astype(np.int64)


def validate_model(model_dir, overrides: Mapping | None = None) -> ValidationReport:
    """Check a model folder (with ``overrides`` as in :func:`load_model`); never raises for
    problems in the model, lists them instead."""
    _, found, problems = _read_model(model_dir, overrides)
    return ValidationReport(found=found, problems=problems)


def load_model(model_dir, overrides: Mapping | None = None) -> Model:
    """Load a model folder.

    Parameters
    ----------
    model_dir : the folder holding model.toml.
    overrides : optional dotted keys set on the parsed model.toml before validation, e.g.
        ``{"stage1.k_init": 1e-2, "stage3.k_smooth": 0.1, "solver.name": "ipopt"}``; the
        file is not changed. ``Model.config`` holds the result. A key is set as a whole: a
        table value (``{"stage3": {"k_smooth": 0.1}}``) replaces that table, and the file's
        other settings in it are gone (on wormeye2d its ``freeze_tol`` and
        ``shift_always``); set single settings by their dotted keys.

    Raises
    ------
    ModelError
        Listing every problem found (missing files, wrong vertex counts, bad indices, unknown
        materials, NaN in poses, ...), overrides of unknown tables or below a value included.
    """
    model, _, problems = _read_model(model_dir, overrides)
    if problems or model is None:
        raise ModelError(model_dir, problems or ["model could not be read"])
    return model
