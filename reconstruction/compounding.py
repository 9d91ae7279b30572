"""Pixel-based forward compounding of tracked frames into a voxel grid (the hot kernel, numba).

Every pasted pixel (column c, row r) is mapped by ``voxel_T_pixel`` to continuous voxel indices (voxel
k's centre at index k, like PLUS) and deposited

- NEAREST: into the voxel whose centre is nearest (index floor(p + 0.5) per axis);
- LINEAR: into the 8 surrounding voxels with trilinear weights (splatting).

Compounding per voxel, with each pixel's weight w (1, or its confidence for confidence-weighted MEAN):

- MEAN: sum(w * v) / sum(w), accumulated in float64 and divided once at the end;
- MAXIMUM: the largest value; LATEST: the value of the last frame (frames in order);
  with LINEAR, both apply to the corner voxels whose trilinear weight is at least 1/8 (PLUS's rule).

The accumulated weight sum(w) is kept for every mode; a voxel with zero weight is a hole. The kernel is
single-threaded and visits frames, rows and columns in order, so results are bit-identical run to run.
"""

from __future__ import annotations

import math

import numba
import numpy as np

NEAREST, LINEAR = 0, 1
MEAN, MAXIMUM, LATEST = 0, 1, 2
INTERPOLATIONS = {"nearest": NEAREST, "linear": LINEAR}
MODES = {"mean": MEAN, "maximum": MAXIMUM, "latest": LATEST}


@numba.njit(cache=True, inline="always")
def _deposit(acc, index, v, w, mode):
    # acc holds (value, weight) pairs side by side: one cache line serves both
    j = 2 * index
    if mode == MEAN:
        acc[j] += w * v
    elif mode == MAXIMUM:
        if acc[j + 1] == 0.0 or v > acc[j]:
            acc[j] = v
    else:
        acc[j] = v
    acc[j + 1] += w


@numba.njit(cache=True, nogil=True)
def _paste(images, pixel_weights, use_weights, voxel_T_pixel, frame_ok, mask, interpolation, mode, acc):
    n, h, w = images.shape
    nz, ny, nx, _ = acc.shape
    flat = acc.reshape(-1)
    for f in range(n):
        if not frame_ok[f]:
            continue
        m = voxel_T_pixel[f]
        # local copies: the compiler cannot hoist loads from m past the stores into acc (both float64)
        xc, yc, zc = m[0, 0], m[1, 0], m[2, 0]
        xr, yr, zr = m[0, 1], m[1, 1], m[2, 1]
        xt, yt, zt = m[0, 3], m[1, 3], m[2, 3]
        for r in range(h):
            ox = xt + xr * r
            oy = yt + yr * r
            oz = zt + zr * r
            for c in range(w):
                if mask[r, c] == 0:
                    continue
                pw = pixel_weights[f, r, c] if use_weights else 1.0
                if not pw > 0.0:
                    continue
                v = float(images[f, r, c])
                px = ox + xc * c
                py = oy + yc * c
                pz = oz + zc * c
                if interpolation == NEAREST:
                    ix = int(math.floor(px + 0.5))
                    iy = int(math.floor(py + 0.5))
                    iz = int(math.floor(pz + 0.5))
                    if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
                        continue
                    _deposit(flat, (iz * ny + iy) * nx + ix, v, pw, mode)
                else:
                    fx0 = math.floor(px)
                    fy0 = math.floor(py)
                    fz0 = math.floor(pz)
                    x0, y0, z0 = int(fx0), int(fy0), int(fz0)
                    if x0 < -1 or y0 < -1 or z0 < -1 or x0 >= nx or y0 >= ny or z0 >= nz:
                        continue
                    tx, ty, tz = px - fx0, py - fy0, pz - fz0
                    for corner in range(8):
                        dx, dy, dz = (corner >> 2) & 1, (corner >> 1) & 1, corner & 1
                        ix, iy, iz = x0 + dx, y0 + dy, z0 + dz
                        if ix < 0 or iy < 0 or iz < 0 or ix >= nx or iy >= ny or iz >= nz:
                            continue
                        cw = ((tx if dx else 1.0 - tx) * (ty if dy else 1.0 - ty) * (tz if dz else 1.0 - tz))
                        if cw <= 0.0 or (mode != MEAN and cw < 0.125):
                            continue
                        _deposit(flat, (iz * ny + iy) * nx + ix, v, pw * cw, mode)


def paste_frames(images: np.ndarray, voxel_T_pixel: np.ndarray, frame_ok: np.ndarray, mask: np.ndarray,
                 shape: tuple[int, int, int], interpolation: str = "nearest", mode: str = "mean",
                 pixel_weights: np.ndarray | None = None, accumulator: np.ndarray | None = None) -> np.ndarray:
    """Compound frames into an accumulator.

    Parameters
    ----------
    images : (N, H, W) grey levels (any numeric dtype).
    voxel_T_pixel : (N, 4, 4) pixel (column, row, 0, 1) -> continuous voxel indices (x, y, z, 1).
    frame_ok : (N,) bool; frames that are False are skipped.
    mask : (H, W) pasted pixels (non-zero), e.g. :func:`reconstruction.frame_mask.pixel_mask`.
    shape : (Z, Y, X) voxels.
    interpolation : "nearest" or "linear"; mode : "mean", "maximum" or "latest".
    pixel_weights : (N, H, W) non-negative weights (confidence) or None for 1.
    accumulator : a (Z, Y, X, 2) float64 accumulator to continue (e.g. frames arriving in batches).

    Returns
    -------
    (Z, Y, X, 2) float64: [..., 0] the weighted sum for MEAN (the value otherwise), [..., 1] the weight.
    """
    if interpolation not in INTERPOLATIONS or mode not in MODES:
        raise ValueError(f"interpolation must be one of {tuple(INTERPOLATIONS)} and mode one of {tuple(MODES)}, "
                         f"got {interpolation!r}, {mode!r}")
    images = np.asarray(images)
    if images.ndim != 3 or len(voxel_T_pixel) != len(images) or len(frame_ok) != len(images):
        raise ValueError(f"images (N, H, W) {images.shape}, voxel_T_pixel {np.shape(voxel_T_pixel)} and frame_ok "
                         f"{np.shape(frame_ok)} must agree in N")
    if tuple(mask.shape) != images.shape[1:]:
        raise ValueError(f"mask shape {mask.shape} differs from the frame shape {images.shape[1:]}")
    acc = np.zeros(tuple(shape) + (2,)) if accumulator is None else accumulator
    use = pixel_weights is not None
    if use and np.shape(pixel_weights) != images.shape:
        raise ValueError(f"pixel_weights shape {np.shape(pixel_weights)} differs from images {images.shape}")
    pw = np.ascontiguousarray(pixel_weights, dtype=np.float32) if use else np.ones((1, 1, 1), np.float32)
    _paste(np.ascontiguousarray(images), pw, use, np.ascontiguousarray(voxel_T_pixel, dtype=np.float64),
           np.ascontiguousarray(frame_ok, dtype=np.bool_), np.ascontiguousarray(mask, dtype=np.uint8),
           INTERPOLATIONS[interpolation], MODES[mode], acc)
    return acc


def finish(accumulator: np.ndarray, mode: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    """(data, weight), float32 (Z, Y, X): the mean (or value) where weight > 0, else 0; and the weight."""
    value, weight = accumulator[..., 0], accumulator[..., 1]
    hit = weight > 0
    out = np.zeros(value.shape, np.float32)
    if mode == "mean":
        np.divide(value, weight, out=out, where=hit, casting="unsafe")
    else:
        out[hit] = value[hit]
    return out, weight.astype(np.float32)
