"""Regenerate the bar2d model: an 80 x 10 mm silicone bar with 4 pins, 3 bending keyframes.

Rig: a curve deformation (characterdesign.rigs.curve_deform). The bar's centreline y = 5 is
mapped onto a planar curve with curvature kappa_i(s); the keyframes (constant bend up, constant
bend down, an S-curve) are an animator's shapes, not equilibria, so they are not exactly
reachable.

Run: python models/bar2d/make_model.py   (writes rest.obj, pose1-3.obj; prints the pins)
"""

from pathlib import Path

import numpy as np

from characterdesign.mesh_io import write_obj
from characterdesign.meshing import triangulate_outline
from characterdesign.rigs import curve_deform

HERE = Path(__file__).resolve().parent
LENGTH, HEIGHT = 80.0, 10.0


def main():
    outline = np.array([[0, 0], [LENGTH, 0], [LENGTH, HEIGHT], [0, HEIGHT]], float)
    mesh = triangulate_outline(outline, edge_length=1.6)
    V = mesh.vertices
    write_obj(HERE / "rest.obj", np.c_[V, np.zeros(len(V))], mesh.cells)
    poses = [lambda s: np.full_like(s, 1 / 70.0),
             lambda s: np.full_like(s, -1 / 90.0),
             lambda s: (1 / 45.0) * np.cos(np.pi * s / LENGTH)]
    for i, kappa in enumerate(poses, start=1):
        P = curve_deform(V, kappa, LENGTH, HEIGHT / 2)
        write_obj(HERE / f"pose{i}.obj", np.c_[P, np.zeros(len(P))], mesh.cells)
    b = mesh.boundary_vertices
    want = np.array([[0, 5], [LENGTH, 5], [LENGTH / 3, HEIGHT], [2 * LENGTH / 3, 0]])
    pins = [int(b[np.argmin(np.linalg.norm(V[b] - w, axis=1))]) for w in want]
    print(f"{mesh}; pins {pins}")


if __name__ == "__main__":
    main()
