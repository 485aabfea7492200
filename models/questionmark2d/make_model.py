"""Regenerate questionmark2d: an 80 x 6 mm bar, both end caps clamped, bent into a question mark.

The paper's Questionmark (Fig. 6/9) in 2D. Rig: a curve deformation of the centreline: straight
for the first 40 % (the stem), then a hook of constant curvature turning 250 degrees. With both
end caps clamped, a homogeneous bar bends into an elastica of smoothly varying curvature, so it
cannot hold a straight stem and a tight hook at once; stage 3 can, by making the stem stiff.

Run: python models/questionmark2d/make_model.py
"""

from pathlib import Path

import numpy as np

from characterdesign.mesh_io import write_obj
from characterdesign.meshing import triangulate_outline
from characterdesign.rigs import curve_deform

HERE = Path(__file__).resolve().parent
LENGTH, HEIGHT = 80.0, 6.0


def kappa(s):
    hook = np.deg2rad(250.0) / (0.6 * LENGTH)
    return np.where(s < 0.4 * LENGTH, 0.0, hook)


def main():
    outline = np.array([[0, 0], [LENGTH, 0], [LENGTH, HEIGHT], [0, HEIGHT]], float)
    mesh = triangulate_outline(outline, edge_length=1.2)
    V = mesh.vertices
    write_obj(HERE / "rest.obj", np.c_[V, np.zeros(len(V))], mesh.cells)
    P = curve_deform(V, kappa, LENGTH, HEIGHT / 2)
    write_obj(HERE / "pose1.obj", np.c_[P, np.zeros(len(P))], mesh.cells)
    print(mesh)


if __name__ == "__main__":
    main()
