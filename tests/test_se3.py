"""Rigid transforms: inverse, log/exp, interpolation and refusal of non-rigid matrices."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import se3


def random_pose(rng):
    return se3.make(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix(), rng.normal(size=3))


def test_inverse_and_apply():
    rng = np.random.default_rng(1)
    a_T_b = random_pose(rng)
    assert np.allclose(se3.inv(a_T_b) @ a_T_b, np.eye(4), atol=1e-12)
    p = rng.normal(size=(5, 3))
    assert np.allclose(se3.apply(se3.inv(a_T_b), se3.apply(a_T_b, p)), p, atol=1e-12)


def test_inverse_of_one_matrix_is_the_stacked_inverse_bit_for_bit():
    rng = np.random.default_rng(2)
    poses = np.stack([random_pose(rng) for _ in range(2000)])
    poses[:200, :3, 3] = 0.0                        # zero translations: the sign of each zero as einsum's
    poses[200:400, :3, :3] = np.eye(3)
    poses[400:600, :3, :3] = np.diag([-1.0, -1.0, 1.0])   # half a turn about z
    stacked = se3.inv(poses)                         # the einsum path (ndim 3)
    assert all(se3.inv(T).tobytes() == S.tobytes() for T, S in zip(poses, stacked))


def test_log_exp_round_trip_and_small_angles():
    rng = np.random.default_rng(2)
    for _ in range(20):
        T = random_pose(rng)
        assert np.allclose(se3.exp(se3.log(T)), T, atol=1e-10)
    tiny = se3.exp(np.array([1e-3, 0, 0, 1e-12, 0, 0]))
    assert np.allclose(tiny[:3, 3], [1e-3, 0, 0])


def test_pure_rotation_twist_matches_rotation_vector():
    T = se3.make(se3.rotation_about([0, 0, 1], 0.3))
    assert np.allclose(se3.log(T), [0, 0, 0, 0, 0, 0.3])


def test_check_rigid_refuses_nan_scale_and_shear():
    good = se3.make(se3.rotation_about([1, 1, 0], 0.4), [0.1, 0, 0])
    assert se3.check_rigid(good) is not None
    nan = good.copy()
    nan[0, 3] = np.nan
    with pytest.raises(se3.TransformError, match="NaN"):
        se3.check_rigid(nan, "base_T_phantom")
    scaled = good.copy()
    scaled[:3, :3] *= 1.001
    with pytest.raises(se3.TransformError, match="not orthonormal"):
        se3.check_rigid(scaled)
    mirrored = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(se3.TransformError, match="determinant"):
        se3.check_rigid(mirrored)
    with pytest.raises(se3.TransformError, match="4x4"):
        se3.check_rigid(np.eye(3))


def test_interpolate_is_linear_in_position_and_slerp_in_rotation():
    A = se3.make(np.eye(3), [0, 0, 0])
    B = se3.make(se3.rotation_about([0, 0, 1], np.pi / 2), [1, 2, 0])
    mid = se3.interpolate(np.stack([A, B]), np.array([0.0, 1.0]), [0.5, -1.0, 2.0])
    assert np.allclose(mid[0, :3, 3], [0.5, 1, 0])
    assert np.allclose(mid[0, :3, :3], se3.rotation_about([0, 0, 1], np.pi / 4))
    assert np.allclose(mid[1], A) and np.allclose(mid[2], B)


def test_interpolate_pairs_is_interpolate_of_each_pair_bit_for_bit():
    rng = np.random.default_rng(6)
    a = np.stack([random_pose(rng) for _ in range(6)])
    b = np.stack([T @ se3.random_perturbation(rng, rng.uniform(0, 0.3), rng.uniform(0, 3.0)) for T in a])
    a[1, :3, 3], b[2] = -0.0, a[2]                   # signed zeros; a pair of equal poses
    u = np.concatenate([[0.0, 1.0, -0.5, 1.5, 1e-300], rng.uniform(0, 1, 300)])
    pair = rng.integers(0, 6, len(u))
    pair[:5] = 1
    poses = se3.interpolate_pairs(a, b, pair, u)
    for pose, p, x in zip(poses, pair, u):
        assert pose.tobytes() == se3.interpolate(np.stack([a[p], b[p]]), np.array([0.0, 1.0]), x)[0].tobytes()


def test_random_perturbation_has_the_requested_magnitudes():
    T = se3.random_perturbation(np.random.default_rng(3), 0.005, np.deg2rad(4))
    t, r = se3.distance(np.eye(4), T)
    assert t == pytest.approx(0.005) and r == pytest.approx(np.deg2rad(4))


def test_distances_of_stacks_are_distance_pair_by_pair_bit_for_bit():
    rng = np.random.default_rng(5)
    a = np.stack([se3.random_perturbation(rng, rng.uniform(0, 0.5), angle) for angle in np.geomspace(1e-9, 3.1, 200)])
    b = np.stack([T @ se3.random_perturbation(rng, rng.uniform(0, 0.01), rng.uniform(0, 0.2)) for T in a])
    translations, rotations = se3.distances(a, b)
    assert translations.tolist() == [se3.distance(x, y)[0] for x, y in zip(a, b)]
    assert rotations.tolist() == [se3.distance(x, y)[1] for x, y in zip(a, b)]
    assert se3.distances([], [])[0].shape == (0,) and se3.distances([], [])[1].shape == (0,)
