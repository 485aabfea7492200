"""Structured meshes for tests, benchmarks and examples: rectangles and boxes."""

import numpy as np

from .mesh import Mesh

__all__ = ["grid2d", "box3d"]


def grid2d(nx: int, ny: int, length: float = 10.0, height: float = 2.0) -> Mesh:
    """A length x height rectangle [unit] split into nx x ny squares, two triangles each."""
    xs, ys = np.linspace(0, length, nx + 1), np.linspace(0, height, ny + 1)
    V = np.array([[x, y] for y in ys for x in xs])
    T = []
    for j in range(ny):
        for i in range(nx):
            a = j * (nx + 1) + i
            b, c = a + 1, a + nx + 1
            T += [[a, b, c + 1], [a, c + 1, c]]
    return Mesh(V, np.array(T))


def box3d(nx: int, ny: int, nz: int, size=(4.0, 1.0, 1.0)) -> Mesh:
    """A box of the given size [unit] split into nx x ny x nz cubes, six tets each."""
    xs = [np.linspace(0, s, n + 1) for s, n in zip(size, (nx, ny, nz))]
    V = np.array([[x, y, z] for z in xs[2] for y in xs[1] for x in xs[0]])

    def vid(i, j, k):
        return (k * (ny + 1) + j) * (nx + 1) + i

    T = []
    for k in range(nz):
        for j in range(ny):
            for i in range(nx):
                c = [vid(i + a, j + b, k + e) for e in (0, 1) for b in (0, 1) for a in (0, 1)]
                # Six tets around the diagonal c0-c7 (Kuhn subdivision).
                for p in ([1, 3], [3, 2], [2, 6], [6, 4], [4, 5], [5, 1]):
                    t = [c[0], c[p[0]], c[p[1]], c[7]]
                    x = V[t]
                    if np.linalg.det((x[1:] - x[0])) < 0:
                        t[1], t[2] = t[2], t[1]
                    T.append(t)
    return Mesh(V, np.array(T))
