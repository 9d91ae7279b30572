"""Where the tissue is in the robot base frame: the true ``base_T_phantom`` and the one a system measures.

The paper obtains the phantom (or MRI) to robot-base transform "by measurement or marker localization".
In simulation the true pose places the tissue in the scene, and the planner uses an *assumed* pose: the
true one with a calibration error of given magnitude in a random direction (seeded), or an explicit
assumed pose. The error is applied in the phantom frame (``base_T_phantom_true @ error``), so its
translation magnitude is exactly ``calibration_error_mm`` whatever the phantom's place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import se3
from pipeline.params import param


@dataclass(frozen=True)
class PlacementParams:
    """True phantom pose in the base frame and the calibration error of its measurement (``[placement]``)."""

    translation_m: tuple[float, float, float] = param((0.55, 0.0, 0.80), lo=-5.0, hi=5.0,
                                                      doc="true base_T_phantom translation, m")
    rotation_rpy_deg: tuple[float, float, float] = param((0.0, 0.0, 0.0), lo=-360.0, hi=360.0,
                                                         doc="true base_T_phantom roll, pitch, yaw "
                                                             "(fixed axes x, y, z), deg")
    calibration_error_mm: float = param(1.0, lo=0.0, hi=100.0, doc="translation error of the measured pose, mm")
    calibration_error_deg: float = param(0.5, lo=0.0, hi=45.0, doc="rotation error of the measured pose, deg")
    assumed_translation_m: tuple[float, float, float] | None = param(
        None, lo=-5.0, hi=5.0, doc="explicit measured base_T_phantom translation, m (replaces the random error)")
    assumed_rotation_rpy_deg: tuple[float, float, float] | None = param(
        None, lo=-360.0, hi=360.0, doc="explicit measured base_T_phantom roll, pitch, yaw, deg")

    def validate(self) -> None:
        if (self.assumed_translation_m is None) != (self.assumed_rotation_rpy_deg is None):
            raise ValueError("give both assumed_translation_m and assumed_rotation_rpy_deg, or neither "
                             "(then the assumed pose is the true one with the calibration error)")


def pose_from_rpy(translation_m, rotation_rpy_deg) -> np.ndarray:
    """4x4 pose from a translation (m) and roll, pitch, yaw about the fixed x, y, z axes (deg, URDF order)."""
    return se3.make(Rotation.from_euler("xyz", rotation_rpy_deg, degrees=True).as_matrix(), translation_m)


def true_base_T_phantom(params: PlacementParams) -> np.ndarray:
    """The true (simulated) phantom pose in the robot base frame, (4, 4)."""
    return pose_from_rpy(params.translation_m, params.rotation_rpy_deg)


def assumed_base_T_phantom(params: PlacementParams, rng: np.random.Generator) -> np.ndarray:
    """The measured phantom pose the planner uses, (4, 4): explicit, or the true one with the calibration
    error (magnitudes from ``params``, directions drawn from ``rng``)."""
    if params.assumed_translation_m is not None:
        return pose_from_rpy(params.assumed_translation_m, params.assumed_rotation_rpy_deg)
    error = se3.random_perturbation(rng, params.calibration_error_mm * 1e-3,
                                    np.deg2rad(params.calibration_error_deg))
    return se3.check_rigid(true_base_T_phantom(params) @ error, "assumed base_T_phantom")
