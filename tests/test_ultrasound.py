"""The simulated scanner behaves like a real probe where it matters: coupling, speckle, shadowing,
reverberation, compression. Tested on small labelled blocks built here (controlled geometry)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
import trimesh

from acquisition.confidence import confidence_map
from acquisition.probe import ProbeParams
from acquisition.speckle import scatterer_field
from acquisition.tissue import LABEL, TISSUE_NAMES, TissueModel
from acquisition.tissue_properties import default_tissue_properties
from acquisition.ultrasound import UltrasoundError, UltrasoundParams, UltrasoundSimulator
from pipeline import se3

PROBE = ProbeParams()
BASE_T_PHANTOM = np.eye(4)
BASE_T_PHANTOM[:3, 3] = (0.55, 0.0, 0.80)
SKIN_Z = -0.060          # the blocks' scanned (lower) face, phantom frame
SKIN_THICKNESS = 0.0015
BLOCK_HALF_X = 0.040


def _block(spacing: float, inclusions: bool) -> TissueModel:
    """Fat block x in [-40, 40] mm, y in [-10, 10] mm, z in [-60, 0] mm with 1.5 mm of skin at its
    lower face; with ``inclusions`` a cyst sphere (x = +10 mm, 20 mm deep, r = 4 mm) and a bone bar
    along y (x = -12 mm, 25 mm deep, r = 2.5 mm). Voxel faces fall on the block's faces."""
    lo = np.array([-BLOCK_HALF_X, -0.010, SKIN_Z])
    hi = np.array([BLOCK_HALF_X, 0.010, 0.0])
    n = np.round((hi - lo) / spacing).astype(int)
    x, y, z = (lo[a] + (np.arange(n[a]) + 0.5) * spacing for a in range(3))
    zz, yy, xx = np.meshgrid(z, y, x, indexing="ij", sparse=True)
    labels = np.full((len(z), len(y), len(x)), LABEL["fat"], np.uint8)
    labels[np.broadcast_to(zz < SKIN_Z + SKIN_THICKNESS, labels.shape)] = LABEL["skin"]
    if inclusions:
        labels[(xx - 0.010) ** 2 + (zz - (SKIN_Z + 0.020)) ** 2 + yy ** 2 < 0.004 ** 2] = LABEL["cyst"]
        bar = np.broadcast_to((xx + 0.012) ** 2 + (zz - (SKIN_Z + 0.025)) ** 2 < 0.0025 ** 2, labels.shape)
        labels[bar] = LABEL["bone"]
    box = trimesh.creation.box(extents=hi - lo)
    box.apply_translation((hi + lo) / 2)
    return TissueModel("block", labels, np.full(3, spacing), lo + spacing / 2,
                       np.asarray(box.vertices), np.asarray(box.faces))


@pytest.fixture(scope="module")
def fat_block() -> UltrasoundSimulator:
    return UltrasoundSimulator(_block(0.0004, inclusions=False), PROBE, speckle_seed=7)


@pytest.fixture(scope="module")
def inclusion_block() -> UltrasoundSimulator:
    return UltrasoundSimulator(_block(0.0003, inclusions=True), PROBE, speckle_seed=7)


def probe_pose(face_z: float, x: float = 0.0, tilt_rad: float = 0.0) -> np.ndarray:
    """base_T_probe with the face centre at phantom (x, 0, face_z), beam along +z, tilted about y."""
    phantom_T_probe = np.eye(4)
    phantom_T_probe[:3, :3] = se3.rotation_about(np.array([0.0, 1.0, 0.0]), tilt_rad)
    phantom_T_probe[:3, 3] = (x, 0.0, face_z)
    return BASE_T_PHANTOM @ phantom_T_probe


def image(sim: UltrasoundSimulator, pose: np.ndarray, seed: int = 0, **kwargs) -> np.ndarray:
    return sim.frame(BASE_T_PHANTOM, pose, np.random.default_rng(seed), **kwargs).image


def rows_between(z0: float, z1: float) -> slice:
    _, dz = PROBE.pixel_spacing_m
    return slice(int(round(z0 / dz)), int(round(z1 / dz)))


def columns_between(x0: float, x1: float) -> np.ndarray:
    x = PROBE.line_x_m()
    return np.flatnonzero((x >= x0) & (x <= x1))


def correlation(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel().astype(float), b.ravel().astype(float))[0, 1])


def test_frame_shape_and_determinism(fat_block):
    pose = probe_pose(SKIN_Z + 0.001)
    a = image(fat_block, pose, seed=3)
    assert a.shape == (PROBE.rows, PROBE.columns) and a.dtype == np.uint8
    again = UltrasoundSimulator(fat_block.tissue, PROBE, speckle_seed=7)
    np.testing.assert_array_equal(a, image(again, pose, seed=3))


def test_simulators_of_one_tissue_share_its_smoothed_indicator():
    tissue = _block(0.0004, inclusions=False)
    first, second = (UltrasoundSimulator(tissue, PROBE, speckle_seed=seed) for seed in (1, 2))
    assert second.occupancy_volume is first.occupancy_volume and not first.occupancy_volume.flags.writeable
    other = UltrasoundSimulator(_block(0.0004, inclusions=False), PROBE)   # equal labels, another array
    assert other.occupancy_volume is not first.occupancy_volume
    np.testing.assert_array_equal(other.occupancy_volume, first.occupancy_volume)
    assert first.occupancy_volume.max() == 255 and first.occupancy_volume[0, 0, 0] == 0   # padded with air


def test_geometric_indentation_is_the_depth_below_the_surface(fat_block):
    ind = fat_block.indentation(BASE_T_PHANTOM, probe_pose(SKIN_Z + 0.0023))
    np.testing.assert_allclose(ind, 0.0023, atol=1e-6)
    gap = fat_block.indentation(BASE_T_PHANTOM, probe_pose(SKIN_Z - 0.0012))
    np.testing.assert_allclose(gap, -0.0012, atol=1e-6)
    tilt = np.radians(4.0)
    tilted = fat_block.indentation(BASE_T_PHANTOM, probe_pose(SKIN_Z, tilt_rad=tilt))
    # Face point at x (probe) sits at phantom z = SKIN_Z - x sin(tilt); along the tilted beam its depth
    # below the plane is -x sin(tilt) / cos(tilt).
    np.testing.assert_allclose(tilted, -PROBE.line_x_m() * np.tan(tilt), atol=2e-6)


def test_psf_envelope_is_opencv_sepfilter2d_magnitude(fat_block):
    """The compiled PSF pass against OpenCV's sepFilter2D (the beam across lines, each pulse component
    along them, zero borders) and the analytic signal's magnitude averaged over each output row's
    samples: bit-identical where OpenCV runs its AVX2/FMA3 code (this pass copies its arithmetic)."""
    sim = fat_block
    rf = np.random.default_rng(3).standard_normal((sim.n_display, PROBE.columns, 2)).astype(np.float32)
    rf[:, :7] = 0.0   # lines in air
    by_re, by_im = (cv2.sepFilter2D(rf, -1, sim.lateral, pulse, borderType=cv2.BORDER_CONSTANT)
                    for pulse in (sim.axial_re, sim.axial_im))
    magnitude = np.sqrt((by_re[..., 0] - by_im[..., 1]) ** 2 + (by_im[..., 0] + by_re[..., 1]) ** 2)
    factor = sim.params.oversampling
    expected = np.zeros((PROBE.rows, PROBE.columns), np.float32)
    for k in range(factor):
        expected += magnitude[k::factor]
    expected *= np.float32(1.0 / factor)
    features = cv2.getCPUFeaturesLine()
    if "*AVX2 " in features and "*AVX512-SKX?" in features:
        np.testing.assert_array_equal(sim.envelope(rf), expected)
    else:
        np.testing.assert_allclose(sim.envelope(rf), expected, rtol=1e-5, atol=1e-7)


def test_speckle_is_stable_and_electronic_noise_is_not(fat_block):
    pose = probe_pose(SKIN_Z + 0.001)
    a, b = image(fat_block, pose, seed=1), image(fat_block, pose, seed=2)
    assert not np.array_equal(a, b)                      # electronic noise changes frame to frame
    assert correlation(a, b) > 0.9                       # the tissue speckle does not
    other_field = UltrasoundSimulator(fat_block.tissue, PROBE, speckle_seed=8)
    fat = rows_between(0.005, 0.03)
    assert abs(correlation(a[fat], image(other_field, pose, seed=1)[fat])) < 0.2   # another speckle seed


def test_speckle_is_fixed_in_tissue_coordinates(fat_block):
    dx, _ = PROBE.pixel_spacing_m
    a = image(fat_block, probe_pose(SKIN_Z + 0.001))[rows_between(0.005, 0.03)]
    b = image(fat_block, probe_pose(SKIN_Z + 0.001, x=dx))[rows_between(0.005, 0.03)]
    # Moving the probe one line pitch along the array moves the same speckle one column.
    assert correlation(b[:, 1:-2], a[:, 2:-1]) > 0.9
    assert correlation(b, a) < 0.5
    # Turned 180 deg about the beam, the probe sees the same tissue mirrored (noise off to compare exactly).
    quiet = UltrasoundSimulator(fat_block.tissue, PROBE, UltrasoundParams(noise_db=-200.0), speckle_seed=7)
    straight = probe_pose(SKIN_Z + 0.001)
    straight[1, 3] += 0.123e-3  # off a scatterer-cell boundary, where a rounding error picks the neighbour
    turned = straight.copy()
    turned[:3, :3] = turned[:3, :3] @ se3.rotation_about(np.array([0.0, 0.0, 1.0]), np.pi)
    straight, mirrored = image(quiet, straight), image(quiet, turned)
    assert np.mean(np.abs(straight.astype(int) - mirrored[:, ::-1]) <= 1) > 0.99


def test_scatterer_field_statistics():
    points = np.random.default_rng(0).uniform(-0.05, 0.05, (40000, 3))
    field = scatterer_field(points, 5e-5, seed=3, occupancy=0.3)
    np.testing.assert_array_equal(field, scatterer_field(points, 5e-5, seed=3, occupancy=0.3))
    assert abs(np.mean(field != 0) - 0.3) < 0.01           # occupied cells
    assert abs(np.mean(np.abs(field) ** 2) - 1.0) < 0.03   # unit mean power per cell
    assert abs(np.mean(field)) < 0.02                      # zero-mean amplitudes
    other = scatterer_field(points, 5e-5, seed=4, occupancy=0.3)
    assert abs(np.vdot(field, other)) / len(points) < 0.03  # another seed: another field


def test_full_contact_confidence_is_high_and_stable(fat_block):
    means = [confidence_map(image(fat_block, probe_pose(SKIN_Z + 0.0015, x=x), seed=i)).mean()
             for i, x in enumerate((-0.003, 0.0, 0.002, 0.004))]
    assert min(means) > 0.6, means
    assert np.ptp(means) < 0.03, means


def test_lifted_probe_confidence_is_low(fat_block):
    frame = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z - 0.005), np.random.default_rng(0))
    assert not frame.coupled.any()
    full = confidence_map(image(fat_block, probe_pose(SKIN_Z + 0.0015))).mean()
    assert confidence_map(frame.image).mean() < full - 0.3


def test_confidence_falls_monotonically_with_the_aperture_in_air(fat_block):
    means = []
    for fraction in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0):
        x = BLOCK_HALF_X - PROBE.aperture_m / 2 + fraction * PROBE.aperture_m
        frame = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z + 0.0015, x=x), np.random.default_rng(1))
        assert abs((1.0 - frame.coupled.mean()) - fraction) <= 0.02
        means.append(confidence_map(frame.image).mean())
    assert np.all(np.diff(means) < 0), means


@pytest.mark.parametrize("tilt_deg", [6.0, -6.0])
def test_tilted_probe_moves_the_confidence_barycentre_to_the_touching_side(fat_block, tilt_deg):
    tilt = np.radians(tilt_deg)
    half = PROBE.aperture_m / 2
    # Rotating about +y lowers the +x end (away from the tissue above): the -x end touches for tilt > 0.
    pose = probe_pose(SKIN_Z + 0.002 - half * np.sin(abs(tilt)), tilt_rad=tilt)
    frame = fat_block.frame(BASE_T_PHANTOM, pose, np.random.default_rng(0))
    touching = np.sign(-tilt_deg)
    assert 0.2 < frame.coupled.mean() < 0.8
    assert np.sign(np.mean(PROBE.line_x_m()[frame.coupled])) == touching
    conf = confidence_map(frame.image)
    barycentre_column = float(conf.sum(axis=0) @ np.arange(PROBE.columns)) / conf.sum()
    assert np.sign(barycentre_column - (PROBE.columns - 1) / 2) == touching
    assert abs(barycentre_column - (PROBE.columns - 1) / 2) > 1.5


def test_bone_shadows_below_it_and_confidence_falls_there(inclusion_block):
    img = image(inclusion_block, probe_pose(SKIN_Z + 0.001)).astype(float)
    conf = confidence_map(img.astype(np.uint8))
    below = rows_between(0.030, 0.042)
    shadow, reference = columns_between(-0.013, -0.011), columns_between(-0.004, 0.002)
    assert img[below][:, shadow].mean() < 0.5 * img[below][:, reference].mean()
    # The confidence drops at the bone and stays low under it; beside it, it decays with depth only.
    under = rows_between(0.026, 0.034)
    assert conf[under][:, shadow].mean() < conf[under][:, reference].mean() - 0.1


def test_bone_shadow_without_confidence(inclusion_block):
    img = image(inclusion_block, probe_pose(SKIN_Z + 0.001)).astype(float)
    above, below = rows_between(0.008, 0.018), rows_between(0.030, 0.042)
    shadow = columns_between(-0.013, -0.011)
    assert img[below][:, shadow].mean() < 0.5 * img[above][:, shadow].mean()
    # The cyst (anechoic, low attenuation) is dark inside and brightens what lies below it.
    cyst, beside = columns_between(0.009, 0.011), columns_between(-0.004, 0.002)
    centre = rows_between(0.0185, 0.0215)
    assert img[centre][:, cyst].mean() < 0.3 * img[centre][:, beside].mean()
    assert img[below][:, cyst].mean() > img[below][:, beside].mean()


@pytest.mark.parametrize("tgc_db_cm_mhz", [0.5, 1.0])
def test_depth_slope_is_attenuation_minus_tgc(fat_block, tgc_db_cm_mhz):
    # Fat at 0.6 dB/cm/MHz, round trip, over the path c_fat / c0 per displayed cm, less the TGC slope,
    # in grey levels per displayed cm (255 levels per dynamic range). Row medians: robust to speckle.
    params = UltrasoundParams(tgc_db_cm_mhz=tgc_db_cm_mhz)
    sim = UltrasoundSimulator(fat_block.tissue, PROBE, params, speckle_seed=7)
    fat, p, f_mhz = default_tissue_properties()["fat"], sim.params, PROBE.center_frequency_hz / 1e6
    net_db_per_cm = (2 * fat.attenuation_db_cm_mhz * f_mhz * fat.speed_m_s / p.assumed_speed_m_s
                     - 2 * tgc_db_cm_mhz * f_mhz)
    expected = -net_db_per_cm * 255.0 / p.dynamic_range_db
    offsets = np.linspace(-0.01, 0.01, 5)
    frames = [image(sim, probe_pose(SKIN_Z + 0.001, x=x), seed=i) for i, x in enumerate(offsets)]
    profile = np.mean([np.median(f, axis=1) for f in frames], axis=0)
    z_cm = PROBE.row_z_m() * 100
    fat_rows = (z_cm > 0.6) & (z_cm < 4.0)
    slope = np.polyfit(z_cm[fat_rows], profile[fat_rows], 1)[0]
    assert slope == pytest.approx(expected, abs=0.8)


def test_in_air_reverberation_bands_decay_to_the_noise_floor(fat_block):
    frame = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z - 0.01), np.random.default_rng(0))
    assert not frame.coupled.any()
    profile = frame.image.astype(float).mean(axis=1)
    _, dz = PROBE.pixel_spacing_m
    p = fat_block.params
    spacing_rows = p.lens_thickness_m * p.assumed_speed_m_s / p.lens_speed_m_s / dz
    top = profile[rows_between(0.0, 0.012)] - profile[rows_between(0.0, 0.012)].mean()
    autocorrelation = np.correlate(top, top, "full")[len(top) - 1:]
    first_peak = 2 + int(np.argmax(autocorrelation[2:len(top) // 2]))
    assert abs(first_peak - spacing_rows) <= 1.0
    band_rows = (np.arange(1, 6) * spacing_rows).round().astype(int)
    assert np.all(np.diff(profile[band_rows]) < 0)       # each band fainter than the one before
    # Deeper than ~2 cm only electronic noise: the same as a display of no echo at all.
    noise_only = fat_block.display(np.zeros((PROBE.rows, PROBE.columns), np.float32), np.random.default_rng(1))
    deep = rows_between(0.025, 0.045)
    assert abs(frame.image[deep].mean() - noise_only[deep].mean()) < 1.0
    assert profile[band_rows[0]] > 200


def test_display_grey_levels_are_numpy_log10f_ones(fat_block):
    """The display's fast logarithm (log10f only near a grey-level boundary) gives NumPy's float32 levels,
    also for envelopes placed on the boundaries to within a float32 step."""
    sim = fat_block
    rows, columns = PROBE.rows, PROBE.columns
    dr = sim.params.dynamic_range_db

    def numpy_display(envelope, rng):
        level = rng.standard_exponential(envelope.shape, dtype=np.float32)
        level *= sim.noise_power
        level += envelope * envelope
        np.maximum(level, np.float32(1e-30), out=level)
        np.log10(level, out=level)
        level *= 10.0
        level += sim.tgc_db
        level += dr
        level *= 255.0 / dr
        return np.clip(level, 0.0, 255.0, out=level).astype(np.uint8)

    rng = np.random.default_rng(5)
    log_uniform = (10.0 ** rng.uniform(-9.0, 1.0, (rows, columns))).astype(np.float32)
    # Envelopes whose grey level is an integer (plus or minus a hair), noise negligible beside them.
    grey = rng.integers(0, 257, (rows, columns)) + rng.choice([-1e-4, 0.0, 1e-4], (rows, columns))
    power_db = grey * dr / 255.0 - dr - sim.tgc_db
    boundary = np.sqrt(10.0 ** (power_db / 10.0)).astype(np.float32)
    for envelope in (log_uniform, boundary, np.nextafter(boundary, np.float32(0.0)), np.zeros_like(boundary)):
        for seed in range(3):
            np.testing.assert_array_equal(sim.display(envelope, np.random.default_rng(seed)),
                                          numpy_display(envelope, np.random.default_rng(seed)))


def test_layers_are_the_per_sample_cut():
    """The run-mask layer cut against the per-sample one: runs of one label, the support (the first air or
    bone sample from the first tissue sample on, at the limit at the latest) starting a layer of its own,
    also inside a run; random columns of air, gel, skin, fat and bone."""
    from acquisition.ultrasound import _layers

    def per_sample(column, n_u, first_tissue, limit):
        n_support = next((k for k in range(first_tissue, limit) if column[k] in (LABEL["air"], LABEL["bone"])),
                         limit)
        labels, starts, above = [], [], len(column)
        for k in range(n_u):
            if k == 0 or column[k] != column[k - 1] or k == n_support:
                above = len(labels) if k == n_support else above
                labels.append(column[k])
                starts.append(k)
        return labels, starts + [n_u], len(labels) if n_support >= n_u else above

    rng = np.random.default_rng(11)
    values = np.array([LABEL[name] for name in ("air", "gel", "skin", "fat", "bone")], np.uint8)
    n = 300
    compliance = np.arange(1.0, 1.0 + len(TISSUE_NAMES))
    scratch = [np.zeros(n + 1, np.uint8), np.zeros(n + 2, np.int64), np.zeros(n + 1), np.zeros(n + 1)]
    change = np.zeros(8 * ((n + 7) // 8), np.uint8)
    for _ in range(2000):
        column = np.repeat(rng.choice(values, 40), rng.integers(1, 25, 40))[:n].astype(np.uint8)
        n_u = int(rng.integers(1, len(column) + 1))
        first_tissue = int(rng.integers(0, n_u))
        limit = int(rng.integers(0, n_u + 1))
        layers, above = _layers(column, n_u, first_tissue, limit, 0.5, compliance, change, *scratch)
        labels, starts, expected_above = per_sample(column, n_u, first_tissue, limit)
        assert (layers, above) == (len(labels), expected_above)
        np.testing.assert_array_equal(scratch[0][:layers], labels)
        np.testing.assert_array_equal(scratch[1][:layers + 1], starts)
        np.testing.assert_array_equal(scratch[2][:layers], np.diff(starts) * 0.5)
        np.testing.assert_array_equal(scratch[3][:layers], compliance[labels])


def _layered_column(spacing: float) -> TissueModel:
    """x, y in [-25, 25] x [-5, 5] mm, from z = -50 mm up: 1.5 mm skin, fat, a 3 mm fibroglandular
    sheet 20 mm above the skin surface, fat, a bone plate (the support) 35 mm above it."""
    lo, hi = np.array([-0.025, -0.005, -0.050]), np.array([0.025, 0.005, 0.0])
    n = np.round((hi - lo) / spacing).astype(int)
    z = lo[2] + (np.arange(n[2]) + 0.5) * spacing
    depth = z - lo[2]
    column = np.full(len(z), LABEL["fat"], np.uint8)
    column[depth < 0.0015] = LABEL["skin"]
    column[(depth >= 0.020) & (depth < 0.023)] = LABEL["fibroglandular"]
    column[(depth >= 0.035) & (depth < 0.040)] = LABEL["bone"]
    labels = np.ascontiguousarray(np.broadcast_to(column[:, None, None], (n[2], n[1], n[0])))
    box = trimesh.creation.box(extents=hi - lo)
    box.apply_translation((hi + lo) / 2)
    return TissueModel("layers", labels, np.full(3, spacing), lo + spacing / 2,
                       np.asarray(box.vertices), np.asarray(box.faces))


def _echo_depth(img: np.ndarray, near_m: float) -> float:
    """Sub-row depth (m) of the brightest row of the column-mean profile within 1 mm of ``near_m``."""
    _, dz = PROBE.pixel_spacing_m
    profile = img.astype(float).mean(axis=1)
    window = rows_between(near_m - 0.001, near_m + 0.001)
    r = window.start + int(np.argmax(profile[window]))
    a, b, c = profile[r - 1:r + 2]
    return (r + 0.5 + 0.5 * (a - c) / (a - 2 * b + c)) * dz


@pytest.mark.parametrize("indentation", [0.002, 0.004])
def test_compression_moves_an_inclusion_up_by_the_layer_strain(indentation):
    sim = UltrasoundSimulator(_layered_column(0.00025), PROBE, speckle_seed=1)
    props = default_tissue_properties()
    skin, fat, sheet = props["skin"], props["fat"], props["fibroglandular"]
    c0 = sim.params.assumed_speed_m_s
    rest_depth = 0.0015 * c0 / skin.speed_m_s + 0.0185 * c0 / fat.speed_m_s
    rest = image(sim, probe_pose(-0.050))
    pressed = image(sim, probe_pose(-0.050 + indentation))
    # Springs in series from the skin to the bone plate: one stress, strain sigma / E in each layer.
    compliance = 0.0015 / skin.youngs_modulus_pa + 0.0305 / fat.youngs_modulus_pa + 0.003 / sheet.youngs_modulus_pa
    stress = indentation / compliance
    shift = stress * (0.0015 / skin.youngs_modulus_pa * c0 / skin.speed_m_s
                      + 0.0185 / fat.youngs_modulus_pa * c0 / fat.speed_m_s)
    measured = _echo_depth(rest, rest_depth) - _echo_depth(pressed, rest_depth - shift)
    frame = sim.frame(BASE_T_PHANTOM, probe_pose(-0.050 + indentation), np.random.default_rng(0))
    np.testing.assert_allclose(frame.stress_pa, stress, rtol=0.02)  # sampled column vs exact layers
    _, dz = PROBE.pixel_spacing_m
    assert abs(_echo_depth(rest, rest_depth) - rest_depth) < dz
    assert measured == pytest.approx(shift, abs=0.25 * dz)


def test_contact_model_indentation_overrides_geometry(fat_block):
    pose = probe_pose(SKIN_Z + 0.001)
    lifted = np.full(PROBE.columns, -np.inf)
    frame = fat_block.frame(BASE_T_PHANTOM, pose, np.random.default_rng(0), indentation_m=lifted)
    assert not frame.coupled.any()
    # A contact model claiming 2 mm of indentation where the labels hold air below the face: no coupling.
    claimed = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z - 0.005), np.random.default_rng(0),
                              indentation_m=np.full(PROBE.columns, 0.002))
    assert not claimed.coupled.any()
    with pytest.raises(UltrasoundError, match="indentation_m"):
        fat_block.frame(BASE_T_PHANTOM, pose, np.random.default_rng(0), indentation_m=np.zeros(3))
    with pytest.raises(UltrasoundError, match="base_T_probe"):
        fat_block.frame(BASE_T_PHANTOM, np.full((4, 4), np.nan), np.random.default_rng(0))


def test_scatterer_cells_stay_within_int32_indices(fat_block):
    far = dataclasses.replace(fat_block.tissue, origin_m=np.array([2.0e5, 0.0, 0.0]))   # 200 km: 4e9 cells
    with pytest.raises(UltrasoundError, match="scatterer field"):
        UltrasoundSimulator(far, PROBE)
    with pytest.raises(ValueError, match="within"):
        scatterer_field(np.array([[0.0, 0.0, 1.1e5]]), 5e-5, seed=0)
    # Cell indices of either sign up to the limit (2e9 here) hash as the 64-bit integers they are.
    points = np.array([[-1e-3, 2e-3, -0.07], [-1.0e5, 5.0e4, -3.0e4], [1.0e5, -1.0e5, 7e-5]])
    mask = 2**64 - 1

    def mix(h: int) -> int:
        return h ^ (h >> 33)

    expected = []
    for point in points:
        ix, iy, iz = (math.floor(v * (1.0 / 5e-5)) for v in point)
        h = (((ix + 2**40) * 0x9E3779B97F4A7C15) ^ ((iy + 2**40) * 0xC2B2AE3D27D4EB4F)
             ^ ((iz + 2**40) * 0x165667B19E3779F9) ^ 3) & mask
        h = mix((mix((mix(h) * 0xFF51AFD7ED558CCD) & mask) * 0xC4CEB9FE1A85EC53) & mask)
        fields = [((h >> shift) & 0xFFFFF) / 2**20 for shift in (0, 20)]
        expected.append(complex(*[(f - 0.5) * math.sqrt(6.0) for f in fields]))
    np.testing.assert_array_equal(scatterer_field(points, 5e-5, seed=3), expected)


def test_gel_couples_a_thin_gap_only(fat_block):
    gap = fat_block.params.gel_gap_m
    near = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z - 0.6 * gap), np.random.default_rng(0))
    far = fat_block.frame(BASE_T_PHANTOM, probe_pose(SKIN_Z - 1.5 * gap), np.random.default_rng(0))
    assert near.coupled.all() and not far.coupled.any()


def test_params_validate_in_config():
    from pipeline.params import ConfigError, build
    assert build(UltrasoundParams, {"gel_gap_m": 0.001}).gel_gap_m == 0.001
    with pytest.raises(ConfigError, match="dynamic_range_db"):
        build(UltrasoundParams, {"dynamic_range_db": 1.0})


def test_envelope_is_the_same_wherever_its_buffers_lie(monkeypatch):
    # a paper-phantom frame's reflectivity, enveloped again and again (the allocator handing out buffers at
    # other addresses): equal to the bit (cv2.magnitude's last bit depended on where its buffers lay, so
    # runs of one scan differed; ~0.1 % of the samples moved between calls)
    from pipeline.config import PHANTOM_CONFIG, load_config
    from tests.planned_phantom import planned_phantom

    phantom = planned_phantom(load_config(PHANTOM_CONFIG))
    sim = UltrasoundSimulator(phantom.tissue, PROBE)
    captured = []
    envelope = sim.envelope
    monkeypatch.setattr(sim, "envelope", lambda rf: captured.append(rf.copy()) or envelope(rf))
    pose = phantom.plan.base_T_probe[len(phantom.plan) // 2].copy()
    pose[:3, 3] += 0.001 * pose[:3, 2]   # pressed 1 mm in
    sim.frame(phantom.true_base_T_phantom, pose, np.random.default_rng(0))
    monkeypatch.undo()
    first = sim.envelope(captured[0])
    held = []
    for size in range(1, 60, 3):
        held.append(np.empty(size * 1000, np.float32))
        assert np.array_equal(sim.envelope(captured[0].copy()), first)
