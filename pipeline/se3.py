"""Rigid transforms as 4x4 homogeneous matrices named ``a_T_b`` (maps frame-b coordinates to frame a).

Plain functions on NumPy arrays; every pose that enters the pipeline from a file or a config passes
:func:`check_rigid`, which refuses NaN and non-rigid matrices with a message that says why.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp


class TransformError(ValueError):
    """A matrix that should be a rigid transform is not one."""


def make(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """a_T_b from a 3x3 rotation and a 3-vector translation (metres). Shape (4, 4)."""
    T = np.eye(4)
    if rotation is not None:
        T[:3, :3] = rotation
    if translation is not None:
        T[:3, 3] = translation
    return T


def inv(a_T_b: np.ndarray) -> np.ndarray:
    """b_T_a of a rigid a_T_b, shape (..., 4, 4).

    A single float64 matrix in scalar arithmetic (2.4 us instead of 7.8 us by the einsum, called per frame):
    the same bits, each -R^T t summed from +0.0 in einsum's order (the sign of a zero as einsum's)."""
    if a_T_b.shape == (4, 4) and a_T_b.dtype == np.float64:
        (r00, r01, r02, t0), (r10, r11, r12, t1), (r20, r21, r22, t2), _ = a_T_b.tolist()
        return np.array([[r00, r10, r20, -(0.0 + r00 * t0 + r10 * t1 + r20 * t2)],
                         [r01, r11, r21, -(0.0 + r01 * t0 + r11 * t1 + r21 * t2)],
                         [r02, r12, r22, -(0.0 + r02 * t0 + r12 * t1 + r22 * t2)],
                         [0.0, 0.0, 0.0, 1.0]])
    R = a_T_b[..., :3, :3]
    t = a_T_b[..., :3, 3]
    out = np.zeros_like(a_T_b)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def apply(a_T_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map points (N, 3) in frame b to frame a."""
    return points_b @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def check_rigid(T: np.ndarray, name: str = "transform", atol: float = 1e-6) -> np.ndarray:
    """Return ``T`` as float64 (..., 4, 4) if every matrix is finite and rigid, else raise TransformError.

    Rigid: orthonormal rotation with determinant +1 (within ``atol``) and last row (0, 0, 0, 1).
    """
    T = np.asarray(T, dtype=float)
    if T.shape[-2:] != (4, 4):
        raise TransformError(f"{name} must be 4x4 homogeneous matrices, got shape {T.shape}")
    flat = T.reshape(-1, 4, 4)
    bad = ~np.isfinite(flat).all(axis=(1, 2))
    if bad.any():
        raise TransformError(f"{name}: matrix {int(np.argmax(bad))} contains NaN or inf")
    R = flat[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    last = np.abs(flat[:, 3] - np.array([0, 0, 0, 1.0])).max(axis=1)
    for label, err in (("rotation is not orthonormal", ortho), ("rotation determinant is not +1", np.abs(det - 1)),
                       ("last row is not (0, 0, 0, 1)", last)):
        if (err > atol).any():
            i = int(np.argmax(err))
            raise TransformError(f"{name}: matrix {i} is not rigid: {label} (error {err[i]:.3g} > {atol:g}); "
                                 f"pass a rotation + translation in metres, not a scaled or sheared matrix")
    return T


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation of ``angle_rad`` about the unit ``axis``."""
    return Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * angle_rad).as_matrix()


def log(a_T_b: np.ndarray) -> np.ndarray:
    """Twist (v, w) of a_T_b, shape (6,): translation part of the SE(3) logarithm and rotation vector (rad)."""
    R = a_T_b[:3, :3]
    t = a_T_b[:3, 3]
    w = Rotation.from_matrix(R).as_rotvec()
    theta = np.linalg.norm(w)
    W = _hat(w)
    if theta < 1e-9:
        V_inv = np.eye(3) - 0.5 * W
    else:
        V_inv = np.eye(3) - 0.5 * W + (1 - theta * np.sin(theta) / (2 * (1 - np.cos(theta)))) / theta**2 * W @ W
    return np.concatenate([V_inv @ t, w])


def exp(twist: np.ndarray) -> np.ndarray:
    """4x4 transform of a twist (v, w), the inverse of :func:`log`."""
    v, w = np.asarray(twist[:3], float), np.asarray(twist[3:], float)
    theta = np.linalg.norm(w)
    W = _hat(w)
    if theta < 1e-9:
        V = np.eye(3) + 0.5 * W
    else:
        V = np.eye(3) + (1 - np.cos(theta)) / theta**2 * W + (theta - np.sin(theta)) / theta**3 * W @ W
    return make(Rotation.from_rotvec(w).as_matrix(), V @ v)


def _hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def distance(a_T_b: np.ndarray, a_T_c: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (rad) between two poses of the same frame."""
    d = inv(a_T_b) @ a_T_c
    return float(np.linalg.norm(d[:3, 3])), float(np.linalg.norm(Rotation.from_matrix(d[:3, :3]).as_rotvec()))


def distances(a_T_b: np.ndarray, a_T_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`distance` of each pair of two stacks of poses (N, 4, 4): translations (m) and rotations (rad),
    (N,) each, the same bits as pair by pair (``vecdot`` is the 1-D norm's dot) in one scipy call."""
    a_T_b, a_T_c = np.reshape(a_T_b, (-1, 4, 4)), np.reshape(a_T_c, (-1, 4, 4))
    d = inv(a_T_b) @ a_T_c
    translation = d[:, :3, 3]
    rotvec = Rotation.from_matrix(d[:, :3, :3]).as_rotvec()
    return np.sqrt(np.vecdot(translation, translation)), np.sqrt(np.vecdot(rotvec, rotvec))


def interpolate(poses: np.ndarray, s: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Poses at arc lengths ``s_query`` between poses (N, 4, 4) at increasing ``s`` (N,).

    Position linear, rotation by slerp; queries outside [s[0], s[-1]] are clamped. Shape (M, 4, 4).
    """
    s = np.asarray(s, float)
    q = np.clip(np.atleast_1d(np.asarray(s_query, float)), s[0], s[-1])
    out = np.tile(np.eye(4), (len(q), 1, 1))
    for k in range(3):
        out[:, k, 3] = np.interp(q, s, poses[:, k, 3])
    out[:, :3, :3] = Slerp(s, Rotation.from_matrix(poses[:, :3, :3]))(q).as_matrix()
    return out


def interpolate_pairs(a_T_from: np.ndarray, a_T_to: np.ndarray, pair: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Poses at fractions ``u`` (M,) of the way from ``a_T_from[pair]`` to ``a_T_to[pair]`` (P, 4, 4) each,
    ``pair`` (M,) int; ``u`` is clamped to [0, 1]. Shape (M, 4, 4).

    Each pose has the bits of ``interpolate(np.stack([a_T_from[p], a_T_to[p]]), [0, 1], u)`` (np.interp's
    and scipy Slerp's arithmetic, written out) in one scipy call for all pairs instead of one per pair."""
    u = np.clip(np.asarray(u, float), 0.0, 1.0)[:, None]
    start, end = a_T_from[pair, :3, 3], a_T_to[pair, :3, 3]
    out = np.tile(np.eye(4), (len(u), 1, 1))
    out[:, :3, 3] = np.where(u == 1.0, end, np.where(u == 0.0, start, (end - start) * u + start))
    rotations = Rotation.from_matrix(a_T_from[:, :3, :3])
    rotvecs = (rotations.inv() * Rotation.from_matrix(a_T_to[:, :3, :3])).as_rotvec()
    out[:, :3, :3] = (rotations[pair] * Rotation.from_rotvec(rotvecs[pair] * u)).as_matrix()
    return out


def random_perturbation(rng: np.random.Generator, translation_m: float, rotation_rad: float) -> np.ndarray:
    """A rigid transform with a translation of norm ``translation_m`` and rotation angle ``rotation_rad``,
    both in uniformly random directions drawn from ``rng``."""
    d = rng.normal(size=3)
    a = rng.normal(size=3)
    return make(rotation_about(a, rotation_rad), d / np.linalg.norm(d) * translation_m)
