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
def _mm(A, B):
    """A @ B for 3x3 matrices (explicit loops: no BLAS call for the tiny products)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return C


@numba.njit(cache=True)
def _trace_of_product(A, B):
    """tr(A @ B) for 3x3 matrices."""
    t = 0.0
    for i in range(3):
        t += A[i, 0] * B[0, i] + A[i, 1] * B[1, i] + A[i, 2] * B[2, i]
    return t


@numba.njit(cache=True)
def _axial(A, scale, out):
    """Adds scale * as(A) to out (3,): as(A) is the vector w with hat(w) = (A - A^T) / 2."""
    out[0] += scale * 0.5 * (A[2, 1] - A[1, 2])
    out[1] += scale * 0.5 * (A[0, 2] - A[2, 0])
    out[2] += scale * 0.5 * (A[1, 0] - A[0, 1])


@numba.njit(cache=True)
def _spring_terms(R, p, Go, Gt, Gc):
    """Potential (J) and wrench (f, m) (6,) in frame c of the spring with co-stiffnesses Go, Gt, Gc at
    d_T_c = (R (3, 3), p (3,)); see the module docstring."""
    P = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
    RT = R.T.copy()
    PR = _mm(P, R)
    RTP = _mm(RT, P)
    GoR = _mm(Go, R)
    V = (-0.25 * _trace_of_product(_mm(P, Gt), P) - 0.25 * _trace_of_product(_mm(PR, Gt), RTP)
         + Go[0, 0] + Go[1, 1] + Go[2, 2] - (GoR[0, 0] + GoR[1, 1] + GoR[2, 2]) + _trace_of_product(Gc, RTP))
    out = np.zeros(6)
    m = out[3:]
    _axial(GoR, -2.0, m)
    _axial(_mm(Gt, _mm(RTP, PR)), -1.0, m)
    _axial(_mm(Gc, PR), -2.0, m)
    a = np.zeros(3)
    _axial(_mm(Gt, P), 1.0, a)
    f = out[:3]
    for i in range(3):
        f[i] = -(RT[i, 0] * a[0] + RT[i, 1] * a[1] + RT[i, 2] * a[2])
    _axial(_mm(Gt, _mm(RTP, R)), -1.0, f)
    _axial(_mm(Gc, R), -2.0, f)
    return V, out


@numba.njit(cache=True)
def spring_between(base_T_desired, base_T_current, Go, Gt, Gc):
    """:func:`_spring_terms` at d_T_c = base_T_desired^-1 base_T_current (both (4, 4)): the compiled kernel
    of :meth:`SpatialSpring.between`, for compiled callers (the SAIP step) with the co-stiffnesses Go, Gt,
    Gc (3, 3) of :func:`co_stiffness`."""
    R = np.empty((3, 3))
    p = np.empty(3)
    for a in range(3):
        p[a] = 0.0
        for c in range(3):
            p[a] += base_T_desired[c, a] * (base_T_current[c, 3] - base_T_desired[c, 3])
        for b in range(3):
            R[a, b] = (base_T_desired[0, a] * base_T_current[0, b] + base_T_desired[1, a] * base_T_current[1, b]
                       + base_T_desired[2, a] * base_T_current[2, b])
    return _spring_terms(R, p, Go, Gt, Gc)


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
        object.__setattr__(self, "_G", (co_stiffness(self.rotational), co_stiffness(self.translational),
                                        co_stiffness(self.coupling)))

    @classmethod
    def diagonal(cls, rotational: tuple, translational: tuple, coupling: tuple = (0.0, 0.0, 0.0)):
        """A spring with diagonal stiffness matrices (principal axes = desired-frame axes)."""
        return cls(np.diag(rotational), np.diag(translational), np.diag(coupling))

    def potential_and_wrench(self, R: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray]:
        """Energy (J) and wrench (f, m) on frame c in c coordinates (N, N m) for d_T_c = (R (3, 3), p (3,))."""
        return _spring_terms(np.ascontiguousarray(R, dtype=float), np.ascontiguousarray(p, dtype=float), *self._G)

    def between(self, base_T_desired: np.ndarray, base_T_current: np.ndarray) -> tuple[float, np.ndarray]:
        """:meth:`potential_and_wrench` of frame c at ``base_T_current`` against d at ``base_T_desired``
        ((4, 4) each, C-contiguous float64), in one compiled call (the controller's per-period use)."""
        return spring_between(base_T_desired, base_T_current, *self._G)

    def potential(self, d_T_c: np.ndarray) -> float:
        """Energy stored in the spring (J) at relative pose d_T_c (4, 4); zero at d_T_c = I."""
        return float(self.potential_and_wrench(d_T_c[:3, :3], d_T_c[:3, 3])[0])

    def wrench(self, d_T_c: np.ndarray) -> np.ndarray:
        """Wrench (f, m) the spring applies to frame c, in c coordinates (N, N m), shape (6,)."""
        return self.potential_and_wrench(d_T_c[:3, :3], d_T_c[:3, 3])[1]
