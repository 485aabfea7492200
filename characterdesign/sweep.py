"""Weight sweeps: many design runs of one model folder, each with model.toml overrides, on Dask.

::

    from characterdesign.sweep import parse_grid, plot_sweep, run_sweep

    grids = [parse_grid("stage3.k_smooth=1e-3:1e0:4:log"), parse_grid("solver.name=ipopt,alm")]
    table = run_sweep("models/questionmark2d", grids, "sweeps/qm")   # a pandas.DataFrame
    plot_sweep(table, "sweeps/qm/sweep.png", x="stage3.k_smooth")

(A key of a stage the model does not run, e.g. ``stage1.k_init`` on a model with user pins
or ``stage3.*`` on one without a material stage, changes nothing; each run's log warns about it.)

A run is :func:`~characterdesign.pipeline.design_model` on
``load_model(model_dir, overrides=...)`` for one point of the grids' cartesian product. The
sweep folder holds::

    runs.parquet    one row per run (rebuilt from runs/*.json, never edited in place), of
                    every sweep into the folder
    runs/KEY.json   a run's summary: overrides, status, error, per-stage errors, actuator
                    count, iterations, times, the settings each stage ran with
    runs/KEY.npz    its arrays: final x per pose, actuator rest positions, positions and
                    forces per pose, rho after stage 3, and the design.json text
    sweep.json      the last sweep's model folder, model hash, code digest, grids, stages
                    and run keys

KEY is a hash of the run's full config: the content of the model folder's files that
model.toml names, the overrides, the stages, the package version and the digest of its source
(:func:`characterdesign.pipeline.code_digest`: a run of other code is not reused when the
version number was not bumped). :func:`read_sweep` and ``sweep-plot`` show the runs of the last
sweep (the keys in sweep.json) by default, not those of an edited model or of older code that
the folder also holds (``all_runs=True``, ``--all-runs``: every run; the ``model_hash``,
``model_dir`` and ``code_digest`` columns tell them apart). Every file is written to
a temporary file and then ``os.replace``'d, the summary last, so a summary exists only for a
finished run. A rerun skips keys whose summary exists: an interrupted sweep resumes where it
stopped; a failed run (an exception in the run, e.g. the ValueError of a negative weight) is
recorded with status ``"failed"`` and its message, and is rerun only with ``retry_failed``.

Runs go to a local Dask cluster by default (``n_workers`` processes, one thread each), or to an
existing cluster (``scheduler="tcp://HOST:PORT"``). The workers read the model folder and write
``runs/`` themselves, so with a remote cluster both paths must be on a file system the workers
share, and the workers need characterdesign installed. The local cluster's workers are
started as new processes, so a script calling :func:`run_sweep` needs the usual
``if __name__ == "__main__":`` guard. Dask, pandas and pyarrow are the ``sweeps`` extra; they
are imported where used.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import socket
import time
import tomllib
import traceback
from collections.abc import Iterable, Mapping
from datetime import datetime, timezone
from itertools import product
from pathlib import Path

import numpy as np

from .io import parse_value
from .mesh_io import _atomic_stream

log = logging.getLogger(__name__)

__all__ = ["parse_value", "parse_grid", "grid_product", "check_override_keys", "model_hash",
           "run_key", "with_override_files", "run_sweep", "read_sweep", "rebuild_table",
           "plot_sweep", "add_sweep_parsers", "STATUSES"]

STATUSES = ("ok", "budget_stopped", "out_of_range", "not_converged", "failed")
"""Run statuses, the first that applies from the end: ``failed``, an exception stopped the run
(its message is in ``error``); ``not_converged``, finished but some stage did not converge or
re-simulate; ``out_of_range``, stage 1 ended outside [actuators].count (``in_range`` False);
``budget_stopped``, stage 3's time budget (``[stage3].max_seconds``) ended or cut its k_mat
continuation (``stopped[materials]`` says how, ``chosen[materials]`` which layout won);
``ok``, none of these: every stage converged and re-simulated to the optimizer's poses."""

# Stage 3's ``stopped`` begins so when its time budget ended or cut the continuation
# (stages.material_optimization): how a design.json without ``stop_reason`` (before 0.3.21)
# says it.
_BUDGET_STOP = "the time budget ("

SUMMARY_SCHEMA = "characterdesign.sweep-run/1"
TABLE = "runs.parquet"
RUNS = "runs"
MANIFEST = "sweep.json"

# Keys of the stage tables: the config dataclass fields that pipeline.stage_config accepts
# (count and candidates of stage 1 come from [actuators]; a table's solver key is read by the
# pipeline, which passes it on).
_STAGE_TABLES = {"stage1": ("Stage1Config", {"count", "candidates"}),
                 "stage2": ("Stage2Config", set()),
                 "stage3": ("Stage3Config", set())}

# Columns first in the table, after the override columns.
_LEAD = ["key", "status", "error"]
_MAIN = ["n_actuators", "max_error", "mean_error", "distance", "iterations", "seconds"]


# ---------------------------------------------------------------------------------------------
# Grids


def _split_top(text: str) -> list[str]:
    """Split at commas outside brackets and quotes."""
    parts, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        cur += ch
    parts.append(cur)
    return parts


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


def parse_grid(spec: str) -> tuple[str, list]:
    """One grid axis from ``KEY=SPEC``.

    SPEC is a range ``lo:hi:n[:log|lin]`` (n values from lo to hi, both included, spaced
    evenly or log-evenly; ``lin`` by default; a ``lin`` range of integers stays integer) or an
    explicit list ``a,b,c`` of TOML values (bare words are strings).

    >>> parse_grid("stage1.k_init=1e-3:1e-1:3:log")
    ('stage1.k_init', [0.001, 0.01, 0.1])
    >>> parse_grid("solver.name=ipopt,alm")
    ('solver.name', ['ipopt', 'alm'])
    """
    if not isinstance(spec, str) or "=" not in spec:
        raise ValueError(f"grid {spec!r}: expected KEY=SPEC, e.g. stage1.k_init=1e-3:1e1:9:log")
    key, _, rhs = spec.partition("=")
    key, rhs = key.strip(), rhs.strip()
    if not key or not all(p.strip() for p in key.split(".")):
        raise ValueError(f"grid {spec!r}: KEY must be a dotted model.toml key, e.g. "
                         "stage1.k_init")
    if not rhs:
        raise ValueError(f"grid {spec!r}: no values after '='")
    fields = rhs.split(":")
    if len(fields) in (3, 4) and "[" not in rhs and '"' not in rhs:
        lo_s, hi_s, n_s = (f.strip() for f in fields[:3])
        mode = fields[3].strip().lower() if len(fields) == 4 else "lin"
        try:
            lo, hi, n = float(lo_s), float(hi_s), int(n_s)
        except ValueError:
            raise ValueError(f"grid {spec!r}: a range is lo:hi:n[:log|lin] with numbers lo, hi "
                             "and an integer n") from None
        if n < 1:
            raise ValueError(f"grid {spec!r}: n must be >= 1, got {n}")
        if mode not in ("lin", "log"):
            raise ValueError(f"grid {spec!r}: spacing must be 'lin' or 'log', got {mode!r}")
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"grid {spec!r}: lo and hi must be finite")
        if mode == "log":
            if lo <= 0 or hi <= 0:
                raise ValueError(f"grid {spec!r}: a log range needs lo, hi > 0")
            vals = np.logspace(math.log10(lo), math.log10(hi), n) if n > 1 else np.array([lo])
        else:
            vals = np.linspace(lo, hi, n) if n > 1 else np.array([lo])
        if mode == "lin" and _is_int(lo_s) and _is_int(hi_s) and np.allclose(vals, vals.round()):
            return key, [int(round(v)) for v in vals]
        return key, [float(f"{v:.12g}") for v in vals]
    if len(fields) > 1 and "[" not in rhs and '"' not in rhs and "'" not in rhs:
        raise ValueError(f"grid {spec!r}: a range is lo:hi:n[:log|lin]")
    values = [parse_value(v) for v in _split_top(rhs)]
    if _numeric(values) and any(isinstance(v, float) for v in values):
        values = [float(v) for v in values]  # one number type per axis: "1e-3,-1" is two floats
    return key, values


def _as_grids(grids) -> list[tuple[str, list]]:
    """Grids given as a mapping {key: values}, or an iterable of ``KEY=SPEC`` strings and
    (key, values) pairs."""
    if isinstance(grids, Mapping):
        items = list(grids.items())
    elif isinstance(grids, str):
        items = [parse_grid(grids)]
    else:
        items = [parse_grid(g) if isinstance(g, str) else tuple(g) for g in grids]
    out, seen = [], set()
    for key, values in items:
        if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
            values = [values]
        values = list(values)
        if key in seen:
            raise ValueError(f"grid key {key!r} given twice; list all its values in one grid")
        if not values:
            raise ValueError(f"grid {key!r} has no values")
        seen.add(key)
        out.append((key, values))
    return out


def grid_product(grids) -> list[dict]:
    """The cartesian product of the grids: one ``{key: value}`` overrides dict per run, the
    last grid varying fastest. ``grids`` as for :func:`run_sweep`."""
    g = _as_grids(grids)
    if not g:
        return [{}]
    keys = [k for k, _ in g]
    return [dict(zip(keys, combo)) for combo in product(*(v for _, v in g))]


def _check_runs(model_dir, base, stages, overrides: list[dict]) -> None:
    """Validate each run's model.toml (with its overrides) and the stage list before the
    cluster starts: a value no run can use (a non-integer count, alpha <= 2, an unknown key of
    [solver]) would otherwise become failed rows one by one. Raises ModelError naming them."""
    from .io import ModelError, validate_model
    from .pipeline import UnsupportedModelError, model_stages

    problems = []
    if stages is not None:
        try:
            model_stages(base, stages)
        except UnsupportedModelError as exc:
            problems.append(str(exc))
    for ov in overrides:
        rep = validate_model(model_dir, ov)
        problems += [f"{_fmt_overrides(ov)}: {p}" for p in rep.problems]
    if problems:
        raise ModelError(model_dir, problems + ["nothing was run"])


def _fmt_overrides(ov: dict) -> str:
    return " ".join(f"{k}={v!r}" for k, v in ov.items()) or "(no overrides)"


def check_override_keys(keys: Iterable[str], model_dir=None) -> None:
    """Refuse override keys of unknown tables, and unknown keys of the stage tables
    ([stage1], [stage2], [stage3]) before any run starts.

    Raises
    ------
    ModelError
        Listing every unknown key (a model.toml with these keys would fail the same way).
    """
    import dataclasses

    from . import stages
    from .io import TOP_KEYS, ModelError

    problems = []
    for key in keys:
        parts = key.split(".")
        if parts[0] not in TOP_KEYS:
            problems.append(f"override {key!r}: unknown table or key {parts[0]!r} (model.toml "
                            f"knows {sorted(TOP_KEYS)})")
        elif parts[0] in _STAGE_TABLES:
            cls_name, fixed = _STAGE_TABLES[parts[0]]
            allowed = {f.name for f in dataclasses.fields(getattr(stages, cls_name))} - fixed
            if len(parts) != 2 or parts[1] not in allowed:
                problems.append(f"override {key!r}: [{parts[0]}] has no key "
                                f"{'.'.join(parts[1:])!r}; allowed: {sorted(allowed)}")
    if problems:
        raise ModelError(model_dir if model_dir is not None else "(overrides)", problems)


# ---------------------------------------------------------------------------------------------
# Keys


def _named_files(d: Path, cfg) -> set[Path]:
    """Files in ``d`` that a string anywhere in model.toml names, and every file in a
    sub-folder of ``d`` that one names (``[stage3] layout_model``)."""
    out = set()
    if isinstance(cfg, str):
        p = d / cfg
        try:
            if p.is_file():
                out.add(p.resolve())
            elif cfg and p.is_dir() and p.resolve() != d.resolve() \
                    and d.resolve() in p.resolve().parents:
                out |= {f.resolve() for f in p.rglob("*") if f.is_file()}
        except (OSError, ValueError):
            pass
    elif isinstance(cfg, dict):
        for v in cfg.values():
            out |= _named_files(d, v)
    elif isinstance(cfg, list):
        for v in cfg:
            out |= _named_files(d, v)
    return out


def model_hash(model_dir) -> str:
    """SHA-256 of a model folder's model.toml and of the files it names (meshes, poses, a
    tet-mesh cache, every file of a folder it names such as ``[stage3] layout_model``;
    ``rest_tets.vtu`` and ``stage3_tets.vtu``, the default caches, if present), by relative
    path."""
    d = Path(model_dir).resolve()
    toml = d / "model.toml"
    cfg = tomllib.loads(toml.read_text())
    files = {toml.resolve()} | _named_files(d, cfg)
    for default in ("rest_tets.vtu", "stage3_tets.vtu"):
        if (d / default).is_file():
            files.add((d / default).resolve())
    return _files_digest(hashlib.sha256(), d, files)


def _files_digest(h, root: Path, files) -> str:
    """``h`` fed with each file's path relative to ``root`` and the SHA-256 of its bytes, in
    sorted order; its hex digest."""
    for p in sorted(files):
        h.update(os.path.relpath(p, root).encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    return h.hexdigest()


def with_override_files(model_dir, model_digest: str, overrides: Mapping) -> str:
    """``model_digest`` (:func:`model_hash`) extended by the contents of the folder's files
    that override values name (``--grid rest=other.obj``, ``poses=[...]``), so that a run
    with such an override is keyed by what the files hold, as model.toml's own are."""
    root = Path(model_dir).resolve()
    named = _named_files(root, list(overrides.values()))
    if not named:
        return model_digest
    return _files_digest(hashlib.sha256(model_digest.encode()), root, named)


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=True)


def run_key(model_digest: str, overrides: Mapping, stages=None, version: str | None = None,
            code: str | None = None) -> str:
    """The key of one run: 16 hex digits of SHA-256 over its full config (``version``: the
    package version, ``code``: the digest of its source, :func:`~characterdesign.pipeline.
    code_digest`; by default this process's)."""
    if version is None:
        from . import __version__ as version
    if code is None:
        from .pipeline import code_digest

        code = code_digest()
    cfg = {"model": model_digest,
           "overrides": {k: _key_value(_jsonable(v)) for k, v in overrides.items()},
           "stages": list(stages) if stages is not None else None, "version": version,
           "code": code}
    return hashlib.sha256(_canonical(cfg).encode()).hexdigest()[:16]


def _key_value(v):
    """A value as the key sees it: a whole-number float is that integer (``k=1,10`` and
    ``k=1e0:1e1:2:log`` are the same runs; the model reads them the same)."""
    if isinstance(v, float) and v.is_integer():
        return int(v)
    if isinstance(v, list):
        return [_key_value(x) for x in v]
    if isinstance(v, dict):
        return {k: _key_value(x) for k, x in v.items()}
    return v


def _jsonable(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (tuple, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


# ---------------------------------------------------------------------------------------------
# Atomic files


def _write_json(path: Path, obj) -> None:
    text = json.dumps(obj, indent=1, allow_nan=True).encode()
    _atomic_stream(path, lambda fh: fh.write(text))


# ---------------------------------------------------------------------------------------------
# One run (executed on a worker)


def _stage_iterations(st, rec: dict) -> int:
    """Solver iterations of a stage (``rec`` its design.json entry): stage 1's total (every
    eps step of every k_sparse, and the debias solve), stage 2's rounds (and the strings'
    start solve, when stage 2 made it), stage 3's total over its outer steps; a user layout's
    solve."""
    if "stage1" in rec:
        return int(rec["stage1"]["total_iterations"])
    if "stage3" in rec:
        return int(rec["stage3"]["total_iterations"])
    if "stage2" in rec:  # a start given by stage 1 is stage 1's solve: not counted again
        return (sum(int(r["iterations"]) for r in rec["stage2"]["rounds"]
                    if r["round"] != "start")
                + int(st.details.start.iterations if getattr(st.details, "start", None)
                      is not None else 0))
    return int(st.result.iterations)


def _budget_stopped(stage3: dict) -> bool:
    """Whether stage 3's time budget ended its continuation (``stage3``: design.json's
    ``stages[i].stage3``): its ``stop_reason``, or in a record of a version without it the
    ``stopped`` text's start."""
    if "stop_reason" in stage3:
        return stage3["stop_reason"] == "budget"
    return str(stage3.get("stopped") or "").startswith(_BUDGET_STOP)


def _config_columns(stage: str, config: dict) -> dict:
    """``config[STAGE].FIELD`` columns of a stage's resolved settings (design.json's
    ``stages[i].config``): numbers, strings, booleans and None as they are, lists and tables
    as JSON text."""
    return {f"config[{stage}].{k}": (json.dumps(v) if isinstance(v, (list, dict)) else v)
            for k, v in config.items()}


def _actuator_count(acts: dict) -> int:
    if "strings" in acts:
        return len(acts["strings"]["anchors"])
    if "rest_positions" in acts:
        return len(acts["rest_positions"])
    if "groups" in acts:
        return len(acts["groups"])
    return 0


def _summary_of(run) -> tuple[dict, dict]:
    """The metrics row and the arrays of a finished DesignRun."""
    from .pipeline import design_dict, design_json

    d = design_dict(run)
    m = run.model
    row: dict = {"model": m.name, "unit": m.unit, "size": m.size,
                 "elements": int(m.mesh.n_cells),
                 "stages": ",".join(st.name for st in run.stages)}
    total_it = 0
    for st, rec in zip(run.stages, d["stages"]):
        s = st.name
        it = _stage_iterations(st, rec)
        total_it += it
        row[f"max_error[{s}]"] = max(e["max"] for e in st.errors)
        row[f"mean_error[{s}]"] = float(np.mean([e["mean"] for e in st.errors]))
        row[f"distance[{s}]"] = float(st.result.distance)  # E_d (eq. 3) [unit^2]
        row[f"resim_max_distance[{s}]"] = float(st.resim["max_distance"])  # NaN: a pose failed
        row[f"n_actuators[{s}]"] = _actuator_count(rec["actuators"])
        row[f"iterations[{s}]"] = it
        row[f"seconds[{s}]"] = float(st.seconds)
        row[f"converged[{s}]"] = bool(st.result.success)
        row[f"resim_ok[{s}]"] = bool(st.resim["ok"])
        row[f"solver_status[{s}]"] = str(st.result.status)
        if "stage1" in rec:
            row[f"in_range[{s}]"] = bool(rec["stage1"]["in_range"])
            row[f"n_solves[{s}]"] = int(rec["stage1"]["n_solves"])
            row[f"note[{s}]"] = str(rec["stage1"]["status"])
            k = rec["stage1"]["k_sparse"]  # the selected path point's
            row[f"k_sparse[{s}]"] = float("nan") if k is None else float(k)
        if "stage2" in rec:
            row[f"accepted[{s}]"] = bool(rec["stage2"]["accepted"])
        if "stage3" in rec:
            row[f"binary[{s}]"] = bool(rec["stage3"]["binary"])
            row[f"stiff_elements[{s}]"] = int(rec["stage3"]["stiff_elements"])
            row[f"stopped[{s}]"] = str(rec["stage3"]["stopped"] or "")  # "": not stopped
            row[f"stop_reason[{s}]"] = str(rec["stage3"].get("stop_reason") or "")
            row[f"chosen[{s}]"] = str(rec["stage3"]["chosen"] or "")
        row.update(_config_columns(s, rec.get("config") or {}))
    final = d["stages"][-1]
    row["n_actuators"] = _actuator_count(final["actuators"])
    row["max_error"] = max(e["max"] for e in run.errors)
    row["mean_error"] = float(np.mean([e["mean"] for e in run.errors]))
    row["distance"] = float(run.result.distance)
    for e in run.errors:  # Table 1 per pose, of the final stage
        row[f"pose_max_error[{e['pose']}]"] = float(e["max"])
        row[f"pose_mean_error[{e['pose']}]"] = float(e["mean"])
    s1 = next((rec["stage1"] for rec in d["stages"] if "stage1" in rec), None)
    row["in_range"] = None if s1 is None else bool(s1["in_range"])
    row["iterations"] = total_it
    row["solver"] = final["solver"]["name"]
    row["design_seconds"] = float(run.seconds)
    row["resim_ok"] = bool(run.resim["ok"])
    row["budget_stopped"] = any(_budget_stopped(rec["stage3"])
                                for rec in d["stages"] if "stage3" in rec)
    arrays = {"x": np.asarray(run.result.x)}  # (n_poses, n, d) [unit]
    acts = final["actuators"]
    if "rest_positions" in acts:
        arrays["actuator_rest_positions"] = np.asarray(acts["rest_positions"], float)
        arrays["actuator_positions"] = np.asarray([p["positions"] for p in acts["poses"]], float)
        arrays["forces"] = np.asarray([p["forces_N"] for p in acts["poses"]], float)  # [N]
    elif "strings" in acts:
        s = acts["strings"]
        arrays["actuator_rest_positions"] = np.asarray(s["rest_attachment"], float)
        arrays["actuator_positions"] = np.asarray([p["attachment"] for p in s["poses"]], float)
        arrays["forces"] = np.asarray([p["tension_N"] for p in s["poses"]], float)  # [N]
        arrays["string_anchors"] = np.asarray(s["anchors"], float)
        arrays["string_lengths"] = np.asarray([p["length"] for p in s["poses"]], float)
    elif "groups" in acts:
        arrays["clamp_motions"] = np.asarray([p["motions"] for p in acts["poses"]], float)
    if run.final.name == "materials":
        arrays["rho"] = np.asarray(run.final.details.rho, float)  # (m,) 0 soft, 1 stiff
    arrays["design_json"] = np.array(design_json(d))
    return row, arrays


def _run_one(spec: dict) -> dict:
    """Load the model with the run's overrides, design it, write ``runs/KEY.npz`` and then
    ``runs/KEY.json``; return the summary. Exceptions are recorded, not raised."""
    from .io import load_model
    from .pipeline import design_model

    t0 = time.perf_counter()
    rec = {"schema": SUMMARY_SCHEMA, "key": spec["key"], "status": "failed", "error": None,
           "overrides": spec["overrides"], "config": spec["config"],
           "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
           "worker": f"{socket.gethostname()}:{os.getpid()}",
           "metrics": {"model": spec["config"].get("model"), "unit": spec["config"].get("unit")}}
    runs = Path(spec["out_dir"]) / RUNS
    try:
        model = load_model(spec["model_dir"], overrides=spec["overrides"])
        rec["metrics"]["load_seconds"] = time.perf_counter() - t0
        run = design_model(model, stages=spec["config"]["stages"])
        row, arrays = _summary_of(run)
        rec["metrics"].update(row)
        rec["status"] = ("not_converged" if not run.ok else
                         "out_of_range" if row.get("in_range") is False else
                         "budget_stopped" if row["budget_stopped"] else "ok")
        _atomic_stream(runs / f"{spec['key']}.npz", lambda fh: np.savez_compressed(fh, **arrays))
    except Exception as exc:  # a failed run is a result: recorded, the sweep goes on
        rec["error"] = f"{type(exc).__name__}: {exc}"
        rec["traceback"] = traceback.format_exc()
        log.info("run %s %s failed: %s", spec["key"], spec["overrides"], rec["error"])
    rec["metrics"]["seconds"] = time.perf_counter() - t0
    rec["finished_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    _write_json(runs / f"{spec['key']}.json", rec)
    return rec


# ---------------------------------------------------------------------------------------------
# The table


def _read_summaries(out: Path) -> dict[str, dict]:
    recs = {}
    for p in sorted((out / RUNS).glob("*.json")):
        if p.name.startswith("."):
            continue
        try:
            rec = json.loads(p.read_text())
        except (OSError, ValueError) as exc:  # not expected: summaries are replaced whole
            log.warning("skipping unreadable run summary %s: %s", p, exc)
            continue
        if rec.get("schema") == SUMMARY_SCHEMA and rec.get("key") == p.stem:
            recs[p.stem] = rec
    return recs


def _cell(v):
    """A table cell: lists and tables as JSON text (Parquet columns need one type)."""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def _table(recs: Iterable[dict]):
    """The runs table of summaries: key, status, error, the overrides, the main metrics, the
    rest alphabetically. ``attrs["overrides"]`` lists the override columns."""
    import pandas as pd

    recs = list(recs)
    okeys: list[str] = []
    for r in recs:
        okeys += [k for k in r["overrides"] if k not in okeys]
    rows = []
    for r in recs:
        row = {"key": r["key"], "status": r["status"], "error": r.get("error")}
        row.update({k: _cell(r["overrides"].get(k)) for k in okeys})
        row.update({k: v for k, v in r["metrics"].items() if k not in row})
        row["version"] = r["config"].get("version")
        # What keyed the run: which model folder, its content's hash, the package source's
        # digest (runs of an edited model or of other code differ here).
        row["model_dir"] = r["config"].get("model_dir")
        row["model_hash"] = r["config"].get("model_hash")
        row["code_digest"] = r["config"].get("code_digest")
        row["started_at"] = r.get("started_at")
        row["worker"] = r.get("worker")
        rows.append(row)
    df = pd.DataFrame(rows)
    if df.empty:
        df = pd.DataFrame(columns=_LEAD + okeys + _MAIN)
    for c in _MAIN:
        if c not in df:
            df[c] = np.nan
    rest = sorted(c for c in df.columns if c not in _LEAD + okeys + _MAIN)
    df = df[_LEAD + okeys + _MAIN + rest]
    for c in df.columns:
        if df[c].dtype == object:
            vals = df[c].dropna()
            kinds = {type(v) for v in vals}
            if kinds <= {int, float} and kinds:
                df[c] = df[c].astype(float)
            elif len(kinds) > 1:
                df[c] = df[c].map(lambda v: None if v is None or v != v else str(v))
            else:
                df[c] = df[c].map(lambda v: None if isinstance(v, float) and v != v else v)
    for c in df.columns:  # integers stay integers beside a failed run's missing value
        vals = [row[c] for row in rows if row.get(c) is not None and row[c] == row[c]]
        if vals and all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))
                        for v in vals) and len(vals) < len(rows):
            df[c] = df[c].astype("Int64")
    df = df.sort_values(okeys + ["key"] if okeys else ["key"], kind="stable",
                        ignore_index=True)
    df.attrs["overrides"] = okeys
    return df


def _write_table(out: Path, recs: Iterable[dict]):
    df = _table(recs)
    _atomic_stream(out / TABLE, lambda fh: df.to_parquet(fh, index=False))
    return df


def rebuild_table(out_dir):
    """Rewrite ``out_dir/runs.parquet`` from the run summaries ``runs/*.json``; return it."""
    out = Path(out_dir)
    return _write_table(out, _read_summaries(out).values())


def read_sweep(out_dir, *, all_runs: bool = False):
    """The runs table of a sweep folder (a pandas.DataFrame, one row per finished run); rebuilt
    from the run summaries if ``runs.parquet`` is missing or does not list every run.

    By default only the runs of the folder's last sweep (the keys its ``sweep.json`` lists:
    that sweep's grid on the model and code as they were then), not those of an earlier sweep
    of an edited model, of other code or of another grid that the folder also holds
    (``runs.parquet`` lists them all; their ``model_hash``, ``model_dir`` and ``code_digest``
    columns tell them apart). ``all_runs=True``: every run; so also without a sweep.json."""
    import pandas as pd

    out = Path(out_dir)
    recs = _read_summaries(out)
    df = None
    if (out / TABLE).is_file():
        df = pd.read_parquet(out / TABLE)
        if set(df["key"]) != set(recs):
            df = None
    if df is None:
        if not recs and not (out / RUNS).is_dir():
            raise FileNotFoundError(f"{out} is not a sweep folder (no {RUNS}/ and no {TABLE})")
        df = _write_table(out, recs.values())
    if all_runs:
        return df
    try:
        keys = json.loads((out / MANIFEST).read_text())["keys"]
    except FileNotFoundError:
        log.warning("%s has no %s: every run is listed", out, MANIFEST)
        return df
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("%s is unreadable (%s): every run is listed", out / MANIFEST, exc)
        return df
    mine = df[df["key"].isin(list(keys))].reset_index(drop=True)
    mine.attrs = dict(df.attrs)
    if len(mine) < len(df):
        log.info("%s: %d of %d runs are of other sweeps (another model version, code or grid) "
                 "and are left out (all_runs=True or --all-runs lists them)", out,
                 len(df) - len(mine), len(df))
    return mine


# ---------------------------------------------------------------------------------------------
# The sweep


class _Cluster:
    """A Dask client on a new LocalCluster, or on an existing scheduler; closes what it
    opened."""

    def __init__(self, scheduler, n_workers, log_level=logging.WARNING):
        self.scheduler, self.n_workers, self.log_level = scheduler, n_workers, log_level
        self.cluster = self.client = None

    def __enter__(self):
        from distributed import Client, LocalCluster

        # The scheduler's and nannies' start/stop chatter: distributed's import sets its
        # logger to INFO with a handler of its own, whatever the caller's logging says. It is
        # held at ``log_level`` (WARNING by default) while the cluster runs.
        dlog = logging.getLogger("distributed")
        self._old_level = dlog.level
        if self.log_level is not None:
            dlog.setLevel(self.log_level)
        try:
            return self._start(Client, LocalCluster)
        except BaseException:
            self.__exit__(None, None, None)  # the level restored, a half-made cluster closed
            raise

    def _start(self, Client, LocalCluster):
        if self.scheduler is None:
            self.cluster = LocalCluster(n_workers=self.n_workers, threads_per_worker=1,
                                        processes=True, dashboard_address=None,
                                        silence_logs=logging.WARNING)
            self.client = Client(self.cluster)
            log.info("local Dask cluster with %d worker processes", self.n_workers)
        else:
            self.client = Client(self.scheduler, timeout="30s")
            log.info("Dask scheduler %s: %d workers", self.scheduler,
                     len(self.client.scheduler_info().get("workers", {})))
        return self.client

    def __exit__(self, *exc):
        try:
            if self.client is not None:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            if self.log_level is not None:
                logging.getLogger("distributed").setLevel(self._old_level)
        return False


def run_sweep(model_dir, grids, out_dir, *, scheduler: str | None = None, n_workers: int = 2,
              stages=None, progress=None, retry_failed: bool = False,
              table_interval: float = 1.0, dask_log_level: int | None = logging.WARNING,
              check_runs: bool = True):
    """Design a model for every point of a grid of model.toml overrides, on Dask.

    Parameters
    ----------
    model_dir : model folder.
    grids : ``{key: values}``, or a list of ``"KEY=SPEC"`` strings (:func:`parse_grid`) and
        ``(key, values)`` pairs; the runs are their cartesian product.
    out_dir : sweep folder (created); finished runs in it are skipped.
    scheduler : address of an existing Dask scheduler (``"tcp://HOST:PORT"``); None starts a
        local cluster of ``n_workers`` processes with one thread each.
    stages : stages to run (as ``design_model(stages=...)``), None for the model's own.
    progress : optional ``callable(done, total, row)`` after each run computed in this call
        (``row`` is the run's table row as a dict); an exception in it stops the sweep (the
        runs finished so far are kept).
    retry_failed : rerun keys whose summary says ``"failed"``.
    table_interval : rewrite ``runs.parquet`` at most this often while runs finish [s]
        (always at the end).
    dask_log_level : level of the ``distributed`` logger while the local cluster runs (its
        import sets INFO, with its own handler: each worker's start and stop); None leaves it.
    check_runs : validate every run to do (its model.toml with the overrides, as
        ``characterdesign validate --set`` does, and the stages) before the cluster starts,
        and refuse the sweep if one is invalid; False skips that (each run's mesh is read
        once more; an invalid run then fails and is recorded as ``"failed"``).

    Returns
    -------
    pandas.DataFrame
        The rows of this sweep's runs, in grid order (``runs.parquet`` lists every run in the
        folder, earlier sweeps' included).

    Raises
    ------
    ModelError
        The model folder is invalid, an override key is unknown, or (``check_runs``) a run's
        configuration is invalid: before any run starts, naming each.
    ValueError
        A malformed grid.
    """
    from . import __version__
    from .io import load_model
    from .pipeline import code_digest

    model_dir = Path(model_dir).resolve()
    out = Path(out_dir).resolve()
    g = _as_grids(grids)
    combos = grid_product(g)
    check_override_keys([k for k, _ in g], model_dir)
    stages = list(stages) if stages is not None else None
    base = load_model(model_dir)  # validates the folder (and caches a 3D tet mesh) once
    digest = model_hash(model_dir)
    code = code_digest()
    config = {"model_dir": str(model_dir), "model_hash": digest, "stages": stages,
              "version": __version__, "code_digest": code, "model": base.name,
              "unit": base.unit}
    specs: dict[str, dict] = {}
    for ov in combos:
        ov = {k: _jsonable(v) for k, v in ov.items()}
        key = run_key(with_override_files(model_dir, digest, ov), ov, stages, __version__,
                      code)
        specs.setdefault(key, {"key": key, "overrides": ov, "config": config,
                               "model_dir": str(model_dir), "out_dir": str(out)})
    recs = _read_summaries(out)
    others = sorted({r.get("config", {}).get("model") or "?" for r in recs.values()
                     if r.get("config", {}).get("model_hash") != digest})
    if others:
        log.warning("%s also holds runs of another model or model version (%s): %s lists "
                    "them too (column model_hash); read_sweep and sweep-plot show this "
                    "sweep's runs only unless asked for all (all_runs=True, --all-runs)",
                    out, ", ".join(others), TABLE)
    todo = [k for k in specs
            if k not in recs or (retry_failed and recs[k]["status"] == "failed")]
    if check_runs:
        _check_runs(model_dir, base, stages, [specs[k]["overrides"] for k in todo])
    (out / RUNS).mkdir(parents=True, exist_ok=True)
    _write_json(out / MANIFEST, {**config,
                                 "grids": {k: [_jsonable(v) for v in vals] for k, vals in g},
                                 "keys": list(specs)})
    log.info("sweep of %s: %d runs, %d finished before, %d to run", base.name, len(specs),
             len(specs) - len(todo), len(todo))
    if todo:
        with _Cluster(scheduler, n_workers, dask_log_level) as client:
            _compute(client, [specs[k] for k in todo], out, recs, progress, table_interval)
    df = _write_table(out, {**_read_summaries(out), **recs}.values())
    mine = df.set_index("key").loc[[k for k in specs if k in recs]].reset_index()
    mine.attrs = dict(df.attrs)
    return mine


def _compute(client, specs: list[dict], out: Path, recs: dict, progress,
             table_interval: float) -> None:
    """Submit the runs, collect summaries as they finish, keep the table current."""
    from distributed import as_completed

    futures = {client.submit(_run_one, s, key=f"characterdesign-sweep-{s['key']}", pure=False,
                             retries=0): s for s in specs}
    last = time.monotonic()
    done = 0
    try:
        for fut in as_completed(futures):
            s = futures[fut]
            try:
                rec = fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or the task was lost
                rec = {"schema": SUMMARY_SCHEMA, "key": s["key"], "status": "failed",
                       "error": f"{type(exc).__name__}: {exc}", "overrides": s["overrides"],
                       "config": s["config"],
                       "metrics": {"model": s["config"].get("model"),
                                   "unit": s["config"].get("unit")}}
                _write_json(out / RUNS / f"{s['key']}.json", rec)
            recs[s["key"]] = rec
            done += 1
            log.debug("run %s %s: %s", s["key"], s["overrides"], rec["status"])
            if time.monotonic() - last >= table_interval:
                _write_table(out, recs.values())
                last = time.monotonic()
            if progress is not None:
                progress(done, len(specs), _table([rec]).iloc[0].to_dict())
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            log.warning("sweep stopped: cancelling %d runs; rerun to resume", len(pending))
            client.cancel(pending)
        # Every summary in the folder (another sweep into it may have added some meanwhile).
        _write_table(out, {**_read_summaries(out), **recs}.values())


# ---------------------------------------------------------------------------------------------
# Plot


def _numeric(values) -> bool:
    return all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
               for v in values)


def _wide(values) -> bool:
    """Positive values over more than a decade: a log axis."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return v.size > 0 and v.min() > 0 and v.max() / v.min() > 10


# Hollow markers of the finished runs that are not ok (failed runs: a red x at the bottom).
_STATUS_MARKERS = {"budget_stopped": "v", "out_of_range": "^", "not_converged": "D"}


def plot_sweep(table, out_png, *, x: str | None = None, y: str = "max_error",
               count: str = "n_actuators", group: str | None = None,
               title: str | None = None) -> Path:
    """Error and actuator count against a swept weight, and error against actuator count
    (the paper's Fig. 3): a PNG written atomically with matplotlib's Agg canvas.

    The lines (and the coloured points) are the ``ok`` runs only; a finished run of another
    status (``budget_stopped``, ``out_of_range``, ``not_converged``) is a hollow marker of its
    own in the legend, a ``failed`` one a red x at the bottom; the title counts the runs per
    status.

    Parameters
    ----------
    table : the runs table (:func:`run_sweep`, :func:`read_sweep`).
    out_png : image path.
    x : the swept column; default the first override column with more than one value.
    y : error column (``max_error``, ``mean_error``, ``max_error[STAGE]``, ...) [model unit].
    count : actuator-count column.
    group : a second override column drawn as one line per value (default: the next override
        column with more than one value, if any).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm, Normalize
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    df = table
    okeys = list(df.attrs.get("overrides") or
                 [c for c in df.columns if c not in _LEAD + _MAIN and "[" not in c
                  and c.split(".")[0] in _override_tables()])
    varied = [c for c in okeys if c in df and df[c].nunique(dropna=True) > 1]
    if x is None:
        if not varied:
            raise ValueError("the table has no override column with more than one value; "
                             "name the x column")
        x = varied[0]
    for c in (x, y, count):
        if c not in df:
            raise ValueError(f"no column {c!r} in the runs table; columns: {list(df.columns)}")
    if group is None:
        group = next((c for c in varied if c != x), None)
    missing = df[x].isna()
    if missing.any():  # runs of another sweep in the folder, without this override
        log.warning("%d runs have no %s (another sweep's, in the same folder): not drawn",
                    int(missing.sum()), x)
        df = df[~missing]
    done = df[df["status"] != "failed"]  # every run with results (the axes' scales)
    ok = df[df["status"] == "ok"]
    failed = df[df["status"] == "failed"]
    order = {s: i for i, s in enumerate(STATUSES)}
    # Finished runs that are not ok: points of their own, never on the lines.
    others = [(s, done[done["status"] == s])
              for s in sorted(set(done["status"]) - {"ok"}, key=lambda s: order.get(s, 99))]
    xs_all = df[x].dropna().tolist()
    numeric = _numeric(xs_all)
    cats = sorted(set(map(str, xs_all))) if not numeric else None

    def xpos(col):
        return col.astype(float) if numeric else col.astype(str).map(cats.index).astype(float)

    unit = done["unit"].dropna().iloc[0] if "unit" in done and done["unit"].notna().any() else ""
    fig = Figure(figsize=(11, 4.2))
    FigureCanvasAgg(fig)
    ax, ax_r = fig.subplots(1, 2)
    ax_n = ax.twinx()
    groups = [(None, ok)] if group is None else list(ok.groupby(group, dropna=False))
    for i, (gv, part) in enumerate(groups):
        if part.empty:  # no ok run: no line (and no legend entry)
            continue
        part = part.sort_values(x, key=xpos)
        label = "" if gv is None else f"{group}={gv}"
        ax.plot(xpos(part[x]), part[y], "o-", color=f"C{i}", label=f"{y} {label}".strip())
        ax_n.plot(xpos(part[x]), part[count], "s--", color=f"C{i}", alpha=0.5, ms=4,
                  label=f"{count} {label}".strip())
    for s, part in others:  # hollow, one marker per status
        mk = _STATUS_MARKERS.get(s, "X")
        ax.plot(xpos(part[x]), part[y], linestyle="none", marker=mk, mfc="none", mec="k",
                ms=8, label=f"{s} ({len(part)})")
        ax_n.plot(xpos(part[x]), part[count], linestyle="none", marker=mk, mfc="none",
                  mec="0.5", ms=5)
    if len(failed):  # at the bottom of the axes
        fx = xpos(failed[x].dropna())
        ax.plot(fx, np.full(len(fx), 0.03), "x", color="red", ms=8,
                transform=ax.get_xaxis_transform(), label=f"failed ({len(failed)})")
    if numeric and _wide(xs_all):
        ax.set_xscale("log")
    if not numeric:
        ax.set_xticks(range(len(cats)), cats)
    if _wide(done[y]):
        ax.set_yscale("log")
    ax.set_xlabel(x)
    ax.set_ylabel(f"{y} [{unit}]" if unit else y)
    ax_n.set_ylabel(count)
    ax_n.yaxis.set_major_locator(MaxNLocator(integer=True))
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax_n.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="best")
    cx = xpos(ok[x]).to_numpy()
    norm = (LogNorm(cx.min(), cx.max()) if numeric and _wide(cx) and cx.size
            else Normalize(*(cx.min(), cx.max()) if cx.size else (0, 1)))
    sc = ax_r.scatter(ok[count], ok[y], c=cx, cmap="viridis", norm=norm, s=36,
                      label=f"ok ({len(ok)})" if len(ok) else None)
    for s, part in others:
        ax_r.scatter(part[count], part[y], marker=_STATUS_MARKERS.get(s, "X"),
                     facecolors="none", edgecolors="k", s=48, label=f"{s} ({len(part)})")
    if others:
        ax_r.legend(fontsize=7, loc="best")
    cb = fig.colorbar(sc, ax=ax_r)
    cb.set_label(f"{x} (ok runs)")
    if not numeric:
        cb.set_ticks(range(len(cats)), labels=cats)
    ax_r.set_xlabel(count)
    ax_r.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax_r.set_ylabel(f"{y} [{unit}]" if unit else y)
    if _wide(done[y]):
        ax_r.set_yscale("log")
    model = done["model"].dropna().iloc[0] if "model" in done and done["model"].notna().any() \
        else ""
    counts = df["status"].value_counts().to_dict()
    per_status = ", ".join(f"{counts[s]} {s}" for s in sorted(counts,
                                                                key=lambda s: order.get(s, 99)))
    fig.suptitle(title or f"{model}: sweep over {x} ({len(df)} runs: {per_status})")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    _atomic_stream(out_png, lambda fh: fig.savefig(fh, format="png", dpi=110))
    return out_png


def _override_tables():
    from .io import TOP_KEYS

    return TOP_KEYS


# ---------------------------------------------------------------------------------------------
# Command line (registered by characterdesign.cli.build_parser)


def add_sweep_parsers(sub) -> None:
    """Add ``sweep`` and ``sweep-plot`` to the CLI's subparsers."""
    s = sub.add_parser("sweep", help="design a model over a grid of model.toml overrides, on "
                                     "Dask (resumable)")
    s.add_argument("model_dir")
    s.add_argument("--grid", action="append", required=True, metavar="KEY=SPEC",
                   help="e.g. stage1.k_init=1e-3:1e1:9:log, stage3.k_smooth=0:1:5:lin or "
                        "solver.name=ipopt,alm; several --grid give their product")
    s.add_argument("--out", required=True, help="sweep folder (finished runs are skipped)")
    s.add_argument("--scheduler", help="existing Dask scheduler, tcp://HOST:PORT (default: a "
                                       "local cluster)")
    s.add_argument("--workers", type=int, default=2, help="local cluster worker processes "
                                                          "(default 2)")
    s.add_argument("--stages", help="comma-separated stages, as for design")
    s.add_argument("--retry-failed", action="store_true", help="rerun runs recorded as failed")
    s.set_defaults(func=_cmd_sweep)
    p = sub.add_parser("sweep-plot", help="plot error and actuator count vs a swept weight")
    p.add_argument("sweep_dir")
    p.add_argument("--all-runs", action="store_true",
                   help="every run in the folder, not only the last sweep's (sweep.json): "
                        "also those of an edited model or of other code")
    p.add_argument("--x", help="swept column (default: the first varied override)")
    p.add_argument("--y", default="max_error", help="error column (default max_error)")
    p.add_argument("--out", help="image (default SWEEP_DIR/sweep.png)")
    p.set_defaults(func=_cmd_sweep_plot)


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _missing_sweep_packages() -> list[str]:
    """The packages of the ``sweeps`` extra that cannot be imported."""
    import importlib.util

    return [name for name in ("distributed", "pandas", "pyarrow")
            if importlib.util.find_spec(name) is None]


def _cmd_sweep(args) -> int:
    import sys

    from .io import ModelError

    missing = _missing_sweep_packages()
    if missing:
        print(f"error: sweeps need {', '.join(missing)}: pip install 'characterdesign[sweeps]' "
              "(in a checkout: pip install -e '.[sweeps]')", file=sys.stderr)
        return 2
    if getattr(args, "verbose", 0) < 1:  # the scheduler's and nannies' start/stop chatter
        import distributed  # noqa: F401  (its import sets its loggers to INFO)

        logging.getLogger("distributed").setLevel(logging.WARNING)
    try:
        grids = [parse_grid(g) for g in args.grid]
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    quiet = getattr(args, "quiet", False)

    def show(done, total, row):
        if quiet:  # -q: failures and the summary line only
            return
        ov = " ".join(f"{k}={_fmt(row.get(k))}" for k, _ in grids)
        if row["status"] == "failed":
            what = f"FAILED: {row['error']}"
        else:
            what = (f"{row['status']}, {int(row['n_actuators'])} actuators, max error "
                    f"{row['max_error']:.4g} {row.get('unit') or ''}, {row['seconds']:.1f} s")
        print(f"[{done}/{total}] {row['key']} {ov}: {what}", flush=True)

    try:
        table = run_sweep(args.model_dir, grids, args.out, scheduler=args.scheduler,
                          n_workers=args.workers,
                          stages=[s.strip() for s in args.stages.split(",")] if args.stages
                          else None,
                          progress=show, retry_failed=args.retry_failed,
                          dask_log_level=None if getattr(args, "verbose", 0) >= 1
                          else logging.WARNING)
    except (ModelError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the sweep folder cannot be made or written
        print(f"error: sweep folder {args.out}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; finished runs are kept: run the same command again to resume",
              file=sys.stderr)
        return 130
    cols = ["key"] + [k for k, _ in grids] + ["status", *_MAIN]
    if not quiet:
        print()
        print(table[[c for c in cols if c in table]].to_string(index=False))
    for _, r in table[table["status"] == "failed"].iterrows():
        print(f"{r['key']}: {r['error']}")
    counts = table["status"].value_counts().to_dict()
    print(f"\n{len(table)} runs: " + ", ".join(f"{counts.get(s, 0)} {s}" for s in STATUSES)
          + f"; table {Path(args.out) / TABLE}")
    return 0 if counts.get("ok", 0) == len(table) else 1


def _cmd_sweep_plot(args) -> int:
    import sys

    try:
        table = read_sweep(args.sweep_dir, all_runs=args.all_runs)
        out = plot_sweep(table, args.out or Path(args.sweep_dir) / "sweep.png", x=args.x,
                         y=args.y)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
