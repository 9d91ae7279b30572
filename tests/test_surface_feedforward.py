"""Planned-surface feed-forward on an analytic tilted plane."""

import numpy as np
import pytest

from acquisition.probe import ProbeParams
from acquisition.raycast import SurfaceRaycaster
from acquisition.surface_feedforward import SurfaceFeedforward
from acquisition.trajectory import ScanTrajectory, TrajectoryParams
from pipeline import se3


def test_tilted_plane_gives_its_slope_and_angle():
    slope, h0 = 0.2, 0.01
    x = np.array([-0.2, 0.2])
    y = np.array([-0.2, 0.2])
    verts = np.array([[xi, yi, h0 + slope * xi] for xi in x for yi in y])
    faces = np.array([[0, 3, 1], [0, 2, 3]])
    base_T_phantom = se3.make(translation=(0.5, 0.0, 0.8))
    s = np.linspace(0, 0.06, 4)
    # reference: probe z up (+z), x along the path (+x), 2 mm below the plane's height at x = 0
    waypoints = np.stack([base_T_phantom @ se3.make(translation=(si - 0.03, 0.0, h0 - 0.002)) for si in s])
    params = TrajectoryParams(scan_speed_m_s=0.01)
    traj = ScanTrajectory(waypoints, s, waypoints[0], params)
    ff = SurfaceFeedforward(SurfaceRaycaster(verts, faces), base_T_phantom, traj, ProbeParams())
    mid = len(ff.s_m) // 2
    assert ff.z_needed_m[mid] == pytest.approx(0.002 + slope * (ff.s_m[mid] - 0.03), abs=1e-9)
    assert ff.theta_needed_rad == pytest.approx(np.full_like(ff.s_m, -np.arctan(slope)), abs=1e-9)
    dz, dtheta = ff.rate(0.03, moving=True)
    assert dz == pytest.approx(slope * 0.01) and dtheta == pytest.approx(0.0, abs=1e-9)
    assert ff.rate(0.03, moving=False) == (0.0, 0.0)
