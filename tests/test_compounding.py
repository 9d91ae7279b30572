"""Compounding against ground truth: frames cut from known 3D fields along a known sweep.

Also: the modes' definitions, confidence weighting, determinism, batching, and agreement with an
independent NumPy implementation (bincount). The withheld-frames test prints its RMS table (run with -s).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from skimage.measure import marching_cubes

from acquisition.probe import ProbeParams
from pipeline.benchmarks.reconstruct import numpy_nearest_mean
from pipeline.se3 import rotation_about
from reconstruction import compounding
from reconstruction.hole_filling import fill_holes
from reconstruction.plus_config import HoleFillingElement
from reconstruction.volume_extent import grid_from_frames

SPACING = 0.5e-3
PROBE = ProbeParams(aperture_m=0.02, depth_m=0.03, rows=60, columns=50)


def sweep(n: int = 120, step_m: float = 0.25e-3) -> np.ndarray:
    """base_T_pixel (n, 4, 4): the probe slides along base y with a slow wobble about its x and z axes."""
    base_T_probe = np.zeros((n, 4, 4))
    for i in range(n):
        t = i / max(n - 1, 1)
        base_T_probe[i, :3, :3] = rotation_about([1, 0, 0], 0.08 * np.sin(2 * np.pi * t)) @ rotation_about(
            [0, 0, 1], 0.05 * np.cos(3 * t))
        base_T_probe[i, :3, 3] = (0.0005 * np.sin(5 * t), i * step_m, 0.0)
        base_T_probe[i, 3, 3] = 1.0
    return base_T_probe @ PROBE.probe_T_image()


def pixel_points(base_T_pixel: np.ndarray) -> np.ndarray:
    """Base positions (n, rows, columns, 3) of every pixel centre."""
    rows, cols = np.mgrid[0:PROBE.rows, 0:PROBE.columns]
    pix = np.stack([cols, rows, np.zeros_like(rows), np.ones_like(rows)], -1).astype(float)
    return np.einsum("nij,rcj->nrci", base_T_pixel, pix)[..., :3]


def smooth_field(p: np.ndarray) -> np.ndarray:
    """Grey levels of a smooth field at base points (..., 3), metres."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return 110 + 50 * np.sin(2 * np.pi * x / 0.02) * np.cos(2 * np.pi * z / 0.025) + 800 * y


SPHERE_CENTRE = np.array([0.0, 0.015, 0.015])
SPHERE_RADIUS = 0.006


def sphere_field(p: np.ndarray) -> np.ndarray:
    return np.where(np.linalg.norm(p - SPHERE_CENTRE, axis=-1) < SPHERE_RADIUS, 200.0, 40.0)


def compound(images, base_T_pixel, method=("nearest", "mean"), weights=None, ok=None):
    ok = np.ones(len(images), bool) if ok is None else ok
    grid = grid_from_frames(base_T_pixel, np.ones(len(images), bool), images.shape[1:], (SPACING,) * 3)
    acc = compounding.paste_frames(images, grid.voxel_T_base() @ base_T_pixel, ok,
                                   np.ones(images.shape[1:], np.uint8), grid.shape, *method, pixel_weights=weights)
    data, weight = compounding.finish(acc, method[1])
    return grid, data, weight


def voxel_centres(grid) -> np.ndarray:
    z, y, x = np.meshgrid(*(np.arange(n) for n in grid.shape), indexing="ij")
    return (np.stack([x, y, z], -1) * np.asarray(grid.spacing_m) + np.asarray(grid.origin_m))


def test_smooth_field_is_reproduced():
    base_T_pixel = sweep()
    images = np.round(smooth_field(pixel_points(base_T_pixel))).astype(np.uint8)
    truth_rms = {}
    for method in (("nearest", "mean"), ("linear", "mean")):
        grid, data, weight = compound(images, base_T_pixel, method)
        hit = weight > 0
        # compare away from the sweep's lateral/axial border, where voxels are fully covered
        truth = smooth_field(voxel_centres(grid))
        inner = np.zeros_like(hit)
        inner[2:-2, 2:-2, 2:-2] = True
        err = (data - truth)[hit & inner]
        truth_rms[method[0]] = float(np.sqrt(np.mean(err ** 2)))
        assert hit[inner].mean() > 0.8
    print(f"\nsmooth field RMS error (grey levels): {truth_rms}")
    assert truth_rms["nearest"] < 2.0
    assert truth_rms["linear"] < 2.0


def test_sphere_surface_within_one_voxel():
    base_T_pixel = sweep()
    images = sphere_field(pixel_points(base_T_pixel)).astype(np.uint8)
    grid, data, weight = compound(images, base_T_pixel)
    filled, _ = fill_holes(data, weight > 0, (HoleFillingElement(type="STICK", stick_length_limit=9),))
    verts, _, _, _ = marching_cubes(filled, level=120.0)
    points = verts[:, ::-1] * SPACING + np.asarray(grid.origin_m)
    radial = np.linalg.norm(points - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS
    near = np.abs(radial) < 3 * SPACING  # the sphere's surface (not the volume's border)
    assert near.sum() > 500
    print(f"\nsphere surface error: max {np.abs(radial[near]).max() * 1e3:.3f} mm, "
          f"rms {np.sqrt(np.mean(radial[near] ** 2)) * 1e3:.3f} mm (voxel {SPACING * 1e3} mm)")
    assert np.abs(radial[near]).max() < SPACING


ELEMENTS = {
    "none": (),
    "STICK": (HoleFillingElement(type="STICK", stick_length_limit=9),),
    "NEAREST_NEIGHBOR": (HoleFillingElement(type="NEAREST_NEIGHBOR", size=5),),
    "GAUSSIAN": (HoleFillingElement(type="GAUSSIAN", size=5, stdev=1.0),),
    "GAUSSIAN_ACCUMULATION": (HoleFillingElement(type="GAUSSIAN_ACCUMULATION", size=5, stdev=1.0),),
    "DISTANCE_WEIGHT_INVERSE": (HoleFillingElement(type="DISTANCE_WEIGHT_INVERSE", size=5),),
}


def test_withheld_frames():
    """Remove every 4th frame (1 mm gaps for 0.5 mm voxels), reconstruct, compare at the removed frames."""
    base_T_pixel = sweep()
    points = pixel_points(base_T_pixel)
    images = np.round(smooth_field(points)).astype(np.uint8)
    withheld = np.arange(len(images)) % 4 == 2
    confidence = np.broadcast_to(np.linspace(1.0, 0.3, PROBE.rows)[:, None], images.shape).astype(np.float32)
    table = {}
    for name, method, weights in (("nearest_mean", ("nearest", "mean"), None),
                                  ("linear_mean", ("linear", "mean"), None),
                                  ("confidence_mean", ("nearest", "mean"), confidence)):
        grid, data, weight = compound(images, base_T_pixel, method, weights=weights, ok=~withheld)
        voxel = (points[withheld] - np.asarray(grid.origin_m)) / SPACING
        coords = voxel.reshape(-1, 3)[:, ::-1].T  # (z, y, x) index rows for map_coordinates
        inside = np.all((coords > 1) & (coords < np.array(grid.shape)[:, None] - 2), axis=0)
        expected = images[withheld].reshape(-1).astype(float)[inside]
        for element_name, elements in ELEMENTS.items():
            filled, done = fill_holes(data, weight > 0, elements, voxel_weight=weight)
            known = (weight > 0) | done
            sampled = map_coordinates(filled, coords[:, inside], order=1)
            coverage = map_coordinates(known.astype(float), coords[:, inside], order=1)
            err = (sampled - expected)[coverage > 0.999]
            table[name, element_name] = (float(np.sqrt(np.mean(err ** 2))), float((coverage > 0.999).mean()))
    print("\nwithheld every 4th frame: RMS grey-level error at the removed planes (fraction of pixels covered)")
    for (name, element_name), (rms, covered) in table.items():
        print(f"  {name:16s} {element_name:24s} {rms:6.2f}  ({covered:.2f})")
    for (name, element_name), (rms, covered) in table.items():
        if element_name != "none":
            assert covered > 0.95, (name, element_name)
            assert rms < 4.0, (name, element_name, rms)
    assert table["nearest_mean", "none"][1] < table["nearest_mean", "STICK"][1]


def test_modes_on_two_frames_at_one_pose():
    base_T_pixel = np.repeat(sweep(1), 2, axis=0)
    a = np.full((2, PROBE.rows, PROBE.columns), 10, np.uint8)
    a[1] = 30
    conf = np.ones(a.shape, np.float32)
    conf[0], conf[1] = 0.75, 0.25
    _, mean, w = compound(a, base_T_pixel)
    _, latest, _ = compound(a, base_T_pixel, ("nearest", "latest"))
    _, maximum, _ = compound(a[::-1].copy(), base_T_pixel, ("nearest", "maximum"))
    _, weighted, _ = compound(a, base_T_pixel, weights=conf)
    hit = w > 0
    assert np.allclose(mean[hit], 20.0)
    assert np.all(latest[hit] == 30) and np.all(maximum[hit] == 30)
    assert np.allclose(weighted[hit], 0.75 * 10 + 0.25 * 30)


def test_zero_confidence_pixels_leave_holes():
    base_T_pixel = sweep(1)
    img = np.full((1, PROBE.rows, PROBE.columns), 50, np.uint8)
    _, _, w_all = compound(img, base_T_pixel)
    _, _, w_none = compound(img, base_T_pixel, weights=np.zeros(img.shape, np.float32))
    assert (w_all > 0).any() and not (w_none > 0).any()


def test_invalid_frames_are_skipped():
    base_T_pixel = sweep(10)
    images = np.full((10, PROBE.rows, PROBE.columns), 100, np.uint8)
    images[3] = 0
    ok = np.ones(10, bool)
    ok[3] = False
    _, data, weight = compound(images, base_T_pixel, ok=ok)
    assert np.all(data[weight > 0] == 100)


def test_matches_numpy_bincount_and_is_deterministic():
    base_T_pixel = sweep(60)
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (60, PROBE.rows, PROBE.columns), dtype=np.uint8)
    grid, data, weight = compound(images, base_T_pixel)
    reference = numpy_nearest_mean(images, grid.voxel_T_base() @ base_T_pixel, grid.shape)
    assert np.allclose(data, reference, atol=1e-4)
    _, again, _ = compound(images, base_T_pixel)
    assert np.array_equal(data, again)


def test_batches_accumulate_like_one_call():
    base_T_pixel = sweep(40)
    images = np.random.default_rng(4).integers(0, 256, (40, PROBE.rows, PROBE.columns), dtype=np.uint8)
    grid = grid_from_frames(base_T_pixel, np.ones(40, bool), images.shape[1:], (SPACING,) * 3)
    voxel_T_pixel = grid.voxel_T_base() @ base_T_pixel
    mask = np.ones(images.shape[1:], np.uint8)
    whole = compounding.paste_frames(images, voxel_T_pixel, np.ones(40, bool), mask, grid.shape, "linear")
    acc = compounding.paste_frames(images[:25], voxel_T_pixel[:25], np.ones(25, bool), mask, grid.shape, "linear")
    acc = compounding.paste_frames(images[25:], voxel_T_pixel[25:], np.ones(15, bool), mask, grid.shape, "linear",
                                   accumulator=acc)
    assert np.array_equal(whole, acc)


def test_bad_arguments():
    base_T_pixel = sweep(2)
    images = np.zeros((2, PROBE.rows, PROBE.columns), np.uint8)
    mask = np.ones(images.shape[1:], np.uint8)
    with pytest.raises(ValueError, match="interpolation"):
        compounding.paste_frames(images, base_T_pixel, np.ones(2, bool), mask, (4, 4, 4), "cubic")
    with pytest.raises(ValueError, match="agree in N"):
        compounding.paste_frames(images, base_T_pixel[:1], np.ones(2, bool), mask, (4, 4, 4))
    with pytest.raises(ValueError, match="mask shape"):
        compounding.paste_frames(images, base_T_pixel, np.ones(2, bool), mask[:-1], (4, 4, 4))
