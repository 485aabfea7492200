"""Animation rigs that make target poses from a rest shape, as an animator's keyframes would.

These produce *targets*, which need not be reachable by any actuation: a curve deformation of a
centreline (:func:`curve_deform`), and a skeleton with linear blend skinning (:class:`Skeleton`,
:func:`bone_weights`, :func:`skeleton_lbs`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["curve_frame", "curve_deform", "Skeleton", "bone_weights", "forward_kinematics",
           "principal_stretches", "rotation_2d", "rotation_3d", "segment_distances",
           "skeleton_lbs"]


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
    coordinate, if present, is kept (a 3D bar bends in the x-y plane). Points with x outside
    [0, length] move rigidly with the nearer end (along its tangent).
    """
    P = np.asarray(points, dtype=float)
    s, c, nrm = curve_frame(kappa, length)
    x = np.clip(P[:, 0], 0.0, length)
    beyond = P[:, 0] - x  # points past the curve's ends continue along its end tangents
    cx, cy = np.interp(x, s, c[:, 0]), np.interp(x, s, c[:, 1])
    nx, ny = np.interp(x, s, nrm[:, 0]), np.interp(x, s, nrm[:, 1])
    cx, cy = cx + beyond * ny, cy - beyond * nx  # the tangent is (n_y, -n_x)
    v = P[:, 1] - centre_y
    out = P.copy()
    out[:, 0] = cx + v * nx
    out[:, 1] = centre_y + cy + v * ny
    return out


# ====================================================================== skeletons, LBS
@dataclass(frozen=True, eq=False)
class Skeleton:
    """A tree of bones; bone ``j`` is the segment ``heads[j] -> tails[j]`` [unit] at rest and
    rotates about its head (the joint with its parent).

    Attributes
    ----------
    heads, tails : (b, d) rest positions of the bone ends [unit], d = 2 or 3.
    parents : (b,) index of each bone's parent, -1 for a root; parents come before children.
    names : (b,) bone names (for rigs and messages).
    """

    heads: np.ndarray
    tails: np.ndarray
    parents: tuple
    names: tuple = ()

    def __post_init__(self):
        h = np.asarray(self.heads, dtype=float)
        t = np.asarray(self.tails, dtype=float)
        if h.ndim != 2 or h.shape != t.shape or h.shape[1] not in (2, 3):
            raise ValueError(f"heads and tails must both be (b, 2) or (b, 3), got {h.shape} "
                             f"and {t.shape}")
        if np.any(np.linalg.norm(t - h, axis=1) == 0):
            raise ValueError("every bone needs a positive length (head != tail)")
        par = tuple(int(p) for p in self.parents)
        if len(par) != h.shape[0]:
            raise ValueError(f"parents must have {h.shape[0]} entries, got {len(par)}")
        for j, p in enumerate(par):
            if not -1 <= p < j:
                raise ValueError(f"bone {j}: parent {p} must be -1 or an earlier bone")
        names = tuple(self.names) or tuple(f"bone{j}" for j in range(h.shape[0]))
        if len(names) != h.shape[0]:
            raise ValueError(f"names must have {h.shape[0]} entries, got {len(names)}")
        object.__setattr__(self, "heads", h)
        object.__setattr__(self, "tails", t)
        object.__setattr__(self, "parents", par)
        object.__setattr__(self, "names", names)

    @classmethod
    def from_bones(cls, bones: dict) -> "Skeleton":
        """From ``{name: (head, tail, parent_name or None)}``, parents listed first."""
        names = list(bones)
        par = []
        for n in names:
            p = bones[n][2]
            if p is not None and p not in names[: names.index(n)]:
                raise ValueError(f"bone {n!r}: parent {p!r} must be listed before it")
            par.append(-1 if p is None else names.index(p))
        return cls(np.array([bones[n][0] for n in names], float),
                   np.array([bones[n][1] for n in names], float), tuple(par), tuple(names))

    @property
    def dim(self) -> int:
        return int(self.heads.shape[1])

    @property
    def n_bones(self) -> int:
        return int(self.heads.shape[0])

    def index(self, name: str) -> int:
        return self.names.index(name)


def rotation_2d(degrees: float) -> np.ndarray:
    """(2, 2) counter-clockwise rotation by ``degrees``."""
    a = np.deg2rad(degrees)
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def rotation_3d(axis, degrees: float) -> np.ndarray:
    """(3, 3) right-handed rotation by ``degrees`` about ``axis`` (Rodrigues' formula)."""
    k = np.asarray(axis, dtype=float)
    n = np.linalg.norm(k)
    if k.shape != (3,) or n == 0:
        raise ValueError(f"axis must be a non-zero 3-vector, got {axis!r}")
    k = k / n
    a = np.deg2rad(degrees)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def segment_distances(points: np.ndarray, heads: np.ndarray, tails: np.ndarray) -> np.ndarray:
    """(n, b) Euclidean distances [unit] from each point (n, d) to each segment (b, d)-(b, d)."""
    P = np.asarray(points, dtype=float)[:, None, :]  # (n, 1, d)
    a, b = np.asarray(heads, float)[None], np.asarray(tails, float)[None]  # (1, b, d)
    ab = b - a
    t = np.clip(np.sum((P - a) * ab, axis=2) / np.sum(ab * ab, axis=2), 0.0, 1.0)  # (n, b)
    return np.linalg.norm(P - (a + t[..., None] * ab), axis=2)


def bone_weights(points: np.ndarray, skeleton: Skeleton, blend: float) -> np.ndarray:
    """Smooth skinning weights (n, b) from the distances to the bone segments.

    With d_j the distance of a point to bone j and d_min its distance to the nearest bone,
    w_j is proportional to phi((d_j - d_min) / blend), phi(t) = (1 - t)^4 (4 t + 1) for
    t < 1 and 0 beyond (Wendland's C2 function). Weights are >= 0 and sum to 1; a point more
    than ``blend`` [unit] closer to one bone than to every other is attached rigidly to it
    (weight exactly 1), and near a joint the weights blend smoothly over a zone about
    ``blend`` wide.
    """
    if not blend > 0:
        raise ValueError(f"blend must be a positive length, got {blend!r}")
    D = segment_distances(points, skeleton.heads, skeleton.tails)  # (n, b)
    t = np.clip((D - D.min(axis=1, keepdims=True)) / blend, 0.0, 1.0)
    w = (1 - t) ** 4 * (4 * t + 1)
    return w / w.sum(axis=1, keepdims=True)


def forward_kinematics(skeleton: Skeleton, rotations, root_translation=None) -> np.ndarray:
    """World transforms (b, d+1, d+1) of the bones, homogeneous, rest -> posed.

    ``rotations`` (b, d, d): each bone's rotation about its head, relative to its parent (a
    child turns with its parent, then by its own rotation); ``root_translation`` (d,)
    [unit] moves the whole skeleton afterwards.
    """
    d, nb = skeleton.dim, skeleton.n_bones
    R = np.asarray(rotations, dtype=float)
    if R.shape != (nb, d, d):
        raise ValueError(f"rotations must have shape {(nb, d, d)}, got {R.shape}")
    if not np.allclose(np.einsum("bij,bkj->bik", R, R), np.eye(d), atol=1e-9):
        raise ValueError("rotations must be orthogonal matrices")
    flipped = np.flatnonzero(np.linalg.det(R) <= 0)
    if flipped.size:
        raise ValueError(f"rotations of bones {flipped.tolist()} are reflections (det -1), not "
                         "rotations: they would invert the skinned poses")
    M = np.zeros((nb, d + 1, d + 1))
    for j in range(nb):
        local = np.eye(d + 1)  # rotate about the rest head: x -> h + R (x - h)
        local[:d, :d] = R[j]
        local[:d, d] = skeleton.heads[j] - R[j] @ skeleton.heads[j]
        p = skeleton.parents[j]
        M[j] = local if p < 0 else M[p] @ local
    if root_translation is not None:
        M[:, :d, d] += np.asarray(root_translation, dtype=float)
    return M


def skeleton_lbs(points: np.ndarray, skeleton: Skeleton, weights: np.ndarray, transforms
                 ) -> np.ndarray:
    """Linear blend skinning: x_i = sum_j w_ij (A_j p_i + b_j).

    Parameters
    ----------
    points : (n, d) rest positions [unit].
    skeleton : the bones (for the shapes of the arguments and forward kinematics).
    weights : (n, b) skinning weights, >= 0, each row summing to 1 (:func:`bone_weights`).
    transforms : (b, d, d) local bone rotations (passed to :func:`forward_kinematics`) or
        (b, d+1, d+1) homogeneous world transforms.

    Returns
    -------
    (n, d) posed positions [unit].
    """
    P = np.asarray(points, dtype=float)
    W = np.asarray(weights, dtype=float)
    d, nb = skeleton.dim, skeleton.n_bones
    if P.ndim != 2 or P.shape[1] != d:
        raise ValueError(f"points must have shape (n, {d}), got {P.shape}")
    if W.shape != (P.shape[0], nb):
        raise ValueError(f"weights must have shape {(P.shape[0], nb)}, got {W.shape}")
    if np.any(W < 0) or not np.allclose(W.sum(axis=1), 1.0, atol=1e-9):
        raise ValueError("weights must be >= 0 and sum to 1 per point")
    T = np.asarray(transforms, dtype=float)
    M = forward_kinematics(skeleton, T) if T.shape == (nb, d, d) else T
    if M.shape != (nb, d + 1, d + 1):
        raise ValueError(f"transforms must have shape {(nb, d, d)} or {(nb, d + 1, d + 1)}, "
                         f"got {T.shape}")
    per_bone = np.einsum("bij,nj->nbi", M[:, :d, :d], P) + M[None, :, :d, d]  # (n, b, d)
    return np.einsum("nb,nbi->ni", W, per_bone)


def principal_stretches(rest: np.ndarray, cells: np.ndarray, posed: np.ndarray) -> np.ndarray:
    """(m, d) principal stretches (singular values of F, descending) of every element of a
    posed simplex mesh, signed: the smallest is negative where an element is inverted.

    A check for rigs: a target pose for silicone should keep them within about [0.6, 1.6]."""
    X = np.asarray(rest, dtype=float)
    x = np.asarray(posed, dtype=float)
    T = np.asarray(cells)
    Dm = np.swapaxes(X[T[:, 1:]] - X[T[:, :1]], 1, 2)  # (m, d, d) rest edge columns
    Ds = np.swapaxes(x[T[:, 1:]] - x[T[:, :1]], 1, 2)
    F = Ds @ np.linalg.inv(Dm)
    s = np.linalg.svd(F, compute_uv=False)
    s[:, -1] *= np.sign(np.linalg.det(F))
    return s
