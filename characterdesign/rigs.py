"""Animation rigs that make target poses from a rest shape, as an animator's keyframes would.

These produce *targets*, which need not be reachable by any actuation.
"""

from __future__ import annotations

import numpy as np

__all__ = ["curve_frame", "curve_deform"]


def curve_frame(kappa, length: float, n: int = 4001):
    """A planar curve of curvature ``kappa(s)`` [1/unit] from the origin along +x.

    Returns arc length s (n,), positions c (n, 2) and left unit normals (n, 2).
    """
    s = np.linspace(0.0, length, n)
    k = np.asarray(kappa(s), dtype=float)
    th = np.concatenate([[0.0], np.cumsum(0.5 * (k[1:] + k[:-1]) * np.diff(s))])
    mid = 0.5 * (th[1:] + th[:-1])
    c = np.zeros((n, 2))
    c[1:, 0] = np.cumsum(np.cos(mid) * np.diff(s))
    c[1:, 1] = np.cumsum(np.sin(mid) * np.diff(s))
    return s, c, np.stack([-np.sin(th), np.cos(th)], axis=1)


def curve_deform(points: np.ndarray, kappa, length: float, centre_y: float) -> np.ndarray:
    """Bend a shape lying along x in [0, length] around its centreline y = centre_y.

    The rest point (s, centre_y + v) goes to c(s) + v n(s) (+ (0, centre_y)); a third
    coordinate, if present, is kept (a 3D bar bends in the x-y plane).
    """
    P = np.asarray(points, dtype=float)
    s, c, nrm = curve_frame(kappa, length)
    x = np.clip(P[:, 0], 0.0, length)
    cx, cy = np.interp(x, s, c[:, 0]), np.interp(x, s, c[:, 1])
    nx, ny = np.interp(x, s, nrm[:, 0]), np.interp(x, s, nrm[:, 1])
    v = P[:, 1] - centre_y
    out = P.copy()
    out[:, 0] = cx + v * nx
    out[:, 1] = centre_y + cy + v * ny
    return out
