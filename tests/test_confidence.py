"""Confidence maps: the random walk of Karamalis et al. as MONAI implements it, on ultrasound-like frames
built here (speckle, a probe partly in air, an acoustic shadow), plus its analytic constant-image case,
its boundary semantics and its refusal of bad input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import fftconvolve

from acquisition.confidence import ConfidenceInputError, ConfidenceMapper, confidence_map
from tests.numba_cache_states import results_in_three_cache_states

SHAPE = (145, 100)  # the paper's frame size


def frame(seed: int, shape=SHAPE, shift: int = 0, air_columns: int = 0, shadow: bool = False,
          cyst: bool = False) -> np.ndarray:
    """An ultrasound-like uint8 B-mode frame: speckle from a complex Gaussian scatterer field blurred by
    an axial pulse and a lateral beam, depth attenuation, log compression to 50 dB. ``shift`` slides the
    probe by that many scatterer cells (a quarter column each); ``air_columns`` leaves the left columns in
    air (reverberation bands fading in the first rows, then the noise floor); ``shadow`` puts a strong
    reflector with an acoustic shadow below it; ``cyst`` an anechoic disc."""
    rows, cols = shape
    rng = np.random.default_rng(seed)
    depth, span = 2 * rows, 4 * cols + 64
    z, x = np.mgrid[0:depth, 0:span]
    echo = np.ones((depth, span))
    reflector = np.zeros((depth, span))
    if cyst:
        echo[((z - 0.5 * depth) / (0.1 * depth)) ** 2 + ((x - 0.35 * span) / (0.08 * span)) ** 2 < 1] = 0.03
    if shadow:
        under = np.abs(x - 0.65 * span) < 0.07 * span
        reflector[(np.abs(z - 0.3 * depth) < 2) & under] = 40.0
        echo[(z > 0.3 * depth + 2) & under] *= 0.02
    field = np.random.default_rng(1000 + seed).standard_normal((2, depth, span))
    scatter = (field[0] + 1j * field[1]) * echo + reflector
    az, ax = np.arange(-12, 13), np.arange(-10, 11)
    psf = (np.exp(-(az / 4.0) ** 2) * np.exp(2j * np.pi * az / 5.0))[:, None] * np.exp(-(ax / 4.0) ** 2)
    envelope = np.abs(fftconvolve(scatter, psf, mode="same")) * np.exp(-np.linspace(0, 2.5, depth))[:, None]
    window = envelope[:, 32 + shift:32 + shift + 4 * cols]
    image = window.reshape(depth, cols, 4).mean(axis=2).reshape(rows, 2, cols).mean(axis=1)
    image += 0.02 * np.abs(rng.standard_normal(shape))  # electronic noise, new every frame
    db = 20 * np.log10(image / np.percentile(image, 99) + 1e-6)
    image = np.clip((db + 50) / 50, 0, 1)
    if air_columns:
        image[:, :air_columns] = 0.02 * rng.random((rows, air_columns))
        for band in range(1, 5):
            image[6 * band:6 * band + 2, :air_columns] = 0.9 * np.exp(-band / 2)
    return (255 * image).astype(np.uint8)


@pytest.fixture(scope="module")
def monai_map():
    ucm = pytest.importorskip("monai.data.ultrasound_confidence_map")
    reference = ucm.UltrasoundConfidenceMap(alpha=2.0, beta=90.0, gamma=0.05, mode="B", sink_mode="all")
    return reference


@pytest.fixture(scope="module")
def simulated_sequence():
    """Simulator frames along the paper phantom, the probe sliding and tilting off the skin (the
    benchmark's sequence): full contact first, then partial contact, then mostly air."""
    from pipeline.benchmarks.confidence import scan_frames
    return scan_frames(SHAPE, 24)


@pytest.mark.parametrize("index, contact", [(0, "full"), (8, "partial"), (16, "partial"), (23, "mostly air")])
def test_agrees_with_monai_on_simulated_frames(monai_map, simulated_sequence, index, contact):
    image = simulated_sequence[index]
    coupled = (image[60:] > 20).mean(axis=0) > 0.5  # columns whose deep half shows tissue speckle
    assert {"full": coupled.all(), "partial": 0.05 < coupled.mean() < 0.95,
            "mostly air": coupled.mean() < 0.2}[contact]
    assert np.abs(confidence_map(image) - monai_map(image)).max() < 1e-6


def test_agrees_with_monai_on_a_large_simulated_frame(monai_map):
    from pipeline.benchmarks.confidence import scan_frames
    image = scan_frames((256, 192), 9)[8]  # partial contact at another size and aspect
    assert np.abs(confidence_map(image) - monai_map(image)).max() < 1e-6


FRAMES = {
    "speckle": dict(seed=1),
    "cyst": dict(seed=2, cyst=True),
    "partly in air": dict(seed=3, air_columns=35),
    "shadow": dict(seed=4, shadow=True),
    "air and shadow": dict(seed=5, air_columns=20, shadow=True, cyst=True),
}


@pytest.mark.parametrize("name", FRAMES)
def test_agrees_with_monai_within_1e3(monai_map, name):
    image = frame(**FRAMES[name])
    ours = ConfidenceMapper()(image)
    assert ours.shape == image.shape
    assert np.abs(ours - monai_map(image)).max() < 1e-6  # a direct solve: the target 1e-3 with margin


def test_agrees_with_monai_on_float_images_and_other_sizes(monai_map):
    rng = np.random.default_rng(0)
    for image in (rng.random((60, 37)) * 7.0 - 3.0,      # float, negative values, odd width
                  rng.random((3, 12)),                   # a single unknown row
                  rng.random((40, 1)),                   # one scan line
                  frame(6, shape=(90, 64), shadow=True).astype(np.float32)):
        assert np.abs(confidence_map(image) - monai_map(image)).max() < 1e-3


def test_range_and_boundary_rows():
    conf = confidence_map(frame(7, air_columns=30, shadow=True))
    assert conf.dtype == np.float64 and conf.shape == SHAPE
    assert conf.min() >= 0.0 and conf.max() <= 1.0
    assert np.all(conf[0] == 1.0) and np.all(conf[-1] == 0.0)
    assert np.all(conf[1:-1] < 1.0) and np.all(conf[1:-1] > 0.0)


def test_constant_image_gives_the_linear_depth_profile():
    # Constant image: every vertical edge has conductance 1 + 1e-5, every other edge 1e-5 + exp(-90)
    # (the same on every column), so the map is the discrete harmonic profile 1 - row / (H - 1).
    for value in (0, 128, 255):
        conf = confidence_map(np.full(SHAPE, value, np.uint8))
        expected = 1.0 - np.arange(SHAPE[0]) / (SHAPE[0] - 1)
        assert np.all(np.isfinite(conf))
        assert np.abs(conf - expected[:, None]).max() < 1e-4


def test_uint8_is_scaled_like_any_affine_copy(monai_map):
    image = frame(8, cyst=True)
    as_uint8 = confidence_map(image)
    affine = confidence_map(image.astype(np.float64) * 0.01 - 5.0)  # min-max scaling removes the affine map
    assert np.abs(as_uint8 - affine).max() < 1e-4
    assert np.abs(as_uint8 - monai_map(image)).max() < 1e-3


def test_confidence_falls_monotonically_with_depth_under_a_dark_region():
    image = frame(9, air_columns=40)
    conf = confidence_map(image)
    dark = conf[30:, 5:35]  # below the reverberation bands, well inside the air columns
    assert np.all(np.diff(dark, axis=0) <= 1e-6)
    # and the air columns hold less confidence than the coupled ones at the same depths
    assert conf[30:, :35].mean() < conf[30:, 50:].mean() - 0.2


def test_confidence_falls_under_a_shadowing_reflector():
    conf = confidence_map(frame(10, shadow=True))
    # the reflector spans columns ~58..71 at row ~43; compare the band below it with one beside it
    assert conf[60:120, 60:70].mean() < conf[60:120, 15:25].mean() - 0.2


def test_mapper_follows_a_change_of_frame_size(monai_map):
    mapper = ConfidenceMapper()
    for shape in (SHAPE, (64, 48), SHAPE):
        image = frame(12, shape=shape, shadow=True)
        assert np.abs(mapper(image) - monai_map(image)).max() < 1e-3


@pytest.mark.parametrize("image, words", [
    (np.full((10, 10), np.nan), "NaN"),
    (np.where(np.eye(10) > 0, np.inf, 1.0), "NaN/inf"),
    (np.zeros((5, 6, 3)), "2-D"),
    (np.zeros(20), "2-D"),
    (np.zeros((2, 50)), "at least 3 rows"),
    (np.zeros((10, 0)), "1 column"),
    (np.zeros((10, 10), complex), "real-valued"),
])
def test_bad_input_is_refused_with_the_problem_named(image, words):
    with pytest.raises(ConfidenceInputError, match=words) as info:
        confidence_map(image)
    assert isinstance(info.value, ValueError)


def test_bad_parameters_are_refused():
    with pytest.raises(ConfidenceInputError, match="beta"):
        ConfidenceMapper(beta=float("nan"))
    with pytest.raises(ConfidenceInputError, match="gamma"):
        ConfidenceMapper(gamma=-1.0)


def test_exponential_is_numpys_within_an_ulp_and_zero_where_the_floor_absorbs_it():
    from acquisition.confidence import _EXP_ZERO_BELOW, CONDUCTANCE_FLOOR, _exp_nonpositive
    x = np.concatenate([np.linspace(-100.0, 0.0, 400_001), [-np.inf, -0.0, _EXP_ZERO_BELOW,
                                                            np.nextafter(_EXP_ZERO_BELOW, -np.inf)]])
    values = x.copy()
    _exp_nonpositive(values, np.empty(values.size, np.int64))
    expected = np.exp(x)
    kept = x >= _EXP_ZERO_BELOW
    assert np.all(np.abs(values[kept] - expected[kept]) <= np.spacing(expected[kept]))
    assert np.all(values[~kept] == 0.0)
    # where it is 0, NumPy's exponential vanishes in the floor all the same
    assert np.array_equal(values + CONDUCTANCE_FLOOR, np.where(kept, values, expected) + CONDUCTANCE_FLOOR)


@pytest.mark.slow
def test_a_map_is_the_same_whether_numba_compiled_the_kernels_or_loaded_them(tmp_path):
    # the third process compiles the map's fastmath callers and the factorisation against cached callees
    np.save(tmp_path / "image.npy", frame(4, air_columns=20, shadow=True))
    code = ("import sys, numpy as np\n"
            "from acquisition.confidence import ConfidenceMapper\n"
            "np.save(sys.argv[2], ConfidenceMapper()(np.load(sys.argv[1])))")
    maps = results_in_three_cache_states(tmp_path, code, tmp_path / "image.npy", (
        "confidence._edge_exponents-*", "confidence._degrees-*", "grid_cholesky._factor-*"))
    assert all(np.array_equal(m, maps[0]) for m in maps[1:])
