"""Regenerate the bar2d model: an 80 x 10 mm silicone bar with 4 pins, 3 bending keyframes.

Rig: a curve deformation. The bar's centreline y = 5 is mapped onto a planar curve with
curvature kappa_i(s) (s = arc length from the left end); each rest point (s, 5 + v) goes to
c(s) + v n(s), with n the curve's left normal. The keyframes (constant bend up, constant bend
down, an S-curve) are an animator's shapes, not equilibria, so they are not exactly reachable.

Run: python models/bar2d/make_model.py   (writes rest.obj, pose1-3.obj, model.toml pins)
"""

from pathlib import Path

import numpy as np

from characterdesign.mesh_io import write_obj
from characterdesign.meshing import triangulate_outline

HERE = Path(__file__).resolve().parent
LENGTH, HEIGHT = 80.0, 10.0


def curve(kappa, s_max, n=4001):
    """Centreline positions and normals of a curve with curvature kappa(s), from the origin."""
    s = np.linspace(0.0, s_max, n)
    th = np.concatenate([[0.0], np.cumsum(0.5 * (kappa(s[1:]) + kappa(s[:-1])) * np.diff(s))])
    c = np.stack([np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (th[1:] + th[:-1])) * np.diff(s))]),
                  np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (th[1:] + th[:-1])) * np.diff(s))])],
                 axis=1)
    nrm = np.stack([-np.sin(th), np.cos(th)], axis=1)
    return s, c, nrm


def deform(V, kappa):
    s, c, nrm = curve(kappa, LENGTH)
    cx = np.interp(V[:, 0], s, c[:, 0])
    cy = np.interp(V[:, 0], s, c[:, 1])
    nx = np.interp(V[:, 0], s, nrm[:, 0])
    ny = np.interp(V[:, 0], s, nrm[:, 1])
    v = V[:, 1] - HEIGHT / 2
    return np.stack([cx + v * nx, HEIGHT / 2 + cy + v * ny], axis=1)


def main():
    outline = np.array([[0, 0], [LENGTH, 0], [LENGTH, HEIGHT], [0, HEIGHT]], float)
    mesh = triangulate_outline(outline, edge_length=1.6)
    V = mesh.vertices
    write_obj(HERE / "rest.obj", np.c_[V, np.zeros(len(V))], mesh.cells)
    poses = [lambda s: np.full_like(s, 1 / 70.0),
             lambda s: np.full_like(s, -1 / 90.0),
             lambda s: (1 / 45.0) * np.cos(np.pi * s / LENGTH)]
    for i, kappa in enumerate(poses, start=1):
        P = deform(V, kappa)
        write_obj(HERE / f"pose{i}.obj", np.c_[P, np.zeros(len(P))], mesh.cells)
    b = mesh.boundary_vertices
    want = np.array([[0, 5], [LENGTH, 5], [LENGTH / 3, HEIGHT], [2 * LENGTH / 3, 0]])
    pins = [int(b[np.argmin(np.linalg.norm(V[b] - w, axis=1))]) for w in want]
    print(f"{mesh}; pins {pins}")


if __name__ == "__main__":
    main()
