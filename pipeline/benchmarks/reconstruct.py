"""``rbus bench reconstruct``: compounding throughput (input pixels per second) per method, and hole filling.

Input: a freehand-like sweep of 145 x 100 frames (the paper's size, 0.38 x 0.31 mm pixels) over 60 mm
with a slow tilt and wobble, into a 0.5 mm grid (about 1 M voxels). Each method of
:mod:`reconstruction.compounding` (one thread) is timed against the obvious NumPy alternative in the same
process: all pixel positions by one matrix product, nearest voxel, then ``np.bincount`` (and ``np.add.at``)
accumulation of sums and counts; ``max_abs_diff`` compares its mean volume with ours. PLUS's fixed-point
arithmetic (:mod:`reconstruction.plus_compounding`) is timed too. Hole filling: a 256^3 volume hit on every
third z plane plus 20 % of the other voxels, filled by the ``[reconstruct]`` default elements.

Times are wall-clock medians (the headline fields); ``cpu_*`` fields give the process's CPU-time medians
of the same runs, and ``load_average`` the machine's 1-minute load when the benchmark ended, because on a
shared machine wall time also counts other processes.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from acquisition.probe import ProbeParams
from pipeline.bench import median_seconds, note
from pipeline.se3 import rotation_about
from reconstruction import compounding, plus_compounding
from reconstruction.hole_filling import fill_holes
from reconstruction.reconstruct import METHODS, ReconstructParams
from reconstruction.volume_extent import grid_from_frames

SWEEP_M = 0.06
SPACING_M = 0.0005


def sweep(n_frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images (N, 145, 100) uint8, confidence (N, 145, 100) float32, base_T_pixel (N, 4, 4))."""
    probe = ProbeParams()
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (n_frames, probe.rows, probe.columns), dtype=np.uint8)
    depth = np.linspace(1.0, 0.2, probe.rows, dtype=np.float32)[:, None]
    confidence = np.broadcast_to(depth, images.shape).astype(np.float32)
    s = np.linspace(0.0, 1.0, n_frames)
    base_T_probe = np.zeros((n_frames, 4, 4))
    for i, t in enumerate(s):
        R = rotation_about([1, 0, 0], 0.15 * np.sin(2 * np.pi * t)) @ rotation_about([0, 0, 1], 0.05 * t)
        base_T_probe[i, :3, :3] = R
        base_T_probe[i, :3, 3] = (0.002 * np.sin(6 * t), SWEEP_M * t, 0.0)
        base_T_probe[i, 3, 3] = 1.0
    return images, confidence, base_T_probe @ probe.probe_T_image()


def numpy_nearest_mean(images, voxel_T_pixel, shape, use_add_at=False):
    """The obvious NumPy alternative: vectorised positions, nearest voxel, bincount (or add.at) sums."""
    n, h, w = images.shape
    rows, cols = np.mgrid[0:h, 0:w]
    pix = np.stack([cols.ravel(), rows.ravel(), np.zeros(h * w), np.ones(h * w)])
    p = np.floor(np.einsum("nij,jk->nik", voxel_T_pixel[:, :3], pix) + 0.5).astype(np.int64)
    nz, ny, nx = shape
    inside = (p[:, 0] >= 0) & (p[:, 0] < nx) & (p[:, 1] >= 0) & (p[:, 1] < ny) & (p[:, 2] >= 0) & (p[:, 2] < nz)
    flat = ((p[:, 2] * ny + p[:, 1]) * nx + p[:, 0])[inside]
    values = images.reshape(n, -1).astype(np.float64)[inside]
    size = nz * ny * nx
    if use_add_at:
        total, count = np.zeros(size), np.zeros(size)
        np.add.at(total, flat, values)
        np.add.at(count, flat, 1.0)
    else:
        total = np.bincount(flat, weights=values, minlength=size)
        count = np.bincount(flat, minlength=size).astype(np.float64)
    return compounding.finish(np.stack([total.reshape(shape), count.reshape(shape)], -1), "mean")[0]


def holey_volume(side: int = 256, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A smooth (Z, Y, X) field and its known mask: every 3rd z plane plus 20 % of the rest."""
    rng = np.random.default_rng(seed)
    z, y, x = np.ogrid[0:side, 0:side, 0:side]
    data = (100 + 50 * np.sin(x / 9.0) * np.cos(y / 13.0) + z / 4.0).astype(np.float32)
    known = (z % 3 == 0) | (rng.random((side, side, side)) < 0.2)
    return data, known


def timed(fn, repeat: int) -> tuple[float, float]:
    """(wall, cpu) median seconds of ``fn()`` over ``repeat`` runs after a warm-up."""
    cpu = []

    def once():
        start = time.process_time()
        fn()
        cpu.append(time.process_time() - start)

    wall = median_seconds(once, repeat=repeat)
    return wall, statistics.median(cpu[1:])


def run(repeat: int | None = None, quick: bool = False) -> dict:
    repeat = repeat or (3 if quick else 7)
    n_frames = 200 if quick else 1500
    images, confidence, base_T_pixel = sweep(n_frames)
    ok = np.ones(n_frames, bool)
    grid = grid_from_frames(base_T_pixel, ok, images.shape[1:], (SPACING_M,) * 3)
    voxel_T_pixel = grid.voxel_T_base() @ base_T_pixel
    mask = np.ones(images.shape[1:], np.uint8)
    pixels = images.size
    note(f"{n_frames} frames of {images.shape[2]} x {images.shape[1]} into {grid.size} voxels")
    rates, cpu_rates = {}, {}
    for method, (interpolation, mode, weighted) in METHODS.items():
        weights = confidence if weighted else None
        run_once = lambda: compounding.paste_frames(images, voxel_T_pixel, ok, mask, grid.shape, interpolation,
                                                    mode, pixel_weights=weights)
        seconds, cpu = timed(run_once, repeat)
        rates[method], cpu_rates[method] = round(pixels / seconds), round(pixels / cpu)
        note(f"{method}: {pixels / seconds / 1e6:.1f} Mpixel/s ({pixels / cpu / 1e6:.1f} by CPU time)")
    for method in ("nearest_mean", "linear_mean"):
        interpolation, mode, _ = METHODS[method]
        seconds, cpu = timed(lambda: plus_compounding.paste_frames_plus(
            images, voxel_T_pixel, ok, mask, grid.shape, interpolation, mode), repeat)
        rates[f"plus_{method}"], cpu_rates[f"plus_{method}"] = round(pixels / seconds), round(pixels / cpu)
        note(f"plus_{method}: {pixels / seconds / 1e6:.1f} Mpixel/s ({pixels / cpu / 1e6:.1f} by CPU time)")
    base_s, base_cpu = timed(lambda: numpy_nearest_mean(images, voxel_T_pixel, grid.shape), max(1, repeat // 2))
    add_at_s = median_seconds(lambda: numpy_nearest_mean(images, voxel_T_pixel, grid.shape, use_add_at=True),
                              repeat=1, warmup=0)
    note(f"numpy bincount: {pixels / base_s / 1e6:.1f} Mpixel/s, add.at: {pixels / add_at_s / 1e6:.1f} Mpixel/s")
    ours = compounding.finish(compounding.paste_frames(images, voxel_T_pixel, ok, mask, grid.shape), "mean")[0]
    diff = float(np.abs(ours - numpy_nearest_mean(images, voxel_T_pixel, grid.shape)).max())

    side = 96 if quick else 256
    data, known = holey_volume(side)
    elements = ReconstructParams().hole_filling
    hole_s, hole_cpu = timed(lambda: fill_holes(data, known, elements), max(1, repeat // 2))
    note(f"hole filling {side}^3 ({100 * (1 - known.mean()):.0f} % holes): {hole_s:.2f} s ({hole_cpu:.2f} s CPU)")
    return {
        "frames": n_frames, "frame_shape": list(images.shape[1:]), "voxels": grid.n_voxels,
        "pixels_per_s": rates,
        "cpu_pixels_per_s": cpu_rates,
        "baseline_pixels_per_s": round(pixels / base_s),
        "cpu_baseline_pixels_per_s": round(pixels / base_cpu),
        "baseline_add_at_pixels_per_s": round(pixels / add_at_s),
        "ratio_nearest_mean_vs_baseline": round(rates["nearest_mean"] * base_s / pixels, 2),
        "max_abs_diff_vs_baseline": diff,
        "frames_per_s_nearest_mean": round(rates["nearest_mean"] / (images.shape[1] * images.shape[2])),
        "hole_filling_side": side,
        "hole_filling_hole_fraction": round(float(1 - known.mean()), 3),
        f"hole_filling_{side}_s": round(hole_s, 3),
        f"cpu_hole_filling_{side}_s": round(hole_cpu, 3),
        "hole_filling_elements": [e.type for e in elements],
        "load_average": round(os.getloadavg()[0], 2),
    }
