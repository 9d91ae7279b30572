"""How good a registration is: ICP fit, surface distances, target registration error (TRE) at landmarks,
and the recovered phantom pose against the true one. Millimetres and degrees here are report units;
inputs are metres and 4x4 transforms.

TRE needs simulation truth (the true ``base_T_phantom`` and landmarks in the phantom frame): a landmark L
sits in the base frame at base_T_phantom_true L; the registration maps it back to mri_T_base (that point),
and the TRE is that point's distance from L.
"""

from __future__ import annotations

import numpy as np

from pipeline import se3
from registration.skin_target import SkinTarget


def surface_distances_mm(points_base_m: np.ndarray, mri_T_base: np.ndarray, target: SkinTarget) -> dict:
    """Distances of the contact points (base frame) to the skin after mapping by ``mri_T_base``:
    mean, 95th percentile and maximum, mm."""
    d = 1e3 * target.distance(se3.apply(mri_T_base, points_base_m))
    return {"mean_mm": float(d.mean()), "p95_mm": float(np.percentile(d, 95)), "max_mm": float(d.max())}


def target_registration_errors_mm(mri_T_base: np.ndarray, true_base_T_phantom: np.ndarray,
                                  landmarks_m: dict[str, np.ndarray]) -> dict[str, float]:
    """TRE (mm) per named landmark (phantom metres)."""
    M = mri_T_base @ true_base_T_phantom
    return {name: float(1e3 * np.linalg.norm(se3.apply(M, np.asarray(p, float)[None])[0] - p))
            for name, p in landmarks_m.items()}


def pose_error(mri_T_base: np.ndarray, true_base_T_phantom: np.ndarray) -> dict:
    """Error of the recovered phantom pose inv(mri_T_base) against the true one: translation (mm, the
    phantom origin's displacement) and rotation (deg)."""
    t, r = se3.distance(true_base_T_phantom, se3.inv(mri_T_base))
    return {"translation_mm": 1e3 * t, "rotation_deg": float(np.rad2deg(r))}


def landmark_kind(name: str) -> str:
    """``"lesion"`` for lesion/cyst/tumour/mass landmarks, ``"fiducial"`` otherwise."""
    return "lesion" if any(k in name.lower() for k in ("lesion", "cyst", "tumo", "mass", "target")) else "fiducial"
