"""Can the contact points fix all six degrees of freedom? The point-to-plane ICP Hessian says.

For points p_i with surface normals n_i, a small rigid motion (translation t, rotation w about the points'
centroid c) changes the normal distances by J_i (t, w) with J_i = [n_i, (p_i - c) x n_i]. The Gauss-Newton
Hessian H = sum J_i^T J_i is what ICP inverts: a direction with a (near) zero eigenvalue moves the points
along the surface without changing any distance, so ICP returns an arbitrary value there. A flat patch
leaves two translations and one rotation free; a cylinder the translation along and the rotation about
its axis; a sphere all three rotations about its centre.

Rotations are scaled by the points' RMS radius L about the centroid (w L is metres of motion), so the
eigenvalues of H / N are dimensionless in [0, 1] and comparable between translations and rotations.

A direction with a small but non-zero eigenvalue is fixed only as well as the data allow: with residual
sigma (m) over n independent measurements (frames: tracking errors are per frame), its estimate scatters
by about sigma / sqrt(lambda n) metres of motion (at the patch radius L for its rotation part). Such a
direction counts as free too when its predicted translation or rotation error exceeds a tolerance, so
noisy or deformed contacts on a small or nearly flat patch are not trusted either (a small patch turns
a sub-millimetre scatter into degrees, and degrees into millimetres at a lesion further away).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline import se3

@dataclass(frozen=True)
class Direction:
    """One under-constrained direction, in base coordinates (metres).

    kind ``"translation"``: along ``axis``; kind ``"rotation"``: about ``axis`` through ``point_m``
    (with ``pitch_m_per_rad`` of translation along the axis per radian, 0 for a pure rotation).
    ``eigenvalue`` is its normalised Hessian eigenvalue; ``predicted_error_m`` the scatter the data leave
    along it (metres of motion; for a rotation at the patch radius), NaN without a residual.
    """

    kind: str
    axis: tuple[float, float, float]
    point_m: tuple[float, float, float] | None
    pitch_m_per_rad: float
    eigenvalue: float
    predicted_error_m: float = float("nan")

    def describe(self) -> str:
        a = ", ".join(f"{v:+.2f}" for v in self.axis)
        name = _axis_name(np.array(self.axis))
        if self.kind == "translation":
            return f"translation along ({a}){name} (base frame)"
        p = ", ".join(f"{1e3 * v:.1f}" for v in self.point_m)
        pitch = f", pitch {1e3 * self.pitch_m_per_rad:.1f} mm/rad" if abs(self.pitch_m_per_rad) > 1e-4 else ""
        return f"rotation about ({a}){name} through ({p}) mm (base frame){pitch}"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "axis": list(self.axis),
                "point_mm": None if self.point_m is None else [1e3 * v for v in self.point_m],
                "pitch_mm_per_rad": 1e3 * self.pitch_m_per_rad, "eigenvalue": self.eigenvalue,
                "predicted_error_mm": _finite_or_none(1e3 * self.predicted_error_m), "description": self.describe()}


@dataclass(frozen=True, eq=False)
class Observability:
    """Eigen-analysis of the point-to-plane Hessian of a set of points with normals (base frame).

    eigenvalues (6,) ascending, of H / N in scaled units; eigenvectors (6, 6) columns in (t, w L);
    predicted_error_m (6,): the scatter along each (NaN without a residual); free_mask (6,): which are
    free; centre_m (3,) and length_m: the rotation centre c and scale L; constrained: all six fixed;
    reason: why not (empty when constrained); free: the under-constrained directions, described.
    """

    n_points: int
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    predicted_error_m: np.ndarray
    free_mask: np.ndarray
    centre_m: np.ndarray
    length_m: float
    min_points: int
    min_eigenvalue: float
    max_predicted_error_m: float
    max_predicted_rotation_rad: float
    min_radius_m: float
    residual_m: float | None
    n_independent: int | None
    constrained: bool
    reason: str
    free: tuple[Direction, ...] = field(default_factory=tuple)

    @property
    def condition_number(self) -> float:
        return float(self.eigenvalues[-1] / self.eigenvalues[0]) if self.eigenvalues[0] > 0 else float("inf")

    def to_dict(self) -> dict:
        return {"status": "constrained" if self.constrained else "under-constrained", "reason": self.reason,
                "n_points": self.n_points, "min_points": self.min_points,
                "eigenvalues": self.eigenvalues.tolist(), "min_eigenvalue": self.min_eigenvalue,
                "predicted_error_mm": [_finite_or_none(1e3 * v) for v in self.predicted_error_m],
                "max_predicted_error_mm": 1e3 * self.max_predicted_error_m,
                "max_predicted_rotation_deg": float(np.rad2deg(self.max_predicted_rotation_rad)),
                "min_radius_mm": 1e3 * self.min_radius_m,
                "residual_mm": None if self.residual_m is None else 1e3 * self.residual_m,
                "independent_measurements": self.n_independent,
                "condition_number": self.condition_number if np.isfinite(self.condition_number) else None, "length_scale_mm": 1e3 * self.length_m,
                "centre_mm": (1e3 * self.centre_m).tolist(), "free_directions": [d.to_dict() for d in self.free]}


def _finite_or_none(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def predicted_error(eigenvalues: np.ndarray, residual_m: float | None, n_independent: int | None) -> np.ndarray:
    """Scatter sigma / sqrt(lambda n) of the estimate along each eigen-direction, m of motion (inf where
    lambda is 0, NaN without a residual)."""
    values = np.asarray(eigenvalues, float)
    if residual_m is None or not n_independent:
        return np.full(values.shape, np.nan)
    with np.errstate(divide="ignore"):
        return residual_m / np.sqrt(values * n_independent)


def scaled_jacobian(points_m: np.ndarray, normals: np.ndarray, centre_m: np.ndarray, length_m: float) -> np.ndarray:
    """Rows J_i = [n_i, (p_i - c) x n_i / L] (N, 6): normal-distance change per (t, w L)."""
    return np.hstack([normals, np.cross(points_m - centre_m, normals) / length_m])


def _axis_name(axis: np.ndarray) -> str:
    i = int(np.argmax(np.abs(axis)))
    return f" ~ {'+' if axis[i] > 0 else '-'}{'xyz'[i]}" if abs(axis[i]) > 0.95 else ""


def _direction(vector: np.ndarray, eigenvalue: float, centre_m: np.ndarray, length_m: float,
               predicted_error_m: float = float("nan")) -> Direction:
    """A scaled twist (t, w L) as a translation or a screw (axis, point on it, pitch)."""
    t, w = vector[:3], vector[3:] / length_m
    if np.linalg.norm(vector[3:]) < 0.5:                   # mostly translation
        axis = t / np.linalg.norm(t)
        axis = axis if axis[int(np.argmax(np.abs(axis)))] > 0 else -axis
        return Direction("translation", tuple(axis), None, 0.0, eigenvalue, predicted_error_m)
    wn = np.linalg.norm(w)
    axis = w / wn
    # A motion p -> p + w x (p - c) + t is a rotation about the axis through q = c + w x t / |w|^2, plus
    # a slide of (t . axis) along it.
    point = centre_m + np.cross(w, t) / wn**2
    sign = 1.0 if axis[int(np.argmax(np.abs(axis)))] > 0 else -1.0
    return Direction("rotation", tuple(sign * axis), tuple(point), float(t @ axis / wn), eigenvalue, predicted_error_m)


def analyse(points_m: np.ndarray, normals: np.ndarray, min_points: int = 50, min_eigenvalue: float = 1e-3,
            residual_m: float | None = None, n_independent: int | None = None,
            max_predicted_error_m: float = 0.0005, max_predicted_rotation_rad: float = np.deg2rad(0.5),
            min_radius_m: float = 0.0) -> Observability:
    """Observability of a rigid fit of ``points_m`` (N, 3) with unit surface ``normals`` (N, 3), base frame.

    Directions whose normalised eigenvalue is below ``min_eigenvalue``, or (given the fit's ``residual_m``
    and the number of independent measurements ``n_independent``) whose predicted error exceeds
    ``max_predicted_error_m`` in translation or ``max_predicted_rotation_rad`` in rotation, are free; so
    are the rotation-dominated directions of a patch whose RMS radius is below ``min_radius_m`` (there a
    sub-millimetre deformation of the tissue, which no noise estimate sees, tilts the fit by degrees); fewer than ``min_points`` points is under-constrained outright. Within the free subspace, pure translations are separated
    from rotations (SVD of its rotation block), so a flat patch reads as "translation along x, along y,
    rotation about z" rather than as three mixtures.
    """
    points_m = np.asarray(points_m, float)
    normals = np.asarray(normals, float)
    n = len(points_m)
    centre = points_m.mean(axis=0) if n else np.zeros(3)
    length = float(np.sqrt(((points_m - centre) ** 2).sum(axis=1).mean())) if n > 1 else 0.0
    length = max(length, 1e-6)
    if n == 0:
        values, vectors = np.zeros(6), np.eye(6)
    else:
        J = scaled_jacobian(points_m, normals, centre, length)
        values, vectors = np.linalg.eigh(J.T @ J / n)
        values = np.clip(values, 0.0, None)
    predicted = predicted_error(values, residual_m, n_independent)
    flat = values < min_eigenvalue
    with np.errstate(invalid="ignore"):
        translation_error = predicted * np.linalg.norm(vectors[:3], axis=0)
        rotation_error = predicted * np.linalg.norm(vectors[3:], axis=0) / length
        noisy = ~flat & ((translation_error > max_predicted_error_m) | (rotation_error > max_predicted_rotation_rad))
    small = ~flat & ~noisy & (length < min_radius_m) & (np.linalg.norm(vectors[3:], axis=0) > 0.5)
    free_mask = flat | noisy | small
    reasons = []
    if n < min_points:
        reasons.append(f"only {n} contact points (at least {min_points} needed); scan more of the skin with "
                       f"the probe coupled")
    if flat.any():
        reasons.append(f"{int(flat.sum())} of 6 directions have Hessian eigenvalues below {min_eigenvalue:g} "
                       f"(the contact patch is too flat or too symmetric to fix them)")
    if noisy.any():
        worst = ", ".join(f"{1e3 * t:.2f} mm / {np.rad2deg(r):.2f} deg"
                          for t, r in zip(translation_error[noisy], rotation_error[noisy]))
        reasons.append(f"{int(noisy.sum())} more direction(s) are fixed only to {worst} by a residual of "
                       f"{1e3 * residual_m:.2f} mm over {n_independent} frames (tolerance "
                       f"{1e3 * max_predicted_error_m:.2f} mm / {np.rad2deg(max_predicted_rotation_rad):.2f} deg); "
                       f"scan a larger, more curved patch")
    if small.any():
        reasons.append(f"the contact patch's RMS radius is {1e3 * length:.1f} mm (< {1e3 * min_radius_m:.0f} mm): "
                       f"too small to fix {int(small.sum())} rotation(s) against tissue deformation; scan a larger area")
    free = ()
    if free_mask.any():
        basis = vectors[:, free_mask]
        u, s, vt = np.linalg.svd(basis[3:], full_matrices=True)
        rotated = basis @ vt.T                             # columns ordered by rotation content
        order = np.argsort(np.linalg.norm(rotated[3:], axis=0))
        ev = np.diag(rotated.T @ (vectors * values) @ vectors.T @ rotated)
        scatter = predicted_error(np.clip(ev, 0.0, None), residual_m, n_independent)
        free = tuple(_direction(rotated[:, i] / np.linalg.norm(rotated[:, i]), float(ev[i]), centre, length,
                                float(scatter[i])) for i in order)
    return Observability(n_points=n, eigenvalues=values, eigenvectors=vectors, predicted_error_m=predicted,
                         free_mask=free_mask, centre_m=centre, length_m=length, min_points=min_points,
                         min_eigenvalue=min_eigenvalue, max_predicted_error_m=max_predicted_error_m,
                         max_predicted_rotation_rad=max_predicted_rotation_rad, min_radius_m=min_radius_m,
                         residual_m=residual_m, n_independent=n_independent, constrained=not reasons,
                         reason="; ".join(reasons), free=free)
