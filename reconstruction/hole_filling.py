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


@numba.njit(cache=True, inline="always")
def _steps(pos, step, n, limit):
    # how many steps of `step` (-1, 0, 1) stay inside [0, n) from `pos`, at most `limit`
    if step > 0:
        return min(limit, n - 1 - pos)
    if step < 0:
        return min(limit, pos)
    return limit


@numba.njit(cache=True, nogil=True)
def _sticks(data, known, todo, length_limit, sticks_to_use, plus, out, done):
    nz, ny, nx = data.shape
    d = data.reshape(-1)
    k = known.reshape(-1)
    ns = STICKS.shape[0]
    values = np.zeros(ns)
    weights = np.zeros(ns)
    fwd = np.zeros(ns, np.int64)
    fwd_reach = np.zeros(ns, np.int64)
    offsets = np.empty(ns, np.int64)
    norms = np.empty(ns)
    for s in range(ns):
        offsets[s] = (STICKS[s, 2] * ny + STICKS[s, 1]) * nx + STICKS[s, 0]
        norms[s] = math.sqrt(STICKS[s, 0] ** 2 + STICKS[s, 1] ** 2 + STICKS[s, 2] ** 2)
    extra = 1 if plus else 0  # PLUS counts a stick of f + r steps as f + r + 1 long
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if not todo[z, y, x]:
                    continue
                p = (z * ny + y) * nx + x
                for s in range(ns):
                    weights[s] = 0.0
                    fwd[s] = 0
                    fwd_reach[s] = _steps(z, STICKS[s, 2], nz, _steps(y, STICKS[s, 1], ny,
                                                                       _steps(x, STICKS[s, 0], nx, length_limit - 1)))
                # Forward searches advance one step at a time in all directions, so short sticks complete
                # first; with one stick to use, a direction whose stick would already be longer than the
                # shortest complete one (steps * norm) cannot win and stops searching.
                shortest = np.inf
                for j in range(1, length_limit):
                    searching = False
                    for s in range(ns):
                        if fwd[s] != 0 or j > fwd_reach[s]:
                            continue
                        if sticks_to_use == 1 and (j + 1 + extra) * norms[s] > shortest * (1 + 1e-12):
                            continue
                        searching = True
                        q = p + j * offsets[s]
                        if not k[q]:
                            continue
                        fwd[s] = j
                        back = length_limit - 1 - j
                        if sticks_to_use == 1 and shortest < np.inf:
                            back = min(back, int(shortest / norms[s] * (1 + 1e-12)) - extra - j)
                        sx, sy, sz = STICKS[s, 0], STICKS[s, 1], STICKS[s, 2]
                        reach = _steps(z, -sz, nz, _steps(y, -sy, ny, _steps(x, -sx, nx, back)))
                        r = 0
                        q2 = p
                        for i in range(1, reach + 1):
                            q2 -= offsets[s]
                            if k[q2]:
                                r = i
                                break
                        if r == 0:
                            continue
                        fval, rval = d[q], d[q2]
                        if plus:
                            total = j + r + 1.0
                            wf = (r + 1) / total
                            values[s] = math.floor((1.0 - wf) * rval + wf * fval)
                        else:
                            total = float(j + r)
                            wf = r / total
                            values[s] = (1.0 - wf) * rval + wf * fval
                        weights[s] = 1.0 / (total * norms[s])
                        shortest = min(shortest, total * norms[s])
                    if not searching:
                        break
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
    d = data.reshape(-1)
    k = known.reshape(-1)
    max_range = (size - 1) // 2
    # flat offsets of the cube of each range, for voxels far enough from the border
    cube = np.empty((max_range + 1, (2 * max_range + 1) ** 3), np.int64)
    cube_n = np.zeros(max_range + 1, np.int64)
    for rng in range(1, max_range + 1):
        i = 0
        for dz in range(-rng, rng + 1):
            for dy in range(-rng, rng + 1):
                for dx in range(-rng, rng + 1):
                    cube[rng, i] = (dz * ny + dy) * nx + dx
                    i += 1
        cube_n[rng] = i
    for z in range(nz):
        for y in range(ny):
            for x in range(nx):
                if not todo[z, y, x]:
                    continue
                p = (z * ny + y) * nx + x
                total = 0.0
                count = 0
                for rng in range(1, max_range + 1):
                    if rng <= x < nx - rng and rng <= y < ny - rng and rng <= z < nz - rng:
                        for i in range(cube_n[rng]):
                            q = p + cube[rng, i]
                            if k[q]:
                                total += d[q]
                                count += 1
                    else:
                        for zz in range(max(z - rng, 0), min(z + rng, nz - 1) + 1):
                            for yy in range(max(y - rng, 0), min(y + rng, ny - 1) + 1):
                                for xx in range(max(x - rng, 0), min(x + rng, nx - 1) + 1):
                                    q = (zz * ny + yy) * nx + xx
                                    if k[q]:
                                        total += d[q]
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
    data : (Z, Y, X) compounded values (hole values are ignored), handled as float32 (sums in float64).
    known : (Z, Y, X) bool, voxels hit by compounding.
    elements : hole-filling elements, e.g. from a PLUS config or the ``[reconstruct]`` section.
    voxel_weight : (Z, Y, X) accumulated weights, needed by GAUSSIAN_ACCUMULATION.
    plus_compatible : truncate to integers and use PLUS's stick weights (see the module docstring).

    Returns
    -------
    (filled, filled_mask): float32 (Z, Y, X) with holes that no element filled set to 0, and a bool
    mask of the voxels filled here.
    """
    data = np.ascontiguousarray(data, dtype=np.float32)
    known = np.ascontiguousarray(known, dtype=np.bool_)
    if data.shape != known.shape or data.ndim != 3:
        raise ValueError(f"data {data.shape} and known {known.shape} must be the same (Z, Y, X) shape")
    out = np.where(known, data, np.float32(0))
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
            vw = np.ascontiguousarray(voxel_weight, np.float32) if use else np.zeros((1, 1, 1), np.float32)
            _windowed(data, known, todo, window_kernel(element), vw, use, element.min_ratio, plus_compatible,
                      out, done)
    return out, done
