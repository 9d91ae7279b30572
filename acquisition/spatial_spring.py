"""The geometric spatial spring between the probe frame and its desired pose (Fasse & Broenink 1997;
Stramigioli 2001), as used by the SAIP controller (Raiola et al., RA-L 2018, eq. 4-6).

The spring is set by three symmetric 3x3 co-stiffness matrices, rotational ``Ko`` (N m/rad),
translational ``Kt`` (N/m) and coupling ``Kc`` (N), expressed in the desired frame at rest. With
``G = tr(K)/2 I - K`` and the relative pose ``(R, p) = d_T_c`` (the current frame c seen from the desired
frame d), its potential energy is

    V = -1/4 tr(p~ Gt p~) - 1/4 tr(p~ R Gt R^T p~) + tr(Go) - tr(Go R) + tr(Gc R^T p~)

and the wrench it applies to frame c, expressed in c (force f, moment m about c's origin), is

    m = -2 as(Go R) - as(Gt R^T p~ p~ R) - 2 as(Gc p~ R)
    f = -R^T as(Gt p~) - as(Gt R^T p~ R) - 2 as(Gc R)

with ``as(A)`` the axial vector of the skew part of A and ``p~`` the cross-product matrix of p. For
``Ko = ko I``, ``Kt = kt I``, ``Kc = 0`` this is ``V = kt |p|^2 / 2 + ko (1 - cos theta)``. The wrench is the
negative gradient of V along body twists of c (``tests/test_saip.py`` checks it numerically).
Wrenches are ordered (f, m) like pinocchio's, so joint torques are ``J_body^T W``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np


@numba.njit(cache=True)
def _hat(p):
    return np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])


@numba.njit(cache=True)
def _axial(A):
    """as(A): the vector w with hat(w) = (A - A^T) / 2."""
    return 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]])


@numba.njit(cache=True)
def _spring_terms(R, p, Go, Gt, Gc):
    """Potential (J) and wrench (f, m) in frame c of the spring at d_T_c = (R, p); see the module docstring."""
    P = _hat(p)
    RT = R.T.copy()
    PR = P @ R
    V = (-0.25 * np.trace(P @ Gt @ P) - 0.25 * np.trace(PR @ Gt @ RT @ P)
         + np.trace(Go) - np.trace(Go @ R) + np.trace(Gc @ RT @ P))
    m = -2.0 * _axial(Go @ R) - _axial(Gt @ RT @ P @ PR) - 2.0 * _axial(Gc @ PR)
    f = -RT @ _axial(Gt @ P) - _axial(Gt @ RT @ PR) - 2.0 * _axial(Gc @ R)
    out = np.empty(6)
    out[:3] = f
    out[3:] = m
    return V, out


def co_stiffness(K: np.ndarray) -> np.ndarray:
    """G = tr(K)/2 I - K for a symmetric stiffness K (3, 3)."""
    return 0.5 * np.trace(K) * np.eye(3) - K


@dataclass(frozen=True)
class SpatialSpring:
    """A spatial spring with stiffness matrices ``rotational`` (N m/rad), ``translational`` (N/m) and
    ``coupling`` (N), each (3, 3) symmetric and in the desired frame."""

    rotational: np.ndarray
    translational: np.ndarray
    coupling: np.ndarray

    def __post_init__(self) -> None:
        for name in ("rotational", "translational", "coupling"):
            K = np.asarray(getattr(self, name), float)
            if K.shape != (3, 3) or not np.allclose(K, K.T):
                raise ValueError(f"spatial spring {name} stiffness must be a symmetric 3x3 matrix, got {K!r}")
            object.__setattr__(self, name, K)
        object.__setattr__(self, "_Go", co_stiffness(self.rotational))
        object.__setattr__(self, "_Gt", co_stiffness(self.translational))
        object.__setattr__(self, "_Gc", co_stiffness(self.coupling))

    @classmethod
    def diagonal(cls, rotational: tuple, translational: tuple, coupling: tuple = (0.0, 0.0, 0.0)):
        """A spring with diagonal stiffness matrices (principal axes = desired-frame axes)."""
        return cls(np.diag(rotational), np.diag(translational), np.diag(coupling))

    def potential_and_wrench(self, R: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Energy (J) and wrench (f, m) on frame c in c coordinates (N, N m) for d_T_c = (R (3, 3), p (3,))."""
        return _spring_terms(np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(p, dtype=float),
                             self._Go, self._Gt, self._Gc)

    def potential(self, d_T_c: np.ndarray) -> float:
        """Energy stored in the spring (J) at relative pose d_T_c (4, 4); zero at d_T_c = I."""
        return float(self.potential_and_wrench(d_T_c[:3, :3], d_T_c[:3, 3])[0])

    def wrench(self, d_T_c: np.ndarray) -> np.ndarray:
        """Wrench (f, m) the spring applies to frame c, in c coordinates (N, N m), shape (6,)."""
        return self.potential_and_wrench(d_T_c[:3, :3], d_T_c[:3, 3])[1]
