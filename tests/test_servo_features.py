"""Servo features on synthetic confidence maps with analytic barycentres and means."""

import numpy as np
import pytest

from acquisition.probe import ProbeParams
from acquisition.servo_features import FeatureError, servo_features, top_section_rows

PROBE = ProbeParams()


def _pixel_to_probe(column: float, row: float) -> np.ndarray:
    """Independent route: the probe's own calibration matrix."""
    return (PROBE.probe_T_image() @ np.array([column, row, 0.0, 1.0]))[:3]


def test_uniform_section_is_centred_and_normal():
    conf = np.ones((PROBE.rows, PROBE.columns))
    f = servo_features(conf, PROBE, top_rows=20, c_set=0.8)
    assert f.mu_column == pytest.approx((PROBE.columns - 1) / 2)
    assert f.mu_row == pytest.approx(9.5)
    assert f.mu_x_m == pytest.approx(0.0, abs=1e-12)
    assert f.mu_z_m == pytest.approx(_pixel_to_probe(0, 9.5)[2])
    assert f.e_theta_rad == pytest.approx(0.0, abs=1e-12)
    assert f.c_mean == pytest.approx(1.0)
    assert f.e_c == pytest.approx(-0.2)


def test_half_contact_barycentre_and_angle_are_analytic():
    # Only the +x half (right columns) has confidence, linear ramp in depth within the section.
    top = 30
    conf = np.zeros((PROBE.rows, PROBE.columns))
    rows = np.arange(top)
    weights = 1.0 - rows / top
    conf[:top, 50:] = weights[:, None]
    conf[top:] = 0.7  # below the section: must not matter
    f = servo_features(conf, PROBE, top_rows=top, c_set=0.5)
    mu_col = np.mean(np.arange(50, 100))
    mu_row = (weights @ rows) / weights.sum()
    expected = _pixel_to_probe(mu_col, mu_row)
    assert f.mu_x_m == pytest.approx(expected[0])
    assert f.mu_z_m == pytest.approx(expected[2])
    assert f.e_theta_rad == pytest.approx(np.arctan(expected[0] / expected[2]))
    assert f.e_theta_rad > 0
    assert f.c_mean == pytest.approx(weights.sum() * 50 / (top * PROBE.columns))
    # mirrored map: mirrored angle
    g = servo_features(conf[:, ::-1], PROBE, top_rows=top, c_set=0.5)
    assert g.e_theta_rad == pytest.approx(-f.e_theta_rad)
    assert g.c_mean == pytest.approx(f.c_mean)


def test_single_pixel_gives_its_own_position():
    conf = np.zeros((PROBE.rows, PROBE.columns))
    conf[7, 83] = 0.4
    f = servo_features(conf, PROBE, top_rows=10, c_set=0.0)
    x, _, z = _pixel_to_probe(83, 7)
    assert (f.mu_x_m, f.mu_z_m) == pytest.approx((x, z))
    assert f.c_mean == pytest.approx(0.4 / (10 * PROBE.columns))


def test_black_map_has_no_preferred_side():
    f = servo_features(np.zeros((PROBE.rows, PROBE.columns)), PROBE, top_rows=12, c_set=0.6)
    assert f.e_theta_rad == 0.0 and f.c_mean == 0.0 and f.e_c == pytest.approx(0.6)


def test_top_section_rows_from_depth_and_errors():
    _, dz = PROBE.pixel_spacing_m
    assert top_section_rows(PROBE, 10 * dz) == 10
    assert top_section_rows(PROBE, 1e-6) == 1
    with pytest.raises(FeatureError, match="exceeds the image depth"):
        top_section_rows(PROBE, 0.2)
    with pytest.raises(FeatureError, match="shape"):
        servo_features(np.ones((10, 10)), PROBE, 5, 0.5)
