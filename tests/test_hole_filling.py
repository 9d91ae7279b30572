"""Hole filling against straightforward re-implementations of PLUS's element definitions.

The references below follow ``vtkIGSIOFillHolesInVolume`` literally (per hole, plain Python/NumPy, no
pruning), so the numba kernels' search limits and fast paths are checked against the definition.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.ndimage import correlate

from reconstruction.hole_filling import STICKS, fill_holes, window_kernel
from reconstruction.plus_config import HoleFillingElement


def reference_stick(data, known, hole, length, sticks_to_use, plus):
    z, y, x = hole
    weights, values = [], []
    for sx, sy, sz in STICKS:
        found = []
        for sign, limit in ((1, length - 1), (-1, None)):
            steps = limit if limit is not None else length - 1 - found[0][0]
            hit = None
            for j in range(1, steps + 1):
                q = (z + sign * j * sz, y + sign * j * sy, x + sign * j * sx)
                if not all(0 <= q[i] < data.shape[i] for i in range(3)):
                    break
                if known[q]:
                    hit = (j, float(data[q]))
                    break
            if hit is None:
                break
            found.append(hit)
        if len(found) < 2:
            weights.append(0.0)
            values.append(0.0)
            continue
        (f, fv), (r, rv) = found
        total = f + r + 1.0 if plus else float(f + r)
        wf = (r + 1) / total if plus else r / total
        v = (1 - wf) * rv + wf * fv
        values.append(math.floor(v) if plus else v)
        weights.append(1.0 / (total * math.sqrt(sx * sx + sy * sy + sz * sz)))
    used, sv, sw = 0, 0.0, 0.0
    while used < sticks_to_use and max(weights) > 0:
        best = max(weights)
        for i, w in enumerate(weights):
            if w == best:
                sv, sw, used = sv + values[i] * w, sw + w, used + 1
                weights[i] = 0.0
    if sw == 0:
        return None
    return math.floor(sv / sw) if plus else sv / sw


@pytest.fixture
def random_volume():
    rng = np.random.default_rng(7)
    data = rng.integers(0, 256, (14, 15, 16)).astype(np.float32)
    known = rng.random(data.shape) < 0.18
    return data, known


@pytest.mark.parametrize("plus", [False, True])
@pytest.mark.parametrize("sticks", [1, 3])
def test_stick_matches_definition(random_volume, plus, sticks):
    data, known = random_volume
    element = HoleFillingElement(type="STICK", stick_length_limit=7, sticks_to_use=sticks)
    out, done = fill_holes(data, known, (element,), plus_compatible=plus)
    for hole in map(tuple, np.argwhere(~known)):
        expected = reference_stick(data, known, hole, 7, sticks, plus)
        assert done[hole] == (expected is not None), hole
        if expected is not None:
            assert out[hole] == pytest.approx(expected, rel=1e-6, abs=1e-4), hole
    assert np.array_equal(out[known], data[known])


def test_stick_interpolates_a_linear_ramp_exactly():
    z, y, x = np.mgrid[0:12, 0:13, 0:12]   # hit planes y = 0, 4, 8, 12
    data = (3.0 * x + 2.0 * y + z).astype(np.float32)
    known = (y % 4 == 0)
    out, done = fill_holes(data, known, (HoleFillingElement(type="STICK", stick_length_limit=9),))
    assert done[~known].all()
    assert np.allclose(out, data, atol=1e-4)


def windowed_reference(data, known, element, weight=None):
    """Normalised correlation with PLUS's kernel: sum(k w v) / sum(k w) over the known voxels."""
    kernel = window_kernel(element).astype(np.float64)
    mass = known * (weight if weight is not None else 1.0)
    num = correlate(data * mass, kernel, mode="constant")
    den = correlate(mass, kernel, mode="constant")
    count = correlate(known.astype(float), np.ones_like(kernel), mode="constant")
    ok = (den > 0) & (count / kernel.size > element.min_ratio) & ~known
    return np.where(ok, num / np.where(den > 0, den, 1), 0), ok


@pytest.mark.parametrize("kind", ["GAUSSIAN", "GAUSSIAN_ACCUMULATION", "DISTANCE_WEIGHT_INVERSE"])
def test_windowed_elements_match_normalised_correlation(random_volume, kind):
    data, known = random_volume
    weight = np.random.default_rng(8).random(data.shape) * known
    element = HoleFillingElement(type=kind, size=5, stdev=1.3, min_ratio=0.12)
    out, done = fill_holes(data, known, (element,), voxel_weight=weight)
    expected, ok = windowed_reference(data.astype(float), known, element,
                                      weight if kind == "GAUSSIAN_ACCUMULATION" else None)
    assert np.array_equal(done, ok)
    assert np.allclose(out[ok], expected[ok], rtol=1e-5)
    assert 0 < done.sum() < (~known).sum()  # min_ratio rejects some holes


def test_nearest_neighbor_uses_the_closest_shell():
    data = np.zeros((9, 9, 9), np.float32)
    known = np.zeros(data.shape, bool)
    known[4, 4, 6], data[4, 4, 6] = True, 10.0   # 2 voxels from the centre
    known[4, 6, 6], data[4, 6, 6] = True, 50.0   # also on the range-2 shell
    known[0, 0, 0], data[0, 0, 0] = True, 99.0   # far away
    out, done = fill_holes(data, known, (HoleFillingElement(type="NEAREST_NEIGHBOR", size=5),))
    assert done[4, 4, 4] and out[4, 4, 4] == pytest.approx(30.0)
    assert out[4, 4, 5] == pytest.approx(10.0)   # range 1 reaches only the first voxel
    ratio = HoleFillingElement(type="NEAREST_NEIGHBOR", size=5, min_ratio=0.5)
    _, done = fill_holes(data, known, (ratio,))
    assert not done.any()


def test_elements_are_tried_in_order():
    data = np.zeros((5, 5, 40), np.float32)
    known = np.zeros(data.shape, bool)
    known[:, :, 0], data[:, :, 0] = True, 100.0
    known[:, :, 3], data[:, :, 3] = True, 40.0
    elements = (HoleFillingElement(type="STICK", stick_length_limit=5),
                HoleFillingElement(type="NEAREST_NEIGHBOR", size=5))
    out, done = fill_holes(data, known, elements)
    assert out[2, 2, 1] == pytest.approx(80.0) and out[2, 2, 2] == pytest.approx(60.0)  # sticks
    assert out[2, 2, 5] == pytest.approx(40.0)                                             # nearest neighbour
    assert not done[2, 2, 20] and out[2, 2, 20] == 0                                      # nothing near


def test_bad_element_arguments():
    data = np.zeros((4, 4, 4), np.float32)
    with pytest.raises(ValueError, match="same"):
        fill_holes(data, np.zeros((4, 4, 3), bool), ())
    with pytest.raises(ValueError, match="accumulated"):
        fill_holes(data, np.zeros(data.shape, bool), (HoleFillingElement(type="GAUSSIAN_ACCUMULATION", size=3),))
