"""Feed-forward for the ``pd_ff`` servo: how the planned skin moves under the reference along the path.

For reference poses sampled along the path, rays are cast along the probe axis from both ends of the
transducer face onto the *planned* surface (the mesh placed at the assumed base_T_phantom). Their depths
d+ (end at +x) and d- give the adjustment the model says the reference needs in its own frame::

    z_needed(s)     = (d+ + d-) / 2                      (push along the probe axis)
    theta_needed(s) = -atan((d+ - d-) / aperture)         (rotation about y; + x end deeper -> negative)

The servo adds their rates, d/ds · ds/dt (ds/dt the reference's speed there, slower where the plan
turns sharply), so on path 1 (the plan itself) it adds nearly nothing and on
the variants with constant z or orientation it predicts the change the reference leaves out; the PD on
the confidence map corrects what the model gets wrong (calibration error, deformation).
"""

from __future__ import annotations

import numpy as np

from acquisition.probe import ProbeParams
from acquisition.raycast import SurfaceRaycaster
from acquisition.trajectory import ScanTrajectory
from pipeline import se3

# Rays start this far behind the face so that a reference already inside the skin still sees it (m).
_BACKOFF_M = 0.03


class SurfaceFeedforward:
    """Planned-surface adjustment profile along a trajectory's path and its rates.

    Parameters
    ----------
    raycaster : the planned surface in the phantom frame.
    base_T_phantom : where the planner assumes the phantom is.
    trajectory : the scan trajectory (its path and speed).
    probe : the probe (aperture).
    step_m : arc-length sampling of the profile, m.
    """

    def __init__(self, raycaster: SurfaceRaycaster, base_T_phantom: np.ndarray, trajectory: ScanTrajectory,
                 probe: ProbeParams, step_m: float = 5e-4):
        self._speed_at = trajectory.speed_at
        n = max(2, int(np.ceil(trajectory.length_m / step_m)) + 1)
        self.s_m = np.linspace(0.0, trajectory.length_m, n)
        phantom_T_ref = se3.inv(base_T_phantom) @ trajectory.path_pose(self.s_m)
        half = probe.aperture_m / 2
        depths = []
        for x in (half, -half):
            origins = phantom_T_ref[:, :3, :3] @ np.array([x, 0.0, -_BACKOFF_M]) + phantom_T_ref[:, :3, 3]
            hits = raycaster.cast(origins, phantom_T_ref[:, :3, 2])
            depth = np.where(hits.hit, hits.distance_m - _BACKOFF_M, np.nan)
            depths.append(_fill_gaps(depth))
        d_plus, d_minus = depths
        self.z_needed_m = 0.5 * (d_plus + d_minus)
        self.theta_needed_rad = -np.arctan2(d_plus - d_minus, probe.aperture_m)
        self._dz_ds = np.gradient(self.z_needed_m, self.s_m)
        self._dtheta_ds = np.gradient(self.theta_needed_rad, self.s_m)

    def rate(self, s_m: float, moving: bool) -> tuple[float, float]:
        """(dz/dt m/s, dtheta/dt rad/s) at arc length ``s_m``; zero while the reference is not moving."""
        if not moving:
            return 0.0, 0.0
        speed = self._speed_at(s_m)
        return (float(np.interp(s_m, self.s_m, self._dz_ds)) * speed,
                float(np.interp(s_m, self.s_m, self._dtheta_ds)) * speed)


def _fill_gaps(values: np.ndarray) -> np.ndarray:
    """Replace NaN (rays that missed the surface) by linear interpolation; all-NaN gives zeros."""
    ok = np.isfinite(values)
    if not ok.any():
        return np.zeros_like(values)
    idx = np.arange(len(values))
    return np.interp(idx, idx[ok], values[ok])
