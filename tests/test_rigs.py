"""Rigs: curve deformation and linear blend skinning."""

import numpy as np
import pytest

from characterdesign.rigs import (Skeleton, bone_weights, curve_deform, forward_kinematics,
                                  principal_stretches,
                                  rotation_2d, rotation_3d, segment_distances, skeleton_lbs)


def _arm(dim):
    """Upper arm (0,0)-(10,0), forearm (10,0)-(20,0), a finger (20,0)-(20,5) on the forearm."""
    z = [0.0] * (dim - 2)
    return Skeleton.from_bones({
        "upper": ([0, 0, *z], [10, 0, *z], None),
        "fore": ([10, 0, *z], [20, 0, *z], "upper"),
        "finger": ([20, 0, *z], [20, 5, *z], "fore"),
    })


def _points(dim, rng, n=400):
    P = rng.uniform([-2, -3], [22, 7], size=(n, 2))
    return np.c_[P, rng.uniform(-2, 2, size=(n, 1))] if dim == 3 else P


@pytest.mark.parametrize("dim", [2, 3])
def test_weights_are_a_partition_of_unity(dim, rng):
    sk = _arm(dim)
    P = _points(dim, rng)
    W = bone_weights(P, sk, blend=2.0)
    assert W.shape == (P.shape[0], 3)
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    # Far from the joints a point belongs to one bone only.
    far = bone_weights(np.array([[3.0, 1.0, *[0.0] * (dim - 2)]]), sk, blend=2.0)
    np.testing.assert_array_equal(far, [[1.0, 0.0, 0.0]])
    # Weights vary continuously across the elbow (no jump at the medial line x = 10).
    line = np.c_[np.linspace(8, 12, 401), np.full(401, 1.0), np.zeros((401, dim - 2))]
    assert np.max(np.abs(np.diff(bone_weights(line, sk, blend=2.0), axis=0))) < 0.02


@pytest.mark.parametrize("dim", [2, 3])
def test_identity_transforms_give_the_rest_shape(dim, rng):
    sk = _arm(dim)
    P = _points(dim, rng)
    W = bone_weights(P, sk, blend=2.0)
    eye = np.broadcast_to(np.eye(dim), (3, dim, dim))
    np.testing.assert_allclose(skeleton_lbs(P, sk, W, eye), P, atol=1e-12)
    np.testing.assert_allclose(skeleton_lbs(P, sk, W, forward_kinematics(sk, eye)), P,
                               atol=1e-12)


@pytest.mark.parametrize("dim", [2, 3])
def test_one_bone_rotation_rotates_its_rigid_points_exactly(dim, rng):
    """Rotating the forearm by R about the elbow h moves each point rigidly attached to the
    forearm or (through the hierarchy) to the finger to h + R (p - h); the upper arm's points
    stay where they are."""
    sk = _arm(dim)
    P = _points(dim, rng, n=2000)
    W = bone_weights(P, sk, blend=1.5)
    R = rotation_2d(35.0) if dim == 2 else rotation_3d([0.3, -0.2, 1.0], 35.0)
    rots = np.broadcast_to(np.eye(dim), (3, dim, dim)).copy()
    rots[1] = R
    X = skeleton_lbs(P, sk, W, rots)
    h = sk.heads[1]
    moved = (W[:, 1] + W[:, 2]) == 1.0
    still = W[:, 0] == 1.0
    assert moved.sum() > 100 and still.sum() > 100
    np.testing.assert_allclose(X[moved], h + (P[moved] - h) @ R.T, atol=1e-12)
    np.testing.assert_allclose(X[still], P[still], atol=1e-12)
    # Distances between rigidly attached points are kept.
    i, j = np.flatnonzero(moved)[:2]
    assert np.linalg.norm(X[i] - X[j]) == pytest.approx(np.linalg.norm(P[i] - P[j]), rel=1e-12)


def test_forward_kinematics_composes_parent_rotations():
    sk = _arm(2)
    rots = np.stack([rotation_2d(90.0), rotation_2d(90.0), np.eye(2)])
    M = forward_kinematics(sk, rots, root_translation=[1.0, 0.0])
    # Finger tip (20, 5): the forearm's quarter turn about the elbow (10, 0) takes it to
    # (5, 10), the upper arm's quarter turn about the shoulder to (-10, 5), then + (1, 0).
    tip = M[2] @ np.array([20.0, 5.0, 1.0])
    np.testing.assert_allclose(tip[:2], [-9.0, 5.0], atol=1e-12)


def test_segment_distances():
    D = segment_distances(np.array([[5.0, 3.0], [-4.0, 3.0], [13.0, 0.0]]),
                          np.array([[0.0, 0.0]]), np.array([[10.0, 0.0]]))
    np.testing.assert_allclose(D[:, 0], [3.0, 5.0, 3.0])


def test_bad_rig_input_is_named():
    with pytest.raises(ValueError, match="parent"):
        Skeleton(np.zeros((2, 2)), np.ones((2, 2)), (1, 0))
    with pytest.raises(ValueError, match="positive length"):
        Skeleton(np.zeros((1, 2)), np.zeros((1, 2)), (-1,))
    sk = _arm(2)
    with pytest.raises(ValueError, match="sum to 1"):
        skeleton_lbs(np.zeros((1, 2)), sk, np.array([[0.5, 0.2, 0.0]]),
                     np.tile(np.eye(2), (3, 1, 1)))
    with pytest.raises(ValueError, match="orthogonal"):
        forward_kinematics(sk, np.tile(2 * np.eye(2), (3, 1, 1)))
    with pytest.raises(ValueError, match="blend"):
        bone_weights(np.zeros((1, 2)), sk, blend=0.0)
    with pytest.raises(ValueError, match="reflections"):  # orthogonal, but det -1
        forward_kinematics(sk, np.stack([np.eye(2), np.diag([1.0, -1.0]), np.eye(2)]))


def test_curve_deform_continues_past_the_curve_ends():
    """Points beyond [0, length] move with the nearer end (they used to collapse onto it)."""
    P = np.array([[5.0, 0.0], [6.0, 0.0], [-1.0, 0.0]])
    np.testing.assert_allclose(curve_deform(P, lambda s: 0 * s, 4.0, 0.0), P)
    R = 8 / np.pi  # a quarter circle of length 4: the end points up (+y)
    Q = curve_deform(P, lambda s: 0 * s + 1 / R, 4.0, 0.0)
    np.testing.assert_allclose(Q, [[R, R + 1], [R, R + 2], [-1.0, 0.0]], atol=1e-3)


def test_curve_deform_is_an_isometry_of_the_centreline():
    P = np.c_[np.linspace(0, 50, 101), np.full(101, 2.0)]
    Q = curve_deform(P, lambda s: np.full_like(s, 1 / 30.0), 50.0, 2.0)
    seg = np.linalg.norm(np.diff(Q, axis=0), axis=1)
    np.testing.assert_allclose(seg, 0.5, rtol=1e-3)
    np.testing.assert_allclose(Q[0], P[0], atol=1e-12)
    # ... and bent: a circle of radius 30, so the end turned by 50 / 30 rad
    th = 50.0 / 30.0
    np.testing.assert_allclose(Q[-1] - Q[0], 30.0 * np.array([np.sin(th), 1 - np.cos(th)]),
                               rtol=1e-4)
    # A point 1 mm off the centreline stays 1 mm off it, along the normal.
    O = curve_deform(np.array([[50.0, 3.0]]), lambda s: np.full_like(s, 1 / 30.0), 50.0, 2.0)
    np.testing.assert_allclose(O[0] - Q[-1], [-np.sin(th), np.cos(th)], rtol=1e-4, atol=1e-4)


def test_principal_stretches_of_a_stretch_and_an_inversion():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    T = np.array([[0, 1, 2]])
    s = principal_stretches(X, T, X @ np.diag([1.5, 0.8]).T @ rotation_2d(30.0).T)
    np.testing.assert_allclose(s, [[1.5, 0.8]], atol=1e-12)
    s = principal_stretches(X, T, X * [1.0, -1.0])
    assert s[0, -1] < 0
