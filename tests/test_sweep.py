"""Weight sweeps on Dask: grids, model.toml overrides, a killed sweep resumed without
recomputing, a failing configuration recorded, the Parquet table and the Fig. 3-like plot.

The model is a 40 x 8 mm bar of 32 triangles posed by two planted pins (forward-simulated, so
the targets are reachable); stage 1 picks 1-3 pins from the boundary. A design takes
~0.3 s alone, ~1 s on each of two busy workers."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pd = pytest.importorskip("pandas")
pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from conftest import write_pinned_bar_model  # noqa: E402

from characterdesign.cli import main  # noqa: E402
from characterdesign.io import ModelError, load_model  # noqa: E402
from characterdesign.sweep import (check_override_keys, grid_product, model_hash,  # noqa: E402
                                   parse_grid, plot_sweep, read_sweep, run_key, run_sweep)

MODEL_TOML = """name = "tinybar"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj", "pose2.obj"]
thickness = 5.0
[actuators]
kind = "pin"
count = [1, 3]
[solver]
name = "ipopt-gn"
"""


def _write_tiny_model(d: Path) -> Path:
    return write_pinned_bar_model(d, MODEL_TOML)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return _write_tiny_model(tmp_path_factory.mktemp("sweep") / "tinybar")


@pytest.fixture(scope="module")
def scheduler():
    """An existing 2-worker cluster, reached by address like a remote one."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        yield cluster.scheduler_address


# ------------------------------------------------------------------------------- grids


def test_parse_grid_ranges_and_lists():
    key, v = parse_grid("stage1.k_init=1e-3:1e1:9:log")
    assert key == "stage1.k_init" and len(v) == 9
    assert v[0] == 1e-3 and v[-1] == 10.0 and v[4] == pytest.approx(0.1)
    np.testing.assert_allclose(np.diff(np.log10(v)), 0.5)
    assert parse_grid("stage3.k_smooth=0:1:5:lin")[1] == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_grid("stage3.k_smooth=0:1:3")[1] == [0.0, 0.5, 1.0]  # lin by default
    assert parse_grid("stage1.max_solves=4:12:3")[1] == [4, 8, 12]  # integers stay integers
    assert parse_grid("solver.name=ipopt,alm")[1] == ["ipopt", "alm"]
    assert parse_grid("stage1.k_init = 1e-3, .5, 2")[1] == [1e-3, 0.5, 2]
    assert parse_grid("actuators.count=[1, 3],[2,4]")[1] == [[1, 3], [2, 4]]
    assert parse_grid("stage3.interpolation=\"linear\",geometric")[1] == ["linear", "geometric"]
    assert parse_grid("thickness=2.5:2.5:1:log")[1] == [2.5]


@pytest.mark.parametrize("spec, message", [
    ("stage1.k_init", "KEY=SPEC"),
    ("=1,2", "dotted"),
    ("stage1..k=1", "dotted"),
    ("stage1.k_init=", "no values"),
    ("stage1.k_init=0:1:5:log", "lo, hi > 0"),
    ("stage1.k_init=1:2:0", "n must be >= 1"),
    ("stage1.k_init=1:2:3:cubic", "'lin' or 'log'"),
    ("stage1.k_init=a:b:3", "lo:hi:n"),
    ("stage1.k_init=1:2", "lo:hi:n"),
])
def test_parse_grid_errors(spec, message):
    with pytest.raises(ValueError, match=message):
        parse_grid(spec)


def test_grid_product_and_run_keys(tiny, tmp_path):
    runs = grid_product([parse_grid("stage1.k_init=1e-3,1e-2,1e-1"),
                         parse_grid("solver.name=ipopt,alm")])
    assert len(runs) == 6 and runs[1] == {"stage1.k_init": 1e-3, "solver.name": "alm"}
    assert grid_product({"a.b": [1, 2]}) == [{"a.b": 1}, {"a.b": 2}]
    with pytest.raises(ValueError, match="twice"):
        grid_product(["stage1.k_init=1", "stage1.k_init=2"])
    h = model_hash(tiny)
    k = run_key(h, {"stage1.k_init": 1e-3, "solver.name": "alm"})
    assert k == run_key(h, {"solver.name": "alm", "stage1.k_init": 0.001})  # order-free
    assert k != run_key(h, {"stage1.k_init": 1e-3, "solver.name": "ipopt"})
    assert k != run_key(h, {"stage1.k_init": 1e-3, "solver.name": "alm"}, ["actuation"])
    assert k != run_key(h, {"stage1.k_init": 1e-3, "solver.name": "alm"}, version="9.9")
    import shutil

    other = tmp_path / "copy"
    shutil.copytree(tiny, other)
    (other / "notes.txt").write_text("not named by model.toml")
    assert model_hash(other) == h
    pose = other / "pose2.obj"
    pose.write_text(pose.read_text().replace("v ", "v  ", 1))
    assert model_hash(other) != h
    # A file only an override names (not model.toml) keys the run by its contents too.
    from characterdesign.sweep import with_override_files

    shutil.copy(other / "pose2.obj", other / "alt.obj")
    h2 = model_hash(other)
    ov = {"poses": ["pose1.obj", "alt.obj"]}
    k1 = run_key(with_override_files(other, h2, ov), ov)
    assert with_override_files(other, h2, {"stage1.k_init": 1e-3}) == h2
    alt = other / "alt.obj"
    alt.write_text(alt.read_text().replace("v ", "v  ", 1))
    assert model_hash(other) == h2  # model.toml does not name it
    assert run_key(with_override_files(other, h2, ov), ov) != k1
    # 1 and 1.0 are the same setting (a list of ints and a range of floats): the same run
    assert run_key(h2, {"stage3.k_smooth": 1}) == run_key(h2, {"stage3.k_smooth": 1.0})
    assert run_key(h2, {"stage3.k_smooth": 1}) != run_key(h2, {"stage3.k_smooth": 1.5})


# ------------------------------------------------------------------------------- overrides


def test_overrides_set_dotted_keys_without_touching_the_file(tiny):
    before = (tiny / "model.toml").read_text()
    m = load_model(tiny, overrides={"stage1.k_init": 1e-2, "stage3.k_smooth": 0.1,
                                    "solver.name": "ipopt", "thickness": np.float64(3.0)})
    assert m.config["stage1"] == {"k_init": 1e-2} and m.config["stage3"] == {"k_smooth": 0.1}
    assert m.solver["name"] == "ipopt" and m.thickness == 3.0
    assert (tiny / "model.toml").read_text() == before
    assert "stage1" not in load_model(tiny).config


def test_override_errors_are_model_errors(tiny, tmp_path):
    for overrides, message in [({"stage9.k_init": 1}, "unknown table or key 'stage9'"),
                               ({"name.first": "x"}, "'name' is a value, not a table"),
                               ({"solver": "ipopt"}, r"\[solver\] is a table"),
                               ({"stage1..k": 1}, "dotted names"),
                               ({"stage1.k_init": float("nan")}, "not a TOML value")]:
        with pytest.raises(ModelError, match=message):
            load_model(tiny, overrides=overrides)
    # a bad value gives the same problem as in a file
    with pytest.raises(ModelError) as from_override:
        load_model(tiny, overrides={"solver.name": "newton", "unit": "furlong"})
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny, bad)
    text = MODEL_TOML.replace('name = "ipopt-gn"', 'name = "newton"')
    (bad / "model.toml").write_text(text.replace('unit = "mm"', 'unit = "furlong"'))
    with pytest.raises(ModelError) as from_file:
        load_model(bad)
    assert from_override.value.problems == from_file.value.problems
    assert len(from_file.value.problems) == 2
    # stage-table keys are checked before a sweep starts
    check_override_keys(["stage1.k_init", "stage3.k_smooth", "solver.name", "thickness"])
    with pytest.raises(ModelError, match=r"\[stage1\] has no key 'k_int'.*k_init"):
        check_override_keys(["stage1.k_int"])
    with pytest.raises(ModelError, match="stage9"):
        run_sweep(tiny, ["stage9.k=1,2"], tmp_path / "never")
    assert not (tmp_path / "never").exists()


# ------------------------------------------------------------------------------- sweeps


def _finished(out: Path) -> dict[str, tuple[int, int]]:
    """Summary and array files of finished runs: key -> (json mtime, npz mtime) [ns]."""
    runs = out / "runs"
    if not runs.is_dir():
        return {}
    return {p.stem: (p.stat().st_mtime_ns, (runs / f"{p.stem}.npz").stat().st_mtime_ns)
            for p in runs.glob("*.json") if not p.name.startswith(".")}


def test_killed_sweep_resumes_without_recomputing(tiny, tmp_path, scheduler):
    """The CLI sweep (its own local cluster of 2 workers) is killed, driver and workers, after
    its first runs finish; the rerun computes only the rest and the table is complete."""
    out = tmp_path / "sweep"
    spec = "stage1.k_init=1e-4:1e-1:6:log"
    log_file = tmp_path / "sweep.log"
    with open(log_file, "wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "characterdesign.cli", "sweep", str(tiny), "--grid", spec,
             "--out", str(out), "--workers", "2"],
            stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while not _finished(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the sweep's own process group: driver + workers
        proc.wait(timeout=10)
    before = _finished(out)
    assert 1 <= len(before) < 6, log_file.read_text()
    for _ in range(100):  # every process of the group is gone
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail("processes of the killed sweep survive")
    computed = []
    table = run_sweep(tiny, [parse_grid(spec)], out, scheduler=scheduler,
                      progress=lambda done, total, row: computed.append(row["key"]))
    after = _finished(out)
    assert len(after) == 6 and not set(computed) & set(before)
    assert set(computed) | set(before) == set(after)
    assert all(after[k] == before[k] for k in before)  # finished runs untouched
    assert len(table) == 6 and set(table["status"]) <= {"ok", "not_converged"}
    np.testing.assert_allclose(table["stage1.k_init"], parse_grid(spec)[1])
    disk = pd.read_parquet(out / "runs.parquet")
    assert sorted(disk["key"]) == sorted(after)
    computed.clear()
    run_sweep(tiny, [parse_grid(spec)], out, scheduler=scheduler,
              progress=lambda *a: computed.append(a))
    assert computed == [] and _finished(out) == after  # a complete sweep does nothing


def test_progress_exception_stops_the_sweep_and_a_rerun_resumes(tiny, tmp_path, scheduler):
    out = tmp_path / "sweep"
    grid = {"stage1.k_init": [1e-4, 1e-3, 1e-2, 1e-1]}

    def stop(done, total, row):
        raise KeyboardInterrupt  # as Ctrl-C in the CLI's progress printer

    with pytest.raises(KeyboardInterrupt):
        run_sweep(tiny, grid, out, scheduler=scheduler, progress=stop)
    before = _finished(out)
    assert 1 <= len(before) <= 3  # the other runs were cancelled (or were still running)
    assert set(pd.read_parquet(out / "runs.parquet")["key"]) <= set(before)
    computed = []
    table = run_sweep(tiny, grid, out, scheduler=scheduler,
                      progress=lambda d, t, row: computed.append(row["key"]))
    assert len(table) == 4 and not set(computed) & set(before)
    assert all(_finished(out)[k] == before[k] for k in before)


@pytest.fixture(scope="module")
def failing_sweep(tiny, scheduler, tmp_path_factory):
    """k_init in {1e-3, -1, 1e-1}, without the check before the cluster starts: the negative
    weight is refused when the run reads the model (Stage1Config's check), a failed run."""
    out = tmp_path_factory.mktemp("failing") / "sweep"
    rows = []
    table = run_sweep(tiny, {"stage1.k_init": [1e-3, -1.0, 1e-1]}, out, scheduler=scheduler,
                      progress=lambda done, total, row: rows.append((done, total, row)),
                      check_runs=False)
    return out, table, rows


def test_invalid_runs_are_refused_before_the_cluster_starts(tiny, tmp_path):
    """By default every run's configuration is validated first: a negative weight and a
    non-integer count are named, nothing runs, no folder is made."""
    out = tmp_path / "sweep"
    with pytest.raises(ModelError) as err:
        run_sweep(tiny, {"stage1.k_init": [1e-3, -1.0], "stage1.max_solves": [2, 2.5]}, out)
    text = str(err.value)
    assert "stage1.k_init=-1.0 stage1.max_solves=2: [stage1]: k_init must be > 0" in text
    assert "stage1.k_init=0.001 stage1.max_solves=2.5: [stage1].max_solves must be an integer" \
        in text and "nothing was run" in text
    assert "stage1.k_init=0.001 stage1.max_solves=2:" not in text  # the valid one
    assert not out.exists()


def test_failed_run_is_recorded_and_the_others_complete(failing_sweep, tiny, scheduler):
    out, table, rows = failing_sweep
    assert [r[:2] for r in rows] == [(1, 3), (2, 3), (3, 3)]
    assert table["stage1.k_init"].tolist() == [1e-3, -1.0, 1e-1]  # grid order
    bad = table[table["stage1.k_init"] < 0].iloc[0]
    # refused when the model is read with the override, before anything runs
    assert bad["status"] == "failed" and bad["error"].startswith("ModelError: ")
    assert "[stage1]: k_init must be > 0" in bad["error"]
    assert np.isnan(bad["max_error"])
    good = table[table["stage1.k_init"] > 0]
    assert (good["status"] == "ok").all() and good["error"].isna().all()
    assert good["n_actuators"].between(1, 3).all()
    assert (good["max_error"] < 0.05 * 40).all() and (good["iterations"] > 0).all()
    summary = json.loads((out / "runs" / f"{bad['key']}.json").read_text())
    assert "Traceback" in summary["traceback"] and summary["overrides"] == {"stage1.k_init": -1}
    assert not (out / "runs" / f"{bad['key']}.npz").exists()
    for _, r in good.iterrows():
        with np.load(out / "runs" / f"{r['key']}.npz", allow_pickle=False) as z:
            n_a = int(r["n_actuators"])
            assert z["x"].shape == (2, 27, 2)
            assert z["actuator_rest_positions"].shape == (n_a, 2)
            assert z["actuator_positions"].shape == z["forces"].shape == (2, n_a, 2)
            assert json.loads(str(z["design_json"]))["model"] == "tinybar"
    # the failure is kept: a rerun skips it, retry_failed runs it (and only it) again
    again = []
    run_sweep(tiny, {"stage1.k_init": [1e-3, -1.0, 1e-1]}, out, scheduler=scheduler,
              progress=lambda *a: again.append(a))
    assert again == []
    with pytest.raises(ModelError, match="k_init must be > 0"):  # checked before it reruns
        run_sweep(tiny, {"stage1.k_init": [1e-3, -1.0, 1e-1]}, out, scheduler=scheduler,
                  retry_failed=True)
    run_sweep(tiny, {"stage1.k_init": [1e-3, -1.0, 1e-1]}, out, scheduler=scheduler,
              retry_failed=True, progress=lambda d, t, row: again.append(row["key"]),
              check_runs=False)
    assert again == [bad["key"]]


def test_table_reads_back_with_pandas_and_plots(failing_sweep, tiny, scheduler, capsys):
    out, table, _ = failing_sweep
    disk = pd.read_parquet(out / "runs.parquet")
    assert len(disk) == 3 and list(disk.columns[:4]) == ["key", "status", "error",
                                                        "stage1.k_init"]
    for c, kind in [("stage1.k_init", "f"), ("max_error", "f"), ("mean_error", "f"),
                    ("n_actuators", "i"), ("iterations", "i"), ("seconds", "f"),
                    ("max_error[initial_actuation]", "f"), ("distance", "f"),
                    ("distance[initial_actuation]", "f"), ("pose_max_error[pose2]", "f"),
                    ("pose_mean_error[pose1]", "f")]:
        assert disk[c].dtype.kind == kind, (c, disk[c].dtype)
    # Counts stay integers beside the failed run's missing value (pandas' nullable Int64).
    failed = disk["status"] == "failed"
    assert disk.loc[failed, "n_actuators"].isna().all()
    assert (disk.loc[~failed, "n_actuators"] >= 1).all()
    assert set(disk["status"]) == {"ok", "failed"} and disk["key"].is_unique
    assert disk.attrs["overrides"] == ["stage1.k_init"]
    (out / "runs.parquet").unlink()  # the table is derived data: rebuilt from runs/*.json
    assert sorted(read_sweep(out)["key"]) == sorted(disk["key"])
    png = plot_sweep(read_sweep(out), out / "fig3.png")
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    assert main(["sweep-plot", str(out), "--x", "stage1.k_init"]) == 0
    assert (out / "sweep.png").is_file()
    with pytest.raises(ValueError, match="no column"):
        plot_sweep(disk, out / "x.png", x="stage1.nothing")
    # the CLI on the finished folder: nothing recomputed, the summary printed, exit 1 (a
    # failed run)
    capsys.readouterr()
    rc = main(["sweep", str(tiny), "--grid", "stage1.k_init=1e-3,-1,1e-1", "--out", str(out),
               "--scheduler", scheduler])
    text = capsys.readouterr().out
    assert rc == 1 and "[1/" not in text
    assert "3 runs: 2 ok, 0 budget_stopped, 0 out_of_range, 0 not_converged, 1 failed" in text
    assert "k_init must be > 0" in text
    assert "max_error" in text  # the table
    rc = main(["-q", "sweep", str(tiny), "--grid", "stage1.k_init=1e-3,-1,1e-1", "--out",
               str(out), "--scheduler", scheduler])
    quiet = capsys.readouterr().out
    assert rc == 1 and "max_error" not in quiet and "k_init must be > 0" in quiet  # -q: no table
    assert quiet.strip().splitlines()[-1].startswith("3 runs: 2 ok")
    assert main(["sweep", str(tiny), "--grid", "stage1.k_init", "--out", str(out)]) == 2
