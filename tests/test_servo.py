"""Visual servo: the frame algebra of eq. 1, the deviation bounds and convergence on a kinematic plant."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acquisition.probe import ProbeParams
from acquisition.servo import ServoParams, VisualServo, adjustment, limit_deviation, planar_parameters
from acquisition.servo_features import servo_features, top_section_rows
from pipeline import se3

PROBE = ProbeParams()
HALF = PROBE.aperture_m / 2


def test_rotation_is_about_the_transducer_end():
    theta = 0.2
    T = adjustment(0.0, theta, HALF)
    # the pivot end stays where it is; the other end moves into tissue (+z) for theta > 0
    assert se3.apply(T, np.array([[HALF, 0, 0]]))[0] == pytest.approx([HALF, 0, 0], abs=1e-12)
    other = se3.apply(T, np.array([[-HALF, 0, 0]]))[0]
    assert other[2] == pytest.approx(2 * HALF * np.sin(theta))
    # independent construction: x' = R_y(theta) (x - p) + p
    R = Rotation.from_rotvec([0, theta, 0]).as_matrix()
    pts = np.random.default_rng(0).normal(size=(5, 3)) * 0.02
    p = np.array([HALF, 0, 0])
    assert se3.apply(T, pts) == pytest.approx((pts - p) @ R.T + p, abs=1e-12)
    # mirrored pivot and angle move the +x end into tissue
    assert se3.apply(adjustment(0.0, -theta, -HALF), np.array([[HALF, 0, 0]]))[0, 2] > 0


def test_dz_is_along_the_probe_axis_before_the_rotation():
    T = adjustment(0.003, 0.1, -HALF)
    # H_dz on the left: the pivot point ends up 3 mm deeper along the old z axis
    assert se3.apply(T, np.array([[-HALF, 0, 0]]))[0] == pytest.approx([-HALF, 0, 0.003], abs=1e-12)
    assert se3.check_rigid(T) is not None


def test_accumulation_follows_eq1():
    servo = VisualServo(ServoParams(), PROBE)
    base_T_ref = se3.make(Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix(), (0.5, 0.1, 0.8))
    conf = np.zeros((PROBE.rows, PROBE.columns))
    conf[:, 60:] = 1.0  # contact on +x only
    rows = top_section_rows(PROBE, ServoParams().top_section_depth_m)
    steps = [servo.step(servo_features(conf, PROBE, rows, 0.75), 1 / 24) for _ in range(3)]
    expected = np.eye(4)
    for s in steps:
        expected = expected @ adjustment(s.dz_m, s.dtheta_rad, s.pivot_x_m)
        assert s.pivot_x_m == HALF and s.dtheta_rad > 0
    assert servo.ref_T_adj == pytest.approx(expected, abs=1e-12)
    base_T_vs = base_T_ref @ servo.ref_T_adj
    assert se3.check_rigid(base_T_vs) is not None


def test_deviation_is_limited():
    big = adjustment(0.05, 0.0, 0.0) @ adjustment(0.0, 0.8, HALF)
    limited, was = limit_deviation(big, 0.01, 0.2)
    x, z, theta = planar_parameters(limited)
    assert was and abs(theta) == pytest.approx(0.2) and np.hypot(x, z) == pytest.approx(0.01)
    same, was = limit_deviation(adjustment(0.001, 0.01, HALF), 0.01, 0.2)
    assert not was
    servo = VisualServo(dataclasses.replace(ServoParams(), max_translation_m=0.004), PROBE)
    black = np.zeros((PROBE.rows, PROBE.columns))
    for _ in range(200):
        step = servo.step(servo_features(black, PROBE, 10, 0.75), 1 / 24)
        x, z, _ = planar_parameters(step.ref_T_adj)
        assert np.hypot(x, z) <= 0.004 + 1e-12
    assert step.limited


def _plant_confidence(z_adj: float, theta_adj: float, surface_depth: float, surface_tilt: float) -> np.ndarray:
    """A kinematic plant shaped like the simulator's maps: a flat skin at ``surface_depth`` below the
    reference face, tilted by ``surface_tilt`` in the image plane. A line whose face point is within the
    0.5 mm gel gap of the skin (or pressed in) keeps its confidence deep (~0.97 over the top 25 mm); a
    line in air loses it within ~2 cm (~0.57)."""
    adj = np.eye(4)
    adj[:3, :3] = Rotation.from_rotvec([0, theta_adj, 0]).as_matrix()
    adj[2, 3] = z_adj
    face = np.zeros((PROBE.columns, 3))
    face[:, 0] = PROBE.line_x_m()
    face_ref = se3.apply(adj, face)
    skin_z = surface_depth + np.tan(surface_tilt) * face_ref[:, 0]
    coupled = face_ref[:, 2] - skin_z > -0.5e-3
    decay = np.where(coupled, 0.4, 0.02)
    conf = np.exp(-PROBE.row_z_m()[:, None] / decay[None, :])
    conf[0] = 1.0
    return conf


@pytest.mark.parametrize("controller", ["pd", "pd_ff"])
def test_servo_finds_contact_and_aligns_with_a_tilted_skin(controller):
    params = dataclasses.replace(ServoParams(), controller=controller)
    servo = VisualServo(params, PROBE)
    rows = top_section_rows(PROBE, params.top_section_depth_m)
    tilt = 0.15
    history = []
    for _ in range(24 * 8):
        x, z, theta = planar_parameters(servo.ref_T_adj)
        f = servo_features(_plant_confidence(z, theta, 0.004, tilt), PROBE, rows, params.c_set)
        servo.step(f, 1 / 24)
        history.append((f.c_mean, theta))
    last = np.array(history[-48:])   # the last 2 s
    # contact found and kept: the top section reads mostly like full contact, rarely like air
    assert np.mean(last[:, 0] > 0.8) > 0.8 and last[:, 0].mean() > params.c_set - 0.05
    # the skin is deeper on +x, so the +x end must turn into tissue: theta = -tilt
    assert last[:, 1].mean() == pytest.approx(-tilt, abs=0.02)


def test_anti_windup_holds_increments_that_widen_the_tracking_gap():
    params = ServoParams()
    black = np.zeros((PROBE.rows, PROBE.columns))
    f = servo_features(black, PROBE, 10, params.c_set)          # no contact: the servo pushes in (+z)
    servo = VisualServo(params, PROBE)
    assert servo.step(f, 1 / 24, tracking_lag=(params.windup_limit_m * 2, 0.0)).dz_m == 0.0
    assert servo.step(f, 1 / 24, tracking_lag=(params.windup_limit_m / 2, 0.0)).dz_m > 0.0
    assert servo.step(f, 1 / 24, tracking_lag=(-params.windup_limit_m * 2, 0.0)).dz_m > 0.0  # closes the gap
