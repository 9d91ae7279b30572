"""The scan reference waits for a robot that trails it (ReferencePacer in the closed loop).

A 30 mm line over the paper phantom's rolling section (the plan rolls the probe 45 deg about its array
axis within ~15 mm) is scanned with the turn-rate limit lifted, so the reference turns at the plan's own
rates (up to ~0.95 rad/s at 10 mm/s, more than the SAIP energy budget lets the arm follow). With the pacer
the reference waits and the lag stays near its bound; with the bounds out of the way it does not.
"""

import dataclasses

import numpy as np
import pytest

from acquisition.trajectory import Phase, ReferencePacer
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.stages.scan import prepare
from tests.planned_phantom import planned_phantom

ENERGY_TOL_J = 1e-6


def _config(**trajectory):
    cfg = load_config(PHANTOM_CONFIG)
    return dataclasses.replace(
        cfg,
        plan=dataclasses.replace(cfg.plan, length_m=0.03, centre_m=(0.0, 0.0)),
        servo=dataclasses.replace(cfg.servo, enabled=False),
        trajectory=dataclasses.replace(cfg.trajectory, approach_duration_s=0.3, approach_height_m=0.008,
                                       settle_s=0.3, lift_height_m=0.008, retract_duration_s=0.3,
                                       max_rotation_rate_rad_s=10.0, **trajectory),
        scan=dataclasses.replace(cfg.scan, image_rate_hz=12.0, start_clearance_m=0.005))


@pytest.fixture(scope="module")
def world():
    return planned_phantom(_config())


def _scan(world, **trajectory):
    """Run the scan; per SCAN-phase control step the lag (across-axis m, angle rad) of the command from the
    measured probe pose, and the energies; plus the loop and its result."""
    tissue, truth, plan = world
    cfg = _config(**trajectory)
    loop = prepare(cfg, plan, tissue, truth, seed=3)
    frames, control = [], []
    result = loop.run(on_frame=frames.append, on_control=control.append)
    measure = ReferencePacer(cfg.trajectory, cfg.saip.control_period_s)
    model = loop.session.model
    scan_t = [f["time"] for f in frames if f["phase"] == Phase.SCAN]
    rows = [r for r in control if scan_t[0] <= r["time"] <= scan_t[-1]]
    lags = np.array([measure.lag(model.base_T_probe(r["q"]), r["base_T_desired"]) for r in rows])
    energy = np.array([r["total_energy_j"] for r in control])
    return loop, result, frames, lags, energy


def test_the_reference_waits_for_a_trailing_robot(world):
    loop, result, frames, lags, energy = _scan(world)
    params = loop.trajectory.params
    assert result.stop_reason == "completed"
    scan = [f for f in frames if f["phase"] == Phase.SCAN]
    s = np.array([f["s_m"] for f in scan])
    assert np.all(np.diff(s) >= 0) and s[-1] == pytest.approx(loop.trajectory.length_m, abs=1e-3)
    held = np.mean(np.diff(s) == 0)
    assert held > 0.05                                             # the reference did wait
    # the lag overshoots its bound by little (one control period of reaction, the arm's inertia)
    assert lags[:, 0].max() < 1.5 * params.hold_lag_m and lags[:, 1].max() < 1.5 * params.hold_lag_rad
    assert energy.max() <= loop.session.controller.params.max_energy_j + ENERGY_TOL_J


def test_without_pacing_the_robot_falls_far_behind(world):
    loop, result, frames, lags, energy = _scan(world, hold_lag_m=0.1, hold_lag_rad=1.0)
    s = np.array([f["s_m"] for f in frames if f["phase"] == Phase.SCAN])
    assert np.mean(np.diff(s) == 0) == 0.0
    assert lags[:, 0].max() > 2 * 0.008 or lags[:, 1].max() > 2 * 0.06
    assert energy.max() <= loop.session.controller.params.max_energy_j + ENERGY_TOL_J
