"""Gravity (off by default, as in the paper): the nodal weights, a hanging strip and bar
against the small-strain closed form, the design problem's equilibrium rows against the
forward solver, and the model file's [gravity] table."""

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.forward import Loading, simulate
from characterdesign.materials import Material, get_material
from characterdesign.shapes import box3d, grid2d


def _rubber(name, density, nu=0.3, e=2.6e5):
    return Material.from_engineering(name, e, nu, "test", density=density)


@pytest.mark.parametrize("dim", [2, 3])
def test_nodal_weights_sum_to_the_weight_and_are_linear_in_rho(dim, rng):
    mesh = grid2d(8, 3, 40.0, 6.0) if dim == 2 else box3d(5, 2, 2, (40.0, 6.0, 6.0))
    soft, stiff = _rubber("a", 1000.0), _rubber("b", 1500.0, e=1e7)
    g = np.array([0.0, -9.81] if dim == 2 else [0.0, 0.0, -9.81])
    kw = {"thickness": 4.0} if dim == 2 else {}
    fem = FemModel(mesh, soft, stiff, unit="mm", gravity=g, **kw)
    vol_m3 = mesh.volumes.sum() * (4.0 if dim == 2 else 1.0) * 1e-9
    for rho, dens in ((None, 1000.0), (np.ones(mesh.n_cells), 1500.0)):
        total = fem.body_force(rho).reshape(-1, dim).sum(axis=0)
        np.testing.assert_allclose(total, vol_m3 * dens * g, rtol=1e-12, atol=1e-18)
    r = rng.uniform(0, 1, mesh.n_cells)
    f0, f1 = fem.body_force(np.zeros(mesh.n_cells)), fem.body_force(np.ones(mesh.n_cells))
    # Element e's weight sits on its own vertices only.
    e = 3
    one = np.zeros(mesh.n_cells)
    one[e] = 1.0
    moved = np.flatnonzero(fem.body_force(one) - f0)
    assert set(moved // dim) <= set(mesh.cells[e].tolist())
    # The symbolic form and its rho derivative (the NLP's) agree with the numeric one.
    import casadi as ca

    rs = ca.MX.sym("r", mesh.n_cells)
    fn = ca.Function("w", [rs], [fem.body_force_expr(rs)])
    np.testing.assert_allclose(np.asarray(fn(r)).ravel(), fem.body_force(r), rtol=1e-12)
    J = ca.Function("j", [rs], [ca.jacobian(fem.body_force_expr(rs), rs)])(r).sparse()
    cols = np.repeat(np.arange(mesh.n_cells), fem.nloc)
    Jv = np.asarray(J[fem.elem_dofs.ravel(), cols]).ravel()
    np.testing.assert_allclose(Jv, fem.body_force_rho_values(), rtol=1e-12)
    np.testing.assert_allclose(f0 + J @ r, fem.body_force(r), rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(f0 + J @ np.ones(mesh.n_cells), f1, rtol=1e-10, atol=1e-15)
    # Without gravity: zero, and nothing symbolic.
    plain = FemModel(mesh, soft, stiff, unit="mm", **kw)
    assert not plain.body_force(r).any() and plain.body_force_expr(rs) is None


@pytest.mark.parametrize("dim", [2, 3])
def test_a_strip_hanging_from_one_end_stretches_as_the_closed_form(dim):
    """Small strain: a bar held at x = 0 under its own weight along +x stretches its free end
    by rho g L^2 / (2 E) (2D: the incompressible plane-stress plate, E = 6 mu; 3D: nu 0.3,
    the clamped end's lateral constraint costs a few percent)."""
    L = 100.0
    if dim == 2:
        mesh, kw = grid2d(40, 2, L, 5.0), {"thickness": 5.0}
        mat = get_material("silicone")
        e_mod = 6 * mat.mu
    else:
        mesh, kw = box3d(30, 2, 2, (L, 5.0, 5.0)), {}
        mat = _rubber("r", 1070.0, nu=0.3)
        e_mod = mat.youngs_modulus
    g = np.zeros(dim)
    g[0] = 9.81
    fem = FemModel(mesh, mat, unit="mm", gravity=g, **kw)
    X = mesh.vertices
    left = np.flatnonzero(X[:, 0] < 1e-9)
    tip = np.flatnonzero(X[:, 0] > L - 1e-9)
    r = simulate(fem, Loading(prescribed_vertices=left, prescribed_positions=X[left]))
    u_tip = float(np.mean(r.x[tip, 0] - L))
    expected = mat.density * 9.81 * (L * 1e-3) ** 2 / (2 * e_mod) * 1e3  # [mm]
    assert 0.05 < expected < 1.0  # small strain
    assert u_tip == pytest.approx(expected, rel=0.02)  # 0.995 (2D) and 0.994 (3D) of it
    assert np.max(np.abs(r.x[:, 1:] - X[:, 1:])) < 0.2 * expected  # it stretches, not bends


def test_a_design_under_gravity_carries_its_weight_and_resimulates(tmp_path):
    """bar2d (four user pins, no base) with [gravity]: the pins' forces carry the bar's weight
    in every pose (sum of pin forces = -weight, to rounding), the forward re-simulation lands
    on the optimizer's poses, and design.json says what was modelled. Without gravity the pin
    forces sum to zero."""
    import json
    import shutil
    from pathlib import Path

    from characterdesign.io import load_model
    from characterdesign.pipeline import design_dict, design_model

    bar = Path(__file__).resolve().parents[1] / "models" / "bar2d"
    d = tmp_path / "bar"
    shutil.copytree(bar, d)
    (d / "model.toml").write_text((d / "model.toml").read_text()
                                  + "\n[gravity]\nacceleration = [0.0, -9.81]\n")
    sums = {}
    for label, model in (("gravity", load_model(d)), ("none", load_model(bar))):
        run = design_model(model)
        st = run.final
        assert st.result.success and st.resim["ok"], st.resim
        assert st.resim["relative"] < 1e-6
        q = st.result.values["pin_forces"].reshape(model.n_poses, -1, 2)
        sums[label] = q.sum(axis=1)
        if label == "gravity":
            weight = run.fem.body_force(None).reshape(-1, 2).sum(axis=0)
            vol = model.mesh.volumes.sum() * model.thickness * 1e-9
            np.testing.assert_allclose(weight, [0.0, -vol * 1070.0 * 9.81], rtol=1e-12)
            dj = json.loads(json.dumps(design_dict(run)))
            assert dj["physics"]["gravity"]["acceleration_m_s2"] == [0.0, -9.81]
            assert dj["physics"]["gravity"]["weight_N"]["all_soft"][1] == pytest.approx(
                weight[1], rel=1e-12)
            assert dj["materials"]["soft"]["density_kg_m3"] == 1070.0
            from characterdesign.viz import write_report

            page = write_report(run, tmp_path, []).read_text()
            assert "under gravity [0.0, -9.81] m/s^2 (weight" in page
    np.testing.assert_allclose(sums["gravity"], -np.broadcast_to(weight, sums["gravity"].shape),
                               rtol=1e-6, atol=1e-9 * abs(weight[1]))
    assert np.max(np.abs(sums["none"])) < 1e-6 * abs(weight[1])


def test_gravity_table_is_checked(tmp_path):
    import shutil
    from pathlib import Path

    from characterdesign.io import ModelError, load_model

    bar = Path(__file__).resolve().parents[1] / "models" / "bar2d"
    d = tmp_path / "bar"
    shutil.copytree(bar, d)
    base = (d / "model.toml").read_text()
    for extra, msg in (("[gravity]\nacceleration = [0.0, -9.81, 0.0]\n", "must be 2 finite"),
                       ("[gravity]\ng = [0.0, -9.81]\n", "unknown keys ['g']"),
                       ("[gravity]\nacceleration = [0.0, -9.81]\n", "need a density: soft")):
        text = base + "\n" + extra
        if "density" in msg:
            text = text.replace('soft = "silicone"', "soft = {mu = 1e5, kappa = 1e7}")
        (d / "model.toml").write_text(text)
        with pytest.raises(ModelError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            load_model(d)
    (d / "model.toml").write_text(base.replace('soft = "silicone"',
                                               "soft = {mu = 1e5, kappa = 1e7, density = 990}")
                                  + "\n[gravity]\nacceleration = [0.0, -9.81]\n")
    m = load_model(d)
    assert m.soft.density == 990.0 and m.gravity.tolist() == [0.0, -9.81]
    assert load_model(bar).gravity is None
    # Plausible units: mm/s^2 for m/s^2, g/cm^3 for kg/m^3 are noted, not refused.
    from characterdesign.io import validate_model

    (d / "model.toml").write_text(base.replace('soft = "silicone"',
                                               "soft = {mu = 1e5, kappa = 1e7, density = 1.07}")
                                  + "\n[gravity]\nacceleration = [0.0, -9810.0]\n")
    rep = validate_model(d)
    assert rep.ok, rep.problems
    assert any("1000 g" in f and "m/s^2" in f for f in rep.found), rep.found
    assert any("density 1.07 kg/m^3" in f for f in rep.found), rep.found


def test_layout_problem_with_gravity_has_exact_derivatives(rng):
    """With material weights and two densities the equilibrium rows depend on rho through
    the weight too: the constraint Jacobian against central differences, and the Lagrangian
    Hessian's Taylor rates (the weight is linear in rho, so it adds no curvature)."""
    from characterdesign.actuators import ClampActuators, PinActuators, TargetDistance
    from characterdesign.problem import build_problem
    from characterdesign.regularizers import MaterialWeights
    from tests.conftest import lagrangian_hessian_taylor_rates

    soft = get_material("silicone")
    stiff = Material("stiff", mu=50 * soft.mu, kappa=50 * soft.kappa, density=3000.0)
    mesh = grid2d(8, 2, 16.0, 4.0)
    fem = FemModel(mesh, soft, stiff, unit="mm", thickness=5.0, interpolation="geometric",
                   gravity=[3.0, -9.81])
    V = mesh.vertices
    left = np.flatnonzero(np.isclose(V[:, 0], 0))
    B = mesh.boundary_vertices
    T = (V[B] + 0.5 * rng.standard_normal(V[B].shape))[None]
    P = build_problem(fem, [TargetDistance(T, B), PinActuators(B[-2:]), ClampActuators([left]),
                            MaterialWeights(rng.uniform(0.2, 0.8, mesh.n_cells))], n_poses=1)
    z = P.z0 + 1e-3 * rng.standard_normal(P.n_variables)
    dz = rng.standard_normal(P.n_variables)
    _, J = P.functions["jac_g"](z)
    g = lambda zz: np.asarray(P.functions["g"](zz)).ravel()  # noqa: E731
    h = 1e-6
    fd = (g(z + h * dz) - g(z - h * dz)) / (2 * h)
    np.testing.assert_allclose(J.sparse() @ dz, fd, rtol=1e-6, atol=1e-8 * np.abs(fd).max())
    # The free rows are the elastic force minus the weight, in the NLP's row scale.
    x = P.unpack(z)["x"][0]
    rho = P.rho(z)
    rows = np.flatnonzero(~np.isin(np.arange(fem.n_dof) // 2, np.r_[left, B[-2:]]))
    phys = (fem.grad(x, rho) - fem.body_force(rho))[rows]
    np.testing.assert_allclose(g(z)[rows] * fem.force_scale, phys, rtol=1e-9,
                               atol=1e-12 * np.abs(phys).max())
    rates = lagrangian_hessian_taylor_rates(P, rng, z_noise=1e-3, step=1e-2)
    assert np.all(rates > 1.8), rates


def test_a_character_too_weak_for_its_weight_is_warned_about(caplog):
    """Before the stages, a gravity model with a fixed base is forward-solved under its own
    weight alone: toureiffel2d sags 0.54 mm at 1 g (said, no warning); at 10 g it hangs by
    about its own height (there is no contact), and a warning says so."""
    import logging
    from pathlib import Path

    from characterdesign.io import load_model
    from characterdesign.pipeline import _sag_check

    te = Path(__file__).resolve().parents[1] / "models" / "toureiffel2d"
    said = []
    for g, warned in ((-9.81, False), (-98.1, True)):
        m = load_model(te, overrides={"gravity.acceleration": [0.0, g]})
        fem = FemModel(m.mesh, m.soft, m.stiff, unit=m.unit, thickness=m.thickness,
                       gravity=m.gravity)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="characterdesign.pipeline"):
            sag = _sag_check(m, fem, said.append)
        assert (sag > 0.1 * m.size) == warned
        assert bool(caplog.records) == warned
    assert len(said) == 1 and "moves by up to 0.544 mm" in said[0]  # a warning: logged only


def test_gravity_beside_a_bad_material_lists_the_material_problem(tmp_path):
    import shutil
    from pathlib import Path

    from characterdesign.io import validate_model

    d = tmp_path / "bar"
    shutil.copytree(Path(__file__).resolve().parents[1] / "models" / "bar2d", d)
    (d / "model.toml").write_text((d / "model.toml").read_text().replace(
        'soft = "silicone"', 'soft = "rubberium"') + "\n[gravity]\nacceleration = [0.0, -9.81]\n")
    rep = validate_model(d)  # used to fail with an AttributeError on the missing material
    assert not rep.ok and any("rubberium" in p for p in rep.problems), rep.problems


def test_simulate_replays_a_finished_design_under_gravity(tmp_path, capsys, monkeypatch):
    """`simulate MODEL --design RESULT_DIR`: the weightless bar2d design re-simulated as it
    is reproduces its Table-1 errors; with gravity the poses move (its pins are held, so
    only a little) and the errors change; another model's results are refused."""
    import json
    from pathlib import Path

    from characterdesign.cli import main
    from characterdesign.pipeline import final_checkpoint

    root = Path(__file__).resolve().parents[1] / "models"
    out = tmp_path / "res"
    assert main(["-q", "design", str(root / "bar2d"), "--out", str(out)]) == 0
    capsys.readouterr()

    def rows(text):
        lines = [ln.split() for ln in text.splitlines() if ln.startswith("pose")][1:]
        return [(ln[1], ln[2], float(ln[3])) for ln in lines]

    assert main(["simulate", str(root / "bar2d"), "--design", str(out)]) == 0
    text = capsys.readouterr().out
    same = rows(text)
    assert len(same) == 3 and all(a == b and moved < 1e-6 for a, b, moved in same), same
    # each simulated state's stability (the pins held), as stability() finds it
    assert [ln.split()[-1] for ln in text.splitlines() if ln.startswith("pose")][1:] == [
        "stable"] * 3, text
    assert main(["simulate", str(root / "bar2d"), "--design", str(out), "--set",
                 "gravity.acceleration=[0.0,-9.81]"]) == 0
    text = capsys.readouterr().out
    assert "forward-simulated with gravity [0.0, -9.81] m/s^2" in text
    heavy = rows(text)
    assert all(1e-4 < moved < 0.1 for _, _, moved in heavy), heavy
    assert any(a != b for a, b, _ in heavy)
    # A simulated state that is not a stable equilibrium is named, and the exit status says so.
    import characterdesign.pipeline as pl
    from characterdesign.forward import Stability

    with monkeypatch.context() as mp:
        mp.setattr(pl, "_stability", lambda *a, **k: Stability(
            stable=False, lowest_eigenvalue=-0.5, scale=1.0, seconds=0.0))
        assert main(["simulate", str(root / "bar2d"), "--design", str(out)]) == 1
    assert "UNSTABLE (lowest stiffness eigenvalue -0.5 N/mm)" in capsys.readouterr().out
    assert main(["simulate", str(root / "questionmark2d"), "--design", str(out)]) == 2
    assert "its design is of model 'bar2d', not 'questionmark2d'" in capsys.readouterr().err
    # The checkpoint of design.json's final stage, not a later stage an earlier run left.
    (out / "checkpoints" / "2-locations.pkl").write_bytes(b"an earlier run's")
    assert final_checkpoint(out).name == "user_layout"
    d = json.loads((out / "design.json").read_text())
    d["stages"][-1]["errors"][0]["max"] *= 2  # design.json of another run
    (out / "design.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="not the design design.json describes"):
        final_checkpoint(out)
