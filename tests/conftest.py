"""Shared fixtures: small structured meshes and FEM models."""

from pathlib import Path

import numpy as np
import pytest

from characterdesign.fem import FemModel
from characterdesign.materials import Material, get_material
from characterdesign.shapes import box3d, grid2d  # noqa: F401  (re-exported for tests)


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def soft():
    return get_material("silicone")


@pytest.fixture
def stiff():
    return Material("stiffish", mu=4.0 * get_material("silicone").mu,
                    kappa=4.0 * get_material("silicone").kappa)


@pytest.fixture
def fem2d(soft, stiff):
    return FemModel(grid2d(12, 3), soft, stiff, unit="mm", thickness=5.0)


@pytest.fixture
def fem3d(soft, stiff):
    return FemModel(box3d(4, 1, 1), soft, stiff, unit="mm")


def cantilever(soft):
    """A 60 x 6 mm bar (30 x 3 cells, 5 mm thick): its FemModel, left-end and right-end
    vertices."""
    mesh = grid2d(30, 3, 60.0, 6.0)
    fem = FemModel(mesh, soft, unit="mm", thickness=5.0)
    V = mesh.vertices
    return fem, np.flatnonzero(np.isclose(V[:, 0], 0)), np.flatnonzero(np.isclose(V[:, 0], 60))


def lagrangian_hessian_taylor_rates(P, rng, *, z_noise=1e-4, step=1e-3, sigma=0.7):
    """Taylor remainders of the Lagrangian gradient of a DesignProblem along a random
    direction (variables fixed by equal bounds are not perturbed): their halving rates, which
    are ~2 when ``hess_lag`` is the exact Hessian of sigma f + lam . g (sigma, IPOPT's
    objective factor, not 1, so that a Hessian that drops it is caught).

    The halvings run from ``step`` and again from ``step`` / 1000: at large steps the
    O(h^2) remainder hides a small wrong Hessian term (its O(h) error shows only at small
    steps; a dropped multiplier mask gave rates 2.07 / 2.02 / 1.94 at 1e-2 and 1.00 at 1e-6).
    Returns both runs' rates."""
    z = P.z0 + z_noise * rng.standard_normal(P.n_variables)
    dz0 = rng.standard_normal(P.n_variables)
    dz0[P.lbz == P.ubz] = 0.0
    lam = rng.standard_normal(P.n_constraints)

    def grad_L(zz):
        _, gf = P.functions["grad_f"](zz)
        _, J = P.functions["jac_g"](zz)
        return sigma * np.asarray(gf).ravel() + J.sparse().T @ lam

    H = P.functions["hess_lag"](z, sigma, lam).sparse()
    H = H + H.T - np.diag(H.diagonal())
    g0 = grad_L(z)
    rates = []
    for base in (step, step * 1e-3):
        dz = base * dz0
        r = [np.max(np.abs(grad_L(z + h * dz) - g0 - h * (H @ dz)))
             for h in 2.0 ** -np.arange(4)]
        rates.append(np.log2(np.array(r[:-1]) / np.array(r[1:])))
    return np.concatenate(rates)


def write_pinned_bar_model(d, toml: str, *, nx: int = 8, pin_points=([0, 4], [40, 4]),
                           displacements=(((0, 0), (0, 4)), ((0, 0), (-1, -3)))):
    """A model folder with a 40 x 8 mm bar of 2 x nx x 2 triangles posed by pins held at
    planted displacements (forward-simulated, so the targets are reachable); ``toml`` is the
    model.toml text (rest.obj, pose1.obj, pose2.obj, ...)."""
    from characterdesign.forward import Loading, simulate
    from characterdesign.mesh_io import write_obj

    d = Path(d)
    d.mkdir(parents=True)
    mesh = grid2d(nx, 2, 40.0, 8.0)
    fem = FemModel(mesh, get_material("silicone"), unit="mm", thickness=5.0)
    V, B = mesh.vertices, mesh.boundary_vertices
    pins = [int(B[np.argmin(np.linalg.norm(V[B] - p, axis=1))]) for p in pin_points]
    z = np.zeros((len(V), 1))
    write_obj(d / "rest.obj", np.c_[V, z], mesh.cells)
    for k, u in enumerate(displacements):
        x = simulate(fem, Loading(prescribed_vertices=np.array(pins),
                                  prescribed_positions=V[pins] + np.array(u, float))).x
        write_obj(d / f"pose{k + 1}.obj", np.c_[x, z], mesh.cells)
    (d / "model.toml").write_text(toml)
    return d


def pinned_bar_toml(name: str, stages: str) -> str:
    """model.toml of :func:`write_pinned_bar_model`'s bar: stage 1 picks 1-3 pins (silicone,
    VeroClear as the stiff material, ipopt-gn); ``stages`` the TOML list's items."""
    return f"""name = "{name}"
unit = "mm"
rest = "rest.obj"
poses = ["pose1.obj", "pose2.obj"]
thickness = 5.0
stages = [{stages}]
[materials]
soft = "silicone"
stiff = "veroclear"
[actuators]
kind = "pin"
count = [1, 3]
[solver]
name = "ipopt-gn"
"""


BAR2D = Path(__file__).resolve().parents[1] / "models" / "bar2d"


@pytest.fixture
def bar(tmp_path):
    """A copy of the bundled bar2d model folder."""
    import shutil

    d = tmp_path / "bar2d"
    shutil.copytree(BAR2D, d)
    return d


def edit_model_toml(d, old: str, new: str) -> None:
    """Replace ``old`` (which must occur) by ``new`` in the model.toml of folder ``d``."""
    p = Path(d) / "model.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new))
