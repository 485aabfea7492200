"""Regenerate toureiffel2d: a 200 mm tower with an arch, base fixed, swaying in 5 keyframes,
actuated by strings to a support ring (the paper's TourEiffel, Fig. 3/5, in 2D).

Rig: a curve deformation of the tower's vertical axis with curvature kappa_i(s) growing toward
the top (a sway), keyframes alternating left and right with different amplitudes.

Run: python models/toureiffel2d/make_model.py
"""

from pathlib import Path

import numpy as np

from characterdesign.mesh_io import write_obj
from characterdesign.meshing import triangulate_outline
from characterdesign.rigs import curve_deform

HERE = Path(__file__).resolve().parent
H = 200.0


def main():
    # Rig frame: the tower lies along +x (base at x = 0), centred on y = 0.
    outline = np.array([[0, -35], [0, -18], [18, -10], [18, 10], [0, 18], [0, 35],
                        [70, 14], [H, 4], [H, -4], [70, -14]], float)
    mesh = triangulate_outline(outline, edge_length=5.5)
    Vr = mesh.vertices

    def to_world(P):  # rotate the rig frame by +90 degrees: the tower stands along +y
        return np.stack([-P[:, 1], P[:, 0]], axis=1)

    V = to_world(Vr)
    write_obj(HERE / "rest.obj", np.c_[V, np.zeros(len(V))], mesh.cells)
    amps = [1 / 350.0, -1 / 300.0, 1 / 220.0, -1 / 450.0, 1 / 600.0]
    for i, a in enumerate(amps, start=1):
        P = to_world(curve_deform(Vr, lambda s, a=a: 2 * a * s / H, H, 0.0))
        write_obj(HERE / f"pose{i}.obj", np.c_[P, np.zeros(len(P))], mesh.cells)
    print(mesh)


if __name__ == "__main__":
    main()
