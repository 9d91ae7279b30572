"""The closed loop on the real stack (MuJoCo robot, SAIP, contact, simulator, confidence maps): short scans.

One nominal scan is written to scan.h5 and read back; fault scans check recovery or a safe stop with the
SAIP energy and power limits holding throughout. Scans are short (a 12 mm path, 12 Hz imaging) to keep
the module fast.
"""

import dataclasses

import numpy as np
import pytest

from acquisition.trajectory import Phase
from pipeline import se3
from pipeline.config import PHANTOM_CONFIG, load_config
from pipeline.stages.scan import open_scan_file, prepare, scan_to_file
from pipeline.store import StoreError
from pipeline.store.scan import read_scan
from tests.planned_phantom import planned_phantom

ENERGY_TOL_J = 1e-6
POWER_TOL_W = 1e-6


def _config(**sections):
    cfg = load_config(PHANTOM_CONFIG)
    cfg = dataclasses.replace(
        cfg,
        # 30 mm into the phantom's tilting section (in-plane tilt rising to 20 deg)
        plan=dataclasses.replace(cfg.plan, length_m=0.03, centre_m=(0.0, -0.08)),
        trajectory=dataclasses.replace(cfg.trajectory, approach_duration_s=0.3, approach_height_m=0.008,
                                       settle_s=0.3, lift_height_m=0.008, retract_duration_s=0.3),
        scan=dataclasses.replace(cfg.scan, image_rate_hz=12.0, start_clearance_m=0.005))
    for name, changes in sections.items():
        cfg = dataclasses.replace(cfg, **{name: dataclasses.replace(getattr(cfg, name), **changes)})
    return cfg


@pytest.fixture(scope="module")
def world():
    return planned_phantom(_config())


def _scan(world, tmp_path=None, **sections):
    tissue, truth, plan = world
    cfg = _config(**sections)
    loop = prepare(cfg, plan, tissue, truth, seed=3)
    frames, control = [], []
    if tmp_path is None:
        result = loop.run(on_frame=frames.append, on_control=control.append)
        return loop, result, frames, control
    writer = open_scan_file(tmp_path / "scan.h5", truth, {"test": True}, overwrite=False)
    return loop, scan_to_file(loop, writer), None, None


def _limits_held(control, loop):
    saip = loop.session.controller.params
    energy = np.array([r["total_energy_j"] for r in control])
    power = np.array([r["motion_power_w"] for r in control])
    tanks = np.array([r["tank_energy_j"] for r in control])
    assert energy.max() <= saip.max_energy_j + ENERGY_TOL_J
    assert power.max() <= saip.max_power_w + POWER_TOL_W
    assert tanks.min() >= 0.0


@pytest.fixture(scope="module")
def nominal(world, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("scan")
    loop, result, _, _ = _scan(world, tmp)
    return loop, result, read_scan(tmp / "scan.h5", require_complete=True, with_ground_truth=True), tmp


def test_nominal_scan_reads_back_with_every_field(nominal):
    loop, result, scan, _ = nominal
    assert result.stop_reason == "completed" and scan.n_frames == result.n_frames > 10
    phases = scan.frames["phase"].astype(int)
    assert {Phase.DESCEND, Phase.SETTLE, Phase.SCAN, Phase.LIFT} <= set(phases)
    assert np.all(np.diff(scan.frames["time"]) > 0)
    for name in ("confidence", "base_T_ref", "base_T_vs", "c_mean", "e_theta_rad", "adj_z_m", "adj_theta_rad",
                 "contact_wrench", "indentation_m", "contact_force_n"):
        assert name in scan.frames, name
    assert scan.frames["confidence"].shape == scan.images.shape
    assert scan.probe_T_image == pytest.approx(loop.probe.probe_T_image())
    assert {"q", "dq", "tau", "total_energy_j", "motion_power_w", "lambda", "beta", "tank_energy_j"} <= set(scan.control)
    assert len(scan.control["time"]) > 5 * scan.n_frames
    assert {"base_T_phantom", "base_T_probe", "base_T_phantom_now"} <= set(scan.ground_truth)
    # tracked pose = forward kinematics of the measured joints + tracking noise (0.2 mm, 0.5 mrad std)
    errors = [se3.distance(a, b) for a, b in zip(scan.base_T_probe, scan.ground_truth["base_T_probe"])]
    trans = np.array([e[0] for e in errors])
    assert 0.05e-3 < np.median(trans) < 1.5e-3


def test_nominal_scan_keeps_contact_and_the_limits(nominal):
    loop, _, scan, _ = nominal
    scanning = scan.frames["phase"] == Phase.SCAN
    assert np.mean(scan.frames["contact_fraction"][scanning] > 0.5) > 0.8
    assert np.any(scan.frames["dz_m"][scanning] != 0)
    saip = loop.session.controller.params
    assert scan.control["total_energy_j"].max() <= saip.max_energy_j + ENERGY_TOL_J
    assert scan.control["motion_power_w"].max() <= saip.max_power_w + POWER_TOL_W
    # the servo's deviation from the reference respects its bound
    assert np.hypot(scan.frames["adj_x_m"], scan.frames["adj_z_m"]).max() <= loop.servo_params.max_translation_m + 1e-9


def test_a_finished_scan_is_not_overwritten(nominal):
    loop, _, _, tmp = nominal
    with pytest.raises(StoreError, match="--force"):
        open_scan_file(tmp / "scan.h5", loop.base_T_phantom0, {}, overwrite=False)


def test_frozen_frames_tracking_dropout_and_a_phantom_shift_are_recovered(world):
    shift = (0.0, 0.0, 0.006)   # the tissue moves 6 mm up, away from the probe below it
    loop, result, frames, control = _scan(
        world, faults=dict(image_dropout="frozen", image_dropout_start_s=0.2, image_dropout_duration_s=0.3,
                           tracking_dropout_start_s=0.2, tracking_dropout_duration_s=0.3,
                           phantom_shift_m=shift, phantom_shift_at_s=0.6))
    assert result.stop_reason == "completed"
    invalid = [f for f in frames if not f["image_valid"]]
    assert invalid and all(f["dz_m"] == 0 and f["dtheta_rad"] == 0 for f in invalid)
    lost = [f for f in frames if not f["tracking_valid"]]
    assert lost and all(np.array_equal(f["base_T_probe"], lost[0]["base_T_probe"]) for f in lost)
    scanning = [f for f in frames if f["phase"] == Phase.SCAN]
    after = [f for f in scanning if f["time"] >= loop.faults.scan_start_s + 0.6]
    assert after[-1]["adj_z_m"] > 0.003          # the servo followed the tissue down
    assert after[-1]["contact_fraction"] > 0.5   # and found contact again
    _limits_held(control, loop)


def test_black_frames_stop_the_scan_safely(world):
    loop, result, frames, control = _scan(world, faults=dict(image_dropout="black", image_dropout_start_s=0.2,
                                                             image_dropout_duration_s=5.0))
    assert result.stop_reason == "image feed lost"
    assert frames[-1]["phase"] == Phase.LIFT and control[-1]["time"] > frames[-1]["time"]
    assert loop.session.contact_force_n() == 0.0     # lifted off and retracted
    stopped = [f for f in frames if f["phase"] == Phase.SCAN][-1]["ground_truth/base_T_probe"]   # where it stopped
    backed_off = (stopped[:3, 3] - loop.session.true_probe_pose()[:3, 3]) @ stopped[:3, 2]
    assert backed_off > loop.trajectory.params.lift_height_m
    _limits_held(control, loop)


def test_loss_of_contact_stops_the_scan_safely(world):
    loop, result, frames, control = _scan(world, faults=dict(phantom_shift_m=(0.0, 0.0, 0.03), phantom_shift_at_s=0.2),
                                          servo=dict(max_translation_m=0.01), scan=dict(contact_timeout_s=0.5))
    assert result.stop_reason.startswith("contact lost")
    assert max(f["adj_z_m"] for f in frames) == pytest.approx(0.01, abs=1e-3)
    _limits_held(control, loop)


def test_a_sudden_shift_into_the_probe_stays_within_the_energy_budget(world):
    loop, result, frames, control = _scan(world, faults=dict(phantom_shift_m=(0.0, 0.0, -0.008), phantom_shift_at_s=0.6))
    assert result.stop_reason == "completed"
    saip = loop.session.controller.params
    spring_force_bound = np.sqrt(2 * max(saip.translational_stiffness_n_per_m) * saip.max_energy_j)
    after = [f for f in frames if f["phase"] == Phase.SCAN and f["time"] >= loop.faults.scan_start_s + 0.6]
    assert max(f["contact_force_n"] for f in frames) < 1.5 * spring_force_bound
    assert after[-1]["adj_z_m"] < after[0]["adj_z_m"]      # the servo backs off the compressed tissue
    _limits_held(control, loop)
