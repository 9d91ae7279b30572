"""Filling unhit voxels (holes) of a compounded volume with PLUS's hole-filling elements (numba).

Each hole is given to the elements in order until one succeeds; every element reads only the voxels that
compounding hit (never values filled by another element), as PLUS does. Elements
(``vtkIGSIOFillHolesInVolume``):

- STICK: along 13 directions (axes, face and space diagonals) look for the nearest hit voxel on both sides
  within ``stick_length_limit`` steps in total; interpolate linearly along the shortest complete stick(s)
  (``sticks_to_use`` of them, ties included), weighting sticks by 1 / length.
- NEAREST_NEIGHBOR: the mean of the hit voxels on the smallest cube shell (up to size // 2) holding any.
- GAUSSIAN: Gaussian-weighted mean (sigma ``stdev`` voxels) of the hit voxels in a size^3 cube.
- GAUSSIAN_ACCUMULATION: as GAUSSIAN, each voxel's weight also multiplied by its accumulated weight.
- DISTANCE_WEIGHT_INVERSE: mean of the hit voxels in the cube weighted by 1 / distance.

The windowed elements succeed only when the known voxels are more than ``min_ratio`` of the cube.

``plus_compatible=True`` reproduces PLUS's uint8 arithmetic: results truncated to integers (also each
stick's interpolated value), and PLUS's stick weights (r + 1) / (f + r + 1) for the forward end at f steps
(r steps back) instead of the linear interpolation r / (f + r) used by default.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from reconstruction.plus_config import HoleFillingElement

STICKS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, 0, 1], [0, 1, 1], [1, -1, 0], [1, 0, -1],
                   [0, 1, -1], [1, 1, 1], [-1, 1, 1], [1, -1, 1], [-1, -1, 1]], np.int64)  # (dx, dy, dz)
STICK, NEAREST_NEIGHBOR, GAUSSIAN, GAUSSIAN_ACCUMULATION, DISTANCE_WEIGHT_INVERSE = range(5)
TYPES = {"STICK": STICK, "NEAREST_NEIGHBOR": NEAREST_NEIGHBOR, "GAUSSIAN": GAUSSIAN,
         "GAUSSIAN_ACCUMULATION": GAUSSIAN_ACCUMULATION, "DISTANCE_WEIGHT_INVERSE": DISTANCE_WEIGHT_INVERSE}


def window_kernel(element: HoleFillingElement) -> np.ndarray:
    """The (size, size, size) float32 weights of a windowed element (PLUS's values: a normalised Gaussian
    or 1 / distance with 0 at the centre)."""
    size = element.size
    d = np.arange(size, dtype=np.float64) - (size - 1) / 2.0
    dz, dy, dx = np.meshgrid(d, d, d, indexing="ij")
    if element.type in ("GAUSSIAN", "GAUSSIAN_ACCUMULATION"):
        s = np.float32(element.stdev)
        divisor = np.float32(s * s * 2.0)
        norm = np.float32((2 * math.pi) ** 1.5 * float(s) ** 3)
        return (np.float32(1.0) / norm * np.exp(-(dx ** 2 + dy ** 2 + dz ** 2) / divisor)).astype(np.float32)
    dist = np.sqrt(dx ** 2 + dy ** 2 + dz ** 2).astype(np.float32)
    return np.where(dist > 0, 1.0 / np.where(dist > 0, dist, 1), 0).astype(np.float32)


@numba.njit(cache=True, nogil=True)
def _sticks(data, known, todo, length_limit, sticks_to_use, plus, out, done):
    nz, ny, nx = data.shape
    ns = STICKS.shape[0]
    values = np.zeros(ns)
    weights = np.zeros(ns)
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if not todo[z, y, x]:
                    continue
                for s in range(ns):
                    sx, sy, sz = STICKS[s, 0], STICKS[s, 1], STICKS[s, 2]
                    weights[s] = 0.0
                    fwd = 0
                    fval = 0.0
                    for j in range(1, length_limit):
                        xt, yt, zt = x + j * sx, y + j * sy, z + j * sz
                        if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                            break
                        if known[zt, yt, xt]:
                            fwd = j
                            fval = data[zt, yt, xt]
                            break
                    if fwd == 0:
                        continue
                    rvs = 0
                    rval = 0.0
                    for j in range(1, length_limit - fwd):
                        xt, yt, zt = x - j * sx, y - j * sy, z - j * sz
                        if xt < 0 or yt < 0 or zt < 0 or xt >= nx or yt >= ny or zt >= nz:
                            break
                        if known[zt, yt, xt]:
                            rvs = j
                            rval = data[zt, yt, xt]
                            break
                    if rvs == 0:
                        continue
                    if plus:
                        total = fwd + rvs + 1.0
                        wf = (rvs + 1) / total
                        v = (1.0 - wf) * rval + wf * fval
                        values[s] = math.floor(v)
                    else:
                        total = float(fwd + rvs)
                        wf = rvs / total
                        values[s] = (1.0 - wf) * rval + wf * fval
                    weights[s] = 1.0 / (total * math.sqrt(sx * sx + sy * sy + sz * sz))
                used = 0
                sum_v = 0.0
                sum_w = 0.0
                while used < sticks_to_use:
                    best = 0.0
                    for s in range(ns):
                        if weights[s] > best:
                            best = weights[s]
                    if best == 0.0:
                        break
                    for s in range(ns):
                        if weights[s] == best:
                            sum_v += values[s] * weights[s]
                            sum_w += weights[s]
                            used += 1
                            weights[s] = 0.0
                if sum_w != 0.0:
                    v = sum_v / sum_w
                    out[z, y, x] = math.floor(v) if plus else v
                    done[z, y, x] = True


@numba.njit(cache=True, nogil=True)
def _nearest(data, known, todo, size, min_ratio, plus, out, done):
    nz, ny, nx = data.shape
    max_range = (size - 1) // 2
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if not todo[z, y, x]:
                    continue
                total = 0.0
                count = 0
                for rng in range(1, max_range + 1):
                    for zz in range(max(z - rng, 0), min(z + rng, nz - 1) + 1):
                        for yy in range(max(y - rng, 0), min(y + rng, ny - 1) + 1):
                            for xx in range(max(x - rng, 0), min(x + rng, nx - 1) + 1):
                                if known[zz, yy, xx]:
                                    total += data[zz, yy, xx]
                                    count += 1
                    if count > 0:
                        break
                if count > 0 and count / (size * size * size) > min_ratio:
                    v = total / count
                    out[z, y, x] = math.floor(v) if plus else v
                    done[z, y, x] = True


@numba.njit(cache=True, nogil=True)
def _windowed(data, known, todo, kernel, voxel_weight, use_voxel_weight, min_ratio, plus, out, done):
    nz, ny, nx = data.shape
    size = kernel.shape[0]
    half = (size - 1) // 2
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if not todo[z, y, x]:
                    continue
                sum_v = 0.0
                sum_w = 0.0
                count = 0
                for zz in range(max(z - half, 0), min(z + half, nz - 1) + 1):
                    for yy in range(max(y - half, 0), min(y + half, ny - 1) + 1):
                        for xx in range(max(x - half, 0), min(x + half, nx - 1) + 1):
                            if known[zz, yy, xx]:
                                wgt = np.float64(kernel[zz - z + half, yy - y + half, xx - x + half])
                                if use_voxel_weight:
                                    wgt *= voxel_weight[zz, yy, xx]
                                sum_v += data[zz, yy, xx] * wgt
                                sum_w += wgt
                                count += 1
                if sum_w != 0.0 and count / (size * size * size) > min_ratio:
                    v = sum_v / sum_w
                    out[z, y, x] = math.floor(v) if plus else v
                    done[z, y, x] = True


def fill_holes(data: np.ndarray, known: np.ndarray, elements: tuple[HoleFillingElement, ...],
               voxel_weight: np.ndarray | None = None, plus_compatible: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Fill the holes (``known`` False) of ``data`` with ``elements`` tried in order.

    Parameters
    ----------
    data : (Z, Y, X) compounded values (hole values are ignored).
    known : (Z, Y, X) bool, voxels hit by compounding.
    elements : hole-filling elements, e.g. from a PLUS config or the ``[reconstruct]`` section.
    voxel_weight : (Z, Y, X) accumulated weights, needed by GAUSSIAN_ACCUMULATION.
    plus_compatible : truncate to integers and use PLUS's stick weights (see the module docstring).

    Returns
    -------
    (filled, filled_mask): float64 (Z, Y, X) with holes that no element filled set to 0, and a bool
    mask of the voxels filled here.
    """
    data = np.ascontiguousarray(data, dtype=np.float64)
    known = np.ascontiguousarray(known, dtype=np.bool_)
    if data.shape != known.shape or data.ndim != 3:
        raise ValueError(f"data {data.shape} and known {known.shape} must be the same (Z, Y, X) shape")
    out = np.where(known, data, 0.0)
    done = np.zeros(data.shape, np.bool_)
    for element in elements:
        todo = ~known & ~done
        if not todo.any():
            break
        kind = TYPES.get(element.type)
        if kind is None:
            raise ValueError(f"unknown hole-filling element {element.type!r}; use one of {', '.join(TYPES)}")
        if kind == STICK:
            _sticks(data, known, todo, element.stick_length_limit, element.sticks_to_use, plus_compatible, out, done)
        elif kind == NEAREST_NEIGHBOR:
            _nearest(data, known, todo, element.size, element.min_ratio, plus_compatible, out, done)
        else:
            use = kind == GAUSSIAN_ACCUMULATION
            if use and voxel_weight is None:
                raise ValueError("GAUSSIAN_ACCUMULATION needs the accumulated voxel weights")
            vw = np.ascontiguousarray(voxel_weight, np.float64) if use else np.zeros((1, 1, 1))
            _windowed(data, known, todo, window_kernel(element), vw, use, element.min_ratio, plus_compatible,
                      out, done)
    return out, done
