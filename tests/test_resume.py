"""Checkpointed stages: an interrupted design resumes at the first unfinished stage and ends
with the same design as an uninterrupted run; stale checkpoints are not trusted.

The model is a 40 x 8 mm bar (64 triangles, tests/conftest.py) posed by two planted pins; stage 1 picks the pins,
stage 2 slides them."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import write_pinned_bar_model

from characterdesign.io import load_model
from characterdesign.pipeline import design_model, write_results

MODEL_TOML = """name = "resumebar"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj", "pose2.obj"]
thickness = 5.0
stages = ["actuation", "locations"]

[actuators]
kind = "pin"
count = [1, 3]

[solver]
name = "ipopt-gn"
"""


def _write_model(d: Path) -> Path:
    # The second pin sits mid-way along the top, so stage 2 has work.
    return write_pinned_bar_model(d, MODEL_TOML, nx=16, pin_points=([0, 4], [27, 8]),
                                  displacements=(((0, 0), (2, 5)), ((0, 0), (-1, -4))))


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return _write_model(tmp_path_factory.mktemp("resume") / "resumebar")


@pytest.fixture(scope="module")
def reference(model_dir, tmp_path_factory):
    """An uninterrupted run (no checkpoints)."""
    return design_model(load_model(model_dir))


def _same_design(a, b):
    assert [s.name for s in a.stages] == [s.name for s in b.stages]
    for sa, sb in zip(a.stages, b.stages):
        size = a.model.size
        assert np.max(np.abs(sa.result.x - sb.result.x)) < 1e-6 * size, sa.name
        assert abs(sa.result.distance - sb.result.distance) <= 1e-6 * max(sa.result.distance,
                                                                         1e-12)
    ta = next(t for t in a.final.terms if hasattr(t, "rest_positions"))
    tb = next(t for t in b.final.terms if hasattr(t, "rest_positions"))
    np.testing.assert_allclose(ta.rest_positions(a.model.mesh.vertices),
                               tb.rest_positions(b.model.mesh.vertices), atol=1e-6)


class _Stop(KeyboardInterrupt):
    pass


def test_interrupted_in_stage_2_resumes_at_stage_2(model_dir, reference, tmp_path):
    out = tmp_path / "out"
    seen = []

    def ctrl_c_in_stage_2(msg):
        seen.append(msg)
        if msg.startswith("stage 2"):
            raise _Stop  # as if Ctrl-C arrived during stage 2

    with pytest.raises(_Stop):
        design_model(load_model(model_dir), checkpoint_dir=out, progress=ctrl_c_in_stage_2)
    ck = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert ck == ["1-actuation.pkl"]  # stage 1 kept, nothing of stage 2, no temporary file

    msgs = []
    run = design_model(load_model(model_dir), checkpoint_dir=out, progress=msgs.append)
    assert run.stages[0].restored and not run.stages[1].restored
    assert any("restored from the checkpoint" in m for m in msgs)
    assert not any(m.startswith("stage 1:") for m in msgs)  # stage 1 not recomputed
    assert any(m.startswith("stage 2") for m in msgs)
    _same_design(run, reference)
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "1-actuation.pkl", "2-locations.pkl"]
    # A restored run writes a complete results folder.
    again = design_model(load_model(model_dir), checkpoint_dir=out)
    assert all(s.restored for s in again.stages)
    # Files of an earlier run with a material stage: not left to look like this run's.
    (out / ".characterdesign-results").touch()  # as that run's write_results left it
    (out / "fabrication").mkdir()
    (out / "fabrication" / "soft.stl").write_text("solid soft\nendsolid soft\n")
    (out / "design.json").write_text('{"stages": "an older run"}')
    write_results(again, out, render=False)
    # fabrication/ made anew for this all-soft design: the earlier layout's file is gone
    fab = json.loads((out / "design.json").read_text())["fabrication"]
    assert sorted(p.name for p in (out / "fabrication").iterdir()) == sorted(
        Path(f).name for f in fab["files"].values())
    assert fab["warnings"] == []
    d = json.loads((out / "design.json").read_text())
    assert [s["name"] for s in d["stages"]] == ["initial_actuation", "locations"]
    assert (out / "poses.vtu").is_file() and (out / "sparsity_path.png").is_file()


def test_a_folder_of_other_files_is_not_cleaned_out(model_dir, tmp_path):
    """write_results removes an earlier run's renders and fabrication folder, but a folder
    that never held results (no marker, no design.json of this package) is refused before
    anything is written or removed; the CLI refuses it before computing."""
    from characterdesign.pipeline import ResultsFolderError

    proj = tmp_path / "proj"
    (proj / "fabrication").mkdir(parents=True)
    (proj / "fabrication" / "my_cad.step").write_text("x")
    (proj / "render_notes.png").write_text("mine")
    (proj / "notes.txt").write_text("mine")
    run = design_model(load_model(model_dir, overrides={"stages": ["actuation"],
                                                        "stage1.max_candidates": 20}))
    with pytest.raises(ResultsFolderError, match="render_notes.png"):
        write_results(run, proj, render=False)
    assert (proj / "fabrication" / "my_cad.step").read_text() == "x"
    assert (proj / "render_notes.png").read_text() == "mine"
    assert sorted(p.name for p in proj.iterdir()) == ["fabrication", "notes.txt",
                                                      "render_notes.png"]
    res = subprocess.run([sys.executable, "-m", "characterdesign.cli", "design",
                          str(model_dir), "--out", str(proj)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and "holds" in res.stderr and "render_notes.png" in res.stderr
    assert not (proj / "checkpoints").exists()
    # An older version's results folder whose write was cut after it removed design.json
    # (no marker then): its stage checkpoints say whose it is.
    older = tmp_path / "older"
    (older / "checkpoints").mkdir(parents=True)
    (older / "checkpoints" / "1-actuation.pkl").write_bytes(b"")
    (older / "poses.vtu").write_text("old")
    write_results(run, older, render=False)
    assert (older / "design.json").is_file()
    # Other files only: fine, and they stay.
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    write_results(run, other, render=False)
    assert (other / "notes.txt").read_text() == "mine" and (other / "design.json").is_file()
    assert (other / ".characterdesign-results").exists()


def test_ctrl_c_inside_an_ipopt_solve_is_not_taken_for_a_result(model_dir, monkeypatch,
                                                                 tmp_path):
    """A real SIGINT while IPOPT iterates in stage 2: casadi catches its KeyboardInterrupt and
    ends IPOPT with a failure status. The run must stop (not carry on, not checkpoint stage 2
    as a failed result)."""
    import characterdesign.solvers.ipopt as ipopt_mod

    out = tmp_path / "out"
    fired = []
    inner = ipopt_mod._IterationClock.eval

    def eval_with_ctrl_c(self, arg):
        if not fired and len(self.times) == 2 and (out / "checkpoints" /
                                                   "1-actuation.pkl").exists():
            fired.append(True)
            signal.raise_signal(signal.SIGINT)  # as the terminal sends it
        return inner(self, arg)

    monkeypatch.setattr(ipopt_mod._IterationClock, "eval", eval_with_ctrl_c)
    with pytest.raises(KeyboardInterrupt):
        design_model(load_model(model_dir), checkpoint_dir=out)
    assert fired
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["1-actuation.pkl"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored


def test_restart_and_changed_inputs_recompute(model_dir, tmp_path):
    out = tmp_path / "out"
    design_model(load_model(model_dir), checkpoint_dir=out, stages=["actuation"])
    first = (out / "checkpoints" / "1-actuation.pkl").stat().st_mtime_ns
    run = design_model(load_model(model_dir), checkpoint_dir=out, stages=["actuation"],
                       restart=True)
    assert not run.stages[0].restored
    assert (out / "checkpoints" / "1-actuation.pkl").stat().st_mtime_ns > first
    # Another stage-1 setting: the checkpoint is stale and not used.
    other = load_model(model_dir, overrides={"stage1.max_candidates": 20})
    run = design_model(other, checkpoint_dir=out, stages=["actuation"])
    assert not run.stages[0].restored
    # A stage-2 setting does not touch stage 1's checkpoint.
    run = design_model(load_model(model_dir, overrides={"stage2.max_rounds": 2,
                                                        "stage1.max_candidates": 20}),
                       checkpoint_dir=out)
    assert run.stages[0].restored and not run.stages[1].restored
    # A corrupt checkpoint is ignored with a warning, never trusted.
    (out / "checkpoints" / "2-locations.pkl").write_bytes(b"not a pickle")
    run = design_model(load_model(model_dir, overrides={"stage2.max_rounds": 2,
                                                        "stage1.max_candidates": 20}),
                       checkpoint_dir=out)
    assert run.stages[0].restored and not run.stages[1].restored


def test_checkpoint_key_covers_every_target_vertex(model_dir):
    """The solves start from the full target poses: an interior vertex moved in a pose file
    (not a tracked point) makes another key."""
    import dataclasses

    from characterdesign.pipeline import stage_key

    m = load_model(model_dir)
    inner = np.setdiff1d(np.arange(m.mesh.n_vertices), m.mesh.boundary_vertices)
    assert inner.size and m.full_targets is not None
    moved = m.full_targets.copy()
    moved[0, inner[0]] += 0.1
    key = stage_key(m, "ipopt-gn", {}, ["actuation"])
    assert stage_key(m, "ipopt-gn", {}, ["actuation"]) == key
    assert stage_key(dataclasses.replace(m, full_targets=moved), "ipopt-gn", {},
                     ["actuation"]) != key


def test_checkpoint_key_covers_model_fields_changed_in_python(model_dir):
    """A Model changed with dataclasses.replace (the TOML table untouched) gets another key:
    a stiffer material, fewer user pins, another thickness, another fixed group, an array
    element beyond what str() of an array shows."""
    import dataclasses

    from characterdesign.pipeline import stage_key

    m = load_model(model_dir)
    key = stage_key(m, "ipopt-gn", {}, ["actuation"])
    verts = np.arange(2000) % m.mesh.n_vertices
    big = np.arange(2000) % m.mesh.n_vertices
    big[1000] = (big[1000] + 1) % m.mesh.n_vertices  # hidden in str()'s "..."
    changed = [
        dataclasses.replace(m, soft=dataclasses.replace(m.soft, mu=10 * m.soft.mu)),
        dataclasses.replace(m, actuator_vertices=np.array([0, 1, 2])),
        dataclasses.replace(m, thickness=2 * m.thickness),
        dataclasses.replace(m, fixed_groups=[np.array([0, 1])]),
    ]
    keys = {stage_key(c, "ipopt-gn", {}, ["actuation"]) for c in changed}
    assert key not in keys and len(keys) == len(changed)
    a = stage_key(dataclasses.replace(m, fixed_groups=[verts]), "ipopt-gn", {}, ["actuation"])
    b = stage_key(dataclasses.replace(m, fixed_groups=[big]), "ipopt-gn", {}, ["actuation"])
    assert a != b


def test_cli_killed_with_sigkill_resumes(model_dir, reference, tmp_path):
    """kill -9 of `characterdesign design` as soon as stage 1 is checkpointed; the rerun of
    the same command finishes with the uninterrupted run's design."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "characterdesign.cli", "design", str(model_dir), "--out",
           str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    ck = out / "checkpoints" / "1-actuation.pkl"
    t0 = time.monotonic()
    while not ck.exists() and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert ck.exists(), proc.stdout.read().decode()
    assert not (out / "design.json").exists() or (out / "checkpoints" / "2-locations.pkl").exists()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "restored from checkpoint" in res.stdout
    d = json.loads((out / "design.json").read_text())
    ref_final = reference.final
    x = np.array(d["stages"][-1]["actuators"]["rest_positions"])
    np.testing.assert_allclose(
        x, next(t for t in ref_final.terms if hasattr(t, "attachment_points")).attachment_points(
            reference.model.mesh.vertices), atol=1e-6)
    assert abs(d["stages"][-1]["errors"][0]["max"] - ref_final.errors[0]["max"]) < 1e-6


def test_a_stage_solver_key_sets_that_stage_and_the_run_argument_wins(model_dir):
    """``[stage2] solver`` picks stage 2's solver (stage 1 keeps ``[solver].name``); the run's
    ``solver`` argument (the CLI's ``--solver``) overrides both; a bad name is a model error."""
    model = load_model(model_dir, overrides={"stage2.solver": "ipopt"})
    run = design_model(model)
    assert run.stages[0].result.solver == "ipopt-gn"
    assert run.stages[1].details.result.solver == "ipopt"
    run = design_model(model, solver="ipopt-gn")
    assert run.stages[1].details.result.solver == "ipopt-gn"
    with pytest.raises(ValueError, match=r"\[stage2\]\.solver must be"):
        load_model(model_dir, overrides={"stage2.solver": "newton"})
    with pytest.raises(ValueError, match=r"\[stage1\] must be a table"):
        load_model(model_dir, overrides={"stage1": "ipopt"})
